"""One correction protocol: a pose correction for keyframe id k moves exactly keyframe k.

Both paths are run on keyframes whose ids are not their positions (3, 7, 12): the plain
pipeline (`run_slam`, the tracker's `{id: T_wc}` corrections straight to the mapper) and
the mapper node (bundles and `keyframe/path` as the tracker node sends them, by id). Each
Gaussian belongs to the keyframe that seeded it (`anchor`): only keyframe 7's move.
"""
import numpy as np
import pytest
import torch

from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence
from mmdslam_ros.keyframe import Keyframe
from mmdslam_ros.mapping.config import MapperConfig
from mmdslam_ros.tracking.tracker import TrackResult

IDS = {3: 0, 7: 3, 12: 6}       # keyframe id -> frame index
MOVED = 7
SHIFT = np.array([0.03, 0.0, -0.02])
# An iteration budget: no training after the correction, so only the correction moves.
CFG = MapperConfig(keyframe_budget_s=0.0, iterations_per_keyframe=2)


@pytest.fixture(scope='module')
def seq():
    return SyntheticSequence(SyntheticConfig(width=160, height=120, n_frames=9, fps=10.0))


def _keyframe(seq, kf_id):
    f = seq[IDS[kf_id]]
    return Keyframe(id=kf_id, stamp=float(f.stamp), color=f.color, depth=f.depth,
                    camera=f.camera, T_wc=f.gt_pose)


def _shifted(T):
    out = T.copy()
    out[:3, 3] += SHIFT
    return out


def _assert_only_moved(model, before, moved):
    """Check that the Gaussians of keyframe `moved` moved by SHIFT and no others moved."""
    anchor = model.anchor
    assert set(anchor.tolist()) == set(IDS), 'every keyframe seeds Gaussians'
    delta = model.means.detach() - before
    mine = anchor == (-1 if moved is None else moved)
    assert mine.any() == (moved is not None)
    assert torch.allclose(delta[mine], torch.tensor(SHIFT, dtype=delta.dtype), atol=1e-5)
    assert torch.equal(delta[~mine], torch.zeros_like(delta[~mine]))


class _FakeTracker:
    """The Tracker calls run_slam makes: keyframes 3, 7, 12, then a correction of 7."""

    def __init__(self, seq):
        self.seq, self.i, self.stats = seq, -1, {}
        self.poses = {k: (float(seq[i].stamp), seq[i].gt_pose) for k, i in IDS.items()}
        self._kfs, self._corr = [], None

    def track(self, frame):
        self.i += 1
        self._kfs = [_keyframe(self.seq, k) for k, i in IDS.items() if i == self.i]
        if self.i == max(IDS.values()) + 1:       # the frame after the last keyframe
            self.poses[MOVED] = (self.poses[MOVED][0], _shifted(self.poses[MOVED][1]))
            self._corr = {MOVED: self.poses[MOVED][1]}
        made = [kf.id for kf in self._kfs]
        return TrackResult(frame.stamp, frame.gt_pose, 'ok', bool(made),
                           made[0] if made else None, 0, 0, 0.0)

    def pop_keyframes(self):
        out, self._kfs = self._kfs, []
        return out

    def pop_pose_corrections(self):
        out, self._corr = self._corr, None
        return out

    def keyframe_poses(self):
        return dict(self.poses)

    def optimize_global(self):
        return {'ok': True}

    def close(self):
        pass

    def trajectory(self):
        n = self.i + 1
        return (np.array([self.seq[i].stamp for i in range(n)]),
                np.array([self.seq[i].gt_pose for i in range(n)]))


def test_plain_pipeline_moves_exactly_the_keyframe_of_the_correction(seq, tmp_path,
                                                                    monkeypatch):
    from mmdslam_ros.mapping.mapper import Mapper
    from mmdslam_ros.pipeline import plain
    from mmdslam_ros.tracking import tracker as tracker_module
    monkeypatch.setattr(tracker_module, 'Tracker', lambda camera, cfg: _FakeTracker(seq))
    torch.set_num_threads(1)
    mapper = Mapper(CFG, device='cpu')
    calls, before = [], []
    real_update = mapper.update_poses

    def update_poses(poses):
        if not calls:        # the map as the correction finds it
            mapper.apply_pending()
            before.append(mapper.model.means.detach().clone())
        calls.append({k: np.array(T) for k, T in poses.items()})
        real_update(poses)
    mapper.update_poses = update_poses
    monkeypatch.setattr(plain, '_make_mapper', lambda cfg, device: mapper)
    res = plain.run_slam(seq, None, CFG, tmp_path, progress=False)
    assert res['keyframes'] == 3 and res['mapper_iterations'] == 3 * 2
    assert list(calls[0]) == [MOVED]
    mapper.apply_pending()
    _assert_only_moved(mapper.model, before[0], MOVED)


@pytest.fixture()
def mapper_node():
    pytest.importorskip('rclpy')
    import rclpy

    from mmdslam_ros.nodes.mapper_node import MapperNode
    from mmdslam_ros.pipeline.in_process import node_parameters
    torch.set_num_threads(1)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = MapperNode('mapper_protocol', context=ctx, parameter_overrides=node_parameters(
        CFG, output_dir='', train_when_idle=False, save_on_shutdown=False,
        render_rate_hz=0.0))
    try:
        yield node
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_mapper_node_moves_exactly_the_keyframe_named_in_keyframe_path(seq, mapper_node):
    from mmdslam_ros.nodes import messages
    node = mapper_node
    for kf_id in IDS:                      # the bundles as the tracker node sends them
        for part, msg in messages.keyframe_to_messages(_keyframe(seq, kf_id)).items():
            node._on_part(part, msg)
    assert node.wait_idle(120.0) and node.counts['keyframes_added'] == 3
    node.mapper.apply_pending()
    means = node.mapper.model.means.detach().clone()
    poses = {k: (float(seq[i].stamp), seq[i].gt_pose) for k, i in IDS.items()}

    def send(path):
        node._on_path(path)
        assert node.wait_idle(60.0)
        node.mapper.apply_pending()

    # Keyframe 7's id with keyframe 3's stamp: a keyframe 7 of another tracker session
    # (before a ~/reset), so neither 7 nor 3 moves.
    send(messages.keyframe_path_msg({MOVED: (poses[3][0], _shifted(poses[MOVED][1]))}))
    _assert_only_moved(node.mapper.model, means, None)
    # A Path that names no keyframes is refused by name and moves nothing.
    send(messages.path_msg([poses[MOVED][0]], [_shifted(poses[MOVED][1])]))
    _assert_only_moved(node.mapper.model, means, None)
    assert node.warnings.snapshot().get('bad_path') == 1
    assert node.counts['pose_updates'] == 0
    # The tracker node's whole path after a BA that moved keyframe 7 only.
    moved = {**poses, MOVED: (poses[MOVED][0], _shifted(poses[MOVED][1]))}
    send(messages.keyframe_path_msg(moved))
    _assert_only_moved(node.mapper.model, means, MOVED)
    assert node.counts['pose_updates'] == 1
