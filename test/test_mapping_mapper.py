"""Mapper core: fitting a tiny synthetic scene, pose updates, input checks, threading."""
import threading

import numpy as np
import pytest
import torch

from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence
from mmdslam_ros.evaluation.image_metrics import psnr
from mmdslam_ros.geometry import so3_exp
from mmdslam_ros.keyframe import Keyframe
from mmdslam_ros.mapping.config import MapperConfig
from mmdslam_ros.mapping.mapper import Mapper

KEYFRAMES = (0, 6, 12, 18, 24)
HELD_OUT = (3, 9, 15, 21)


@pytest.fixture(scope='module')
def seq():
    torch.set_num_threads(1)
    return SyntheticSequence(SyntheticConfig(scene='atlanta_room', width=64, height=48,
                                             n_frames=25, seed=0))


def keyframe(seq, i, lines=True):
    f = seq[i]
    return Keyframe(i, f.stamp, f.color, f.depth, f.camera, f.gt_pose,
                    lines_w=seq.line_segments_world() if lines else np.zeros((0, 2, 3)))


def held_out_psnr(mapper, seq):
    vals = []
    for i in HELD_OUT:
        f = seq[i]
        color, _, _ = mapper.render(f.camera, f.gt_pose)
        vals.append(psnr(color, f.color, mask=f.depth > 0))
    return float(np.mean(vals))


def test_training_raises_held_out_psnr(seq):
    cfg = MapperConfig(train_scale=1.0, init_stride=2, conversion_interval=50, tss_n=2)
    mapper = Mapper(cfg, device='cpu')
    for i in KEYFRAMES:
        mapper.add_keyframe(keyframe(seq, i))
    mapper.apply_pending()
    before = held_out_psnr(mapper, seq)
    out = mapper.train(600)
    after = held_out_psnr(mapper, seq)
    # Seeded from exact depth the map already looks roughly right (~21.5 dB); 600 steps
    # must add a clear margin on views it never trained on (29.8-30.8 dB here over mapper
    # seeds 0-2; at 300 steps it is still in its transient, 23-26 dB by the seed).
    assert after > before + 4.0 and after > 27.5, (before, after)
    assert out['iterations'] == 600 and out['keyframes'] == len(KEYFRAMES)
    counts = out['counts']
    assert sum(counts.values()) == out['n_gaussians'] == len(mapper.model)
    assert sum(v for k, v in counts.items() if k.startswith('stable')) > 0  # TSS promoted some
    assert out['l_shape'] == 0 and 0 <= out['l_dir'] <= 1   # default shape weight 0: skipped


def test_refine_all_trains_the_keyframes_the_window_left_behind(seq):
    # A window of the 2 latest keyframes and no random older ones: the first 3 keyframes
    # are never trained; refine_all_keyframes trains all 5 and fits the early ones better.
    cfg = MapperConfig(train_scale=1.0, init_stride=2, window_size=2, n_random_old=0)
    early = KEYFRAMES[:3]

    def fit(refine_all):
        mapper = Mapper(cfg, device='cpu')
        mapper.refine_all_keyframes = refine_all
        for i in KEYFRAMES:
            mapper.add_keyframe(keyframe(seq, i))
        mapper.train(150)
        trained = [mapper.views[i].trained for i in KEYFRAMES]
        vals = [psnr(mapper.render(seq[i].camera, seq[i].gt_pose)[0], seq[i].color,
                     mask=seq[i].depth > 0) for i in early]
        return trained, float(np.mean(vals)), mapper.stats()['refine_all_keyframes']

    trained, recent_psnr, flag = fit(False)
    assert trained[:3] == [0, 0, 0] and sum(trained) == 150 and flag is False
    trained, all_psnr, flag = fit(True)
    assert min(trained) >= 15 and sum(trained) == 150 and flag is True
    assert all_psnr > recent_psnr + 1.0, (recent_psnr, all_psnr)


