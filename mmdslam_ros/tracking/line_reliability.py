"""Per-line noise estimates from bundle-adjustment residuals.

A map line's terms (eqs. 3 and 4-6) carry fixed noise models: `line_2d_sigma` for the
endpoint-to-line distances and `line_3d_sigma` · z for the 3D error. Lines differ far
more than that: a sharp texture edge on a plane is measured to a fraction of a pixel and
its depth is the plane's, while an edge on a curved surface, a shadow boundary, or a
segment that EDLines cuts differently from frame to frame keeps a residual in every
keyframe that no pose explains. Treating both alike lets the second kind pull the poses.

After each BA the residuals a line leaves in its keyframes measure its own noise. Per
line and per term, the estimated variance ratio (χ² per degree of freedom, the line's
four parameters taken off) is shrunk towards the window's median line with
`PRIOR_DOF` degrees of freedom, so a line seen twice keeps the median's weight. A line
noisier than the median gets its information divided by the excess; none gets more than
the configured model, so the weights of the whole set stay where `BAConfig` puts them.
The tracker's pose fit and every later BA read the estimates (`info_scale`).
"""
from __future__ import annotations

import numpy as np

PRIOR_DOF = 8.0       # degrees of freedom of the median line's variance, as a prior
LINE_DOF = 2.0        # of the 4 parameters of a line, taken off each term's residuals


def info_scale(lines, ids: np.ndarray) -> np.ndarray | None:
    """Return [M, 2] information multipliers (2D term, 3D term) of map lines `ids`, or
    None where none of them has an excess (switched off, or not measured yet)."""
    ids = np.asarray(ids, np.int64)
    excess = np.column_stack([lines.excess_2d[ids], lines.excess_3d[ids]])
    return 1.0 / (1.0 + excess) if excess.any() else None


def estimate_excess(lm: np.ndarray, n_lines: int, chi2: np.ndarray, used: np.ndarray
                    ) -> np.ndarray:
    """Return [n_lines] variance excess (>= 0) of one term from its BA residuals.

    Args:
        lm: [N] line row of each observation (0..n_lines-1).
        chi2: [N] χ² of the observation at the configured model (2 residuals each).
        used: [N] bool: inlier observations that carry this term.
    """
    dof = np.maximum(2.0 * np.bincount(lm[used], minlength=n_lines) - LINE_DOF, 0.0)
    # A line seen once has no degree of freedom left: its residual says nothing.
    S = np.where(dof > 0, np.bincount(lm[used], weights=chi2[used], minlength=n_lines), 0.0)
    seen = dof >= 2.0 * 2 - LINE_DOF       # at least two observations
    if not seen.any():
        return np.zeros(n_lines)
    ref = float(np.median(S[seen] / dof[seen]))
    if ref <= 0.0:
        return np.zeros(n_lines)
    ratio = (PRIOR_DOF * ref + S) / (PRIOR_DOF + dof)
    return np.maximum(ratio / ref - 1.0, 0.0)


def update_from_ba(lines, ln_ids: np.ndarray, ln_lm: np.ndarray, chi2_2d: np.ndarray,
                   chi2_3d: np.ndarray, inliers: np.ndarray, has_3d: np.ndarray) -> None:
    """Store the excess of the BA's lines `ln_ids` in `lines` (caller holds the map lock).

    `ln_lm` [N] indexes `ln_ids`; chi2_* [N] are at the configured model (scale 1);
    `has_3d` [N] is False for occluding contours (no 3D term).
    """
    ln_ids = np.asarray(ln_ids, np.int64)
    if len(ln_ids) == 0 or len(ln_lm) == 0:
        return
    alive = lines.alive[ln_ids]
    for column, chi2, used in (('excess_2d', chi2_2d, inliers),
                               ('excess_3d', chi2_3d, inliers & has_3d)):
        excess = estimate_excess(ln_lm, len(ln_ids), np.nan_to_num(chi2, posinf=0.0), used)
        lines._cols[column][ln_ids[alive]] = excess[alive]
