"""`mmdslam bench reference`: Open3D's RGB-D trackers on the bench's sequences (the floor).

The peers a user compares this package with include the classic CPU methods Open3D
ships. This benchmark runs two of them on exactly the sequences and the ATE / RPE
protocol of `mmdslam bench tracking`, so the two tables can be read side by side:

- `odometry`: frame-to-frame RGB-D odometry, the hybrid photometric + geometric term
  (`open3d.pipelines.odometry`, Steinbrücker / Park et al.), chained over the sequence;
- `tsdf`: frame-to-model tracking against a TSDF volume raycast at the last pose,
  KinectFusion-style (`open3d.t.pipelines.slam`; point-to-plane ICP of the depth, the
  voxel size `--voxel`), integrating every tracked frame.

Open3D is only measured here, never used at run time: install it beside the package with
`pip install open3d-cpu==0.20.0` (Debian needs `libusb-1.0-0`). Without it the command
says so and exits 2. Both methods take the frames as the package's readers give them
(colour RGB, depth in metres, the sequence's intrinsics); a frame a method fails on keeps
the previous pose and is counted as 'failed'. FPS is frames over the time spent in Open3D.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from mmdslam_ros.evaluation import bench_tracking as bt

METHODS = ('odometry', 'tsdf')
COLUMNS = [('sequence', 'sequence'), ('method', 'method'), ('ate_cm', 'ATE cm'),
           ('rpe_t_cm', 'RPE cm/s'), ('rpe_r_deg', 'RPE deg/s'), ('frames', 'frames'),
           ('failed', 'failed'), ('fps', 'FPS')]
INSTALL_HINT = 'pip install open3d-cpu==0.20.0 (on Debian also apt install libusb-1.0-0)'


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the benchmark's options (the sequences as in `bench tracking`)."""
    bt.add_sequence_arguments(parser, list(bt.SCENES))
    parser.add_argument('--methods', nargs='+', default=list(METHODS), choices=METHODS)
    parser.add_argument('--voxel', type=float, default=0.01,
                        help='TSDF voxel size (m) of the tsdf method')
    parser.add_argument('--depth-max', type=float, default=4.0,
                        help='depth beyond this (m) is ignored by both methods')
    parser.add_argument('--out', type=Path, default=None,
                        help='write <out>/<sequence>-<method>/trajectory.txt (TUM format)')


def odometry(o3d, frames: list, camera, depth_max: float = 4.0) -> tuple[np.ndarray, int]:
    """Chain Open3D's hybrid RGB-D odometry over `frames`; return (T_wc [N, 4, 4], failed)."""
    intr = o3d.camera.PinholeCameraIntrinsic(camera.width, camera.height, camera.fx,
                                             camera.fy, camera.cx, camera.cy)
    option = o3d.pipelines.odometry.OdometryOption(depth_max=depth_max)
    term = o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm()

    def rgbd(frame):
        return o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(frame.color)),
            o3d.geometry.Image(np.ascontiguousarray(frame.depth)), depth_scale=1.0,
            depth_trunc=depth_max, convert_rgb_to_intensity=True)

    poses = [np.eye(4)]
    failed = 0
    prev = rgbd(frames[0])
    for frame in frames[1:]:
        cur = rgbd(frame)
        ok, T_prev_cur, _ = o3d.pipelines.odometry.compute_rgbd_odometry(
            cur, prev, intr, np.eye(4), term, option)
        if not ok or not np.isfinite(T_prev_cur).all():
            failed += 1
            T_prev_cur = np.eye(4)
        poses.append(poses[-1] @ T_prev_cur)
        prev = cur
    return np.array(poses), failed


