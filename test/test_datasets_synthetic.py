"""Tests of the synthetic Atlanta-world generator (mmdslam_ros/datasets/synthetic.py)."""
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from mmdslam_ros.cli import main as cli_main
from mmdslam_ros.datasets.synthetic import (
    SCENES,
    SyntheticConfig,
    SyntheticSequence,
    noisy,
    synthetic_camera,
    write_tum_folder,
)
from mmdslam_ros.geometry import pose_from_tum, se3_inverse, so3_log, transform_points

SMALL = SyntheticConfig(width=160, height=120, n_frames=60)


@pytest.fixture(scope='module')
def room():
    return SyntheticSequence(SMALL)


def _reproject(seq, i, j):
    """Warp frame i into frame j; return (pred z, frame-j depth, colours i, colours j)."""
    fi, fj = seq[i], seq[j]
    cam = seq.camera
    p_c = cam.backproject_depth(fi.depth).reshape(-1, 3)
    valid = fi.depth.reshape(-1) > 0
    p_w = transform_points(fi.gt_pose, p_c[valid])
    q = transform_points(se3_inverse(fj.gt_pose), p_w)
    uv = cam.project(q)
    u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    inside = (q[:, 2] > 0.1) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    z_pred = q[inside, 2]
    z_j = fj.depth[v[inside], u[inside]]
    c_i = fi.color.reshape(-1, 3)[valid][inside].astype(float)
    c_j = fj.color[v[inside], u[inside]].astype(float)
    return z_pred, z_j, c_i, c_j


@pytest.mark.parametrize('scene', ['atlanta_room', 'office_boxes'])
def test_frames_reproject_consistently(scene):
    seq = SyntheticSequence(replace(SMALL, scene=scene))
    z_pred, z_j, c_i, c_j = _reproject(seq, 20, 26)
    assert len(z_pred) > 0.6 * seq.camera.width * seq.camera.height
    # Nearest-pixel lookup on slanted surfaces moves the depth a little; occluded
    # points (a box in front in frame j) differ by far more.
    visible = np.abs(z_j - z_pred) < 0.03 * z_pred
    assert visible.mean() > 0.85
    assert np.median(np.abs(z_j - z_pred)[visible]) < 0.005
    assert np.median(np.abs(c_i - c_j)[visible]) < 6.0
    assert np.mean(np.abs(c_i - c_j)[visible]) < 15.0


def test_depth_is_exact_ray_cast_of_the_scene(room):
    frame = room[7]
    p_w = transform_points(frame.gt_pose, room.camera.backproject_depth(frame.depth)
                           .reshape(-1, 3))
    scene = room.scene
    dist = np.minimum(np.abs(p_w[:, 2]), np.abs(p_w[:, 2] - scene.room.height))
    walls = np.abs(p_w @ scene.room.normals.T - scene.room.offsets)
    dist = np.minimum(dist, walls.min(axis=1))
    for box in scene.boxes:
        local = (p_w - np.r_[box.center, box.z0]) @ box.R
        sdf = np.max(np.abs(local - np.r_[0, 0, box.height / 2])
                     - np.r_[box.half, box.height / 2], axis=1)
        dist = np.minimum(dist, np.abs(sdf))
    # float32 depth: relative precision ~1e-7 of a few metres.
    assert np.max(dist) < 1e-4


def test_same_seed_same_frames_and_random_access_matches_iteration():
    cfg = replace(SMALL, n_frames=8)
    a, b = SyntheticSequence(cfg), SyntheticSequence(cfg)
    fa = a[5]
    fb = list(b)[5]
    assert fa.index == 5 and fb.index == 5
    assert np.array_equal(fa.color, fb.color) and np.array_equal(fa.depth, fb.depth)
    assert np.array_equal(a.gt_poses, b.gt_poses)
    assert a[-1].index == 7
    c = SyntheticSequence(replace(cfg, seed=1))
    assert not np.allclose(c.gt_poses, a.gt_poses)
    assert np.mean(np.abs(c[5].color.astype(int) - fa.color)) > 5


def test_noisy_frames_are_deterministic_per_frame():
    cfg = noisy(replace(SMALL, n_frames=5))
    a, b = SyntheticSequence(cfg), SyntheticSequence(cfg)
    assert np.array_equal(a[3].depth, b[3].depth)
    assert np.array_equal(a[3].color, b[3].color)
    # Frames draw their own noise, not one shared pattern.
    assert not np.array_equal(a[2].depth == 0, a[3].depth == 0)


def test_clean_depth_positive_finite_everywhere(room):
    for i in (0, 30, 59):
        d = room[i].depth
        assert d.dtype == np.float32 and d.shape == (120, 160)
        assert np.all(np.isfinite(d)) and np.all(d > 0.2) and np.all(d < 8.0)


