"""A DBoW2 vocabulary in ORB-SLAM3's text format, trained here (issue 22 §1).

ORB-SLAM3, the peer `mmdslam bench reference` runs, needs an ORB vocabulary tree; the
official `ORBvoc.txt` is not shipped by any wheel and cannot be downloaded here. This
module trains one the way DBoW2 does (Gálvez-López and Tardós 2012), with ORB-SLAM's
parameters: k = 10 branches, L = 6 levels, TF-IDF weighting, L1 scoring, hierarchical
k-medians on the binary descriptors (each centre bit the majority vote of its cluster,
DBoW2's `FORB::meanValue`, seeded by k-means++), a word's weight ln(N / N_i) over the N
training images. Descriptors are OpenCV's ORB with ORB-SLAM3's extractor settings (1000
features, scale 1.2, 8 levels, FAST 20): the same 256-bit rBRIEF pattern ORB-SLAM3 uses.

A tree is only as deep as its training set: a branch stops where it holds one
descriptor, so a few hundred images (a few 10⁵ descriptors) fill 4-5 of the 6 levels.
The header still says L = 6, as ORB-SLAM3 reads its direct-index level (L - 4 = 2)
from it.

The text format (`TemplatedVocabulary::loadFromTextFile` of ORB-SLAM3's DBoW2): a header
line `k L scoring weighting` (0 0 = L1, TF-IDF), then one line per node except the root,
in node-id order: `parent isLeaf d0 ... d31 weight` (descriptor bytes as integers). Node
ids are line numbers (root 0), a node's parent comes before it, and leaves are the words
in line order. The file ends without a newline: ORB-SLAM3's reader turns a trailing empty
line into an extra, empty child of the root.

`python -m mmdslam_ros.evaluation.orb_vocabulary --images DIR... --out voc.txt` trains one
from the images under the folders; `voc.txt.json` beside it lists a digest of every
training image, so the bench can refuse a vocabulary that saw the sequence it evaluates.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mmdslam_ros.datasets.errors import DatasetError
from mmdslam_ros.datasets.images import image_files, read_color
from mmdslam_ros.tracking.matching import hamming

K, LEVELS = 10, 6
L1_NORM, TF_IDF = 0, 0           # DBoW2's ScoringType / WeightingType enum values
MAX_IMAGES = 200                 # evenly spaced over the named images: training in minutes


class VocabularyError(ValueError):
    """A file that is not a DBoW2 text vocabulary (the message names it and why)."""


@dataclass
class TextVocabulary:
    """A DBoW2 vocabulary tree: node i + 1 is row i (the root, node 0, is implicit)."""

    k: int
    levels: int
    parent: np.ndarray            # [N] int64 parent node id (0 = root)
    is_leaf: np.ndarray           # [N] bool
    desc: np.ndarray              # [N, 32] uint8 node centres
    weight: np.ndarray            # [N] float64 idf of a word (0 on inner nodes)
    scoring: int = L1_NORM
    weighting: int = TF_IDF

    @property
    def n_words(self) -> int:
        return int(self.is_leaf.sum())

    def depth(self) -> np.ndarray:
        """Return the level of every node [N] (the root's children are level 1)."""
        depth = np.zeros(len(self.parent) + 1, np.int64)
        for i, p in enumerate(self.parent, start=1):   # parents come first
            depth[i] = depth[p] + 1
        return depth[1:]

    def transform(self, desc: np.ndarray) -> np.ndarray:
        """Return the word index of every descriptor [M, 32] (DBoW2's greedy descent).

        At each node the child at the smallest Hamming distance is taken, the first one
        on a tie, until a leaf; word indices count leaves in node order.
        """
        desc = np.ascontiguousarray(desc, np.uint8).reshape(-1, 32)
        children = _children(self.parent)
        node = np.zeros(len(desc), np.int64)
        active = np.ones(len(desc), bool)
        while active.any():
            for nid in np.unique(node[active]):
                rows = np.flatnonzero(active & (node == nid))
                kids = children[nid]
                d = _hamming(desc[rows], self.desc[kids - 1])
                node[rows] = kids[np.argmin(d, axis=1)]
            active = ~self.is_leaf[node - 1]
        word_of_node = np.cumsum(self.is_leaf) - 1
        return word_of_node[node - 1]

    def write(self, path: str | Path) -> None:
        """Write the vocabulary in ORB-SLAM3's text format (see the module docstring)."""
        rows = [f'{self.k} {self.levels}  {self.scoring} {self.weighting}']
        for p, leaf, d, w in zip(self.parent, self.is_leaf, self.desc, self.weight):
            rows.append(f'{p} {int(leaf)} ' + ' '.join(map(str, d.tolist())) + f' {w:.17g}')
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text('\n'.join(rows), encoding='ascii')

    @staticmethod
    def read(path: str | Path) -> TextVocabulary:
        """Read a text vocabulary (ours or the official ORBvoc.txt).

        Raises:
            VocabularyError: the header or a node line is malformed (names the line).
        """
        path = Path(path)
        try:
            text = path.read_text(encoding='ascii')
        except (OSError, UnicodeDecodeError) as exc:
            raise VocabularyError(f'{path}: cannot read a text vocabulary ({exc})') from None
        lines = text.split('\n')
        k, levels, scoring, weighting = _header(lines[0], path)
        body = [ln for ln in lines[1:] if ln.strip()]
        try:
            table = np.array([ln.split() for ln in body], dtype=np.float64)
        except ValueError:
            raise VocabularyError(f'{path}: node lines are not numbers '
                                  '(parent isLeaf 32 bytes weight)') from None
        if table.ndim != 2 or table.shape[1] != 35 or len(table) < 2:
            raise VocabularyError(f'{path}: expected node lines of 35 numbers, got '
                                  f'{table.shape}')
        parent = table[:, 0].astype(np.int64)
        if np.any(parent >= np.arange(1, len(parent) + 1)) or np.any(parent < 0):
            raise VocabularyError(f'{path}: a node names a parent that is not before it')
        desc = table[:, 2:34]
        if np.any((desc < 0) | (desc > 255)):
            raise VocabularyError(f'{path}: a descriptor byte is outside 0..255')
        return TextVocabulary(k, levels, parent, table[:, 1] > 0, desc.astype(np.uint8),
                              table[:, 34], scoring, weighting)


def _header(line: str, path: Path) -> tuple[int, int, int, int]:
    """Parse a header line `k L scoring weighting` in the ranges ORB-SLAM3 accepts."""
    try:
        k, levels, scoring, weighting = (int(v) for v in line.split())
    except ValueError:
        raise VocabularyError(f'{path}: first line {line[:60]!r} is not '
                              '"k L scoring weighting"') from None
    if not (0 <= k <= 20 and 1 <= levels <= 10 and 0 <= scoring <= 5 and 0 <= weighting <= 3):
        raise VocabularyError(f'{path}: header {line!r} is out of DBoW2\'s ranges')
    return k, levels, scoring, weighting


def check_text_file(path: str | Path) -> tuple[int, int]:
    """Check a vocabulary file's header and first node as ORB-SLAM3 will read them.

    ORB-SLAM3 ends the whole process on a file it cannot read, so the bench checks
    first; only the start is read (the official ORBvoc.txt has a million nodes).

    Returns:
        (k, L) of the header.

    Raises:
        VocabularyError: the file is missing, or its start is not a text vocabulary.
    """
    path = Path(path)
    try:
        with open(path, encoding='ascii') as f:
            head, first = f.readline(), f.readline()
    except (OSError, UnicodeDecodeError) as exc:
        raise VocabularyError(f'{path}: cannot read a text vocabulary ({exc})') from None
    k, levels, _, _ = _header(head, path)
    fields = first.split()
    if len(fields) != 35 or not all(v.lstrip('-').replace('.', '', 1).isdigit()
                                    for v in fields[:34]):
        raise VocabularyError(f'{path}: second line is not a node '
                              '"parent isLeaf 32 bytes weight"')
    return k, levels


def _hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return the Hamming distances [len(a), len(b)] between uint8 descriptors [.., 32]."""
    return hamming(a[:, None], b[None])


def _children(parent: np.ndarray) -> list[np.ndarray]:
    """Return the child node ids of every node id 0..N, in node order."""
    ids = np.arange(1, len(parent) + 1)
    order = np.argsort(parent, kind='stable')
    bounds = np.searchsorted(parent[order], np.arange(len(parent) + 2))
    return [ids[order[bounds[i]:bounds[i + 1]]] for i in range(len(parent) + 1)]


def _k_medians(desc: np.ndarray, k: int, rng, iterations: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """Cluster descriptors [N > k, 32]; return (cluster of each [N], centres [C, 32]).

    k-means++ seeding (a centre drawn with probability ∝ distance, DBoW2's
    initiateClustersKMpp), then majority-vote centres until the assignment stops changing
    or `iterations` rounds (DBoW2 runs to convergence; the cap bounds training time). The
    assignment returned is to the centres returned (nearest, first on a tie), so a
    descriptor's descent through the tree follows its cluster.
    """
    n = len(desc)
    first = rng.integers(n)
    centres = [desc[first]]
    dmin = _hamming(desc, desc[first:first + 1])[:, 0].astype(np.float64)
    for _ in range(k - 1):
        if dmin.sum() <= 0:
            break                 # every descriptor equals a centre: fewer clusters
        pick = rng.choice(n, p=dmin / dmin.sum())
        centres.append(desc[pick])
        dmin = np.minimum(dmin, _hamming(desc, desc[pick:pick + 1])[:, 0])
    centres = np.array(centres)
    bits = np.unpackbits(desc, axis=1)
    assign = np.argmin(_hamming(desc, centres), axis=1)
    for _ in range(iterations):
        # An empty cluster keeps its centre (DBoW2 would give it an empty mean).
        new_centres = np.array([_majority_bits(bits[assign == c]) if np.any(assign == c)
                                else centres[c] for c in range(len(centres))])
        new = np.argmin(_hamming(desc, new_centres), axis=1)
        centres, converged, assign = new_centres, np.array_equal(new, assign), new
        if converged:
            break
    return assign, centres


def train(per_image: list[np.ndarray], k: int = K, levels: int = LEVELS,
          iterations: int = 10, seed: int = 0) -> TextVocabulary:
    """Train a DBoW2 tree on the descriptors of each training image [N_i, 32] uint8.

    A node with at most k descriptors gets one leaf per descriptor (DBoW2's trivial
    case); a branch stops at level `levels` or where it holds one descriptor. Empty
    clusters make no node. Word weights are idf = ln(N / N_i), N_i the training images
    whose descriptors reach word i by `transform`; inner nodes weigh 0.

    Raises:
        ValueError: fewer than k + 1 descriptors in all.
    """
    per_image = [np.ascontiguousarray(d, np.uint8).reshape(-1, 32) for d in per_image]
    desc = np.concatenate(per_image) if per_image else np.zeros((0, 32), np.uint8)
    if len(desc) <= k:
        raise ValueError(f'need more than {k} ORB descriptors to train a vocabulary, '
                         f'got {len(desc)}')
    rng = np.random.default_rng(seed)
    parent, centre = [], []
    stack = [(0, np.arange(len(desc)), 1)]   # (node id, descriptor rows, level of children)
    while stack:
        nid, rows, level = stack.pop()
        if len(rows) <= k:
            groups, centres = [[r] for r in rows], desc[rows]
        else:
            assign, centres = _k_medians(desc[rows], k, rng, iterations)
            used = np.unique(assign)          # empty clusters make no node
            groups, centres = [rows[assign == c] for c in used], centres[used]
        first = len(parent) + 1
        parent += [nid] * len(groups)
        centre += list(centres)
        if level < levels:
            stack += [(first + i, np.asarray(g), level + 1) for i, g in enumerate(groups)
                      if len(g) > 1][::-1]
    parent = np.array(parent, np.int64)
    # Depth-first ids give children after their parent; a leaf is a node nobody names.
    is_leaf = ~np.isin(np.arange(1, len(parent) + 1), parent)
    voc = TextVocabulary(k, levels, parent, is_leaf, np.array(centre, np.uint8),
                         np.zeros(len(parent)))
    images_with = np.zeros(voc.n_words)
    words = voc.transform(desc)
    for part in np.split(words, np.cumsum([len(d) for d in per_image])[:-1]):
        images_with[np.unique(part)] += 1
    idf = np.where(images_with > 0, np.log(len(per_image) / np.maximum(images_with, 1)), 0.0)
    voc.weight[is_leaf] = idf
    return voc


def _majority_bits(bits: np.ndarray) -> np.ndarray:
    """Return the packed majority [32] of unpacked descriptor bits [N, 256] (FORB::meanValue).

    A bit is set when at least half the descriptors have it (a tie sets it, as DBoW2).
    """
    return np.packbits(2 * bits.sum(0, dtype=np.int64) >= len(bits))


def orb_extractor():
    """Return OpenCV's ORB with ORB-SLAM3's TUM RGB-D extractor settings."""
    return cv2.ORB_create(nfeatures=1000, scaleFactor=1.2, nlevels=8, edgeThreshold=19,
                          fastThreshold=20)


def spread(files: list[Path], max_images: int = MAX_IMAGES) -> list[Path]:
    """Return at most `max_images` of the files, evenly spaced over them."""
    if len(files) <= max_images:
        return list(files)
    return [files[i] for i in np.linspace(0, len(files) - 1, max_images).astype(int)]


def pixel_digest(rgb: np.ndarray) -> str:
    """Return a digest of an image's pixels (its size included), to spot a reused image."""
    rgb = np.ascontiguousarray(rgb, np.uint8)
    return hashlib.sha1(repr(rgb.shape).encode() + rgb.tobytes()).hexdigest()


def descriptors(rgb: np.ndarray, orb=None) -> np.ndarray:
    """Return the ORB descriptors [N, 32] of an RGB image (ORB-SLAM3's settings)."""
    orb = orb or orb_extractor()
    _, desc = orb.detectAndCompute(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), None)
    return np.zeros((0, 32), np.uint8) if desc is None else desc