def tsdf_tracking(o3d, frames: list, camera, voxel: float = 0.01,
                  depth_max: float = 4.0) -> tuple[np.ndarray, int]:
    """Track `frames` against a raycast TSDF model (Open3D's KinectFusion-style pipeline).

    Returns:
        (T_wc [N, 4, 4], number of frames whose ICP failed and kept the previous pose).
    """
    core, slam = o3d.core, o3d.t.pipelines.slam
    device = core.Device('CPU:0')
    K = core.Tensor(np.array([[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy],
                              [0, 0, 1]]), core.Dtype.Float64)
    model = slam.Model(voxel, 16, 40000, core.Tensor(np.eye(4)), device)
    h, w = camera.height, camera.width
    frame_in, raycast = slam.Frame(h, w, K, device), slam.Frame(h, w, K, device)
    T = np.eye(4)
    poses, failed = [], 0
    for i, frame in enumerate(frames):
        frame_in.set_data_from_image(
            'depth', o3d.t.geometry.Image(np.ascontiguousarray(frame.depth)))
        # Float depth integrates with float colour only (Open3D's type rule).
        frame_in.set_data_from_image('color', o3d.t.geometry.Image(
            np.ascontiguousarray(frame.color, dtype=np.float32) / 255.0))
        if i > 0:
            try:
                result = model.track_frame_to_model(frame_in, raycast, 1.0, depth_max, 0.07)
                step = result.transformation.numpy()
                if not np.isfinite(step).all():
                    raise RuntimeError('non-finite pose')
                T = T @ step
            except RuntimeError:      # a singular ICP system: keep the last pose
                failed += 1
        poses.append(T.copy())
        model.update_frame_pose(i, core.Tensor(T))
        model.integrate(frame_in, 1.0, depth_max, 8.0)
        model.synthesize_model_frame(raycast, 1.0, 0.1, depth_max, 8.0, False)
    return np.array(poses), failed


def run_method(o3d, method: str, frames: list, camera, args) -> tuple[dict, np.ndarray]:
    """Run one method on loaded frames; return (result row, poses [N, 4, 4]).

    The row's ATE / RPE are those of `bench tracking` (`trajectory_errors`).
    """
    t0 = time.perf_counter()
    if method == 'odometry':
        poses, failed = odometry(o3d, frames, camera, args.depth_max)
    else:
        poses, failed = tsdf_tracking(o3d, frames, camera, args.voxel, args.depth_max)
    elapsed = time.perf_counter() - t0
    row = {'method': method, 'frames': len(frames), 'failed': failed,
           'fps': len(frames) / max(elapsed, 1e-9)}
    stamps = np.array([f.stamp for f in frames])
    row.update(bt.trajectory_errors(frames, stamps, poses, f'bench reference: {method}'))
    return row, poses


def _import_open3d():
    try:
        import open3d
    except (ImportError, OSError) as exc:   # OSError: a shared library (libusb) missing
        return None, str(exc)
    return open3d, ''


def run(args: argparse.Namespace) -> int:
    """Run every method on every sequence and print one row per run."""
    from mmdslam_ros.evaluation.report import format_table
    from mmdslam_ros.evaluation.trajectory import write_tum_trajectory

    o3d, problem = _import_open3d()
    if o3d is None:
        print(f'bench reference: Open3D is not available ({problem}); {INSTALL_HINT}',
              file=sys.stderr)
        return 2
    problem = bt.sequence_arguments_problem(args) or (
        f'--voxel must be > 0, got {args.voxel}' if args.voxel <= 0 else '')
    if problem:
        print(f'bench reference: {problem}', file=sys.stderr)
        return 2
    try:
        sequences = bt.open_sequences(args, list(bt.SCENES))
    except ValueError as exc:
        print(f'bench reference: {exc}', file=sys.stderr)
        return 2
    if not sequences:
        print('bench reference: nothing to run (no --scenes, no --tum)', file=sys.stderr)
        return 2
    print(f'bench reference: Open3D {o3d.__version__}, methods {" ".join(args.methods)}',
          flush=True)
    rows = []
    for seq, limit in sequences:
        name, frames = bt.sequence_frames(seq, limit, args.stride)
        if len(frames) < 2:
            print(f'bench reference: {name}: fewer than 2 frames', file=sys.stderr)
            continue
        for method in args.methods:
            row, poses = run_method(o3d, method, frames, seq.camera, args)
            row = {'sequence': name, **row}
            rows.append(row)
            print(format_table([row], COLUMNS), flush=True)
            if args.out is not None:
                write_tum_trajectory(args.out / f'{name}-{method}' / 'trajectory.txt',
                                     np.array([f.stamp for f in frames]), poses)
    print()
    print(format_table(rows, COLUMNS))
    print(f'RPE: RMSE over frame pairs {bt.RPE_DELTA_S:g} s apart; failed: frames a method '
          'could not align (they keep the previous pose)')
    return 0
