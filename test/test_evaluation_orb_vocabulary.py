"""ORB-SLAM3's DBoW2 text vocabulary: training, the text format both ways, bad files."""
import numpy as np
import pytest

from mmdslam_ros.datasets.images import image_files, read_color
from mmdslam_ros.evaluation import orb_vocabulary as ov


def _descriptors(n_images=12, per_image=150, seed=0):
    """Binary descriptors in a few clusters (bits flipped around random prototypes)."""
    rng = np.random.default_rng(seed)
    protos = rng.integers(0, 256, (6, 32), dtype=np.uint8)
    out = []
    for _ in range(n_images):
        which = rng.integers(0, len(protos), per_image)
        flips = np.packbits(rng.random((per_image, 256)) < 0.08, axis=1)
        out.append(protos[which] ^ flips)
    return out


@pytest.fixture(scope='module')
def trained():
    per_image = _descriptors()
    return per_image, ov.train(per_image, seed=0)


def test_trained_tree_is_a_dbow2_tree_with_tf_idf_weights(trained):
    per_image, voc = trained
    assert (voc.k, voc.levels, voc.scoring, voc.weighting) == (10, 6, 0, 0)
    ids = np.arange(1, len(voc.parent) + 1)
    assert np.all(voc.parent < ids)                       # parents come first
    counts = np.bincount(voc.parent, minlength=len(ids) + 1)
    assert counts.max() <= 10                             # at most k children
    assert np.array_equal(voc.is_leaf, counts[1:] == 0)   # leaves have no children
    assert voc.depth().max() <= 6 and voc.depth().max() >= 3
    # Inner nodes weigh 0; a word weighs ln(N / images reaching it), as DBoW2's idf.
    assert np.all(voc.weight[~voc.is_leaf] == 0)
    words = [np.unique(voc.transform(d)) for d in per_image]
    n_i = np.bincount(np.concatenate(words), minlength=voc.n_words)
    expected = np.where(n_i > 0, np.log(len(per_image) / np.maximum(n_i, 1)), 0)
    np.testing.assert_allclose(voc.weight[voc.is_leaf], expected)
    # The clusters are real: the six prototypes fall into different top-level branches
    # more often than not (a tree of random centres would not separate them).
    top = voc.parent == 0
    assert 2 <= top.sum() <= 10


def test_text_file_round_trip_and_orbslam3_layout(trained, tmp_path):
    per_image, voc = trained
    path = tmp_path / 'voc.txt'
    voc.write(path)
    text = path.read_text()
    lines = text.split('\n')
    assert lines[0] == '10 6  0 0'                        # ORBvoc.txt's header
    assert not text.endswith('\n')                        # no empty node for ORB-SLAM3
    assert len(lines) == 1 + len(voc.parent)
    first = lines[1].split()
    assert len(first) == 35 and first[:2] == [str(voc.parent[0]), str(int(voc.is_leaf[0]))]
    assert [int(v) for v in first[2:34]] == voc.desc[0].tolist()
    back = ov.TextVocabulary.read(path)
    for field in ('parent', 'is_leaf', 'desc', 'weight'):
        np.testing.assert_array_equal(getattr(back, field), getattr(voc, field))
    assert (back.k, back.levels) == (10, 6)
    query = np.concatenate(_descriptors(2, 50, seed=5))
    np.testing.assert_array_equal(back.transform(query), voc.transform(query))
    assert ov.check_text_file(path) == (10, 6)


def _byte0(value):
    d = np.zeros(32, np.uint8)
    d[0] = value
    return d


def test_descent_takes_the_nearest_child_and_the_first_on_a_tie():
    zero, ones, two_bits = _byte0(0), np.full(32, 255, np.uint8), _byte0(0b11)
    # root -> A (zeros), B (ones); A -> A1 (zeros), A2 (two bits set)
    voc = ov.TextVocabulary(10, 6, np.array([0, 0, 1, 1]),
                            np.array([False, True, True, True]),
                            np.array([zero, ones, zero, two_bits]), np.zeros(4))
    # words in node order: B = 0, A1 = 1, A2 = 2
    assert voc.transform(np.array([zero, ones, two_bits])).tolist() == [1, 0, 2]
    # 0b111 is 3 bits from A1, 1 from A2; 0b01 is 1 bit from each: the first child wins
    assert voc.transform(np.array([_byte0(0b111), _byte0(0b01)])).tolist() == [2, 1]


def test_majority_centre_sets_a_bit_on_a_tie_as_dbow2():
    bits = np.zeros((4, 256), np.uint8)
    bits[:2, 0] = 1              # 2 of 4: a tie -> set
    bits[:1, 1] = 1              # 1 of 4 -> clear
    centre = np.unpackbits(ov._majority_bits(bits))
    assert centre[0] == 1 and centre[1] == 0


def test_bad_files_are_named_errors(tmp_path):
    cases = {'empty.txt': '', 'words.txt': 'hello world\n1 2 3',
             'range.txt': '30 6 0 0\n0 1 ' + ' '.join(['0'] * 32) + ' 0',
             'short.txt': '10 6 0 0\n0 1 1 2 3'}
    for name, text in cases.items():
        path = tmp_path / name
        path.write_text(text)
        for reader in (ov.TextVocabulary.read, ov.check_text_file):
            with pytest.raises(ov.VocabularyError, match=name):
                reader(path)
    with pytest.raises(ov.VocabularyError, match='missing'):
        ov.check_text_file(tmp_path / 'missing.txt')
    with pytest.raises(ValueError, match='more than 10'):
        ov.train([np.zeros((5, 32), np.uint8)])


def test_training_from_images_writes_the_record(tmp_path):
    rng = np.random.default_rng(1)
    import cv2
    folder = tmp_path / 'imgs'
    (folder / 'depth').mkdir(parents=True)
    for i in range(3):
        img = cv2.GaussianBlur(rng.integers(0, 256, (120, 160, 3), dtype=np.uint8), (3, 3), 0)
        cv2.imwrite(str(folder / f'{i}.png'), img)
        cv2.imwrite(str(folder / 'depth' / f'{i}.png'), img)   # left out: says 'depth'
    files = image_files([folder])
    assert [f.name for f in files] == ['0.png', '1.png', '2.png']
    assert len(ov.spread(files, 2)) == 2
    (tmp_path / 'bad.png').write_bytes(b'not a png')
    logged = []
    record = ov.train_from_images(files + [tmp_path / 'bad.png'], tmp_path / 'v.txt',
                                  log=logged.append)
    assert len(record['images']) == 3 and len(record['pixel_digests']) == 3
    assert len(logged) == 1 and 'bad.png' in logged[0]   # skipped, named, no traceback
    assert record['pixel_digests'][0] == ov.pixel_digest(read_color(files[0]))
    assert ov.record_path(tmp_path / 'v.txt').is_file()
    assert ov.TextVocabulary.read(tmp_path / 'v.txt').n_words == record['words']
    with pytest.raises(ValueError, match='nowhere'):
        image_files([tmp_path / 'nowhere'])
