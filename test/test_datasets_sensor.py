"""The realistic-sensor mode of the synthetic generator: each switch's physical effect."""
import hashlib
from dataclasses import replace

import numpy as np
import pytest

from mmdslam_ros.cli import main as cli_main
from mmdslam_ros.datasets.synthetic import (
    LOOP_PERIOD_S,
    LOOP_ROOM_FRAMES,
    SCENES,
    SyntheticConfig,
    SyntheticSequence,
    noisy,
    scene_frames,
    write_tum_folder,
)
from mmdslam_ros.datasets.tum import TUMSequence
from mmdslam_ros.geometry import so3_log

# Realistic mode with every part off: each test switches on the one it checks.
OFF = dict(realistic=True, ir_baseline=0.0, registration_error=0.0, flying_pixels=0.0,
           disparity_step=0.0, exposure=0.0, gain_sigma=0.0, gain_steps=0.0, drop_rate=0.0,
           stamp_jitter=0.0, depth_range=(0.0, 100.0))
BASE = SyntheticConfig(scene='loop_room', width=160, height=120, n_frames=240, **OFF)
EXACT = replace(BASE, realistic=False)
FRAMES = (30, 95, 170)      # each sees boxes in front of walls


def _pair(i, **switches):
    """Return (exact frame, frame with `switches` on) at the same pose."""
    return SyntheticSequence(EXACT)[i], SyntheticSequence(replace(BASE, **switches))[i]


# Digests of frames 0, 17, 39 of each scene (160x120, 40 frames), computed before the
# realistic mode existed: exact with seed 3, noisy() with seed 1.
BEFORE = {('atlanta_room', False): '6e4558731a487765501c34135448198c',
          ('atlanta_room', True): 'ab7ee3c133e6ffedef34d954241842d1',
          ('office_boxes', False): '07d4b698eae9f8e32b346ba1aeb308c0',
          ('office_boxes', True): 'b970fda16a48d309c7c2d849793d3c90',
          ('lowtex_lines', False): 'a22b8a08cab2db7356fcf079a9ea7742',
          ('lowtex_lines', True): 'bd75ca947f91a161474a0a84b0e02a66'}


@pytest.mark.parametrize('scene, with_noise', sorted(BEFORE))
def test_existing_scenes_render_exactly_as_before(scene, with_noise):
    cfg = SyntheticConfig(scene=scene, width=160, height=120, n_frames=40, seed=3)
    if with_noise:
        cfg = noisy(replace(cfg, seed=1))
    assert not cfg.realistic_on()
    digest = hashlib.sha256()
    seq = SyntheticSequence(cfg)
    for i in (0, 17, 39):
        f = seq[i]
        for part in (f.color, f.depth, f.gt_pose, np.float64(f.stamp)):
            digest.update(part.tobytes())
    assert digest.hexdigest()[:32] == BEFORE[(scene, with_noise)]


def _hole_runs(measured, exact):
    """Yield (row, first col, last col) of horizontal runs of new holes inside the image."""
    holes = (measured == 0) & (exact > 0)
    for r in range(holes.shape[0]):
        cols = np.flatnonzero(holes[r])
        if not len(cols):
            continue
        splits = np.flatnonzero(np.diff(cols) > 1) + 1
        for run in np.split(cols, splits):
            if run[0] > 0 and run[-1] < holes.shape[1] - 1:
                yield r, run[0], run[-1]


@pytest.mark.parametrize('baseline', [0.08, -0.08])
def test_ir_camera_offset_casts_shadows_beside_foreground_edges(baseline):
    cam = SyntheticSequence(EXACT).camera
    shadows = wrong_side = 0
    widths = []
    for i in FRAMES:
        exact, real = _pair(i, ir_baseline=baseline)
        for r, a, b in _hole_runs(real.depth, exact.depth):
            z_left, z_right = exact.depth[r, a - 1], exact.depth[r, b + 1]
            near, far = min(z_left, z_right), max(z_left, z_right)
            if far - near < 0.1 * near:
                continue                          # not beside a depth edge
            # IR camera at +x: it cannot see the background just left of a foreground.
            fg_right = z_right < z_left
            shadows += 1
            wrong_side += fg_right != (baseline > 0)
            # The hidden strip is as wide as the disparity difference of the two depths.
            widths.append((b - a + 1, cam.fx * abs(baseline) * (1 / near - 1 / exact.depth[
                r, a:b + 1].max())))
        both = (real.depth > 0) & (exact.depth > 0)
        # Elsewhere the registered depth is the colour camera's own, up to landing on the
        # nearest pixel (half a pixel's worth of the depth slope).
        slope = np.maximum(np.abs(np.gradient(exact.depth, axis=0)),
                           np.abs(np.gradient(exact.depth, axis=1)))
        err = np.abs(real.depth - exact.depth)
        assert np.mean((err <= 0.6 * slope + 1e-4)[both]) > 0.97
    assert shadows > 20 and wrong_side <= 0.1 * shadows
    got, want = np.array(widths).T
    assert np.median(np.abs(got - want)) <= 1.0


