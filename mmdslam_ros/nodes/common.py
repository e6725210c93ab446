"""Helpers every node shares (DESIGN §4): QoS profiles, throttled warnings, entry points.

Kept apart from the nodes so the mapper process never loads the tracking core, and the
tracker never loads the mapping core.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
from pathlib import Path

import rclpy
from rclpy.qos import (
    QoSDurabilityPolicy,
    QoSHistoryPolicy,
    QoSProfile,
    QoSReliabilityPolicy,
    qos_profile_sensor_data,
)


def lower_priority(increment: int) -> dict:
    """Add `increment` to the calling thread's niceness; return what now applies.

    On Linux niceness is per thread: this thread and the threads it starts afterwards
    (torch's OpenMP pool) run at the lower priority, the node's callbacks do not. With the
    kernel's autogroup scheduling each session shares the CPU as one group, whatever the
    niceness inside it, so a process that leads its own session (the mapper `mmdslam run`
    starts) also lowers its group's priority (/proc/self/autogroup). Without that, a
    mapper process niced 10 still took a whole core of two beside the live tracker.

    Returns:
        {'thread_nice': this thread's niceness, 'autogroup_nice': its group's (None
        where the kernel has no autogroups or the process does not lead its session)}.
    """
    applied = {'thread_nice': None, 'autogroup_nice': None}
    if not hasattr(os, 'nice'):
        return applied
    if increment > 0:
        with contextlib.suppress(OSError):
            os.nice(int(increment))
    applied['thread_nice'] = os.nice(0)
    if increment > 0 and os.getsid(0) == os.getpid():
        with contextlib.suppress(OSError):
            with open('/proc/self/autogroup', 'w') as f:
                f.write(str(min(19, int(increment))))
    with contextlib.suppress(OSError, ValueError, IndexError):
        text = Path('/proc/self/autogroup').read_text()     # '/autogroup-12 nice 10'
        applied['autogroup_nice'] = int(text.split()[-1])
    return applied


def reliable_qos(depth: int) -> QoSProfile:
    """Return a reliable, volatile, keep-last QoS of `depth`."""
    return QoSProfile(history=QoSHistoryPolicy.KEEP_LAST, depth=int(depth),
                      reliability=QoSReliabilityPolicy.RELIABLE,
                      durability=QoSDurabilityPolicy.VOLATILE)


def bundle_qos(depth: int) -> QoSProfile:
    """Return the keyframe bundle QoS: reliable, transient-local, keep-last `depth`.

    Transient-local: a mapper that starts (or matches) after the tracker still gets the
    last `depth` keyframes, so none is lost to discovery or a restart.
    """
    return QoSProfile(history=QoSHistoryPolicy.KEEP_LAST, depth=int(depth),
                      reliability=QoSReliabilityPolicy.RELIABLE,
                      durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)


def sensor_qos(depth: int) -> QoSProfile:
    """Return qos_profile_sensor_data (best effort) with a history of `depth`."""
    return QoSProfile(history=QoSHistoryPolicy.KEEP_LAST, depth=int(depth),
                      reliability=qos_profile_sensor_data.reliability,
                      durability=qos_profile_sensor_data.durability)


def add_node_arguments(parser: argparse.ArgumentParser, node_name: str) -> None:
    """Add a node command's options: a parameter file and pass-through ROS arguments."""
    parser.add_argument('--params-file',
                        help=f'ROS 2 parameter YAML ({node_name}: ros__parameters:)')
    parser.add_argument('--ros-args', dest='ros_args', nargs=argparse.REMAINDER, default=[],
                        help='the rest goes to ROS, e.g. --ros-args -r __ns:=/robot -p k:=v')


def ros_argv(args: argparse.Namespace) -> list[str]:
    """Return the rclpy argv of `--params-file` plus pass-through ROS arguments."""
    extra = ['--ros-args', *(a for a in (args.ros_args or []) if a != '--ros-args')]
    if args.params_file:
        if not Path(args.params_file).is_file():
            raise SystemExit(f'--params-file {args.params_file}: no such file')
        extra += ['--params-file', args.params_file]
    return ['mmdslam', *extra]


def publish_unless_shutting_down(node, publisher, msg) -> bool:
    """Publish `msg`; return False, quietly, when Ctrl-C invalidated the context meanwhile.

    A timer or worker that publishes while the context shuts down would otherwise leave
    'Failed to publish: publisher's context is invalid' in the log. An error while the
    context is still valid is raised as usual.
    """
    try:
        publisher.publish(msg)
        return True
    except Exception:  # noqa: BLE001 - re-raised unless the context is gone
        if node.context.ok():
            raise
        return False


def shutdown_executor(executor, timeout_s: float) -> bool:
    """Stop an rclpy executor and wait up to `timeout_s` for the callbacks it is running.

    rclpy 7.1's `Executor.shutdown(timeout_sec)` returns without waiting: it tests the
    shutdown flag it has just set. The executor's own work tracker tells when the running
    callbacks are done (private in rclpy, so looked up defensively), and a
    MultiThreadedExecutor's thread pool is shut down after them.

    Returns:
        True when no callback was still running at the end.
    """
    executor.shutdown(timeout_sec=0.0)
    tracker = getattr(executor, '_work_tracker', None)
    done = bool(tracker.wait(timeout_s)) if hasattr(tracker, 'wait') else True
    pool = getattr(executor, '_executor', None)
    if done and hasattr(pool, 'shutdown'):
        pool.shutdown(wait=True)
    return done


def spin_node(node_cls, argv: list[str] | None) -> int:
    """Run one node the Jazzy way until Ctrl-C or an external shutdown."""
    from rclpy.exceptions import ParameterException
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
    rclpy.init(args=argv)
    node = executor = None
    try:
        try:
            node = node_cls()
        except (ValueError, ParameterException) as exc:
            print(f'{node_cls.__name__}: bad parameter: {exc}', file=sys.stderr)
            return 2
        executor = MultiThreadedExecutor(num_threads=2)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if executor is not None:
            # Let callbacks still running finish before the node goes: a callback that
            # publishes into a destroyed node can crash the process.
            if not shutdown_executor(executor, 60.0):
                print(f'{node_cls.__name__}: callbacks still running after 60 s',
                      file=sys.stderr)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
