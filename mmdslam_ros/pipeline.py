"""`mmdslam run`: SLAM on a dataset folder or bag, through the nodes or in plain Python.

Two paths over the same cores (DESIGN §1): `run_slam` feeds a sequence straight to the
Tracker and Mapper (no DDS; the mapper trains `iterations_per_keyframe` iterations after
each keyframe, interleaved), and `run_ros` converts a folder to a bag, then runs the
tracker node and a bag replayer on a MultiThreadedExecutor here and the mapper node in
its own process (`nodes.mapper_process`), all over loopback DDS; the mapper trains
continuously and is topped up to `iterations_per_keyframe` x keyframes after the last
frame, then saves its PLY, which is loaded here for the renders (`InProcessSlam` runs
both nodes on one executor, for the integration tests). Both end in `write_outputs`, which
evaluates as DESIGN §6 says:

- ATE RMSE over every tracked frame, SE(3)-aligned without scale;
- PSNR (pixels with valid ground-truth depth only) and plain SSIM of renders at the
  ground-truth poses of every 5th non-keyframe frame, at the sequence's full resolution.
  The map lives in the tracker's frame, so each ground-truth pose is first moved into
  it by the rigid transform that best maps estimated onto ground-truth poses
  (`map_to_world`);
- tracker FPS (frames / tracking time), mapper its/s (iterations / training time) and
  system FPS (frames / wall time of the whole run); the ROS path adds system_fps_live
  (frames / tracking_wall_s, first frame published -> last tracked, mapping beside it)
  and mapping_tail_s (last frame tracked -> mapper budget reached).

Outputs in DIR: trajectory.txt (TUM, every tracked frame), map.ply, results.json,
trajectory.png and renders.png (render | ground truth pairs).
"""
from __future__ import annotations

import argparse
import os
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np

EVAL_EVERY = 5      # evaluation renders every 5th non-keyframe frame (DESIGN §6)


def _load_configs(tracker_params: str | None, mapper_params: str | None):
    from mmdslam_ros.mapping.config import MapperConfig
    from mmdslam_ros.tracking.config import TrackerConfig
    return (_load_core(TrackerConfig, tracker_params, 'tracker'),
            _load_core(MapperConfig, mapper_params, 'mapper'))


def _load_core(cls, path, section):
    # A node's YAML holds its node parameters too; keep only the core's fields.
    import dataclasses

    from mmdslam_ros.config import config_from_dict, load_yaml_section
    if not path:
        return cls()
    values = load_yaml_section(path, section)
    names = {f.name for f in dataclasses.fields(cls)}
    return config_from_dict(cls, {k: v for k, v in values.items() if k in names})


# --- plain Python -----------------------------------------------------------------
def run_slam(sequence, tracker_cfg, mapper_cfg, out_dir, max_frames: int | None = None,
             use_mapper: bool = True, progress: bool = True, device=None) -> dict:
    """Run tracker and mapper on `sequence` without ROS; write and return the results.

    Args:
        sequence: len, [i] -> RGBDFrame, .camera (any dataset reader).
        tracker_cfg: TrackerConfig.
        mapper_cfg: MapperConfig.
        out_dir: results folder.
        max_frames: use the first N frames only.
        use_mapper: False to track only (no map.ply, no render metrics).
        progress: show a tqdm bar.
        device: torch device of the mapper (None: its config decides).
    """
    from mmdslam_ros.tracking.tracker import Tracker

    n = len(sequence) if max_frames is None else min(len(sequence), int(max_frames))
    tracker = Tracker(sequence.camera, tracker_cfg)
    mapper = _make_mapper(mapper_cfg, device) if use_mapper else None
    timing = {'track_s': 0.0, 'train_s': 0.0, 'iterations': 0}
    kf_stamps: list[float] = []
    states: dict[str, int] = {}
    frames = range(n)
    if progress:
        from tqdm import tqdm
        frames = tqdm(frames, desc='tracking + mapping', unit='frame')
    t_start = time.perf_counter()
    for i in frames:
        frame = sequence[i]
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')
            result = tracker.track(frame)
        timing['track_s'] += time.perf_counter() - t0
        states[result.state] = states.get(result.state, 0) + 1
        for kf in tracker.pop_keyframes():
            kf_stamps.append(kf.stamp)
            if mapper is not None:
                mapper.add_keyframe(kf)
                _train(mapper, mapper_cfg.iterations_per_keyframe, timing)
        corrections = tracker.pop_pose_corrections()
        if corrections and mapper is not None:
            mapper.update_poses(corrections)
    tracker.close()
    if mapper is not None:
        final = tracker.keyframe_poses()
        if final:
            mapper.update_poses({i: T for i, (_, T) in final.items()})
    wall = time.perf_counter() - t_start
    stamps, poses = tracker.trajectory()
    return write_outputs(out_dir, sequence, n, stamps, poses, kf_stamps, mapper,
                         {'mode': 'plain-python', 'frames': n, 'wall_s': wall,
                          'states': states, 'tracker_stats': dict(tracker.stats), **timing})