def test_registration_error_misaligns_depth_at_edges():
    exact, aligned = _pair(FRAMES[0], ir_baseline=0.025)
    _, off = _pair(FRAMES[0], ir_baseline=0.025, registration_error=0.02)
    edge = np.zeros_like(exact.depth, dtype=bool)
    dz = np.abs(np.diff(exact.depth, axis=1)) > 0.1
    edge[:, 1:] |= dz
    edge[:, :-1] |= dz

    def wrong(frame):
        ok = frame.depth > 0
        return np.mean(np.abs(frame.depth - exact.depth)[ok] > 0.05)
    assert wrong(off) > 2 * wrong(aligned)


def test_flying_pixels_float_between_the_two_sides_of_depth_edges():
    for i in FRAMES[:2]:
        exact, real = _pair(i, flying_pixels=0.5)
        flew = np.abs(real.depth - exact.depth) > 0.02
        z = exact.depth
        pad = np.pad(z, 1, mode='edge')
        windows = np.stack([pad[r:r + z.shape[0], c:c + z.shape[1]]
                            for r in range(3) for c in range(3)])
        lo, hi = windows.min(axis=0), windows.max(axis=0)
        edge = hi - lo > 0.05 * lo
        assert flew.sum() > 30
        assert np.all(edge[flew])                                    # only on edges
        assert np.all((real.depth[flew] > lo[flew]) & (real.depth[flew] < hi[flew]))
        assert 0.35 < flew.sum() / edge.sum() < 0.65                 # the set share
    exact, none = _pair(FRAMES[0], flying_pixels=0.0)
    assert np.array_equal(exact.depth, none.depth)


def test_disparity_quantisation_levels_spread_with_depth_squared():
    step, baseline = 0.125, 0.075
    exact, real = _pair(FRAMES[1], disparity_step=step, projector_baseline=baseline)
    cam = SyntheticSequence(EXACT).camera
    bf = baseline * cam.fx
    z, zq = exact.depth.ravel().astype(np.float64), real.depth.ravel().astype(np.float64)
    k = bf / (zq * step)
    assert np.max(np.abs(k - np.rint(k))) < 1e-3                     # on a disparity level
    assert np.all(np.abs(zq - z) <= 0.5 * step * zq * z / bf * 1.01)  # the nearest level
    levels = np.unique(np.rint(k))
    z_levels = bf / (levels * step)
    gaps = -np.diff(z_levels)
    mids = 0.5 * (z_levels[1:] + z_levels[:-1])
    np.testing.assert_allclose(gaps, mids ** 2 * step / bf, rtol=0.02)
    assert mids.max() > 1.8 * mids.min()              # the frame spans a range of depths


def _sharpness(color):
    g = color.astype(np.float64).mean(axis=2)
    return np.mean(np.abs(np.diff(g, axis=1))), np.mean(np.abs(np.diff(g, axis=0)))


def _sharpness_loss(speed, exposure, frames):
    """Return the mean (horizontal, vertical) gradient lost to blur over `frames`."""
    exact = SyntheticSequence(replace(EXACT, speed=speed))
    blurred = SyntheticSequence(replace(BASE, speed=speed, exposure=exposure))
    losses = []
    for i in frames:
        e, b = exact[i], blurred[i]
        assert np.array_equal(e.depth, b.depth)                      # depth is not smeared
        (sx, sy), (bx, by) = _sharpness(e.color), _sharpness(b.color)
        losses.append((1 - bx / sx, 1 - by / sy))
    return np.mean(losses, axis=0)


def test_motion_blur_grows_with_speed_along_the_motion():
    frames = range(10, 230, 20)
    by_speed = [_sharpness_loss(speed, 0.6, frames) for speed in (0.5, 1.0, 2.0)]
    horiz = [h for h, _ in by_speed]
    assert 0.01 < horiz[0] < horiz[1] < horiz[2]
    # The loop turns the camera about the vertical: the smear is mostly horizontal.
    assert all(h > 1.5 * v for h, v in by_speed)
    # At one pose, a longer exposure smears more (the path length is speed x exposure).
    short, long = (_sharpness_loss(1.0, e, [FRAMES[0]])[0] for e in (0.3, 0.9))
    assert 0.0 < short < long
    sharp = SyntheticSequence(replace(BASE, exposure=0.0))[FRAMES[0]]
    assert np.array_equal(sharp.color, SyntheticSequence(EXACT)[FRAMES[0]].color)


def test_auto_exposure_gain_drifts_smoothly_with_a_few_steps():
    seq = SyntheticSequence(replace(BASE, n_frames=LOOP_ROOM_FRAMES, gain_sigma=0.06,
                                    gain_steps=0.05))
    log_gain = np.log(seq.gains)
    jumps = np.abs(np.diff(log_gain))
    steps = jumps > 0.08
    assert 1 <= steps.sum() <= 10
    assert np.max(jumps[~steps]) < 0.03
    assert 0.02 < np.std(log_gain) < 0.3
    i = int(np.argmax(np.abs(log_gain)))
    exact = SyntheticSequence(replace(EXACT, n_frames=LOOP_ROOM_FRAMES))[i]
    frame = seq[i]
    lit = (exact.color > 20) & (exact.color * seq.gains[i] < 240)
    ratio = frame.color[lit].astype(np.float64) / exact.color[lit]
    assert np.median(ratio) == pytest.approx(seq.gains[i], rel=0.02)


