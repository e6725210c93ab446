"""Place recognition for loop closing: a binary bag of ORB words and a keyframe database.

The method is DBoW2's (Gálvez-López and Tardós 2012, the one ORB-SLAM uses): each ORB
descriptor is quantised to its nearest visual word (Hamming), a keyframe becomes a
tf-idf weighted, L1-normalised word histogram, and two keyframes score
s = 1 − ½‖v₁ − v₂‖₁ in [0, 1]. An inverted index (word -> keyframes) makes a query cost
the number of shared words, not the map size. The vocabulary is flat (one level of
`n_words` k-majority centres): at a few thousand words a single brute-force Hamming pass
(cv2, SIMD popcount) is as fast as a vocabulary tree and simpler to train and ship.

The shipped vocabulary (`data/orb_vocabulary.npz`) is trained by
`python -m mmdslam_ros.tracking.train_vocabulary` from frames of the package's own
synthetic generator (so anyone can rebuild it), optionally plus real images.
"""
from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np

VOCABULARY_PATH = Path(__file__).resolve().parent / 'data' / 'orb_vocabulary.npz'


class Vocabulary:
    """Visual words [W, 32] (uint8 ORB descriptors) with their idf weights [W]."""

    def __init__(self, words: np.ndarray, idf: np.ndarray):
        """Wrap trained words and weights (see `load` and `train_vocabulary`)."""
        words = np.ascontiguousarray(words, dtype=np.uint8)
        idf = np.asarray(idf, dtype=np.float64)
        if words.ndim != 2 or words.shape[1] != 32 or len(words) < 2:
            raise ValueError(f'vocabulary words must be [W >= 2, 32] uint8, got {words.shape}')
        if idf.shape != (len(words),) or not np.isfinite(idf).all():
            raise ValueError(f'vocabulary idf must be [{len(words)}] finite, got {idf.shape}')
        self.words = words
        self.idf = idf
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)

    def __len__(self) -> int:
        return len(self.words)

    @staticmethod
    def load(path: str | Path = VOCABULARY_PATH) -> Vocabulary:
        """Load a vocabulary saved by `save` (default: the one shipped with the package).

        Raises:
            FileNotFoundError: with the command that rebuilds it, if the file is missing.
            ValueError: the file is not a vocabulary written by `save` (names the file).
        """
        path = Path(path).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f'ORB vocabulary {path} not found; rebuild it with '
                                    '`python -m mmdslam_ros.tracking.train_vocabulary`')
        try:
            with np.load(path) as data:
                return Vocabulary(data['words'], data['idf'])
        except (KeyError, OSError, TypeError, ValueError) as exc:
            raise ValueError(f'{path}: not an ORB vocabulary written by train_vocabulary '
                             f'({exc})') from None

    def save(self, path: str | Path) -> None:
        """Write the words and weights as a compressed .npz."""
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, words=self.words, idf=self.idf)

    def quantise(self, desc: np.ndarray) -> np.ndarray:
        """Return the nearest word id [N] of each descriptor [N, 32]."""
        if len(desc) == 0:
            return np.zeros(0, np.int64)
        matches = self._matcher.match(np.ascontiguousarray(desc, dtype=np.uint8), self.words)
        out = np.empty(len(desc), np.int64)
        for m in matches:
            out[m.queryIdx] = m.trainIdx
        return out

    def bow(self, desc: np.ndarray) -> dict[int, float]:
        """Return the L1-normalised tf-idf vector {word: weight} of a descriptor set."""
        words = self.quantise(desc)
        if len(words) == 0:
            return {}
        ids, counts = np.unique(words, return_counts=True)
        w = counts / len(words) * self.idf[ids]
        total = w.sum()
        if total <= 0:
            return {}
        return dict(zip(ids.tolist(), (w / total).tolist()))


def bow_score(a: dict[int, float], b: dict[int, float]) -> float:
    """Return DBoW2's L1 similarity 1 − ½‖a − b‖₁ of two normalised vectors, in [0, 1]."""
    # ‖a − b‖₁ = 2 − Σ_shared (|a| + |b| − |a − b|) for L1-normalised a, b.
    shared = sum(abs(a[w]) + abs(b[w]) - abs(a[w] - b[w]) for w in a.keys() & b.keys())
    return 0.5 * shared


def _as_arrays(vector: dict[int, float]) -> tuple:
    """Return a bag-of-words vector as (word ids [n] int64, weights [n] float64)."""
    return (np.fromiter(vector.keys(), np.int64, len(vector)),
            np.fromiter(vector.values(), np.float64, len(vector)))


class KeyframeDatabase:
    """Bag-of-words vectors of keyframes with an inverted index for queries."""

    def __init__(self):
        """Start empty."""
        self.vectors: dict[int, dict[int, float]] = {}
        self._index: dict[int, set[int]] = defaultdict(set)
        self._arrays: dict[int, tuple] = {}   # kf id -> (word ids [n], weights [n])
        self._n_words = 0

    def __len__(self) -> int:
        return len(self.vectors)

    def add(self, kf_id: int, vector: dict[int, float]) -> None:
        """Insert (or replace) keyframe `kf_id`'s vector."""
        self.remove(kf_id)
        self.vectors[kf_id] = vector
        for w in vector:
            self._index[w].add(kf_id)
        self._arrays[kf_id] = _as_arrays(vector)
        if vector:
            self._n_words = max(self._n_words, max(vector) + 1)

    def remove(self, kf_id: int) -> None:
        """Forget keyframe `kf_id` (no-op if absent)."""
        old = self.vectors.pop(kf_id, None)
        self._arrays.pop(kf_id, None)
        for w in old or ():
            self._index[w].discard(kf_id)

    def scores(self, vector: dict[int, float], kf_ids) -> np.ndarray:
        """Return `bow_score(vector, ·)` [K] of the stored keyframes `kf_ids` at once.

        With non-negative weights each shared word adds min(a_w, b_w) (`bow_score`'s
        term), and min(0, b_w) = 0 for the words the query lacks: one pass over the
        candidates' words against the query as a dense array, instead of a Python loop
        over every shared word of every candidate (the cost of a query on a long map).
        """
        kf_ids = list(kf_ids)
        if not kf_ids or not vector:
            return np.zeros(len(kf_ids))
        q_ids, q_w = _as_arrays(vector)
        dense = np.zeros(max(self._n_words, int(q_ids.max()) + 1))
        dense[q_ids] = q_w
        parts = [self._arrays[k] for k in kf_ids]
        sizes = np.array([len(p[0]) for p in parts])
        ids = np.concatenate([p[0] for p in parts])
        terms = np.minimum(dense[ids], np.concatenate([p[1] for p in parts]))
        return np.bincount(np.repeat(np.arange(len(parts)), sizes), weights=terms,
                           minlength=len(parts))

    def query(self, vector: dict[int, float], n: int, exclude=frozenset(),
              min_score: float = 0.0) -> list[tuple[int, float]]:
        """Return up to `n` (keyframe id, score), best first, sharing words with `vector`.

        Args:
            vector: the query's bag-of-words vector.
            n: how many results.
            exclude: keyframe ids never returned (the query's own neighbourhood).
            min_score: results scoring below this are dropped.
        """
        shared = set()
        for w in vector:
            shared |= self._index.get(w, set())
        shared -= set(exclude)
        shared = sorted(shared)
        scored = [(float(s), k) for s, k in zip(self.scores(vector, shared), shared)
                  if s >= min_score]
        scored.sort(reverse=True)
        return [(k, s) for s, k in scored[:n]]