def _make_mapper(mapper_cfg, device):
    from mmdslam_ros.mapping.mapper import Mapper
    return Mapper(mapper_cfg, device=device)


def _train(mapper, iterations: int, timing: dict) -> None:
    if iterations <= 0:
        return
    t0 = time.perf_counter()
    mapper.train(iterations)
    timing['train_s'] += time.perf_counter() - t0
    timing['iterations'] += iterations


# --- through the ROS nodes -----------------------------------------------------------------
def ensure_bag(src: str | Path, work_dir: Path, max_frames: int | None = None,
               progress: bool = True) -> Path:
    """Return a bag of `src`, converting it to MCAP under `work_dir` where needed.

    A bag is used as it is unless `max_frames` asks for its first frames only.
    """
    from mmdslam_ros.datasets.bag import write_bag
    from mmdslam_ros.datasets.sources import detect_kind, open_source
    if detect_kind(src) == 'bag' and max_frames is None:
        return Path(src)
    bag = Path(work_dir) / 'input_bag'
    write_bag(open_source(src), bag, storage='mcap', max_frames=max_frames, progress=progress,
              overwrite=True)
    return bag


class InProcessSlam:
    """Tracker and mapper nodes (plus any others) on one MultiThreadedExecutor.

    A context manager: entering confines DDS to loopback, starts a private rclpy
    context, creates the nodes and spins them on a background thread; leaving shuts
    everything down. Node parameters are rclpy parameter overrides built from the core
    configs plus `tracker_params` / `mapper_params` (node fields).
    """

    def __init__(self, tracker_cfg, mapper_cfg, tracker_params: dict | None = None,
                 mapper_params: dict | None = None, threads: int = 4,
                 with_mapper: bool = True):
        self._cfgs = (tracker_cfg, mapper_cfg)
        self._with_mapper = with_mapper     # False: the mapper runs elsewhere
        self.mapper_node = None
        self._params = (dict(tracker_params or {}), dict(mapper_params or {}))
        self._threads = threads
        self.nodes: list = []

    def __enter__(self) -> InProcessSlam:
        from mmdslam_ros.ros_env import apply_loopback_env
        apply_loopback_env()
        import rclpy
        from rclpy.executors import MultiThreadedExecutor

        from mmdslam_ros.nodes.mapper_node import MapperNode
        from mmdslam_ros.nodes.tracker_node import TrackerNode
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.executor = MultiThreadedExecutor(num_threads=self._threads, context=self.context)
        try:
            self.tracker_node = self.add_node(TrackerNode(
                context=self.context,
                parameter_overrides=node_parameters(self._cfgs[0], **self._params[0])))
            if self._with_mapper:
                self.mapper_node = self.add_node(MapperNode(
                    context=self.context,
                    parameter_overrides=node_parameters(self._cfgs[1], **self._params[1])))
        except BaseException:
            self.__exit__(None, None, None)
            raise
        self._spin = threading.Thread(target=self.executor.spin, daemon=True)
        self._spin.start()
        return self

    def add_node(self, node):
        """Spin `node` (created with this context) on the executor too; return it."""
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def create_node(self, name: str):
        """Create a plain node in this context, spun on the executor."""
        import rclpy
        return self.add_node(rclpy.create_node(name, context=self.context))

    def replay(self, bag_path, rate: float = 1.0):
        """Start replaying `bag_path` from a new 'replay' node; return the BagReplayer."""
        from mmdslam_ros.nodes.replay_node import BagReplayer, topics_with_subscribers
        replayer = BagReplayer(self.create_node('replay'), str(bag_path), rate=rate)
        # Volatile topics lose what is sent before a subscriber matched: wait for the
        # tracker's colour, depth and camera_info subscriptions first.
        if not wait_until(lambda: topics_with_subscribers(replayer) >= 3, 10.0):
            warnings.warn('replay: the tracker has not subscribed to colour, depth and '
                          'camera_info after 10 s; playing anyway', stacklevel=2)
        replayer.start()
        return replayer

    def __exit__(self, *exc) -> None:
        import rclpy
        self.executor.shutdown(timeout_sec=5.0)
        for node in reversed(self.nodes):
            node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        spin = getattr(self, '_spin', None)
        if spin is not None:
            spin.join(timeout=5.0)