def test_noise_has_the_configured_magnitude(room):
    cfg = noisy(SMALL)
    assert cfg.depth_noise == pytest.approx(0.0015) and cfg.depth_dropout == 0.01
    noisy_seq = SyntheticSequence(replace(cfg, depth_noise=0.004))
    clean, dirty = room[12], noisy_seq[12]
    valid = dirty.depth > 0
    invalid = ~valid
    assert np.all(dirty.depth[invalid] == 0.0)
    assert np.all(np.isfinite(dirty.depth)) and np.all(dirty.depth[valid] > 0)
    assert 0.005 < invalid.mean() < 0.02
    z = clean.depth[valid].astype(np.float64)
    normalised = (dirty.depth[valid] - z) / z ** 2
    assert np.std(normalised) == pytest.approx(0.004, rel=0.1)
    assert abs(np.mean(normalised)) < 0.0005
    colour_diff = dirty.color.astype(float) - clean.color
    assert np.std(colour_diff) == pytest.approx(2.0, rel=0.2)


def test_camera_is_centred_with_focal_length_from_width():
    cam = synthetic_camera(640, 480)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (512.0, 512.0, 319.5, 239.5)
    assert (cam.width, cam.height) == (640, 480)


def test_poses_are_rigid_and_trajectory_smooth():
    seq = SyntheticSequence(SyntheticConfig(n_frames=300, width=16, height=12))
    poses = seq.gt_poses
    R = poses[:, :3, :3]
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert np.allclose(poses[:, 3], [0, 0, 0, 1])
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    angles = [np.linalg.norm(so3_log(R[k].T @ R[k + 1])) for k in range(len(R) - 1)]
    assert steps.max() < 0.03 and np.rad2deg(max(angles)) < 2.0
    # Hand-held, not static: it moves about a metre or more and turns tens of degrees.
    assert steps.sum() > 1.0
    forward = R[:, :, 2]
    yaw = np.unwrap(np.arctan2(forward[:, 1], forward[:, 0]))
    assert np.rad2deg(yaw.max() - yaw.min()) > 20.0
    # No jumps: accelerations stay small.
    acc = np.linalg.norm(np.diff(poses[:, :3, 3], 2, axis=0), axis=1)
    assert acc.max() < 0.005
    fast = SyntheticSequence(SyntheticConfig(n_frames=300, width=16, height=12, speed=2.0))
    fast_steps = np.linalg.norm(np.diff(fast.gt_poses[:, :3, 3], axis=0), axis=1)
    # Same path, covered in half the frames.
    assert np.allclose(fast.gt_poses[:150], poses[::2])
    assert fast_steps.mean() > 1.5 * steps.mean()


def test_stamps_follow_fps(room):
    assert np.allclose(np.diff(room.stamps), 1.0 / 30.0)
    assert room[4].stamp == pytest.approx(room.stamps[4])


def test_structural_lines_follow_dominant_directions(room):
    dirs = room.dominant_directions
    assert dirs.shape == (5, 3)
    assert np.allclose(np.linalg.norm(dirs, axis=1), 1.0)
    assert np.allclose(dirs[0], [0, 0, 1])
    # Atlanta, not Manhattan: some horizontal directions are not orthogonal.
    cosines = np.abs(dirs[1:] @ dirs[1:].T)
    assert np.any((cosines > 0.1) & (cosines < 0.9))
    for segs in (room.line_segments_world(), room.line_segments_world(include_painted=True)):
        v = segs[:, 1] - segs[:, 0]
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        assert np.all(np.max(np.abs(v @ dirs.T), axis=1) > 1 - 1e-9)
    assert len(room.line_segments_world(include_painted=True)) > len(room.line_segments_world())


def test_structural_lines_coincide_with_depth_edges(room):
    """Vertical room corners project onto a wall-wall depth crease in the image."""
    frame = room[0]
    cam = room.camera
    segs = room.line_segments_world()
    vertical = segs[np.abs(segs[:, 1, 2] - segs[:, 0, 2]) > 2.0]
    mids = transform_points(se3_inverse(frame.gt_pose), vertical.mean(axis=1))
    uv = cam.project(mids)
    seen = ((mids[:, 2] > 0) & (uv[:, 0] > 3) & (uv[:, 0] < cam.width - 4)
            & (uv[:, 1] > 3) & (uv[:, 1] < cam.height - 4))
    assert seen.any()
    for (u, v), z in zip(uv[seen], mids[seen, 2]):
        d = frame.depth[int(round(v)), int(round(u))]
        if abs(d - z) < 0.05 * z:    # not hidden behind a box
            return
    pytest.fail('no visible room corner at its projected depth')


def test_lowtex_scene_has_fewer_corners_but_strong_lines():
    def corners_and_lines(scene):
        seq = SyntheticSequence(SyntheticConfig(scene=scene, width=320, height=240,
                                                n_frames=40))
        n_corners, n_lines = 0, 0
        lsd = cv2.ximgproc.createFastLineDetector(length_threshold=20)
        for i in (0, 20, 39):
            gray = cv2.cvtColor(seq[i].color, cv2.COLOR_RGB2GRAY)
            n_corners += len(cv2.FastFeatureDetector_create(20).detect(gray))
            lines = lsd.detect(gray)
            n_lines += 0 if lines is None else len(lines)
        return n_corners, n_lines

    low_c, low_l = corners_and_lines('lowtex_lines')
    office_c, _ = corners_and_lines('office_boxes')
    assert low_c < 0.5 * office_c
    assert low_l > 20


