"""Real-sensor handling of the mapper: colour/depth registration, exposure, bounded memory."""
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from synthetic_inputs import boxes_pair, warp_color

from mmdslam_ros import registration
from mmdslam_ros.datasets.synthetic import SyntheticConfig, SyntheticSequence
from mmdslam_ros.keyframe import Keyframe
from mmdslam_ros.mapping.color_registration import mask_depth_edges
from mmdslam_ros.mapping.config import MapperConfig
from mmdslam_ros.mapping.mapper import Mapper

SHARED_7SCENES = (Path(__file__).resolve().parents[2] / 'shared' / 'data'
                  / '7scenes_redkitchen_0000_0299')


@pytest.fixture(scope='module')
def seq():
    torch.set_num_threads(1)
    return SyntheticSequence(SyntheticConfig(scene='office_boxes', width=320, height=240,
                                             n_frames=12, seed=1))


def test_registration_recovers_a_known_colour_offset(seq):
    cam = seq.camera
    align = registration.EdgeAlignment(cam)
    for i in range(4):
        color, depth = boxes_pair(i, cam)
        assert align.add(warp_color(color, cam, 0.92, -6.0, 2.0), depth)
    m = align.model()
    assert not m.is_identity
    assert m.scale == pytest.approx(0.92, abs=0.006)
    assert m.tx == pytest.approx(-6.0, abs=1.0) and m.ty == pytest.approx(2.0, abs=1.0)
    assert m.score > 1.5 * m.identity_score
    # The colour camera the mapper renders through, at the same and at half resolution.
    c = m.color_camera(cam)
    assert c.fx == pytest.approx(m.scale * cam.fx) and c.cx == pytest.approx(cam.cx + m.tx)
    half = m.color_camera(cam.scaled(0.5))
    assert half.fx == pytest.approx(0.5 * c.fx) and half.cx == pytest.approx(
        cam.scaled(0.5).cx + 0.5 * m.tx)
    # Registered depth lands on the colour edges: the warp maps depth into colour pixels.
    color, depth = boxes_pair(0, cam)
    reg = registration.register_depth(depth, m, cam)
    want = cv2.warpAffine(depth, registration.affine(m, cam), (cam.width, cam.height),
                          flags=cv2.INTER_NEAREST)
    assert np.array_equal(reg, want)


def test_registered_pairs_stay_at_the_identity(seq):
    align = registration.EdgeAlignment(seq.camera)
    for i in range(4):
        align.add(*boxes_pair(i, seq.camera))
    assert align.model().is_identity
    # Scenes whose painted edges outnumber their occluding ones must not fool it either.
    for i in (0, 4, 8):
        f = seq[i]
        align.add(f.color, f.depth)
    m = align.model()
    assert m.is_identity
    depth = seq[0].depth
    assert registration.register_depth(depth, m, seq.camera) is depth


@pytest.mark.skipif(not SHARED_7SCENES.exists(), reason='shared 7-Scenes piece not present')
def test_registration_finds_the_kinect_colour_camera_on_7scenes():
    from mmdslam_ros.datasets.sources import open_source
    s = open_source(SHARED_7SCENES)
    align = registration.EdgeAlignment(s.camera)
    for i in (0, 30, 60, 90, 120):
        f = s[i]
        align.add(f.color, f.depth)
    m = align.model()
    # Kinect v1: the colour camera's focal length is ~0.9 of the depth camera's.
    assert 0.88 < m.scale < 0.93 and abs(m.tx) < 15 and abs(m.ty) < 6


def test_depth_edges_are_left_out_of_the_depth_loss():
    d = np.full((20, 20), 2.0, np.float32)
    d[:, 10:] = 1.0
    d[0, 0] = 0.0
    out = mask_depth_edges(d, 0.05)
    assert (out[:, 9:11] == 0).all()                 # both sides of the jump
    assert (out[:, :8] == d[:, :8])[1:].all() and (out[:, 12:] == 1.0).all()
    assert out[0, 0] == 0.0
    assert mask_depth_edges(d, 0.0) is d


def _kf(seq, i, color=None, kid=None):
    f = seq[i]
    return Keyframe(i if kid is None else kid, f.stamp, f.color if color is None else color,
                    f.depth, f.camera, f.gt_pose)


