"""One correction protocol: a pose correction for keyframe id k moves exactly keyframe k.

Both paths are run on keyframes whose ids are not their positions (3, 7, 12): here the
plain pipeline (`run_slam`, the tracker's `{id: T_wc}` corrections straight to the
mapper); the mapper node (bundles and `keyframe/path` as the tracker node sends them, by
id) in test_nodes_mapper_corrections, with these helpers. Each Gaussian belongs to the
keyframe that seeded it (`anchor`): only keyframe 7's move.
"""
import functools

import numpy as np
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


@functools.lru_cache(maxsize=1)
def sequence():
    """Return the 9-frame synthetic sequence the keyframes come from."""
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

    def track(self, frame, next_frame=None):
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


def test_plain_pipeline_moves_exactly_the_keyframe_of_the_correction(tmp_path, monkeypatch):
    from mmdslam_ros.mapping.mapper import Mapper
    from mmdslam_ros.pipeline import plain
    from mmdslam_ros.tracking import tracker as tracker_module
    seq = sequence()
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
