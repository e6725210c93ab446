"""Tracker and mapper nodes on one executor in this process, and waiting on them.

`InProcessSlam` runs the real nodes with a private rclpy context over loopback DDS (the
integration tests use it; `ros.run_ros` uses it for the tracker and the bag replayer).
"""
from __future__ import annotations

import threading
import time
import warnings


class InProcessSlam:
    """Tracker and mapper nodes (plus any others) on one executor.

    `threads` > 1: a MultiThreadedExecutor (callbacks that block, such as a service
    waiting on global BA, leave the others running); 1: a SingleThreadedExecutor, which
    costs less Python per callback where no callback blocks.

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
        from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor

        from mmdslam_ros.nodes.mapper_node import MapperNode
        from mmdslam_ros.nodes.tracker_node import TrackerNode
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        if self._threads > 1:
            self.executor = MultiThreadedExecutor(num_threads=self._threads,
                                                  context=self.context)
        else:
            self.executor = SingleThreadedExecutor(context=self.context)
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

    def replay(self, bag_path, rate: float = 1.0, clock: bool = False):
        """Start replaying `bag_path` from a new 'replay' node; return the BagReplayer.

        Args:
            clock: also publish the bag's time on /clock (nodes with use_sim_time).
        """
        from mmdslam_ros.nodes.replay_node import BagReplayer, topics_with_subscribers
        replayer = BagReplayer(self.create_node('replay'), str(bag_path), rate=rate,
                               clock=clock)
        # Volatile topics lose what is sent before a subscriber matched: wait for the
        # tracker's colour, depth and camera_info subscriptions first.
        if not wait_until(lambda: topics_with_subscribers(replayer) >= 3, 10.0):
            warnings.warn('replay: the tracker has not subscribed to colour, depth and '
                          'camera_info after 10 s; playing anyway', stacklevel=2)
        replayer.start()
        return replayer

    def __exit__(self, *exc) -> None:
        import rclpy

        from mmdslam_ros.nodes.common import shutdown_executor
        # Callbacks still running must end before their nodes are destroyed.
        shutdown_executor(self.executor, 60.0)
        for node in reversed(self.nodes):
            node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        spin = getattr(self, '_spin', None)
        if spin is not None:
            spin.join(timeout=5.0)


def node_parameters(core_cfg, **node_values) -> list:
    """Return rclpy Parameters of a core config's fields plus node parameter values."""
    from rclpy.parameter import Parameter

    from mmdslam_ros.config import config_to_dict
    values = config_to_dict(core_cfg)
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