def train_from_images(files: list[Path], out: Path, seed: int = 0,
                      log=print) -> dict:
    """Train on the images, write `out` and its `out.json` record; return the record.

    The record names the vocabulary's parameters, the training images and a pixel digest
    of each (`pixel_digest`), which the bench checks against the sequences it evaluates.

    Raises:
        ValueError: no image could be read, or too few descriptors.
    """
    t0 = time.perf_counter()
    orb = orb_extractor()
    per_image, used, digests = [], [], []
    for path in files:
        try:
            rgb = read_color(path)
        except DatasetError as exc:
            log(f'orb vocabulary: skipping unreadable image ({exc})')
            continue
        per_image.append(descriptors(rgb, orb))
        used.append(str(path))
        digests.append(pixel_digest(rgb))
    if not per_image:
        raise ValueError('no readable training image')
    voc = train(per_image, seed=seed)
    voc.write(out)
    depth = voc.depth()
    record = {'format': 'DBoW2 text (ORB-SLAM3)', 'k': voc.k, 'L': voc.levels,
              'weighting': 'tf-idf', 'scoring': 'L1', 'words': voc.n_words,
              'levels_populated': int(depth.max()),
              'descriptors': int(sum(len(d) for d in per_image)), 'images': used,
              'pixel_digests': digests, 'seed': seed,
              'train_s': round(time.perf_counter() - t0, 1)}
    record_path(out).write_text(json.dumps(record, indent=1), encoding='utf-8')
    return record


def record_path(vocabulary: Path) -> Path:
    """Return where the training record of a vocabulary file lives (`<file>.json`)."""
    return Path(str(vocabulary) + '.json')


def main(argv=None) -> int:
    """Train a vocabulary from the named folders' images; print what it holds."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--images', type=Path, nargs='+', required=True,
                        help='folders of colour images (found recursively; paths that '
                             'say "depth" are left out)')
    parser.add_argument('--out', type=Path, required=True, help='vocabulary file to write')
    parser.add_argument('--max-images', type=int, default=MAX_IMAGES)
    parser.add_argument('--seed', type=int, default=0)
    args = parser.parse_args(argv)
    try:
        files = spread(image_files(args.images), args.max_images)
        record = train_from_images(files, args.out, args.seed)
    except ValueError as exc:
        print(f'orb vocabulary: {exc}', file=sys.stderr)
        return 2
    print(f'wrote {args.out}: {record["words"]} words, {record["levels_populated"]} of '
          f'{record["L"]} levels populated, from {record["descriptors"]} descriptors of '
          f'{len(record["images"])} images in {record["train_s"]} s')
    return 0


if __name__ == '__main__':
    sys.exit(main())