def _tracker_node_values(out_dir: Path) -> dict:
    # Reliable inputs with room for every frame: the evaluation sees the whole sequence.
    return {'sensor_qos': False, 'max_pending_frames': 100000, 'queue_size': 100,
            'output_dir': str(out_dir)}


def _torch_threads() -> int:
    # The tracker (and its BA thread) keeps the other half of the cores.
    return max(1, (os.cpu_count() or 2) // 2)


def run_ros(bag_path: str | Path, tracker_cfg, mapper_cfg, out_dir,
            sequence=None, rate: float = 1.0, timeout_s: float = 1800.0,
            progress: bool = True) -> dict:
    """Replay a bag through the tracker here and the mapper node in a child process.

    The mapper trains continuously while keyframes arrive (`train_when_idle`); after the
    last frame it tops up until its total reaches `iterations_per_keyframe` x keyframes,
    then saves map.ply over `~/save_map`, which this process loads to render the
    evaluation views. The child is always stopped (SIGINT, then kill) on the way out.

    Timings in the results: `tracking_wall_s` (first frame published -> last frame
    tracked) and `system_fps_live` = frames / tracking_wall_s, `mapping_tail_s` (last
    frame tracked -> mapper budget reached), `system_fps` = frames / `wall_s` (replay
    start -> map saved).
    """
    from mmdslam_ros.datasets.sources import open_source
    from mmdslam_ros.mapping.mapper import Mapper
    from mmdslam_ros.nodes.mapper_process import MapperProcess

    if sequence is None:
        sequence = open_source(bag_path)
    n_frames = len(sequence)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    per_kf = int(mapper_cfg.iterations_per_keyframe)
    end = time.monotonic() + timeout_s
    with InProcessSlam(tracker_cfg, mapper_cfg, _tracker_node_values(out_dir),
                       with_mapper=False) as slam:
        tn = slam.tracker_node
        mp = MapperProcess(slam.create_node('pipeline_mapper_client'), mapper_cfg,
                           {'output_dir': str(out_dir), 'train_when_idle': True,
                            'save_on_shutdown': False, 'render_rate_hz': 0.0,
                            'stats_period_s': 0.2, 'torch_threads': _torch_threads()},
                           out_dir)
        try:
            mp.start()
            mp.wait_ready(min(180.0, timeout_s))     # importing torch takes a while
            t_start = time.perf_counter()
            replayer = slam.replay(bag_path, rate)
            t_last = _wait_tracked(tn, mp, replayer, n_frames, end, progress)
            if tn.tracker is None:
                raise RuntimeError('the tracker node received no frame (check the bag topics)')
            tn.tracker.close()
            tn.publish_keyframe_path()     # the last local BA can end after the last frame
            n_kf = tn.counts['keyframes_sent']
            n_paths = tn.counts['kf_paths_sent']
            if not mp.wait_stats(lambda s: s['counts'].get('keyframes_added', 0) >= n_kf,
                                 max(1.0, min(end - time.monotonic(), 30.0))):
                warnings.warn(f'mapper added {mp.count("keyframes_added")} of {n_kf} keyframe '
                              'bundles', stacklevel=2)
            _wait_budget(mp, per_kf * n_kf, n_paths, end, progress)
            t_budget = time.perf_counter()
            ply_path = mp.save_map()
            t_done = time.perf_counter()
            mstats = mp.next_stats() or {}
        finally:
            code = mp.stop()
        if code not in (0, None):
            warnings.warn(f'the mapper process exited with code {code}', stacklevel=2)
        stamps, poses = tn.tracker.trajectory()
        kf_stamps = [t for t, _ in tn.tracker.keyframe_poses().values()]
        state = tn.state()
        tracker_stats = dict(tn.tracker.stats)
    mcounts = mstats.get('counts', {})
    iterations = int(mcounts.get('iterations', 0))
    tracking_wall = t_last - t_start
    info = {'mode': 'ros-nodes-mapper-process', 'frames': n_frames, 'wall_s': t_done - t_start,
            'tracking_wall_s': tracking_wall,
            'system_fps_live': n_frames / tracking_wall if tracking_wall > 0 else None,
            'mapping_tail_s': max(0.0, t_budget - t_last),
            'mapper_budget_iterations': per_kf * n_kf,
            'mapper_pid': mstats.get('pid'),
            'mapper_exit_code': code,
            'keyframes_sent': n_kf, 'bundles_received': mcounts.get('bundles_received', 0),
            'tracker_warnings': state['warnings'], 'mapper_warnings': mstats.get('warnings'),
            'bundle_counters': mstats.get('bundles'), 'sync': state['sync'],
            'tracker_counts': state['counts'], 'track_s': tn.track_time_s,
            'train_s': mstats.get('train_s'), 'iterations': iterations,
            'tracker_stats': tracker_stats}
    mapper = Mapper.from_ply(ply_path, mapper_cfg)
    return write_outputs(out_dir, sequence, n_frames, stamps, poses, kf_stamps, mapper, info,
                         map_ply=ply_path, mapper_stats=mstats.get('mapper'))


def _wait_tracked(tracker_node, mp, replayer, n_frames: int, end: float,
                  progress: bool) -> float:
    """Wait until the bag is replayed and tracked; return when the last frame was tracked.

    Raises:
        TimeoutError: tracking did not finish by `end` (monotonic).
        RuntimeError: the mapper process died.
    """
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=n_frames, desc='replay -> tracker (+ mapper process)', unit='frame')
    last_n, t_last = 0, time.perf_counter()
    idle_since = None
    try:
        while True:
            n = tracker_node.counts['frames_tracked']
            if n != last_n:
                last_n, t_last = n, time.perf_counter()
            if bar is not None:
                bar.n = n
                bar.set_postfix(kf=tracker_node.counts['keyframes_sent'],
                                mapped=mp.count('keyframes_added'),
                                its=mp.count('iterations'), refresh=False)
                bar.refresh()
            if getattr(replayer, 'done', False) and tracker_node.wait_idle(0.0):
                # Idle for a second after the last publish: nothing is left in flight.
                idle_since = idle_since or time.monotonic()
                if time.monotonic() - idle_since > 1.0:
                    return t_last
            else:
                idle_since = None
            if time.monotonic() > end:
                raise TimeoutError(f'replay/tracking did not finish in time ({n} of '
                                   f'{n_frames} frames tracked)')
            mp.check_alive()
            time.sleep(0.05)
    finally:
        if bar is not None:
            bar.close()


