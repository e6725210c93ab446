"""The node pipeline of `mmdslam run` and `mmdslam demo` (DESIGN §1, §4).

`run_ros` replays a bag through the tracker node on a MultiThreadedExecutor in this
process and the mapper node in its own process (`nodes.mapper_process`), all over
loopback DDS; the mapper trains continuously and is topped up to
`iterations_per_keyframe` x keyframes after the last frame, then saves its PLY, which is
loaded here for the renders of `outputs.write_outputs`. After the last frame the
tracker node runs global bundle adjustment once (`TrackerNode.optimize`, as `~/optimize`
does) and sends the moved keyframes before the mapper's top-up. `ensure_bag` converts a
dataset folder to a bag first.

Nothing is lost when a run does not end well (issue 25): trajectory.txt grows as frames
are tracked; the mapper saves map.ply every `autosave_s`; an error or an interrupt saves
the current map over ~/save_map, the trajectory so far and results.json with the reason
(`outputs.save_stopped_run`); a mapper process that dies is not the tracker's end:
tracking goes on to the last frame and the run ends with EXIT_MAPPER. `choose_domain`
gives each run a DDS domain of its own, so two runs on one machine never meet.
"""
from __future__ import annotations

import os
import random
import socket
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import NamedTuple

from mmdslam_ros.mapping.schedule import KeyframeTraining
from mmdslam_ros.pipeline.in_process import InProcessSlam
from mmdslam_ros.pipeline.outputs import (
    EXIT_MAPPER,
    TrajectoryLog,
    prepare_output_dir,
    save_stopped_run,
    stop_status,
    write_outputs,
)
from mmdslam_ros.pipeline.plain import final_global_ba, input_report
from mmdslam_ros.progress import Progress, is_terminal


def ensure_bag(src: str | Path, work_dir: Path, max_frames: int | None = None,
               progress: bool = True, strict: bool = False, sequence=None) -> Path:
    """Return a bag of `src`, converting it to MCAP under `work_dir` where needed.

    A bag is used as it is unless `max_frames` asks for its first frames only. The
    conversion's progress bar is drawn on a terminal only.

    Args:
        sequence: `src` already opened (its `skipped` then lists the frames the
            conversion left out, for results.json).
    """
    from mmdslam_ros.datasets.bag import write_bag
    from mmdslam_ros.datasets.sources import detect_kind, open_source
    if detect_kind(src) == 'bag' and max_frames is None:
        return Path(src)
    bag = Path(work_dir) / 'input_bag'
    write_bag(sequence if sequence is not None else open_source(src, strict=strict), bag,
              storage='mcap', max_frames=max_frames,
              progress=progress and is_terminal(sys.stderr), overwrite=True)
    return bag


class Domain(NamedTuple):
    """The DDS domain a run uses, how it was chosen, and the lock that holds it."""

    id: int
    how: str
    lock: object = None


def choose_domain(requested: int | None = None) -> Domain:
    """Pick the DDS domain of a ROS-path run and set ROS_DOMAIN_ID to it.

    `requested` (--domain-id) wins, then a ROS_DOMAIN_ID the user exported; else a domain
    that no process of this machine uses: its lock file (tempdir/mmdslam_dds_domain_N.lock,
    held while this process lives) is free and its first participant's discovery port
    (7410 + 250 N, the RTPS well-known port) is not bound. Two runs at once then never
    see each other's frames, keyframes or services (issue 25).

    Raises:
        ValueError: `requested` or ROS_DOMAIN_ID is not a valid domain id (0-232).
    """
    if requested is not None:
        domain = Domain(_valid_domain(requested, '--domain-id'), 'from --domain-id')
    elif os.environ.get('ROS_DOMAIN_ID', '').strip():
        domain = Domain(_valid_domain(os.environ['ROS_DOMAIN_ID'], 'ROS_DOMAIN_ID'),
                        'from ROS_DOMAIN_ID')
    else:
        domain = _free_domain()
    if domain.lock is None and _port_bound(domain.id):
        warnings.warn(f'DDS domain {domain.id} ({domain.how}) already has participants on this '
                      'machine; another run there would cross this one\'s topics', stacklevel=2)
    os.environ['ROS_DOMAIN_ID'] = str(domain.id)
    return domain


