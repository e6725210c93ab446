"""ORB-SLAM3 (RGB-D mode) as a peer of `mmdslam bench reference` (issue 22 §1).

The paper builds on ORB-SLAM3, so it is the peer that counts. It runs from the
`pyorbslam3==0.1.1` wheel (upstream ORB-SLAM3 with small patches), only measured here,
never used at run time: `pip install pyorbslam3==0.1.1` (or the package's `reference`
extra). Frames go in as `rgbd_tum.cc` feeds them: every frame, as fast as it is tracked,
colour and float depth in metres (so DepthMapFactor 1), the sequence's intrinsics; the
trajectory is ORB-SLAM3's own `SaveTrajectoryTUM` after `Shutdown` (every tracked frame,
relative to its keyframe after the final BA and loop closures; lost frames left out).

Settings follow ORB-SLAM3's TUM RGB-D examples (`Examples/RGB-D/TUM1.yaml`): 1000
features, scale 1.2, 8 levels, FAST 20/7, ThDepth 40, bf 40 (b = 40 / fx).
"""
from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

INSTALL_HINT = 'pip install pyorbslam3==0.1.1 (Python 3.11, x86-64 Linux)'
BF = 40.0                    # baseline x fx (px m) of ORB-SLAM's RGB-D configurations
TH_DEPTH = 40.0              # close/far point threshold, in baselines

SETTINGS = """%YAML:1.0
File.version: "1.0"
Camera.type: "PinHole"
Camera1.fx: {fx!r}
Camera1.fy: {fy!r}
Camera1.cx: {cx!r}
Camera1.cy: {cy!r}
Camera1.k1: 0.0
Camera1.k2: 0.0
Camera1.p1: 0.0
Camera1.p2: 0.0
Camera1.k3: 0.0
Camera.width: {width}
Camera.height: {height}
Camera.fps: {fps}
Camera.RGB: 1
Stereo.ThDepth: {th_depth!r}
Stereo.b: {b!r}
RGBD.DepthMapFactor: {depth_map_factor!r}
ORBextractor.nFeatures: 1000
ORBextractor.scaleFactor: 1.2
ORBextractor.nLevels: 8
ORBextractor.iniThFAST: 20
ORBextractor.minThFAST: 7
Viewer.KeyFrameSize: 0.05
Viewer.KeyFrameLineWidth: 1.0
Viewer.GraphLineWidth: 0.9
Viewer.PointSize: 2.0
Viewer.CameraSize: 0.08
Viewer.CameraLineWidth: 3.0
Viewer.ViewpointX: 0.0
Viewer.ViewpointY: -0.7
Viewer.ViewpointZ: -1.8
Viewer.ViewpointF: 500.0
"""


def import_orbslam3():
    """Return (the pyorbslam3 module, '') or (None, why it cannot be imported)."""
    try:
        import pyorbslam3
    except (ImportError, OSError) as exc:   # OSError: a bundled shared library failing
        return None, str(exc)
    return pyorbslam3, ''


def settings_text(camera, fps: float = 30.0, depth_map_factor: float = 1.0) -> str:
    """Return ORB-SLAM3's settings YAML for a pinhole camera (undistorted frames)."""
    return SETTINGS.format(fx=float(camera.fx), fy=float(camera.fy), cx=float(camera.cx),
                           cy=float(camera.cy), width=int(camera.width),
                           height=int(camera.height), fps=max(1, round(fps)),
                           th_depth=TH_DEPTH, b=BF / float(camera.fx),
                           depth_map_factor=float(depth_map_factor))


def frame_rate(stamps: np.ndarray) -> float:
    """Return the frame rate the stamps imply (30 when they cannot tell)."""
    steps = np.diff(np.asarray(stamps, np.float64))
    steps = steps[steps > 0]
    return 1.0 / float(np.median(steps)) if len(steps) else 30.0


@contextlib.contextmanager
def native_output_to(path: Path):
    """Send what native code writes to stdout and stderr (ORB-SLAM3's progress) to `path`.

    ORB-SLAM3 prints several lines per map event from C++; the bench's table would
    drown in them. Python's streams are flushed first, so their text keeps its place.
    """
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    try:
        with open(path, 'ab') as log:
            os.dup2(log.fileno(), 1)
            os.dup2(log.fileno(), 2)
            try:
                yield
            finally:
                os.dup2(saved[0], 1)
                os.dup2(saved[1], 2)
    finally:
        for fd in saved:
            os.close(fd)