def _rigid(deg, axis, t):
    G = np.eye(4)
    G[:3, :3] = so3_exp(np.radians(deg) * np.asarray(axis, float) / np.linalg.norm(axis))
    G[:3, 3] = t
    return G



def test_a_settled_map_only_trains(seq):
    # Mapper.settled (the end of mmdslam run's refinement): the Gaussians stay the same
    # rows, types and states while training goes on and lowers the loss; unsettled, the
    # density control edits the map again.
    cfg = MapperConfig(train_scale=1.0, init_stride=2, densify_interval=20, densify_start=0,
                       densify_grad_threshold=1e-7, conversion_interval=20, tss_n=1,
                       tss_min_seen=0)
    mapper = Mapper(cfg, device='cpu')
    for i in KEYFRAMES:
        mapper.add_keyframe(keyframe(seq, i))
    mapper.train(40)
    before = mapper.stats()
    assert before['density']['n_clone'] + before['density']['n_split'] > 0   # it edits
    mapper.settled = True
    means = mapper.model.params['means'].detach().clone()
    out = mapper.train(60)
    assert out['settled'] is True and out['iterations'] == 100
    assert out['n_gaussians'] == before['n_gaussians'] and out['counts'] == before['counts']
    assert out['density'] == before['density']
    assert not torch.equal(mapper.model.params['means'], means)     # but it trains
    mapper.settled = False
    assert mapper.train(20)['n_gaussians'] != before['n_gaussians']

def test_a_pose_correction_moves_the_keyframes_gaussians_with_it(seq):
    # Densification runs (clones, splits, merges), so children must keep their anchor too.
    mapper = Mapper(MapperConfig(train_scale=1.0, init_stride=2, densify_start=10,
                                 densify_interval=10, init_scale=1.0, pyramid_levels=1,
                                 exposure=False))
    for i in (0, 12):
        mapper.add_keyframe(keyframe(seq, i))
    mapper.apply_pending()
    seeded = len(mapper.model)
    fitted = mapper.train(60)['l_rgb']
    assert len(mapper.model) != seeded                     # densification edited rows
    assert set(mapper.model.anchor.tolist()) == {0, 12}
    cam, T0, T12 = seq[0].camera, seq[0].gt_pose, seq[12].gt_pose
    before = mapper.render(cam, T12)[0]

    # The whole trajectory corrected by one rigid motion: the map moves with it, so the
    # image at the corrected pose is the image at the old pose, and training goes on
    # where it was instead of starting over.
    G = _rigid(6.0, [0.2, 1.0, 0.3], [0.12, -0.05, 0.08])
    owed = mapper.budget.owed_s
    mapper.update_poses({0: G @ T0, 12: G @ T12, 99: np.eye(4)})   # 99: not a keyframe
    mapper.apply_pending()
    assert np.allclose(mapper.views[12].T_wc, G @ T12)
    # Both moved by centimetres: each re-owes its keyframe's training budget.
    assert mapper.n_refit_keyframes == 2
    assert mapper.budget.owed_s - owed == pytest.approx(2 * mapper.config.keyframe_budget_s,
                                                        abs=0.05)
    after = mapper.render(cam, G @ T12)[0]
    assert np.abs(after.astype(float) - before.astype(float)).mean() < 0.5, 'map not moved'
    assert mapper.train(1)['l_rgb'] < 1.3 * fitted

    # One keyframe corrected: only its own Gaussians move, by its correction.
    means = mapper.model.means.detach().clone()
    own = mapper.model.anchor == 12
    D = _rigid(-3.0, [1.0, 0.0, 0.5], [0.0, 0.04, 0.0])
    mapper.update_poses({12: D @ mapper.views[12].T_wc})
    mapper.apply_pending()
    assert mapper.n_refit_keyframes == 3
    now = mapper.model.means.detach()
    assert torch.equal(now[~own], means[~own])
    R, t = torch.tensor(D[:3, :3]).float(), torch.tensor(D[:3, 3]).float()
    assert torch.allclose(now[own], means[own] @ R.T + t, atol=1e-5)
    # A sub-millimetre local-BA touch-up moves the map but owes no retraining.
    tiny = mapper.views[0].T_wc.copy()
    tiny[:3, 3] += 3e-4
    mapper.update_poses({0: tiny})
    mapper.apply_pending()
    assert mapper.n_refit_keyframes == 3
    with pytest.raises(ValueError, match='finite 4x4'):
        mapper.update_poses({0: np.full((4, 4), np.nan)})