def _valid_domain(value, what: str) -> int:
    try:
        domain = int(value)
    except (TypeError, ValueError):
        raise ValueError(f'{what} {value!r} is not a DDS domain id (0-232)') from None
    if not 0 <= domain <= 232:
        raise ValueError(f'{what} {domain} is not a DDS domain id (0-232)')
    return domain


def _free_domain() -> Domain:
    import fcntl
    candidates = list(range(1, 102))        # 0 is everyone's default; > 101 clash on Linux
    random.shuffle(candidates)
    for domain in candidates:
        lock = open(Path(tempfile.gettempdir()) / f'mmdslam_dds_domain_{domain}.lock', 'a')
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            lock.close()
            continue
        if _port_bound(domain):
            lock.close()
            continue
        return Domain(domain, 'a free one; --domain-id or ROS_DOMAIN_ID choose it', lock)
    raise ValueError('no free DDS domain on this machine (1-101 all in use); pass --domain-id')


def _port_bound(domain: int) -> bool:
    """Return whether participant 0's unicast discovery port of `domain` is taken."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind(('0.0.0.0', 7410 + 250 * domain))
        return False
    except OSError:
        return True
    finally:
        probe.close()


def _tracker_node_values(out_dir: Path) -> dict:
    # Reliable inputs with room for every frame: the evaluation sees the whole sequence.
    return {'sensor_qos': False, 'max_pending_frames': 100000, 'queue_size': 100,
            'output_dir': str(out_dir)}


# The live tracker comes first: training takes the CPU it leaves (and all of it once the
# last frame is tracked), as ORB-SLAM's tracking thread outranks its mapping.
MAPPER_TRAINING_NICE = 10


def _torch_threads() -> int:
    # The tracker (and its BA thread) keeps the other half of the cores.
    return max(1, (os.cpu_count() or 2) // 2)


def run_ros(bag_path: str | Path, tracker_cfg, mapper_cfg, out_dir,
            sequence=None, rate: float = 1.0, timeout_s: float = 1800.0,
            progress: bool = True, final_ba: bool = True, timings: dict | None = None,
            autosave_s: float = 120.0, input_sequence=None,
            domain_id: int | None = None, refine_s: float = 0.0,
            settle_share: float = 0.0) -> dict:
    """Replay a bag through the tracker here and the mapper node in a child process.

    The mapper trains continuously while keyframes arrive (`train_when_idle`); after the
    last frame it tops up until its total reaches `iterations_per_keyframe` x keyframes,
    then saves map.ply over `~/save_map`, which this process loads to render the
    evaluation views. The child is always stopped (SIGINT, then kill) on the way out.

    Timings in the results: `tracking_wall_s` (first frame published -> last frame
    tracked) and `system_fps_live` = frames / tracking_wall_s, `mapping_tail_s` (last
    frame tracked -> mapper budget reached), `system_fps` = frames / `wall_s` (replay
    start -> map saved). `timings_s` splits the whole command: the given `timings` (the
    bag conversion), mapper_start, live, final_global_ba, mapping_tail, save_map and
    evaluation (`write_outputs`).

    Args:
        autosave_s: the mapper saves map.ply this often while frames are tracked (0: no),
            the map a run keeps when the mapper process dies.
        input_sequence: the dataset the bag was converted from (its skipped frames go
            into results.json); None: `sequence`.
        refine_s: after the owed training, let the mapper train every keyframe alike for
            this many more seconds (0: save at the budget).
        settle_share: the last share of that refinement settles the map (the mapper
            node's `settle`: no density control or conversion).
        domain_id: the DDS domain (`choose_domain`), recorded in results.json.

    Raises:
        OutputDirError: `out_dir` cannot be written (nothing was done).
        RunStopped: the run failed, was interrupted, or its mapper died; what it had
            is on disk.
    """
    from mmdslam_ros.datasets.sources import open_source
    from mmdslam_ros.mapping.mapper import Mapper
    from mmdslam_ros.nodes.mapper_process import MapperDied, MapperProcess

    out_dir = prepare_output_dir(out_dir)
    if sequence is None:
        sequence = open_source(bag_path)
    n_frames = len(sequence)
    # What the mapper node trains by: the keyframes' debt in iterations (none to wait for
    # on a wall-clock budget, which the node's `budget_left` tells).
    training = KeyframeTraining(mapper_cfg)
    end = time.monotonic() + timeout_s
    log = TrajectoryLog(out_dir / 'trajectory.txt')
    died = None                 # MapperDied: the mapper process exited on its own
    global_ba = None
    # One executor thread: no callback here blocks (the tracker's core and the mapper run
    # in processes of their own, global BA is called from this thread), and rclpy's
    # multi-threaded executor costs more Python per message, under the GIL the node's
    # worker and the replay share.
    with InProcessSlam(tracker_cfg, mapper_cfg, _tracker_node_values(out_dir),
                       with_mapper=False, threads=1) as slam:
        tn = slam.tracker_node
        mp = MapperProcess(slam.create_node('pipeline_mapper_client'), mapper_cfg,
                           {'output_dir': str(out_dir), 'train_when_idle': True,
                            'save_on_shutdown': False, 'render_rate_hz': 0.0,
                            'stats_period_s': 0.2, 'torch_threads': _torch_threads(),
                            'training_nice': MAPPER_TRAINING_NICE},
                           out_dir)
        base = {'mode': 'ros-nodes-mapper-process', 'frames': n_frames,
                'ros_domain_id': domain_id}

        def so_far() -> dict:
            return {**base, 'tracker_counts': dict(tn.counts),
                    **input_report(input_sequence or sequence, tn.warnings)}
        replayer = None
        try:
            t_boot = time.perf_counter()
            mp.start()
            mp.wait_ready(min(180.0, timeout_s))     # importing torch takes a while
            t_start = time.perf_counter()
            replayer = slam.replay(bag_path, rate)
            t_last, died = _wait_tracked(tn, mp, replayer, n_frames, end, progress, log,
                                         autosave_s)
            if not tn.close_tracker():
                raise RuntimeError('the tracker node received no frame (check the bag topics)')
            try:
                if died is not None:
                    raise died
                # Nothing tracks any more: the mapper's tail may use every core, and no new
                # keyframe comes, so it trains every keyframe alike (the early ones are owed
                # most).
                if not mp.set_parameters({'torch_threads': os.cpu_count() or 1,
                                          'refine_all_keyframes': True}):
                    warnings.warn('the mapper did not take torch_threads / '
                                  'refine_all_keyframes for its tail', stacklevel=2)
                t_gba = time.perf_counter()
                global_ba = final_global_ba(tn, tn.optimize) if final_ba else None
                t_gba = time.perf_counter() - t_gba
                tn.publish_keyframe_path()     # the last local BA can end after the last frame
                n_kf = tn.counts['keyframes_sent']
                n_paths = tn.counts['kf_paths_sent']
                if not mp.wait_stats(lambda s: _bundles_settled(s) >= n_kf,
                                     max(1.0, min(end - time.monotonic(), 30.0))):
                    warnings.warn(f'mapper added {mp.count("keyframes_added")} of {n_kf} '
                                  'keyframe bundles', stacklevel=2)
                _wait_budget(mp, training.iterations_for(n_kf), n_paths, end, progress,
                             resend=tn.publish_keyframe_path)
                _wait_refine(mp, refine_s, progress, settle_share)
                t_budget = time.perf_counter()
                ply_path = _save_map(mp)
                t_done = time.perf_counter()
                mstats = mp.next_stats() or {}
            except MapperDied as exc:
                # Not the tracker's end: its trajectory gets the final BA all the same.
                died = died or exc
                if final_ba and global_ba is None:
                    global_ba = final_global_ba(tn, tn.optimize)
        except BaseException as exc:
            log.close()
            if replayer is not None:
                replayer.done = True          # no more frames while what exists is saved
            status, reason, code = stop_status(exc)
            if isinstance(exc, MapperDied):
                reason = f'the mapper process {exc.how} before tracking began (see mapper.log)'
            else:
                reason += f' after {tn.counts["frames_tracked"]} of {n_frames} frames tracked'
            ply = _save_map_if_alive(mp)
            raise save_stopped_run(out_dir, status, reason, code, sequence, n_frames,
                                   tn.trajectory(), _kf_stamps(tn), so_far(),
                                   map_ply=ply) from exc
        finally:
            code = mp.stop()
        log.close()
        if code not in (0, None) and died is None:
            warnings.warn(f'the mapper process exited with code {code}', stacklevel=2)
        stamps, poses = tn.trajectory()
        kf_stamps = _kf_stamps(tn)
        state = tn.state()
        tracker_stats = state['tracker']
        partial = {**so_far(), 'final_global_ba': global_ba, 'mapper_exit_code': code,
                   'tracker_warnings': state['warnings'], 'sync': state['sync'],
                   'track_s': tn.track_time_s, 'tracker_stats': tracker_stats}
    if died is not None:
        raise save_stopped_run(out_dir, 'failed', f'the mapper process {died.how} '
                               f'{_when(died, len(stamps))} (see mapper.log)', EXIT_MAPPER,
                               sequence, n_frames, (stamps, poses), kf_stamps,
                               {**partial, 'mapper_exit_code': died.code})
    mcounts = mstats.get('counts', {})
    iterations = int(mcounts.get('iterations', 0))
    tracking_wall = t_last - t_start
    info = {**partial, 'wall_s': t_done - t_start,
            'tracking_wall_s': tracking_wall,
            'system_fps_live': n_frames / tracking_wall if tracking_wall > 0 else None,
            'mapping_tail_s': max(0.0, t_budget - t_last), 'refine_s': refine_s,
            'mapper_budget_iterations': training.iterations_for(n_kf),
            'mapper_pid': mstats.get('pid'),
            'mapper_training_priority': mstats.get('training_priority'),
            'keyframes_sent': n_kf, 'bundles_received': mcounts.get('bundles_received', 0),
            'mapper_warnings': mstats.get('warnings'),
            'bundle_counters': mstats.get('bundles'),
            'train_s': mstats.get('train_s'), 'iterations': iterations,
            'timings_s': {'mapper_start': t_start - t_boot, 'live': tracking_wall,
                          'final_global_ba': t_gba, 'mapping_tail': max(0.0, t_budget - t_last),
                          'save_map': t_done - t_budget}}
    info['timings_s'] = {**(timings or {}), **info['timings_s']}
    import torch
    threads = torch.get_num_threads()
    torch.set_num_threads(os.cpu_count() or 1)   # the mapper process is gone: every core
    try:
        mapper = Mapper.from_ply(ply_path, mapper_cfg)
        return write_outputs(out_dir, sequence, n_frames, stamps, poses, kf_stamps, mapper,
                             info, map_ply=ply_path, mapper_stats=mstats.get('mapper'))
    except Exception as exc:
        # The evaluation failed: the trajectory and the map the mapper saved still stand.
        status, reason, code = stop_status(exc)
        raise save_stopped_run(out_dir, status, f'evaluation failed: {reason}', code,
                               sequence, n_frames, (stamps, poses), kf_stamps, info,
                               map_ply=ply_path) from exc
    finally:
        torch.set_num_threads(threads)


def _kf_stamps(tracker_node) -> list[float]:
    return [t for t, _ in tracker_node.keyframe_poses().values()]


def _when(died, tracked: int) -> str:
    """Say when the mapper died: after how many tracked frames, or after the last."""
    at = getattr(died, 'frames_tracked', tracked)     # set when it died while tracking
    if at >= tracked:
        return 'after the last frame was tracked, in the mapping tail'
    return f'after {at} of {tracked} frames were tracked; tracking went on to the last frame'


def _save_map(mp, timeout_s: float = 90.0) -> Path:
    """Call ~/save_map, once more if the first call got no answer in `timeout_s`.

    Saving is idempotent. Two runs at once on two cores once left the first call
    unanswered for 60 s, and the next call, made while the failed run was saving, came
    back at once.
    """
    try:
        return mp.save_map(timeout_s=timeout_s)
    except RuntimeError as exc:
        if 'gave no answer' not in str(exc):
            raise
        warnings.warn(f'{exc}; asking again', stacklevel=2)
        return mp.save_map(timeout_s=timeout_s)


def _save_map_if_alive(mp) -> Path | None:
    """Save the map over ~/save_map if the mapper process still runs; None otherwise."""
    if not mp.alive():
        return None
    try:
        return mp.save_map(timeout_s=30.0)
    except (RuntimeError, KeyboardInterrupt) as exc:    # a second Ctrl-C gives up the map
        warnings.warn(f'the map could not be saved: {exc}', stacklevel=2)
        return None


def _wait_tracked(tracker_node, mp, replayer, n_frames: int, end: float,
                  progress: bool, log: TrajectoryLog | None = None,
                  autosave_s: float = 0.0):
    """Wait until the bag is replayed and tracked.

    Meanwhile the trajectory grows in `log` (once a second) and the mapper saves its map
    every `autosave_s`. A mapper process that dies is reported and tracking goes on.

    Returns:
        (when the last frame was tracked, MapperDied or None).

    Raises:
        TimeoutError: tracking did not finish by `end` (monotonic).
    """
    from mmdslam_ros.nodes.mapper_process import MapperDied
    bar = Progress(n_frames, 'replay -> tracker (+ mapper process)', 'frame', progress)
    last_n, t_last = 0, time.perf_counter()
    idle_since = None
    died = None
    t_log = t_save = time.monotonic()
    try:
        while True:
            n = tracker_node.counts['frames_tracked']
            if n != last_n:
                last_n, t_last = n, time.perf_counter()
            bar.update(n, kf=tracker_node.counts['keyframes_sent'],
                       mapped=mp.count('keyframes_added'), its=mp.count('iterations'))
            if getattr(replayer, 'done', False) and tracker_node.wait_idle(0.0):
                # Idle for a second after the last publish: nothing is left in flight.
                idle_since = idle_since or time.monotonic()
                if time.monotonic() - idle_since > 1.0:
                    if log is not None:
                        log.extend(*tracker_node.trajectory())
                    return t_last, died
            else:
                idle_since = None
            if time.monotonic() > end:
                raise TimeoutError(f'replay/tracking did not finish in time ({n} of '
                                   f'{n_frames} frames tracked)')
            now = time.monotonic()
            if log is not None and now - t_log > 1.0:
                log.extend(*tracker_node.trajectory())
                t_log = now
            if died is None:
                try:
                    mp.check_alive()
                    if autosave_s > 0 and now - t_save > autosave_s:
                        t_save = now
                        mp.save_map()
                except MapperDied as exc:
                    died = exc
                    exc.frames_tracked = n
                    print(f'mmdslam run: the mapper process {exc.how} (see mapper.log); '
                          'tracking goes on',
                          file=sys.stderr)
                except RuntimeError as exc:
                    warnings.warn(f'autosave of the map failed: {exc}', stacklevel=2)
            time.sleep(0.05)
    finally:
        bar.close()


def _bundles_settled(stats: dict) -> int:
    """Count the keyframe bundles the mapper is done with: added, or dropped as broken."""
    dropped = stats.get('bundles') or {}
    return (stats['counts'].get('keyframes_added', 0) + dropped.get('timed_out', 0)
            + dropped.get('malformed', 0))


def _wait_refine(mp, refine_s: float, progress: bool, settle_share: float = 0.0) -> None:
    """Let the mapper train `refine_s` more seconds (it trains when idle, every keyframe
    alike after the last frame), the last `settle_share` of them settled (its `settle`
    parameter); a mapper that dies meanwhile raises MapperDied."""
    if refine_s <= 0:
        return
    bar = Progress(int(round(refine_s)), 'mapper training (refinement)', 's', progress)
    t0 = time.monotonic()

    def train_until(t_s):
        while (left := t_s - (time.monotonic() - t0)) > 0:
            mp.wait_stats(lambda s: False, min(0.5, left))
            bar.update(min(int(refine_s), int(time.monotonic() - t0)))
    try:
        train_until(refine_s * (1.0 - settle_share))
        if settle_share > 0 and not mp.set_parameters({'settle': True}):
            warnings.warn('the mapper did not take settle for the end of its refinement',
                          stacklevel=2)
        train_until(refine_s)
    finally:
        bar.close()


def _wait_budget(mp, budget: int, n_paths: int, end: float, progress: bool,
                 resend=None, resend_after_s: float = 3.0, stall_s: float = 60.0) -> int:
    """Wait until the mapper has `budget` iterations and has taken `n_paths` paths.

    A reliable keep-last topic can still lose a sample when the reader falls behind (the
    mapper's callbacks wait on a busy training step), and only the latest path matters:
    when all else is done and a path is still missing after `resend_after_s`, the latest
    path is sent again (`resend()`). Return the number of re-sends. A mapper whose
    iterations stop for `stall_s` while it still owes training (every step failing, say)
    raises TimeoutError at once, naming its warnings, instead of at `end`.
    """
    want = {'paths': n_paths, 'since': None, 'resent': 0}

    def done(s):
        c = s['counts']
        rest = (c.get('iterations', 0) >= budget and not s.get('path_pending', False)
                and s.get('budget_left', 0) <= 0)
        got = c.get('paths_received', 0)
        if got >= want['paths']:
            return rest
        if rest and resend is not None:
            now = time.monotonic()
            want['since'] = want['since'] or now
            if now - want['since'] > resend_after_s:
                resend()
                want.update(paths=got + 1, since=None, resent=want['resent'] + 1)
        return False
    # A time budget (keyframe_budget_s) has no iteration total: the bar counts the top-up's
    # iterations and shows the training seconds still owed.
    bar = Progress(budget or None, 'mapper training (top-up)', 'it', progress)
    its0 = mp.count('iterations')
    seen = (its0, time.monotonic())

    def show(its):
        if budget:
            bar.update(min(budget, its))
        else:
            owed = (mp.stats() or {}).get('budget_left', 0.0)
            bar.update(max(0, its - its0), owed_s=f'{max(0.0, float(owed)):.1f}')
    try:
        while not mp.wait_stats(done, 0.5):
            now, its = time.monotonic(), mp.count('iterations')
            if now > end:
                raise TimeoutError(f'the mapper did not reach {budget} iterations in time '
                                   f'({its} done)')
            if its != seen[0]:
                seen = (its, now)
            elif now - seen[1] > stall_s:
                warned = (mp.stats() or {}).get('warnings') or {}
                raise TimeoutError(f'the mapper stopped training at {its} of {budget} '
                                   f'iterations: none for {stall_s:g} s (its warnings: '
                                   f'{warned or "none"}; see mapper.log)')
            show(its)
    finally:
        show(mp.count('iterations'))
        bar.close()
    if want['resent']:
        warnings.warn(f'the mapper had not taken every keyframe path; the latest was sent '
                      f'again {want["resent"]} time(s)', stacklevel=2)
    return want['resent']
