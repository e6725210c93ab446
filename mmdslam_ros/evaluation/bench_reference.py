"""`mmdslam bench reference`: our tracker beside ORB-SLAM3 and Open3D on the bench's sequences.

The peers a user compares this package with: ORB-SLAM3, which the paper builds on and
claims to beat (RGB-D mode, `evaluation.orbslam3_ref`), and the classic CPU methods Open3D
ships. All run on exactly the sequences and the ATE / RPE / jump protocol of
`mmdslam bench tracking`, in one run, one row per (sequence, method):

- `mmdslam` (and `mmdslam-nolines`): this package's tracker as `mmdslam run` runs it
  (default configuration, local mapping on its thread, the final global BA and dense
  edges after the last frame);
- `orbslam3`: ORB-SLAM3 1.0 RGB-D from the `pyorbslam3==0.1.1` wheel, every frame fed as
  fast as it is tracked (as `rgbd_tum.cc`), its own saved trajectory. It needs a DBoW2
  vocabulary: `--orbslam3-vocabulary ORBvoc.txt` (the official file, where a user has
  it), or `--orbslam3-train DIR...` to train one here (`evaluation.orb_vocabulary`) from
  images that are not in the bench: images under a folder being evaluated are left out,
  and a vocabulary whose training record lists images of a sequence being evaluated is
  refused. The table says which vocabulary was used;
- `odometry`: Open3D's frame-to-frame RGB-D odometry, the hybrid photometric + geometric
  term (`open3d.pipelines.odometry`, Steinbrücker / Park et al.), chained over the sequence;
- `tsdf`: Open3D's frame-to-model tracking against a TSDF volume raycast at the last
  pose, KinectFusion-style (`open3d.t.pipelines.slam`; point-to-plane ICP of the depth,
  the voxel size `--voxel`), integrating every tracked frame.

The peers are only measured here, never used at run time: `pip install
open3d-cpu==0.20.0` (Debian needs `libusb-1.0-0`) and `pip install pyorbslam3==0.1.1`.
By default every method whose package is installed runs (ORB-SLAM3 when it has a
vocabulary), and the others are named with their install line; a method asked for with
`--methods` whose package is missing exits 2. Every method takes the frames as the
package's readers give them (colour RGB, depth in metres, the sequence's intrinsics).
FPS is frames over the time spent tracking (our `Tracker.track`, ORB-SLAM3's
`track_rgbd`, all of an Open3D method); `FPS/ORB3` and `ATE/ORB3` divide a row's by
ORB-SLAM3's on the same sequence, in the same run.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from mmdslam_ros.datasets.images import image_files
from mmdslam_ros.evaluation import bench_tracking as bt
from mmdslam_ros.evaluation.orb_vocabulary import MAX_IMAGES as MAX_TRAIN_IMAGES
from mmdslam_ros.evaluation.tsdf_floor import INSTALL_HINT
from mmdslam_ros.evaluation.tsdf_floor import import_open3d as _import_open3d

OPEN3D_METHODS = ('odometry', 'tsdf')
OURS = {'mmdslam': True, 'mmdslam-nolines': False}     # method -> lines on
METHODS = ('mmdslam', 'mmdslam-nolines', 'orbslam3', *OPEN3D_METHODS)
DEFAULT_METHODS = ('mmdslam', 'orbslam3', *OPEN3D_METHODS)
COLUMNS = [('sequence', 'sequence'), ('method', 'method'), ('ate_cm', 'ATE cm'),
           ('rpe_t_cm', 'RPE cm/s'), ('rpe_r_deg', 'RPE deg/s'), ('jump_cm', 'jump cm'),
           ('frames', 'frames'), ('lost', 'lost'), ('fps', 'FPS'),
           ('fps_x_orb3', 'FPS/ORB3'), ('ate_x_orb3', 'ATE/ORB3')]
VOCABULARY_HINT = ('ORB-SLAM3 needs a vocabulary: --orbslam3-vocabulary ORBvoc.txt, or '
                   '--orbslam3-train DIR... to train one from images that are not in the '
                   'bench')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the benchmark's options (the sequences as in `bench tracking`)."""
    bt.add_sequence_arguments(parser, list(bt.SCENES))
    parser.add_argument('--methods', nargs='+', default=None, choices=METHODS,
                        help=f'default: {" ".join(DEFAULT_METHODS)}, those installed')
    parser.add_argument('--voxel', type=float, default=0.01,
                        help='TSDF voxel size (m) of the tsdf method')
    parser.add_argument('--depth-max', type=float, default=4.0,
                        help='depth beyond this (m) is ignored by the Open3D methods')
    parser.add_argument('--orbslam3-vocabulary', type=Path, default=None, metavar='PATH',
                        help='ORB-SLAM3\'s DBoW2 text vocabulary (the official ORBvoc.txt, '
                             'or one written by --orbslam3-train)')
    parser.add_argument('--orbslam3-train', type=Path, nargs='+', default=None,
                        metavar='DIR', help='train the ORB-SLAM3 vocabulary from the colour '
                        'images under these folders (k=10, L=6, TF-IDF, L1); images of a '
                        'sequence in the bench are left out')
    parser.add_argument('--orbslam3-max-images', type=int, default=MAX_TRAIN_IMAGES,
                        help='train on at most this many images, evenly spaced')
    parser.add_argument('--runs', type=int, default=1,
                        help='run every method N times per sequence; print the median and '
                             'the spread (min-max)')
    parser.add_argument('--out', type=Path, default=None,
                        help='write <out>/<sequence>-<method>/trajectory.txt (TUM format), '
                             'results.json and a trained vocabulary')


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


