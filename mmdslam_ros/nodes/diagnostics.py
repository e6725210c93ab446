"""What the nodes report on /diagnostics, and at which level (DESIGN §4).

Pure functions, no rclpy: each node hands its counters to `tracker_status` /
`mapper_status` once per `diagnostics_period_s` and publishes the returned status with
`messages.diagnostic_array`. Levels follow what the counters did since the previous
report, so a problem that stopped shows OK again one period later:

- ERROR: tracking lost, an exception in the tracker or mapper worker, images arriving
  for a whole period without any camera_info;
- WARN: no input yet, or any bad-input / drop counter rose in the period (each named
  in the message with its increase);
- OK: tracking (with its FPS) or mapping (iterations/s and Gaussian count).
"""
from __future__ import annotations

import os
import resource
import sys

# Counters whose rise makes the status an ERROR rather than a WARN.
TRACKER_ERRORS = ('tracker_error',)
MAPPER_ERRORS = ('mapper_error',)


def memory_mb() -> float:
    """Return this process's resident memory in MB (the peak where /proc is missing)."""
    try:
        with open('/proc/self/statm') as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf('SC_PAGE_SIZE') / 1e6
    except (OSError, ValueError, IndexError, AttributeError):
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return peak / 1e6 if sys.platform == 'darwin' else peak / 1e3


def rises(before: dict, now: dict) -> dict:
    """Return {name: increase} of the counters of `now` that rose since `before`."""
    return {k: int(v) - int(before.get(k, 0)) for k, v in now.items()
            if isinstance(v, (int, float)) and v > before.get(k, 0)}


def _describe(rose: dict) -> str:
    return ', '.join(f'{k} +{v}' for k, v in sorted(rose.items()))


def tracker_status(state: dict, previous: dict | None, elapsed_s: float, node_name: str,
                   topics: tuple[str, str, str], latency_ms: float | None = None,
                   memory: float | None = None) -> dict:
    """Return the tracker's status dict for `messages.diagnostic_array`.

    Args:
        state: `TrackerNode.state()` now (state, message, counts, warnings, sync, tracker).
        previous: the state at the previous report (None at the first).
        elapsed_s: seconds (node clock) since the previous report.
        node_name: the node's fully qualified name (the status name).
        topics: colour, depth and camera_info topic names (for the messages).
        latency_ms: mean time from a frame's arrival to its pose being published.
        memory: resident memory (MB).
    """
    previous = previous or {}
    counts, warn = state.get('counts', {}), state.get('warnings', {})
    new_warn = rises(previous.get('warnings', {}), warn)
    new_counts = rises(previous.get('counts', {}), counts)
    frames = new_counts.get('frames_tracked', 0)
    fps = frames / elapsed_s if elapsed_s > 0 else 0.0
    sync = state.get('sync', {})
    values = {'state': state.get('state', 'waiting'), 'fps': float(fps),
              'latency_ms': float(latency_ms) if latency_ms is not None else 'n/a',
              'memory_mb': float(memory if memory is not None else memory_mb()),
              'frames_in': counts.get('frames_in', 0),
              'frames_tracked': counts.get('frames_tracked', 0),
              'keyframes_sent': counts.get('keyframes_sent', 0),
              'sync_matched': sync.get('matched', 0),
              'sync_dropped_color': sync.get('dropped_color', 0),
              'sync_dropped_depth': sync.get('dropped_depth', 0)}
    values.update({f'count_{k}': v for k, v in sorted(counts.items())})
    values.update({f'warning_{k}': v for k, v in sorted(warn.items())})
    values.update({f'tracker_{k}': v for k, v in sorted(state.get('tracker', {}).items())})
    tstate = state.get('state', 'waiting')
    errors = {k: v for k, v in new_warn.items() if k in TRACKER_ERRORS}
    if tstate == 'lost':
        level, message = 'ERROR', f'tracking lost: {state.get("message") or "no pose"}'
    elif errors:
        level, message = 'ERROR', f'tracker failed on frames: {_describe(errors)}'
    elif counts.get('frames_in', 0) == 0 and (counts.get('color_in', 0)
                                             or counts.get('depth_in', 0)):
        # camera_info often follows the first images by a moment: an error only once
        # images have come for a whole period without it.
        before = previous.get('counts', {})
        level = 'ERROR' if before.get('color_in', 0) or before.get('depth_in', 0) else 'WARN'
        message = f'images arrive but no camera_info on {topics[2]}'
    elif counts.get('frames_in', 0) == 0:
        level, message = 'WARN', f'waiting for frames on {topics[0]} and {topics[1]}'
    elif new_warn:
        level = 'WARN'
        message = f'{tstate} at {fps:.1f} FPS; in the last {elapsed_s:.1f} s: ' \
                  f'{_describe(new_warn)}'
    else:
        level, message = 'OK', f'{tstate} at {fps:.1f} FPS'
    return {'name': f'{node_name.lstrip("/")}: tracking', 'hardware_id': node_name,
            'level': level, 'message': message, 'values': values}


def mapper_status(stats: dict, previous: dict | None, elapsed_s: float, node_name: str,
                  memory: float | None = None) -> dict:
    """Return the mapper's status dict for `messages.diagnostic_array`.

    Args:
        stats: `MapperNode.stats()` now (counts, warnings, bundles, mapper, ...).
        previous: the stats at the previous report (None at the first).
        elapsed_s: seconds (node clock) since the previous report.
        node_name: the node's fully qualified name.
        memory: resident memory (MB).
    """
    previous = previous or {}
    counts, warn = stats.get('counts', {}), stats.get('warnings', {})
    new_warn = rises(previous.get('warnings', {}), warn)
    new_counts = rises(previous.get('counts', {}), counts)
    its = new_counts.get('iterations', 0) / elapsed_s if elapsed_s > 0 else 0.0
    core = stats.get('mapper', {})
    bundles = stats.get('bundles', {})
    n_gauss = core.get('n_gaussians', 0)
    values = {'iterations_per_s': float(its), 'gaussians': n_gauss,
              'keyframes': counts.get('keyframes_added', 0),
              'iterations': counts.get('iterations', 0),
              'budget_left': stats.get('budget_left', 0),
              'memory_mb': float(memory if memory is not None else memory_mb())}
    values.update({f'bundles_{k}': v for k, v in sorted(bundles.items())})
    values.update({f'count_{k}': v for k, v in sorted(counts.items())})
    values.update({f'warning_{k}': v for k, v in sorted(warn.items())})
    values.update({f'mapper_{k}': v for k, v in sorted(core.items()) if k != 'error'})
    errors = {k: v for k, v in new_warn.items() if k in MAPPER_ERRORS}
    if errors or 'error' in core:
        level = 'ERROR'
        message = (f'mapping steps failed: {_describe(errors)}' if errors
                   else f'mapper statistics failed: {core["error"]}')
    elif new_warn:
        level = 'WARN'
        message = f'{n_gauss} Gaussians, {its:.1f} it/s; in the last {elapsed_s:.1f} s: ' \
                  f'{_describe(new_warn)}'
    elif not counts.get('keyframes_added', 0):
        level, message = 'OK', 'waiting for keyframe bundles'
    else:
        level, message = 'OK', f'{n_gauss} Gaussians, {its:.1f} it/s'
    return {'name': f'{node_name.lstrip("/")}: mapping', 'hardware_id': node_name,
            'level': level, 'message': message, 'values': values}