def test_bad_keyframes_are_named(seq):
    mapper = Mapper(MapperConfig(train_scale=1.0))
    f = seq[0]
    with pytest.raises(ValueError, match='sizes differ'):
        mapper.add_keyframe(Keyframe(0, f.stamp, f.color, f.depth[:-1], f.camera, f.gt_pose))
    with pytest.raises(ValueError, match='uint8'):
        mapper.add_keyframe(Keyframe(0, f.stamp, f.color.astype(np.float32), f.depth,
                                     f.camera, f.gt_pose))
    depth = f.depth.copy()
    depth[:5] = np.nan
    with pytest.warns(UserWarning, match='NaN'):
        mapper.add_keyframe(Keyframe(0, f.stamp, f.color, depth, f.camera, f.gt_pose))
    mapper.apply_pending()
    assert bool((mapper.views[0].depth[:5] == 0).all())
    assert np.isfinite(mapper.model.means.detach().numpy()).all()


def test_keyframes_added_while_training_run_queue_up(seq):
    mapper = Mapper(MapperConfig(train_scale=1.0, init_stride=4))
    mapper.add_keyframe(keyframe(seq, 0, lines=False))
    worker = threading.Thread(target=mapper.train, args=(40,))
    worker.start()
    for i in (6, 12):
        mapper.add_keyframe(keyframe(seq, i, lines=False))
    worker.join(timeout=120)
    assert not worker.is_alive()
    mapper.apply_pending()
    assert sorted(mapper.views) == [0, 6, 12]
    color, depth, alpha = mapper.render(seq[6].camera, seq[6].gt_pose)
    assert color.shape == (48, 64, 3) and color.dtype == np.uint8
    assert depth.dtype == np.float32 and alpha.max() > 0.9
    valid = (depth > 0) & (seq[6].depth > 0)
    rel = np.abs(depth[valid] - seq[6].depth[valid]) / seq[6].depth[valid]
    assert np.median(rel) < 0.05      # the map sits on the true surfaces


def test_structural_losses_leave_gaussians_out_of_view_alone(seq):
    from mmdslam_ros.mapping.gaussians import LINE, GaussianModel
    f = seq[0]
    behind = torch.as_tensor(f.gt_pose[:3, 3] - 3.0 * f.gt_pose[:3, 2], dtype=torch.float32)
    moved = {}
    for visible_only in (True, False):
        cfg = MapperConfig(train_scale=1.0, init_stride=4, densify_start=10_000,
                           conversion_interval=10_000, structural_visible_only=visible_only,
                           lambda_shape=0.2)
        mapper = Mapper(cfg, device='cpu')
        mapper.add_keyframe(keyframe(seq, 0, lines=False))
        mapper.apply_pending()
        # A flat ribbon typed line (F_L > 0) behind the camera: no image sees it.
        rows = GaussianModel.new_rows(behind[None], torch.tensor([[0.3, 0.05, 0.01]]),
                                      torch.full((1, 3), 0.5), types=torch.tensor([LINE]))
        mapper.model.append(rows)
        before = mapper.model.params['log_scales'].detach()[-1].clone()
        out = mapper.train(20)
        assert out['l_shape'] > 0
        moved[visible_only] = float((mapper.model.params['log_scales'].detach()[-1]
                                     - before).abs().max())
    assert moved[True] == 0.0 and moved[False] > 0.01, moved