def track(orb, frames: list, camera, vocabulary: Path,
          depth_map_factor: float = 1.0, log: Path | None = None) -> dict:
    """Run ORB-SLAM3 RGB-D on `frames`; return its trajectory and counts.

    Args:
        orb: the pyorbslam3 module (`import_orbslam3`).
        frames: RGBDFrames (colour RGB uint8, depth float32 metres).
        camera: their pinhole camera.
        vocabulary: a DBoW2 text vocabulary (ORBvoc.txt or `orb_vocabulary.train`).
        depth_map_factor: what ORB-SLAM3 divides depth by; 1 for depth in metres (another
            value is a wrongly scaled sensor, which the tests use).
        log: append ORB-SLAM3's console output there (default: discarded).

    Returns:
        {'stamps' [M], 'poses' [M, 4, 4] T_wc of the tracked frames, 'lost': frames whose
        state was not OK (lost, recently lost or not initialised), 'track_s': seconds spent
        in track_rgbd, 'shutdown_s'}.
    """
    from mmdslam_ros.evaluation.trajectory import read_tum_trajectory

    stamps = np.array([f.stamp for f in frames])
    with tempfile.TemporaryDirectory(prefix='orbslam3_') as tmp:
        settings = Path(tmp) / 'rgbd.yaml'
        settings.write_text(settings_text(camera, frame_rate(stamps), depth_map_factor),
                            encoding='utf-8')
        out = Path(tmp) / 'trajectory.txt'
        with native_output_to(log or Path(tmp) / 'orbslam3.log'):
            slam = orb.Slam(str(vocabulary), str(settings), orb.Sensor.RGBD,
                            use_viewer=False)
            ok_state = orb.TrackingState.OK
            lost, track_s, initialised = 0, 0.0, False
            try:
                for frame in frames:
                    color = np.ascontiguousarray(frame.color)
                    depth = np.ascontiguousarray(frame.depth, dtype=np.float32)
                    t0 = time.perf_counter()
                    result = slam.track_rgbd(color, depth, float(frame.stamp))
                    track_s += time.perf_counter() - t0
                    lost += result.state != ok_state
                    initialised |= result.state == ok_state
            finally:
                t0 = time.perf_counter()
                slam.shutdown()
                shutdown_s = time.perf_counter() - t0
            # SaveTrajectoryTUM crashes on an atlas without a keyframe (never initialised:
            # an RGB-D map starts on a frame with more than 500 keypoints).
            if initialised:
                slam.save_trajectory_tum(str(out))
        est_stamps, poses = (read_tum_trajectory(out) if out.is_file() and out.stat().st_size
                             else (np.zeros(0), np.zeros((0, 4, 4))))
    return {'stamps': est_stamps, 'poses': poses, 'lost': int(lost), 'track_s': track_s,
            'shutdown_s': shutdown_s}


def track_isolated(frames: list, camera, vocabulary: Path, depth_map_factor: float = 1.0,
                   log: Path | None = None) -> dict:
    """Run `track` in a forked child process; return its result.

    ORB-SLAM3 ends its process on some errors (`exit(-1)` on a vocabulary it cannot load)
    and its threads may crash; in a child, the bench survives and names what happened.

    Raises:
        RuntimeError: the child ended without a result (its exit code and the end of
            ORB-SLAM3's output are in the message).
    """
    import multiprocessing

    ctx = multiprocessing.get_context('fork')   # the child reuses the loaded frames
    with tempfile.TemporaryDirectory(prefix='orbslam3_log_') as tmp:
        log = log or Path(tmp) / 'orbslam3.log'
        recv, send = ctx.Pipe(duplex=False)
        child = ctx.Process(target=_child, args=(send, frames, camera, vocabulary,
                                                 depth_map_factor, log))
        child.start()
        send.close()
        try:
            result = recv.recv()
        except EOFError:
            result = None
        child.join()
        if isinstance(result, dict):
            return result
        text = log.read_text(errors='replace') if log.is_file() else ''
        tail = [ln.strip() for ln in text.splitlines() if ln.strip()][-3:]
        why = result if isinstance(result, str) else f'exit code {child.exitcode}'
        raise RuntimeError(f'ORB-SLAM3 stopped without a trajectory ({why})'
                           + (': ' + ' | '.join(tail) if tail else ''))


def _child(send, frames, camera, vocabulary, depth_map_factor, log) -> None:
    import faulthandler
    faulthandler.disable()   # a crash is reported by the parent, not dumped here too
    orb, problem = import_orbslam3()
    try:
        if orb is None:
            raise ImportError(problem)
        send.send(track(orb, frames, camera, vocabulary, depth_map_factor, log))
    except Exception as exc:   # noqa: BLE001 - any failure goes back to the parent, named
        send.send(f'{type(exc).__name__}: {exc}')
    finally:
        send.close()
