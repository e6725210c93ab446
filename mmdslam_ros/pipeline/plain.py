"""The plain-Python pipeline of `mmdslam run --no-ros` (DESIGN §1).

Feeds a sequence straight to the Tracker and Mapper cores, no DDS: the mapper trains
`iterations_per_keyframe` iterations after each keyframe, interleaved with tracking.
After the last frame the tracker's global bundle adjustment (`Tracker.optimize_global`)
moves every keyframe once more, the mapper takes the new poses, and
`outputs.write_outputs` evaluates the run.
"""
from __future__ import annotations

import logging
import time
import warnings

from mmdslam_ros.datasets.sequence import readable_frames, skipped_list
from mmdslam_ros.input_warnings import WarningCounters, stamp_not_after, track_result_warning
from mmdslam_ros.mapping.schedule import KeyframeTraining
from mmdslam_ros.nodes.node_configs import TrackerNodeConfig
from mmdslam_ros.pipeline.outputs import (
    EXIT_MAPPER,
    TrajectoryLog,
    prepare_output_dir,
    save_stopped_run,
    stop_status,
    write_outputs,
)
from mmdslam_ros.progress import Progress

_LOG = logging.getLogger('mmdslam_ros.run')


def with_next(items):
    """Yield (item, the next item or None): the tracker extracts the next frame's
    features while it fits this one (`Tracker.track`'s `next_frame`). A read that fails
    (a strict reader's DatasetError) is raised after the item before it has been yielded,
    as without the look-ahead."""
    it = iter(items)
    try:
        current = next(it)
    except StopIteration:
        return
    while True:
        try:
            upcoming = next(it)
        except StopIteration:
            yield current, None
            return
        except Exception:
            yield current, None
            raise
        yield current, upcoming
        current = upcoming


def run_slam(sequence, tracker_cfg, mapper_cfg, out_dir, max_frames: int | None = None,
             use_mapper: bool = True, progress: bool = True, device=None,
             final_ba: bool = True, refine_s: float = 0.0,
             settle_share: float = 0.0) -> dict:
    """Run tracker and mapper on `sequence` without ROS; write and return the results.

    Nothing is lost when the run does not end well (issue 25): trajectory.txt grows as
    frames are tracked; a frame that cannot be decoded is skipped (`readable_frames`)
    and listed; an error or an interrupt writes the trajectory so far, the map and
    results.json with the reason, then raises `RunStopped`; a mapper that fails stops
    mapping only, tracking goes on to the end (RunStopped with EXIT_MAPPER).

    Args:
        sequence: len, [i] -> RGBDFrame, .camera (any dataset reader).
        tracker_cfg: TrackerConfig.
        mapper_cfg: MapperConfig.
        out_dir: results folder (created; refused with OutputDirError before any work
            when it cannot be written).
        max_frames: use the first N frames only.
        use_mapper: False to track only (no map.ply, no render metrics).
        progress: show progress (a bar on a terminal, else a line every few seconds).
        device: torch device of the mapper (None: its config decides).
        final_ba: run the tracker's global BA after the last frame.
        refine_s: then train every keyframe alike for this many more seconds.
        settle_share: the last share of that refinement trains without edits to the map
            (`Mapper.settled`).

    Raises:
        OutputDirError: `out_dir` cannot be written (nothing was done).
        RunStopped: the run failed or was interrupted; what it had is on disk.
    """
    from mmdslam_ros.tracking.tracker import Tracker

    out = prepare_output_dir(out_dir)
    n = len(sequence) if max_frames is None else min(len(sequence), int(max_frames))
    tracker = Tracker(sequence.camera, tracker_cfg)
    mapper = _make_mapper(mapper_cfg, device) if use_mapper else None
    training = KeyframeTraining(mapper_cfg) if use_mapper else None
    timing = {'track_s': 0.0, 'train_s': 0.0, 'iterations': 0}
    kf_stamps: list[float] = []
    states: dict[str, int] = {}
    # The tracker node's counters and texts (input_warnings), so both paths warn alike.
    warn = WarningCounters(_LOG, TrackerNodeConfig().warn_period_s)
    log = TrajectoryLog(out / 'trajectory.txt')
    mapper_failure = None
    bar = Progress(n, 'tracking + mapping', 'frame', enabled=progress)
    t_start = time.perf_counter()

    def info() -> dict:
        return {'mode': 'plain-python', 'frames': n, 'wall_s': time.perf_counter() - t_start,
                'states': states, 'tracker_stats': dict(tracker.stats),
                **input_report(sequence, warn), **timing}
    i, last_stamp = -1, None
    try:
        for (i, frame), upcoming in with_next(readable_frames(sequence, range(n))):
            bar.update(i)
            if last_stamp is not None and not frame.stamp > last_stamp:
                warn.warn(*stamp_not_after(frame.stamp, last_stamp), stamp=frame.stamp)
                continue
            last_stamp = frame.stamp
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter('ignore')     # its problems come back in `result`
                result = tracker.track(frame, upcoming[1] if upcoming else None)
            timing['track_s'] += time.perf_counter() - t0
            states[result.state] = states.get(result.state, 0) + 1
            problem = track_result_warning(result)
            if problem is not None:
                warn.warn(*problem, stamp=frame.stamp)
            else:
                log.add(result.stamp, result.T_wc)
            for kf in tracker.pop_keyframes():
                kf_stamps.append(kf.stamp)
                if mapper is not None:
                    try:
                        mapper.add_keyframe(kf)
                        training.keyframe_added()
                        _train(mapper, training, timing)
                    except Exception as exc:  # noqa: BLE001 - a mapper failure is not the tracker's
                        mapper, mapper_failure = None, _mapper_failed(exc, kf.id)
            corrections = tracker.pop_pose_corrections()
            if corrections and mapper is not None:
                try:
                    mapper.update_poses(corrections)
                except Exception as exc:  # noqa: BLE001 - as above
                    mapper, mapper_failure = None, _mapper_failed(exc, None, 'a pose correction')
        i = n
        bar.update(n)
        bar.close()
        tracker.close()
        global_ba = final_global_ba(tracker) if final_ba else None
        if mapper is not None:
            final = tracker.keyframe_poses()
            if final:
                try:
                    mapper.update_poses({i: T for i, (_, T) in final.items()})
                    # The map moves with its keyframes; the training the correction
                    # re-owed to the moved keyframes (MapperConfig.refit_move_m) is spent here.
                    _train(mapper, training, timing)
                    if refine_s > 0:
                        _refine(mapper, refine_s, timing, settle_share)
                except Exception as exc:  # noqa: BLE001 - as above
                    mapper, mapper_failure = None, _mapper_failed(exc, None, 'the last frame')
        log.close()
        if mapper_failure is None:
            stamps, poses = tracker.trajectory()
            return write_outputs(out, sequence, n, stamps, poses, kf_stamps, mapper,
                                 {**info(), 'final_global_ba': global_ba})
    except BaseException as exc:
        bar.close()
        log.close()
        status, reason, code = stop_status(exc)
        where = f' after {i + 1} of {n} frames' if 0 <= i < n else ''
        raise save_stopped_run(out, status, reason + where, code, sequence, n,
                               tracker.trajectory(), kf_stamps, info(), mapper) from exc
    finally:
        tracker.close()
    raise save_stopped_run(out, 'failed', mapper_failure, EXIT_MAPPER, sequence, n,
                           tracker.trajectory(), kf_stamps,
                           {**info(), 'final_global_ba': global_ba})


