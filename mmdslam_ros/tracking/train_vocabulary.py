"""Train the ORB vocabulary of place recognition (loop closing, paper §III-A).

`python -m mmdslam_ros.tracking.train_vocabulary [--out PATH] [--images DIR ...]`

Descriptors come from the tracker's own ORB extractor on frames of every synthetic scene
(several seeds, so textures and layouts vary), optionally plus the colour images of
real RGB-D folders given with --images (every tenth image). Words are k-majority
centres (k-means under Hamming distance, each centre bit the majority vote of its
cluster, as DBoW2 trains its binary vocabularies), seeded by k-means++; idf is
log(N / n_w) over the training images.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from mmdslam_ros.datasets.images import image_files
from mmdslam_ros.datasets.synthetic import SCENES, SyntheticConfig, SyntheticSequence
from mmdslam_ros.tracking.config import FeatureConfig
from mmdslam_ros.tracking.features import FeatureExtractor
from mmdslam_ros.tracking.matching import hamming
from mmdslam_ros.tracking.place_recognition import VOCABULARY_PATH, Vocabulary


def synthetic_descriptors(seeds=(0, 1, 2), frames_per_seed: int = 12, width: int = 640,
                          height: int = 480) -> list[np.ndarray]:
    """Return ORB descriptors [N_i, 32] per image of every synthetic scene and seed."""
    out = []
    for scene in SCENES:
        for seed in seeds:
            seq = SyntheticSequence(SyntheticConfig(scene, width, height, 600, seed=seed))
            ext = FeatureExtractor(seq.camera, FeatureConfig(use_lines=False))
            for i in np.linspace(0, len(seq) - 1, frames_per_seed).astype(int):
                f = seq[int(i)]
                gray = cv2.cvtColor(f.color, cv2.COLOR_RGB2GRAY)
                out.append(ext.extract_points(gray, f.depth).desc)
    return out


def image_descriptors(folder: Path, step: int = 10) -> list[np.ndarray]:
    """Return ORB descriptors per image of every `step`-th colour image under `folder`."""
    paths = image_files([folder])[::step]
    out = []
    ext = None
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            print(f'skipping unreadable image {p}', file=sys.stderr)
            continue
        if ext is None or ext.camera.width != img.shape[1]:
            from mmdslam_ros.datasets.synthetic import synthetic_camera  # noqa: PLC0415
            ext = FeatureExtractor(synthetic_camera(img.shape[1], img.shape[0]),
                                   FeatureConfig(use_lines=False))
        out.append(ext.extract_points(img, np.zeros(img.shape, np.float32)).desc)
    return out


def k_majority(desc: np.ndarray, k: int, iterations: int = 10, seed: int = 0
               ) -> np.ndarray:
    """Cluster binary descriptors [N, 32] into `k` majority-vote centres [k, 32]."""
    rng = np.random.default_rng(seed)
    n = len(desc)
    if n < k:
        raise ValueError(f'need at least {k} descriptors to train {k} words, got {n}')
    # k-means++ seeding on a subsample keeps the start spread over descriptor space.
    sample = desc[rng.choice(n, min(n, 20 * k), replace=False)]
    centres = [sample[rng.integers(len(sample))]]
    d = hamming(sample, centres[0][None]).astype(np.float64)
    for _ in range(k - 1):
        p = d ** 2
        c = sample[rng.choice(len(sample), p=p / p.sum())] if p.sum() > 0 else \
            sample[rng.integers(len(sample))]
        centres.append(c)
        d = np.minimum(d, hamming(sample, c[None]))
    centres = np.array(centres, np.uint8)
    bits = np.unpackbits(desc, axis=1)
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    for _ in range(iterations):
        assign = np.array([m.trainIdx for m in matcher.match(desc, centres)])
        counts = np.bincount(assign, minlength=k)
        sums = np.zeros((k, 256))
        np.add.at(sums, assign, bits)
        new = np.packbits(sums * 2 > counts[:, None], axis=1)
        # An empty cluster keeps its centre (it may attract points next round).
        new[counts == 0] = centres[counts == 0]
        if np.array_equal(new, centres):
            break
        centres = new
    return centres


def train(per_image: list[np.ndarray], n_words: int = 1024, iterations: int = 10,
          seed: int = 0) -> Vocabulary:
    """Train words on all descriptors and idf over the images they came from."""
    desc = np.concatenate(per_image)
    words = k_majority(desc, n_words, iterations, seed)
    vocab = Vocabulary(words, np.ones(n_words))
    n_images = np.zeros(n_words)
    for d in per_image:
        n_images[np.unique(vocab.quantise(d))] += 1
    idf = np.log(len(per_image) / np.maximum(n_images, 1.0))
    return Vocabulary(words, idf)


def main(argv=None) -> int:
    """Train and save the vocabulary; print its size and training-set statistics."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--out', type=Path, default=VOCABULARY_PATH)
    parser.add_argument('--words', type=int, default=1024)
    parser.add_argument('--iterations', type=int, default=10)
    parser.add_argument('--frames-per-seed', type=int, default=12)
    parser.add_argument('--images', type=Path, nargs='*', default=[],
                        help='extra folders of real colour images (every 10th is used)')
    args = parser.parse_args(argv)
    per_image = synthetic_descriptors(frames_per_seed=args.frames_per_seed)
    for folder in args.images:
        if not folder.is_dir():
            print(f'--images {folder}: not a folder', file=sys.stderr)
            return 2
        per_image += image_descriptors(folder)
    vocab = train(per_image, args.words, args.iterations)
    vocab.save(args.out)
    print(f'wrote {args.out}: {len(vocab)} words from '
          f'{sum(len(d) for d in per_image)} descriptors of {len(per_image)} images')
    return 0


if __name__ == '__main__':
    sys.exit(main())