def test_write_tum_folder_layout(tmp_path):
    seq = SyntheticSequence(replace(SMALL, width=64, height=48, n_frames=4))
    out = write_tum_folder(seq, tmp_path / 'tum', progress=False)
    assert out == tmp_path / 'tum'
    names = {p.name for p in out.iterdir()}
    assert names == {'rgb', 'depth', 'rgb.txt', 'depth.txt', 'groundtruth.txt', 'camera.yaml'}

    def entries(name):
        lines = (out / name).read_text().splitlines()
        assert lines[0].startswith('# ') and len([x for x in lines if x.startswith('#')]) == 3
        return [x.split() for x in lines if not x.startswith('#')]

    rgb, depth, gt = entries('rgb.txt'), entries('depth.txt'), entries('groundtruth.txt')
    assert len(rgb) == len(depth) == len(gt) == 4
    for k, frame in enumerate(seq):
        stamp, path = rgb[k]
        assert float(stamp) == pytest.approx(frame.stamp, abs=1e-6)
        assert path == f'rgb/{stamp}.png'
        bgr = cv2.imread(str(out / path), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), frame.color)
        assert depth[k] == [stamp, f'depth/{stamp}.png']
        d16 = cv2.imread(str(out / depth[k][1]), cv2.IMREAD_UNCHANGED)
        assert d16.dtype == np.uint16
        assert np.max(np.abs(d16 / 5000.0 - frame.depth)) <= 0.5 / 5000 + 1e-6
        assert gt[k][0] == stamp and len(gt[k]) == 8
        pose = pose_from_tum(np.array([float(x) for x in gt[k][1:]]))
        assert np.allclose(pose, frame.gt_pose, atol=1e-7)
    cam = yaml.safe_load((out / 'camera.yaml').read_text())
    assert cam == seq.camera.to_dict()


def test_cli_synth_writes_folder_and_reports_rate(tmp_path, capsys):
    out = tmp_path / 'cli'
    rc = cli_main(['synth', str(out), '--scene', 'lowtex_lines', '--frames', '3', '--width',
                   '48', '--height', '32', '--noise', '--no-progress'])
    assert rc == 0
    assert 'frames/s' in capsys.readouterr().out
    assert len(list(Path(out, 'rgb').iterdir())) == 3
    assert cli_main(['synth', str(tmp_path / 'bad'), '--frames', '0']) == 2
    assert 'n_frames' in capsys.readouterr().err


def test_bad_config_and_index_give_clear_errors():
    with pytest.raises(ValueError, match='unknown synthetic scene'):
        SyntheticSequence(replace(SMALL, scene='garage'))
    with pytest.raises(ValueError, match='depth_dropout'):
        SyntheticSequence(replace(SMALL, depth_dropout=1.5))
    with pytest.raises(ValueError, match='depth_noise'):
        SyntheticSequence(replace(SMALL, depth_noise=float('nan')))
    seq = SyntheticSequence(replace(SMALL, n_frames=3))
    with pytest.raises(IndexError, match='out of range'):
        seq[3]
    assert set(SCENES) == {'atlanta_room', 'office_boxes', 'lowtex_lines', 'loop_room'}


def test_frames_are_painted_where_the_scene_says():
    """Door and window frames appear in the image at their 3D outline, in their colour."""
    seq = SyntheticSequence(replace(SMALL, scene='lowtex_lines', width=320, height=240))
    cam, scene = seq.camera, seq.scene
    errors = []
    for i in (0, 30, 59):
        frame = seq[i]
        T_cw = se3_inverse(frame.gt_pose)
        for k in range(len(scene.room.offsets)):
            surf = scene.surfaces[2 + k]
            for rect in surf.texture.rects():
                st = rect.outline()                                    # [4, 2, 2]
                f = np.linspace(0.05, 0.95, 40)[:, None, None]
                pts = (st[None, :, 0] + f * (st[None, :, 1] - st[None, :, 0])).reshape(-1, 2)
                pts = pts[(pts[:, 1] > 0.15) & (pts[:, 1] < scene.room.height - 0.1)]
                p_w = surf.origin + pts[:, :1] * surf.axis_s + pts[:, 1:] * surf.axis_t
                q = transform_points(T_cw, p_w)
                uv = np.round(cam.project(q)).astype(int)
                ok = ((q[:, 2] > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width)
                      & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height))
                uv, z = uv[ok], q[ok, 2]
                visible = np.abs(frame.depth[uv[:, 1], uv[:, 0]] - z) < 0.01 * z
                want = np.asarray(rect.frame_color) * surf.shade * 255
                got = frame.color[uv[visible, 1], uv[visible, 0]].astype(float)
                errors.append(np.abs(got - want).max(axis=1))
    errors = np.concatenate(errors)
    assert len(errors) > 100
    assert np.median(errors) < 12.0