def input_report(sequence, warn) -> dict:
    """Return what results.json says of the input: frames skipped, dropped and warned of."""
    skipped = skipped_list(sequence)
    return {'frames_skipped': len(skipped), 'skipped_frames': skipped,
            'tracker_warnings': warn.snapshot(), 'warning_events': warn.events_snapshot()}


def _mapper_failed(exc: Exception, kf_id, after: str = '') -> str:
    where = f' on keyframe {kf_id}' if kf_id is not None else f' after {after}'
    _LOG.error(f'the mapper failed{where}: {exc!r}; mapping stops, tracking goes on')
    return f'the mapper failed{where}: {type(exc).__name__}: {exc} (tracking went on)'


def final_global_ba(tracker, optimize=None) -> dict | None:
    """Run global BA once after the last frame; return its report (None without keyframes).

    Args:
        tracker: a `Tracker`, or a `TrackerNode` (both have `keyframe_poses()`).
        optimize: what runs it (default `tracker.optimize_global`; the node pipeline
            passes `TrackerNode.optimize`, which also publishes the moved keyframes).
    """
    if not tracker.keyframe_poses():
        return None
    report = (optimize or tracker.optimize_global)()
    return {k: v for k, v in report.items() if isinstance(v, (int, float, str, bool))}


def _make_mapper(mapper_cfg, device):
    from mmdslam_ros.mapping.mapper import Mapper
    return Mapper(mapper_cfg, device=device)


def _refine(mapper, seconds: float, timing: dict, settle_share: float = 0.0) -> None:
    # No keyframe comes any more: every one alike, for the whole time (the node's tail);
    # the last `settle_share` of it without edits to the map (`Mapper.settled`).
    mapper.refine_all_keyframes = True
    t0 = time.perf_counter()
    edit_s = seconds * (1.0 - settle_share)
    its = mapper.train_for(edit_s, idle=True) if edit_s > 0 else 0
    if settle_share > 0:
        mapper.settled = True
        its += mapper.train_for(seconds - edit_s, idle=True)
    timing['refine_iterations'] = its
    timing['refine_s'] = time.perf_counter() - t0


def _train(mapper, training, timing: dict) -> None:
    # Pay at once all the keyframes owe: the mapper node's rule, without its chunks.
    training.train(mapper)
    timing.update(train_s=training.train_s, iterations=training.iterations)