def _wait_budget(mp, budget: int, n_paths: int, end: float, progress: bool) -> None:
    """Wait until the mapper has `budget` iterations and has taken `n_paths` paths."""
    def done(s):
        c = s['counts']
        return (c.get('iterations', 0) >= budget and c.get('paths_received', 0) >= n_paths
                and not s.get('path_pending', False))
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=budget, desc='mapper training (top-up)', unit='it')
    try:
        while not mp.wait_stats(done, 0.5):
            if time.monotonic() > end:
                raise TimeoutError(f'the mapper did not reach {budget} iterations in time '
                                   f'({mp.count("iterations")} done)')
            if bar is not None:
                bar.n = min(budget, mp.count('iterations'))
                bar.refresh()
    finally:
        if bar is not None:
            bar.n = min(budget, mp.count('iterations'))
            bar.close()


def node_parameters(core_cfg, **node_values) -> list:
    """Return rclpy Parameters of a core config's fields plus node parameter values."""
    import dataclasses

    from rclpy.parameter import Parameter
    values = dataclasses.asdict(core_cfg)
    values.update(node_values)
    return [Parameter(k, value=v) for k, v in values.items()]


def wait_until(predicate, timeout_s: float, period_s: float = 0.05) -> bool:
    """Poll `predicate` until it is true; False after `timeout_s`."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(period_s)
    return bool(predicate())


def wait_for_pipeline(tracker_node, mapper_node, replayer, n_frames: int,
                      timeout_s: float) -> None:
    """Wait until the bag is replayed, tracked, and every keyframe mapped.

    Raises:
        TimeoutError: naming the stage that did not finish within `timeout_s`.
    """
    end = time.monotonic() + timeout_s
    idle_since = None
    while time.monotonic() < end:
        if getattr(replayer, 'done', False) and tracker_node.wait_idle(0.0):
            # Idle for a second after the last publish: nothing is left in flight.
            idle_since = idle_since or time.monotonic()
            if time.monotonic() - idle_since > 1.0:
                break
        else:
            idle_since = None
        time.sleep(0.2)
    else:
        raise TimeoutError(f'replay/tracking did not finish in {timeout_s:.0f} s '
                           f'({tracker_node.counts["frames_tracked"]} of {n_frames} frames '
                           'tracked)')
    left = max(1.0, end - time.monotonic())
    if not wait_until(lambda: mapper_node.counts['bundles_received']
                      >= tracker_node.counts['keyframes_sent'], min(left, 30.0)):
        warnings.warn(f'mapper received {mapper_node.counts["bundles_received"]} of '
                      f'{tracker_node.counts["keyframes_sent"]} keyframe bundles',
                      stacklevel=2)
    _wait_mapper(mapper_node, end)


def _wait_mapper(mapper_node, end: float) -> None:
    while not mapper_node.wait_idle(0.5):
        if time.monotonic() > end:
            raise TimeoutError('the mapper did not finish training in time '
                               f'({mapper_node.counts["iterations"]} iterations done)')


# --- evaluation and outputs -----------------------------------------------------------------
def write_outputs(out_dir, sequence, n_frames: int, stamps, poses, kf_stamps, mapper,
                  info: dict, map_ply: Path | None = None,
                  mapper_stats: dict | None = None) -> dict:
    """Evaluate a run and write trajectory.txt, map.ply, results.json and the PNGs.

    Args:
        map_ply: the map's PLY when another process wrote it (`mapper` was loaded from
            it); None to save `mapper` to DIR/map.ply here.
        mapper_stats: the mapper's statistics when `mapper` is such a loaded copy.
    """
    from mmdslam_ros.datasets.sequence import sequence_name
    from mmdslam_ros.evaluation.report import plot_trajectory, write_results_json
    from mmdslam_ros.evaluation.trajectory import write_tum_trajectory

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stamps = np.asarray(stamps, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    write_tum_trajectory(out / 'trajectory.txt', stamps, poses)
    results = {'mode': info.get('mode'), 'sequence': sequence_name(sequence),
               'frames': n_frames,
               'frames_tracked': int(len(stamps)), 'keyframes': int(len(kf_stamps)),
               'wall_s': info['wall_s'],
               'system_fps': n_frames / info['wall_s'] if info['wall_s'] > 0 else 0.0,
               'tracker_fps': (len(stamps) / info['track_s']
                               if info.get('track_s') else None),
               'mapper_its_per_s': (info['iterations'] / info['train_s']
                                    if info.get('train_s') else None),
               'mapper_iterations': info.get('iterations', 0)}
    results.update({k: v for k, v in info.items()
                    if k not in results and k not in ('track_s', 'train_s', 'iterations')})
    gt_stamps, gt_poses, gt_index = _ground_truth(sequence, n_frames)
    ate = None
    if len(gt_stamps) >= 3 and len(stamps) >= 3:
        from mmdslam_ros.evaluation.ate import ate_rmse
        try:
            ate = ate_rmse(gt_stamps, gt_poses, stamps, poses)
            results['ate'] = ate.summary()
            results['ate_rmse_m'] = ate.rmse
            plot_trajectory(ate.gt_positions, ate.aligned_positions, out / 'trajectory.png',
                            title='trajectory (top view)', ate_m=ate.rmse)
        except ValueError as exc:
            results['ate_error'] = str(exc)
    else:
        results['ate_error'] = 'no ground truth' if len(gt_stamps) < 3 else 'too few poses'
    if mapper is not None:
        if map_ply is None:
            if hasattr(mapper, 'apply_pending'):
                mapper.apply_pending()      # pose corrections queued after the last iteration
            map_ply = mapper.save_ply(out / 'map.ply')
        results['map_ply'] = str(map_ply)
        try:
            core = mapper_stats if mapper_stats is not None else mapper.stats()
            results['mapper'] = {k: v for k, v in core.items()
                                 if isinstance(v, (int, float, str, bool))}
        except Exception as exc:  # noqa: BLE001 - statistics are informative only
            results['mapper'] = {'error': repr(exc)}
        if ate is not None:
            results.update(_render_metrics(out, sequence, n_frames, kf_stamps, mapper,
                                           _pairs(gt_stamps, gt_poses, stamps, poses),
                                           gt_index))
    write_results_json(out / 'results.json', results)
    return results


def _pairs(gt_stamps, gt_poses, stamps, poses):
    from mmdslam_ros.evaluation.trajectory import associate
    i_gt, i_est = associate(gt_stamps, stamps, 0.02)
    return gt_poses[i_gt], poses[i_est]


def _ground_truth(sequence, n_frames):
    gt = getattr(sequence, 'gt_poses', None)
    st = getattr(sequence, 'stamps', None)
    if gt is None or st is None:
        return np.zeros(0), np.zeros((0, 4, 4)), np.zeros(0, int)
    gt = np.asarray(gt, dtype=np.float64)[:n_frames]
    st = np.asarray(st, dtype=np.float64)[:n_frames]
    if gt.ndim != 3 or len(gt) != len(st):
        return np.zeros(0), np.zeros((0, 4, 4)), np.zeros(0, int)
    ok = np.all(np.isfinite(gt.reshape(len(gt), -1)), axis=1)
    return st[ok], gt[ok], np.flatnonzero(ok)


def eval_frame_indices(stamps, kf_stamps, every: int = EVAL_EVERY) -> list[int]:
    """Return the indices of every `every`-th frame, keyframes (stamps within 1 ms) out."""
    kf = np.sort(np.asarray(list(kf_stamps), dtype=np.float64))
    out = []
    for i in range(0, len(stamps), every):
        if len(kf):
            j = np.searchsorted(kf, stamps[i])
            near = [abs(kf[k] - stamps[i]) for k in (j - 1, j) if 0 <= k < len(kf)]
            if near and min(near) < 1e-3:
                continue
        out.append(i)
    return out


def map_to_world(gt_poses: np.ndarray, est_poses: np.ndarray) -> np.ndarray:
    """Return the rigid A [4, 4] that best maps estimated poses onto ground truth.

    Uses whole poses (A = T_gt T_est^-1 averaged: chordal rotation mean, then the mean
    translation), not positions only: on a short, nearly straight trajectory the
    position-only Umeyama rotation of the ATE is ill-conditioned, and a render at a
    slightly wrong rotation would be scored as a bad map.

    Args:
        gt_poses: [K, 4, 4] ground-truth T_wc of associated frames.
        est_poses: [K, 4, 4] estimated T_wc of the same frames.
    """
    rel = gt_poses @ np.linalg.inv(est_poses)
    U, _, Vt = np.linalg.svd(rel[:, :3, :3].sum(axis=0))
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    t = np.mean(gt_poses[:, :3, 3] - est_poses[:, :3, 3] @ R.T, axis=0)
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = R, t
    return A


def _render_metrics(out: Path, sequence, n_frames, kf_stamps, mapper, ate_pairs,
                    gt_index) -> dict:
    from mmdslam_ros.evaluation.image_metrics import psnr, ssim
    from mmdslam_ros.evaluation.report import image_strip

    A_inv = np.linalg.inv(map_to_world(ate_pairs[0], ate_pairs[1]))
    stamps = np.asarray(sequence.stamps, dtype=np.float64)[:n_frames]
    has_gt = set(gt_index.tolist())
    picks = [i for i in eval_frame_indices(stamps, kf_stamps) if i in has_gt]
    psnrs, ssims, pairs, labels = [], [], [], []
    for i in picks:
        frame = sequence[i]
        T_map = A_inv @ frame.gt_pose      # ground truth moved into the map's frame
        color, _, _ = mapper.render(frame.camera, T_map)
        color = np.asarray(color)
        mask = frame.depth > 0
        p = psnr(color, frame.color, mask=mask if mask.any() else None)
        s = ssim(color, frame.color)
        psnrs.append(p)
        ssims.append(s)
        if len(pairs) < 4 or i == picks[-1]:
            pairs.append((color, frame.color))
            labels.append(f'frame {i}: PSNR {p:.1f} dB')
    res = {'eval_frames': len(picks), 'eval_every': EVAL_EVERY,
           'eval_resolution': 'full (sequence camera)',
           'psnr_masked_by': 'valid ground-truth depth'}
    if psnrs:
        res.update({'psnr_db': float(np.mean(psnrs)), 'ssim': float(np.mean(ssims)),
                    'psnr_per_frame': [float(p) for p in psnrs]})
        if len(pairs) > 5:
            pairs, labels = pairs[:4] + pairs[-1:], labels[:4] + labels[-1:]
        image_strip(pairs, out / 'renders.png', labels)
    return res


# --- command line -----------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add `mmdslam run` options."""
    parser.add_argument('src', help='TUM / Replica / ScanNet folder, or a rosbag2 bag')
    parser.add_argument('--out', required=True, help='results folder')
    parser.add_argument('--no-ros', action='store_true',
                        help='plain Python on the cores (no DDS)')
    parser.add_argument('--frames', type=int, default=None, help='first N frames only')
    parser.add_argument('--no-mapper', action='store_true',
                        help='track only (plain Python path)')
    parser.add_argument('--tracker-params', help='tracker YAML (tracker: ros__parameters:)')
    parser.add_argument('--mapper-params', help='mapper YAML (mapper: ros__parameters:)')
    parser.add_argument('--rate', type=float, default=1.0, help='replay speed factor (ROS)')
    parser.add_argument('--no-progress', action='store_true', help='no progress bars')