def test_exposure_term_recovers_a_known_gain(seq):
    cfg = MapperConfig(keyframe_budget_s=0.0, pyramid_levels=2, train_scale=0.25,
                       init_scale=0.25, densify_start=10_000, lr_exposure=0.02,
                       window_size=2, use_structural_losses=False)
    mapper = Mapper(cfg, device='cpu')
    mapper.add_keyframe(_kf(seq, 0))
    mapper.train(150)
    f = seq[1]
    dark = np.clip(f.color.astype(np.float32) * 0.7, 0, 255).astype(np.uint8)
    mapper.add_keyframe(_kf(seq, 1, color=dark))
    mapper.train(300)
    gain = torch.exp(mapper.views[1].exposure[0]).detach().numpy()
    assert np.allclose(gain, 0.7, atol=0.07), gain
    assert mapper.views[0].exposure is None        # the first keyframe fixes the scale
    # The map keeps the reference brightness: a render at frame 1 is not darkened.
    color, _, alpha = mapper.render(f.camera, f.gt_pose)
    seen = alpha > 0.9
    ratio = color[seen].mean() / max(f.color[seen].mean(), 1e-6)
    assert 0.9 < ratio < 1.1, ratio


def test_render_at_a_stamp_uses_the_keyframes_exposure_in_time(seq, tmp_path):
    cfg = MapperConfig(keyframe_budget_s=0.0, pyramid_levels=1, train_scale=0.25,
                       init_scale=0.25)
    mapper = Mapper(cfg, device='cpu')
    for i in (0, 4, 8):
        mapper.add_keyframe(_kf(seq, i))
    mapper.apply_pending()
    log_half = float(np.log(0.5))
    with torch.no_grad():
        mapper.views[4].exposure[0] = log_half      # keyframe 4 half as bright
        mapper.views[8].exposure[:] = 0.0
    t0, t4, t8 = seq[0].stamp, seq[4].stamp, seq[8].stamp
    assert np.allclose(mapper.exposure_at(t4)[0], log_half)
    # Between keyframes the log-gain is interpolated in time; outside them it is held.
    assert np.allclose(mapper.exposure_at(0.25 * t0 + 0.75 * t4)[0], 0.75 * log_half)
    assert np.allclose(mapper.exposure_at(0.5 * (t4 + t8))[0], 0.5 * log_half)
    assert np.allclose(mapper.exposure_at(t0 - 10.0), 0.0)
    f = seq[4]
    plain, _, alpha = mapper.render(f.camera, f.gt_pose)
    dark, _, _ = mapper.render(f.camera, f.gt_pose, stamp=t4)
    seen = (alpha > 0.9) & (plain.max(axis=-1) > 20)
    ratio = dark[seen].astype(float).mean() / plain[seen].astype(float).mean()
    assert 0.45 < ratio < 0.55, ratio
    # One rasterisation through several exposures gives the separate renders.
    both, _, alpha2 = mapper.render_exposures(f.camera, f.gt_pose, [t4, None])
    assert np.array_equal(both[0], dark) and np.array_equal(both[1], plain)
    assert np.array_equal(alpha2, alpha)
    # The table travels with the map: a map loaded from its PLY predicts the same.
    path = mapper.save_ply(tmp_path / 'map.ply')
    loaded = Mapper.from_ply(path, cfg, device='cpu')
    for t in (t0, 0.5 * (t0 + t4), t4, t8 + 1.0):
        assert np.allclose(loaded.exposure_at(t), mapper.exposure_at(t), atol=1e-6)
    # Without the exposure term there is nothing to predict.
    off = Mapper(MapperConfig(exposure=False, keyframe_budget_s=0.0, init_scale=0.25),
                 device='cpu')
    off.add_keyframe(_kf(seq, 0))
    off.apply_pending()
    assert off.exposure_at(t0) is None


def test_max_gaussians_cap_holds_and_prunes_the_least_opaque(seq):
    cap = 250                       # below one keyframe's 300 seeds: the cap binds
    mapper = Mapper(MapperConfig(max_gaussians=cap, keyframe_budget_s=0.0, init_scale=0.25,
                                 densify_interval=20, densify_start=10), device='cpu')
    mapper.add_keyframe(_kf(seq, 0))
    mapper.apply_pending()
    assert len(mapper.model) <= cap
    with torch.no_grad():
        mapper.model.params['opacity_logits'][:50] = -6.0    # the least opaque ones
    marked = mapper.model.means[:50].detach().clone()
    for i in range(2, 12, 2):
        mapper.add_keyframe(_kf(seq, i))
        mapper.train(25)
        assert len(mapper.model) <= cap
    st = mapper.stats()
    assert st['cap_pruned'] > 0 and st['n_gaussians'] <= cap and st['peak_rss_mb'] > 0
    left = mapper.model.means.detach()
    d = torch.cdist(marked, left).min(dim=1).values
    assert bool((d > 1e-6).all())             # every marked Gaussian was pruned
    # The newest keyframe's view still got its own Gaussians.
    f = seq[10]
    _, _, alpha = mapper.render(f.camera, f.gt_pose)
    assert alpha.mean() > 0.5