def test_dropped_frames_and_stamp_jitter(tmp_path):
    fps, jitter = 30.0, 0.004
    cfg = replace(BASE, width=16, height=12, n_frames=3000, drop_rate=0.05,
                  stamp_jitter=jitter)
    seq = SyntheticSequence(cfg)
    assert len(seq) == 3000 and len(seq.stamps) == 3000
    ticks = seq.ticks
    lost = ticks[-1] + 1 - len(ticks)
    assert 0.03 < lost / (ticks[-1] + 1) < 0.07
    assert np.all(np.diff(ticks) >= 1) and np.any(np.diff(ticks) >= 3)    # bursts too
    err = seq.stamps - (1.0 + ticks / fps)
    assert np.max(np.abs(err)) <= jitter and np.std(err) > 0.4 * jitter
    assert np.all(np.diff(seq.stamps) > 0)
    np.testing.assert_allclose(seq.gt_poses, seq.poses_at(ticks / fps))
    # A TUM export lists exactly the delivered frames with their reported stamps.
    short = SyntheticSequence(replace(cfg, n_frames=60))
    folder = write_tum_folder(short, tmp_path / 'tum', progress=False)
    back = TUMSequence(folder)
    np.testing.assert_allclose(back.stamps, short.stamps, atol=2e-6)
    gaps = np.diff(short.ticks)
    assert np.any(gaps > 1)
    big = np.flatnonzero(gaps > 1)
    assert np.all(np.diff(back.stamps)[big] > (gaps[big] - 0.5) / fps)


def test_loop_room_revisits_the_room_on_every_lap():
    cfg = SyntheticConfig(scene='loop_room', width=16, height=12,
                          n_frames=scene_frames('loop_room'))
    assert 'loop_room' in SCENES and cfg.realistic_on() and cfg.n_frames >= 1500
    seq = SyntheticSequence(cfg)
    t = (seq.ticks / cfg.fps)
    pos, R = seq.gt_poses[:, :3, 3], seq.gt_poses[:, :3, :3]
    assert np.all(np.linalg.norm(pos[:, :2], axis=1) < 0.65)
    # Frame 0's place is seen again once per lap, from a little way off.
    close = [k for k in range(len(t)) if t[k] > 5.0
             and np.linalg.norm(pos[k] - pos[0]) < 0.2
             and np.linalg.norm(so3_log(R[0].T @ R[k])) < np.deg2rad(25)]
    laps = np.unique(np.floor(t[close] / LOOP_PERIOD_S + 0.5)).astype(int)
    assert len(laps) >= 3
    assert min(np.linalg.norm(pos[k] - pos[0]) for k in close) > 0.005
    for box in seq.scene.boxes:                     # every box surface stays 0.8 m away
        clearance = np.linalg.norm(pos[:, :2] - box.center, axis=1) - np.hypot(*box.half)
        assert np.min(clearance) > 0.8
    frame = SyntheticSequence(noisy(replace(cfg, width=64, height=48)))[400]
    assert frame.depth.shape == (48, 64) and 0.5 < np.mean(frame.depth > 0) <= 1.0


def test_cli_synth_loop_room(tmp_path, capsys):
    out = tmp_path / 'loop'
    assert cli_main(['synth', str(out), '--scene', 'loop_room', '--frames', '4',
                     '--width', '32', '--height', '24', '--no-progress']) == 0
    text = capsys.readouterr().out
    assert 'realistic sensor' in text and 'loop_room' in text
    assert len(TUMSequence(out)) == 4


def test_bad_realistic_settings_are_named():
    for field, value, message in [('stamp_jitter', 0.02, 'stamp_jitter must be in'),
                                  ('drop_rate', 0.9, 'drop_rate must be in'),
                                  ('depth_range', (2.0, 1.0), 'depth_range must be'),
                                  ('ir_baseline', float('nan'), 'ir_baseline')]:
        with pytest.raises(ValueError, match=message):
            SyntheticSequence(replace(BASE, **{field: value}))


def test_parallel_export_writes_the_same_files(tmp_path):
    seq = SyntheticSequence(replace(SyntheticConfig(scene='loop_room', width=32, height=24,
                                                    n_frames=20)))
    one = write_tum_folder(seq, tmp_path / 'one', progress=False)
    two = write_tum_folder(seq, tmp_path / 'two', progress=False, jobs=2)
    files = sorted(p.relative_to(one) for p in one.rglob('*') if p.is_file())
    assert len(files) == 2 * 20 + 4
    assert files == sorted(p.relative_to(two) for p in two.rglob('*') if p.is_file())
    for f in files:
        assert (one / f).read_bytes() == (two / f).read_bytes(), f