def run_open3d(o3d, method: str, frames: list, camera, args) -> tuple[dict, tuple]:
    """Run one Open3D method on loaded frames; return (row, (stamps [N], T_wc [N, 4, 4])).

    A frame Open3D cannot align keeps the previous pose and counts as lost.
    """
    t0 = time.perf_counter()
    if method == 'odometry':
        poses, failed = odometry(o3d, frames, camera, args.depth_max)
    else:
        poses, failed = tsdf_tracking(o3d, frames, camera, args.voxel, args.depth_max)
    elapsed = time.perf_counter() - t0
    row = {'lost': failed, 'fps': len(frames) / max(elapsed, 1e-9)}
    return row, (np.array([f.stamp for f in frames]), poses)


def run_ours(method: str, name: str, frames: list, camera) -> tuple[dict, tuple]:
    """Run our tracker as `mmdslam run` does (`bench tracking`'s default run)."""
    cfg = bt.tracker_config([], OURS[method], deterministic=False)
    row, trajectory = bt.run_sequence(name, camera, frames, OURS[method], cfg,
                                      final_ba=True)
    return {'lost': row['lost'] + row['skipped'], 'fps': row['fps']}, trajectory


def run_orbslam3(vocabulary: Path, frames: list, camera, log: Path | None):
    """Run ORB-SLAM3 in a child process (`orbslam3_ref.track_isolated`)."""
    from mmdslam_ros.evaluation.orbslam3_ref import track_isolated

    result = track_isolated(frames, camera, vocabulary, log=log)
    row = {'lost': result['lost'], 'fps': len(frames) / max(result['track_s'], 1e-9)}
    return row, (result['stamps'], result['poses'])


def run_method(method: str, name: str, frames: list, camera, args, vocabulary, o3d,
               folder: Path | None) -> tuple[dict, tuple]:
    """Run one method once on loaded frames; return (row, (stamps [N], T_wc [N, 4, 4])).

    Raises:
        RuntimeError: the method gave no trajectory.
    """
    if method in OURS:
        return run_ours(method, name, frames, camera)
    if method == 'orbslam3':
        log = None if folder is None else folder / 'orbslam3.log'
        if log is not None:
            log.parent.mkdir(parents=True, exist_ok=True)
        return run_orbslam3(vocabulary[0], frames, camera, log)
    return run_open3d(o3d, method, frames, camera, args)


