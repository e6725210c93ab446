"""Robust kernel and outlier thresholds for the tracking errors (paper §III-A, ρ in eqs. 1–6).

The paper wraps every error in a robust function ρ; as in ORB-SLAM this is the Huber
kernel on the Mahalanobis norm, with the 95 % chi-square quantiles as outlier thresholds.
"""
from __future__ import annotations

import numpy as np

# 95 % quantiles of the chi-square distribution by degrees of freedom (ORB-SLAM's values).
CHI2_95 = {1: 3.841, 2: 5.991, 3: 7.815}


def huber_weights(chi2: np.ndarray, delta: float) -> np.ndarray:
    """Return the IRLS weight ρ'(χ²) of the Huber kernel for squared errors chi2 [N].

    Inside the threshold (√χ² ≤ delta) the weight is 1; outside it is delta / √χ², so the
    error grows linearly rather than quadratically.
    """
    chi2 = np.asarray(chi2, dtype=np.float64)
    norm = np.sqrt(np.maximum(chi2, 0.0))
    # delta / max(norm, delta) is exactly 1 inside and needs no errstate (called per LM step).
    return delta / np.maximum(norm, delta)


def robust_cost(chi2: np.ndarray, delta: float | None) -> np.ndarray:
    """Return the Huber cost ρ(χ²) [N] of squared errors chi2 [N] (plain χ² if delta is None).

    ρ(s) = s for √s ≤ delta and 2·delta·√s − delta² beyond, the g2o convention, so that
    ρ'(s) equals `huber_weights`.
    """
    chi2 = np.asarray(chi2, dtype=np.float64)
    if delta is None:
        return chi2
    norm = np.sqrt(np.maximum(chi2, 0.0))
    return np.where(norm <= delta, chi2, 2.0 * delta * norm - delta * delta)