def run(args: argparse.Namespace) -> int:
    """Run `mmdslam run`."""
    from mmdslam_ros.datasets.sources import open_source
    try:
        tracker_cfg, mapper_cfg = _load_configs(args.tracker_params, args.mapper_params)
        if args.no_ros:
            seq = open_source(args.src)
            res = run_slam(seq, tracker_cfg, mapper_cfg, args.out, max_frames=args.frames,
                           use_mapper=not args.no_mapper, progress=not args.no_progress)
        else:
            if args.no_mapper:
                print('mmdslam run: --no-mapper applies to --no-ros only', file=sys.stderr)
                return 2
            os.makedirs(args.out, exist_ok=True)
            bag = ensure_bag(args.src, Path(args.out), args.frames, not args.no_progress)
            seq = open_source(bag)
            res = run_ros(bag, tracker_cfg, mapper_cfg, args.out, sequence=seq,
                          rate=args.rate, progress=not args.no_progress)
    except (ValueError, FileNotFoundError, TimeoutError, RuntimeError) as exc:
        print(f'mmdslam run: {exc}', file=sys.stderr)
        return 1
    print(summary_text(res, args.out))
    return 0


def summary_text(res: dict, out_dir) -> str:
    """Return a short human-readable summary of a results dict."""
    def fmt(v, f):
        return format(v, f) if isinstance(v, (int, float)) else 'n/a'
    lines = [f'results in {out_dir}:',
             f'  frames {res.get("frames")} (tracked {res.get("frames_tracked")}), '
             f'keyframes {res.get("keyframes")}',
             f'  ATE RMSE {fmt(res.get("ate_rmse_m"), ".4f")} m' +
             (f'  ({res["ate_error"]})' if 'ate_error' in res else ''),
             f'  PSNR {fmt(res.get("psnr_db"), ".2f")} dB, SSIM {fmt(res.get("ssim"), ".3f")}'
             f' over {res.get("eval_frames", 0)} renders at ground-truth poses',
             f'  tracker {fmt(res.get("tracker_fps"), ".1f")} FPS, mapper '
             f'{fmt(res.get("mapper_its_per_s"), ".1f")} its/s, system '
             f'{fmt(res.get("system_fps"), ".2f")} FPS, wall {fmt(res.get("wall_s"), ".1f")} s']
    if 'tracking_wall_s' in res:
        lines += [f'  live (mapper process training beside tracking): '
                  f'{fmt(res.get("system_fps_live"), ".2f")} FPS over '
                  f'{fmt(res.get("tracking_wall_s"), ".1f")} s (first frame published -> last'
                  f' tracked); mapping tail {fmt(res.get("mapping_tail_s"), ".1f")} s to '
                  f'{res.get("mapper_budget_iterations")} iterations',
                  '  system FPS above = frames / (replay start -> map saved); tracker FPS = '
                  'frames / tracking compute; mapper its/s = iterations / training compute']
    return '\n'.join(lines)