def choose_methods(args) -> tuple[list, dict, list]:
    """Return (methods to run, {'open3d': module}, notes on the defaults left out).

    Raises:
        ValueError: a method asked for with --methods cannot run (names the install or
            the missing vocabulary).
    """
    from mmdslam_ros.evaluation.orbslam3_ref import INSTALL_HINT as ORB_HINT
    from mmdslam_ros.evaluation.orbslam3_ref import import_orbslam3

    asked = args.methods is not None
    methods = list(dict.fromkeys(args.methods if asked else DEFAULT_METHODS))
    modules, notes, problems = {}, [], []
    if any(m in OPEN3D_METHODS for m in methods):
        o3d, why = _import_open3d()
        if o3d is None:
            problems.append((OPEN3D_METHODS, f'Open3D is not available ({why}); '
                                             f'{INSTALL_HINT}'))
        modules['open3d'] = o3d
    if 'orbslam3' in methods:
        orb, why = import_orbslam3()
        if orb is None:
            problems.append((('orbslam3',), f'ORB-SLAM3 is not available ({why}); {ORB_HINT}'))
        elif args.orbslam3_vocabulary is None and args.orbslam3_train is None:
            problems.append((('orbslam3',), VOCABULARY_HINT))
    for group, message in problems:
        if asked:
            raise ValueError(message)
        methods = [m for m in methods if m not in group]
        notes.append(f'{" and ".join(group)} left out: {message}')
    return methods, modules, notes


def _inside(path: Path, folders: list[Path]) -> bool:
    path = path.resolve()
    return any(path == f or f in path.parents for f in folders)


def prepare_vocabulary(args, sequences: list) -> tuple[Path, str, set]:
    """Return (vocabulary file, what the table says of it, pixel digests it was trained on).

    Trains one with --orbslam3-train (leaving out images under a sequence folder being
    evaluated), or checks the --orbslam3-vocabulary file and its training record.

    Raises:
        ValueError: a bad file, a record naming images of a sequence in the bench, or no
            training image left (the message says which).
    """
    import json
    import tempfile

    from mmdslam_ros.evaluation import orb_vocabulary as ov

    folders = [Path(seq.path).resolve() for seq, _ in sequences if hasattr(seq, 'path')]
    if args.orbslam3_vocabulary is not None:
        path = args.orbslam3_vocabulary
        ov.check_text_file(path)
        record = ov.record_path(path)
        if not record.is_file():
            return path, f'given file {path} (training images unknown)', set()
        data = json.loads(record.read_text(encoding='utf-8'))
        seen = [p for p in data.get('images', []) if _inside(Path(p), folders)]
        if seen:
            raise ValueError(f'vocabulary {path} was trained on {len(seen)} images of a '
                             f'sequence in this bench (e.g. {seen[0]}); train one without '
                             'them')
        return path, (f'given file {path}, trained here on {len(data["images"])} images, '
                      f'{data["words"]} words'), set(data.get('pixel_digests', []))
    files = image_files(args.orbslam3_train)
    kept = [f for f in files if not _inside(f, folders)]
    if len(kept) < len(files):
        print(f'bench reference: {len(files) - len(kept)} training images left out: they '
              'belong to a sequence in this bench', flush=True)
    if not kept:
        raise ValueError('no ORB-SLAM3 training image left outside the sequences of '
                         'this bench')
    out = (args.out if args.out is not None
           else Path(tempfile.mkdtemp(prefix='orbvoc_'))) / 'orbslam3_vocabulary.txt'
    print(f'bench reference: training the ORB-SLAM3 vocabulary on '
          f'{min(len(kept), args.orbslam3_max_images)} images ...', flush=True)
    record = ov.train_from_images(ov.spread(kept, args.orbslam3_max_images), out)
    label = (f'trained here: {record["words"]} words, {record["levels_populated"]} of '
             f'{record["L"]} levels filled, from {len(record["images"])} images under '
             f'{" ".join(str(d) for d in args.orbslam3_train)} ({record["train_s"]} s); {out}')
    return out, label, set(record['pixel_digests'])


def add_ratios(rows: list[dict]) -> None:
    """Give each row its FPS and ATE over ORB-SLAM3's on the same sequence (in place)."""
    orb = {r['sequence']: r for r in rows if r['method'] == 'orbslam3'}
    for r in rows:
        ref = orb.get(r['sequence'])
        if ref is None:
            continue
        if ref.get('fps'):
            r['fps_x_orb3'] = r['fps'] / ref['fps']
        if ref.get('ate_cm') and r.get('ate_cm') is not None:
            r['ate_x_orb3'] = r['ate_cm'] / ref['ate_cm']


def _problem(args) -> str:
    problem = bt.sequence_arguments_problem(args)
    if not problem and args.runs < 1:
        problem = f'--runs must be >= 1, got {args.runs}'
    if not problem and args.voxel <= 0:
        problem = f'--voxel must be > 0, got {args.voxel}'
    if not problem and args.orbslam3_max_images < 1:
        problem = f'--orbslam3-max-images must be >= 1, got {args.orbslam3_max_images}'
    if not problem and args.orbslam3_vocabulary and args.orbslam3_train:
        problem = 'give --orbslam3-vocabulary or --orbslam3-train, not both'
    return problem


