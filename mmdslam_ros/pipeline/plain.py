"""The plain-Python pipeline of `mmdslam run --no-ros` (DESIGN §1).

Feeds a sequence straight to the Tracker and Mapper cores, no DDS: the mapper trains
`iterations_per_keyframe` iterations after each keyframe, interleaved with tracking.
After the last frame the tracker's global bundle adjustment (`Tracker.optimize_global`)
moves every keyframe once more, the mapper takes the new poses, and
`outputs.write_outputs` evaluates the run.
"""
from __future__ import annotations

import time
import warnings

from mmdslam_ros.mapping.schedule import KeyframeTraining
from mmdslam_ros.pipeline.outputs import write_outputs
from mmdslam_ros.progress import Progress


def run_slam(sequence, tracker_cfg, mapper_cfg, out_dir, max_frames: int | None = None,
             use_mapper: bool = True, progress: bool = True, device=None,
             final_ba: bool = True) -> dict:
    """Run tracker and mapper on `sequence` without ROS; write and return the results.

    Args:
        sequence: len, [i] -> RGBDFrame, .camera (any dataset reader).
        tracker_cfg: TrackerConfig.
        mapper_cfg: MapperConfig.
        out_dir: results folder.
        max_frames: use the first N frames only.
        use_mapper: False to track only (no map.ply, no render metrics).
        progress: show progress (a bar on a terminal, else a line every few seconds).
        device: torch device of the mapper (None: its config decides).
        final_ba: run the tracker's global BA after the last frame.
    """
    from mmdslam_ros.tracking.tracker import Tracker

    n = len(sequence) if max_frames is None else min(len(sequence), int(max_frames))
    tracker = Tracker(sequence.camera, tracker_cfg)
    mapper = _make_mapper(mapper_cfg, device) if use_mapper else None
    training = KeyframeTraining(mapper_cfg) if use_mapper else None
    timing = {'track_s': 0.0, 'train_s': 0.0, 'iterations': 0}
    kf_stamps: list[float] = []
    states: dict[str, int] = {}
    bar = Progress(n, 'tracking + mapping', 'frame', enabled=progress)
    t_start = time.perf_counter()
    for i in range(n):
        bar.update(i)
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
                training.keyframe_added()
                _train(mapper, training, timing)
        corrections = tracker.pop_pose_corrections()
        if corrections and mapper is not None:
            mapper.update_poses(corrections)
    bar.update(n)
    bar.close()
    tracker.close()
    global_ba = final_global_ba(tracker) if final_ba else None
    if mapper is not None:
        final = tracker.keyframe_poses()
        if final:
            mapper.update_poses({i: T for i, (_, T) in final.items()})
            # The map moves with its keyframes; the training the correction re-owed to
            # the moved keyframes (MapperConfig.refit_move_m) is spent here.
            _train(mapper, training, timing)
    wall = time.perf_counter() - t_start
    stamps, poses = tracker.trajectory()
    return write_outputs(out_dir, sequence, n, stamps, poses, kf_stamps, mapper,
                         {'mode': 'plain-python', 'frames': n, 'wall_s': wall,
                          'final_global_ba': global_ba,
                          'states': states, 'tracker_stats': dict(tracker.stats), **timing})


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


def _train(mapper, training, timing: dict) -> None:
    # Pay at once all the keyframes owe: the mapper node's rule, without its chunks.
    training.train(mapper)
    timing.update(train_s=training.train_s, iterations=training.iterations)