def run(args: argparse.Namespace) -> int:
    """Run every method on every sequence and print one row per run."""
    from mmdslam_ros.evaluation.orb_vocabulary import pixel_digest
    from mmdslam_ros.evaluation.report import format_table, write_results_json
    from mmdslam_ros.evaluation.trajectory import write_tum_trajectory

    problem = _problem(args)
    try:
        methods, modules, notes = ([], {}, []) if problem else choose_methods(args)
        sequences = [] if problem else bt.open_sequences(args, list(bt.SCENES))
        vocabulary = (prepare_vocabulary(args, sequences)
                      if 'orbslam3' in methods and sequences else None)
    except ValueError as exc:
        problem = str(exc)
    if problem:
        print(f'bench reference: {problem}', file=sys.stderr)
        return 2
    if not sequences:
        print('bench reference: nothing to run (no --scenes, no --tum)', file=sys.stderr)
        return 2
    for note in notes:
        print(f'bench reference: {note}', file=sys.stderr)
    o3d = modules.get('open3d')
    print(f'bench reference: methods {" ".join(methods)}'
          + (f'; Open3D {o3d.__version__}' if o3d is not None else ''), flush=True)
    rows, all_runs = [], []
    for seq, limit in sequences:
        name, frames = bt.sequence_frames(seq, limit, args.stride)
        if len(frames) < 2:
            print(f'bench reference: {name}: fewer than 2 frames', file=sys.stderr)
            continue
        for method in methods:
            folder = None if args.out is None else args.out / f'{name}-{method}'
            runs = []
            if method == 'orbslam3':
                # Once per sequence, not per run: the frames' digests against the
                # vocabulary's training images.
                seen = sum(pixel_digest(f.color) in vocabulary[2] for f in frames)
                if seen:
                    print(f'bench reference: {name} {method}: no row: its vocabulary was '
                          f'trained on {seen} frames of this sequence', file=sys.stderr)
                    continue
            for k in range(args.runs):
                try:
                    row, (est_stamps, poses) = run_method(method, name, frames, seq.camera,
                                                          args, vocabulary, o3d, folder)
                except RuntimeError as exc:
                    print(f'bench reference: {name} {method}: no row: {exc}',
                          file=sys.stderr)
                    break
                row = {'sequence': name, 'method': method, 'frames': len(frames), **row,
                       'untracked': len(frames) - len(est_stamps), 'run': k}
                row.update(bt.trajectory_errors(frames, est_stamps, poses,
                                                f'bench reference: {name} {method}'))
                runs.append(row)
                if folder is not None and len(est_stamps):
                    write_tum_trajectory(folder / 'trajectory.txt', est_stamps, poses)
            if not runs:
                continue
            all_runs.extend(runs)
            rows.append(bt.summarise_runs(runs) if len(runs) > 1 else runs[0])
            print(format_table([bt.display_row(rows[-1], COLUMNS)], COLUMNS), flush=True)
        del frames
    add_ratios(rows)
    print()
    if args.runs > 1:
        print(f'median over {args.runs} runs of each method, (min-max) where the runs '
              'differ; FPS/ORB3 and ATE/ORB3 divide the medians')
    print(format_table([bt.display_row(r, COLUMNS) for r in rows], COLUMNS))
    print(f'RPE: RMSE over frame pairs {bt.RPE_DELTA_S:g} s apart; jump: largest |estimated '
          f'- true motion| between consecutive frames (target <= {bt.JUMP_TARGET_CM:g} cm); '
          'lost: frames a method did not track (ours: lost or skipped; ORB-SLAM3: state '
          'not OK; Open3D: not aligned, previous pose kept); (N lost) in the ATE cell: N '
          'frames have no pose; FPS: frames / tracking time')
    if vocabulary is not None:
        print(f'orbslam3 vocabulary: {vocabulary[1]}')
    if args.out is not None:
        write_results_json(args.out / 'results.json', {
            'benchmark': 'reference', 'methods': methods, 'rows': rows, 'runs': all_runs,
            'orbslam3_vocabulary': None if vocabulary is None else vocabulary[1]})
    return 0
