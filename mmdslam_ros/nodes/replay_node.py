"""Bag replay onto live topics (DESIGN §1 "camera / bag replay", §4 topic names).

`BagReplayer` publishes a rosbag2 bag's messages with their original header stamps, at
`rate` times the recorded pace (rate 0: as fast as the subscribers acknowledge), with
topic remapping so a realsense-ros recording (`/camera/camera/...`) plays onto the names
the tracker expects. The bag's serialized CDR bytes are published as they are (rclpy's
`Publisher.publish` takes bytes), so nothing is decoded on the way.

With `clock`, `/clock` (rosgraph_msgs/Clock) carries the bag's time as `ros2 bag play
--clock` does: each message's recorded time just before it is published, and in between
the recorded time interpolated at `clock_hz` (rate > 0), so nodes run with
`use_sim_time:=true` see the recording's time.
"""
from __future__ import annotations

import argparse
import importlib
import sys
import time

from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rosgraph_msgs.msg import Clock

from mmdslam_ros.datasets.bag import open_reader
from mmdslam_ros.datasets.errors import DatasetError
from mmdslam_ros.nodes.messages import clock_msg

TIMER_PERIOD_S = 0.002      # scheduling granularity at rate > 0
MAX_WAIT_S = 0.1            # the longest sleep between two looks at the schedule
ACK_TIMEOUT_S = 2.0         # rate 0: longest wait for subscribers to take a burst
WAIT_SUBSCRIBERS_S = 30.0   # --wait-subscribers: longest wait before playing anyway


def parse_remaps(items) -> dict[str, str]:
    """Parse `/old=/new` strings (a leading '/' is added where missing).

    Raises:
        ValueError: an item without exactly one '='.
    """
    remap = {}
    for item in items or ():
        if item.count('=') != 1 or item.startswith('=') or item.endswith('='):
            raise ValueError(f'bad remap {item!r}: expected /old/topic=/new/topic')
        old, new = (t if t.startswith('/') else '/' + t for t in item.split('='))
        remap[old] = new
    return remap


def message_class(msgtype: str):
    """Return the rclpy message class of 'pkg/msg/Name', or None if not installed."""
    pkg, _, name = msgtype.rpartition('/')
    try:
        return getattr(importlib.import_module(pkg.replace('/', '.')), name)
    except (ImportError, AttributeError, ValueError):
        return None


class BagReplayer:
    """Publish a bag's messages from an rclpy node, in recorded order, at `rate`.

    Use in-process: construct on a node, `start()` a timer (or call `step()` yourself),
    spin the node on any executor with other nodes, and watch `done`.
    """

    def __init__(self, node: Node, bag_path, rate: float = 1.0, remap: dict | None = None,
                 topics=None, loop: bool = False, qos_depth: int = 100,
                 sensor_qos: bool = False, burst: int = 10, gate=None, clock: bool = False,
                 clock_hz: float = 100.0):
        """Open the bag and create one publisher per playable topic.

        Args:
            node: the node that owns the publishers and the timer.
            bag_path: rosbag2 folder or bare .mcap / .db3 file.
            rate: playback speed relative to the recording; 0 = as fast as possible.
            remap: {bag topic: published topic}.
            topics: only these bag topics (default: every topic whose type rclpy has).
            loop: start again at the end.
            qos_depth: history depth of the reliable publishers.
            sensor_qos: publish with sensor-data QoS (best effort) instead of reliable.
            burst: rate 0: messages per step before waiting for acknowledgements.
            gate: optional callable; while it returns False nothing is published (flow
                control: DDS acknowledges on receipt, so a slow consumer with a short
                history still loses samples at rate 0 unless it holds the replay back).
            clock: also publish the bag's time on /clock (for use_sim_time).
            clock_hz: /clock updates per second between messages (rate > 0).

        Raises:
            DatasetError: missing or corrupt bag, or a requested topic not in it.
            ValueError: a negative rate.
        """
        if rate < 0:
            raise ValueError(f'rate must be >= 0, got {rate}')
        self.node, self.rate, self.loop, self.burst = node, float(rate), loop, max(1, burst)
        self.gate = gate
        self.bag_path = bag_path
        self.remap = dict(remap or {})
        self._reader = open_reader(bag_path)
        available = {c.topic: c.msgtype for c in self._reader.connections}
        wanted = list(topics) if topics else list(available)
        missing = [t for t in wanted if t not in available]
        if missing:
            self.close()
            listed = ', '.join(f'{t} ({m})' for t, m in sorted(available.items())) or 'none'
            raise DatasetError(bag_path, f'topic(s) {", ".join(missing)} not in the bag; it '
                               f'has: {listed}')
        for old in self.remap:
            if old not in available:
                node.get_logger().warning(f'remap source {old} is not a topic of the bag')
        qos = qos_profile_sensor_data if sensor_qos else QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=qos_depth,
            reliability=ReliabilityPolicy.RELIABLE)
        self.publishers = {}          # bag topic -> Publisher
        self.skipped = []             # (topic, msgtype) whose type rclpy lacks
        self._connections = []
        for conn in self._reader.connections:
            if conn.topic not in wanted:
                continue
            cls = message_class(conn.msgtype)
            if cls is None:
                self.skipped.append((conn.topic, conn.msgtype))
                continue
            if conn.topic not in self.publishers:
                out = self.remap.get(conn.topic, conn.topic)
                self.publishers[conn.topic] = node.create_publisher(cls, out, qos)
            self._connections.append(conn)
        for topic, msgtype in self.skipped:
            node.get_logger().warning(f'not replaying {topic}: type {msgtype} is not installed')
        if not self._connections:
            self.close()
            raise DatasetError(bag_path, 'no topic of the bag can be replayed')
        self.published = {topic: 0 for topic in self.publishers}
        # Reliable, depth 1: matches rclpy's best-effort /clock subscription too.
        self.clock_publisher = node.create_publisher(
            Clock, '/clock', QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
        ) if clock else None
        self.clock_period_s = 1.0 / max(float(clock_hz), 1e-3)
        self.clock_ns: int | None = None       # the last time published on /clock
        self._clock_wall = 0.0
        self.loops = 0
        self.done = False
        self._timer = None
        self._restart()

    def _restart(self) -> None:
        self._messages = self._reader.messages(connections=self._connections)
        self._pending = self._next()
        self._bag_t0 = self._pending[1] if self._pending else 0
        self._wall_t0 = None
        self._paused_at = None
        self.clock_ns = None                   # a new pass (loop) starts the clock again
        if self._pending is None:
            self.done = True

    def _next(self):
        try:
            return next(self._messages)
        except StopIteration:
            return None
        except Exception as exc:  # a corrupt chunk half-way through the bag
            raise DatasetError(self.bag_path, f'corrupt bag while replaying: {exc}') from None

    def start(self) -> None:
        """Drive `step()` from a timer of the node."""
        if self._timer is None:
            period = 0.0005 if self.rate == 0 else TIMER_PERIOD_S
            self._timer = self.node.create_timer(period, self._on_timer)

    def _on_timer(self) -> None:
        try:
            self.step()
        except DatasetError as exc:
            self.node.get_logger().error(str(exc))
            self.done = True
        if self._timer is None:
            return
        if self.done:
            self._timer.cancel()
            return
        if self.rate > 0:
            # Sleep until the next message is due instead of polling: a 2 ms timer alone
            # kept a MultiThreadedExecutor's thread busy for 23 % of a core (in Python, so
            # under the GIL of every node it spins).
            self._timer.timer_period_ns = int(self._wait_s() * 1e9)
            self._timer.reset()

    def _wait_s(self) -> float:
        """Seconds (rate > 0) until the next look at the schedule: the next message's time,
        bounded by TIMER_PERIOD_S, MAX_WAIT_S and the /clock period; TIMER_PERIOD_S while
        the gate holds the replay back."""
        if self._wall_t0 is None or self._paused_at is not None:
            return TIMER_PERIOD_S
        due = self._wall_t0 + (self._pending[1] - self._bag_t0) * 1e-9 / self.rate
        wait = due - time.monotonic()
        if self.clock_publisher is not None:
            wait = min(wait, self.clock_period_s)
        return min(max(wait, TIMER_PERIOD_S), MAX_WAIT_S)

    def step(self) -> int:
        """Publish every message that is due now (rate 0: the next burst); return how many."""
        if self.done:
            return 0
        now = time.monotonic()
        if self.gate is not None and not self.gate():
            if self._paused_at is None:
                self._paused_at = now
            return 0
        if self._paused_at is not None:
            # Shift the schedule by the pause, so holding back does not cause a burst.
            if self._wall_t0 is not None:
                self._wall_t0 += now - self._paused_at
            self._paused_at = None
        if self._wall_t0 is None:
            self._wall_t0 = now
        count, used = 0, set()
        while self._pending is not None:
            conn, log_ns, raw = self._pending
            if self.rate > 0:
                due = self._wall_t0 + (log_ns - self._bag_t0) * 1e-9 / self.rate
                if due > now:
                    break
            elif count >= self.burst:
                break
            self._publish_clock(log_ns)
            self.publishers[conn.topic].publish(raw if isinstance(raw, bytes) else bytes(raw))
            self.published[conn.topic] += 1
            used.add(conn.topic)
            count += 1
            self._pending = self._next()
        if self.rate > 0 and self._pending is not None and \
                now - self._clock_wall >= self.clock_period_s:
            bag_now = self._bag_t0 + int((now - self._wall_t0) * self.rate * 1e9)
            self._publish_clock(min(bag_now, self._pending[1]))
        if self.rate == 0:
            # Reliable writers acknowledge once readers hold the samples: waiting here keeps
            # a fast replay from overrunning the history of a slow subscriber.
            for topic in used:
                self.publishers[topic].wait_for_all_acked(Duration(seconds=ACK_TIMEOUT_S))
        if self._pending is None:
            if self.loop:
                self.loops += 1
                self._restart()
            else:
                self.done = True
        return count

    def _publish_clock(self, ns: int) -> None:
        if self.clock_publisher is None or (self.clock_ns is not None and ns <= self.clock_ns):
            return
        self.clock_publisher.publish(clock_msg(ns))
        self.clock_ns = int(ns)
        self._clock_wall = time.monotonic()

    def close(self) -> None:
        """Stop the timer and release the bag."""
        if getattr(self, '_timer', None) is not None:
            self._timer.cancel()
            self.node.destroy_timer(self._timer)
            self._timer = None
        reader, self._reader = getattr(self, '_reader', None), None
        if reader is not None:
            reader.close()


# --- entry points ---------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add `mmdslam replay` options."""
    parser.add_argument('bag', help='rosbag2 folder or .mcap / .db3 file')
    parser.add_argument('--rate', type=float, default=1.0,
                        help='speed relative to the recording; 0 = as fast as possible')
    parser.add_argument('--loop', action='store_true', help='play again from the start')
    parser.add_argument('--remap', nargs='+', default=[], metavar='/OLD=/NEW',
                        help='publish a bag topic under another name')
    parser.add_argument('--topics', nargs='+', default=None, help='only these bag topics')
    parser.add_argument('--sensor-qos', action='store_true',
                        help='best-effort sensor-data QoS instead of reliable')
    parser.add_argument('--qos-depth', type=int, default=100, help='reliable history depth')
    parser.add_argument('--clock', action='store_true',
                        help="publish the bag's time on /clock (nodes with use_sim_time:=true)")
    parser.add_argument('--start-delay', type=float, default=0.5,
                        help='seconds to wait for subscribers to discover us before playing')
    parser.add_argument('--wait-subscribers', type=int, default=0, metavar='N',
                        help='before playing, also wait (up to 30 s) until N of the replayed '
                        'topics have a subscriber')


def topics_with_subscribers(replayer: BagReplayer) -> int:
    """Return how many of the replayed topics have at least one subscriber."""
    return sum(p.get_subscription_count() > 0 for p in replayer.publishers.values())


def run(args: argparse.Namespace) -> int:
    """Replay a bag until it ends (or forever with --loop); 2 on bad input."""
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    try:
        remap = parse_remaps(args.remap)
    except ValueError as exc:
        print(f'replay: {exc}', file=sys.stderr)
        return 2
    rclpy.init(args=None)
    node = replayer = None
    try:
        node = Node('replay')
        try:
            replayer = BagReplayer(node, args.bag, rate=args.rate, remap=remap,
                                   topics=args.topics, loop=args.loop,
                                   qos_depth=args.qos_depth, sensor_qos=args.sensor_qos,
                                   clock=args.clock)
        except (DatasetError, ValueError) as exc:
            print(f'replay: {exc}', file=sys.stderr)
            return 2
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        delay_end = time.monotonic() + max(0.0, args.start_delay)
        wait_end = delay_end + WAIT_SUBSCRIBERS_S
        while rclpy.ok() and (time.monotonic() < delay_end or (
                topics_with_subscribers(replayer) < args.wait_subscribers
                and time.monotonic() < wait_end)):
            executor.spin_once(timeout_sec=0.05)
        if topics_with_subscribers(replayer) < args.wait_subscribers:
            node.get_logger().warning(f'only {topics_with_subscribers(replayer)} of '
                                      f'{args.wait_subscribers} topics have subscribers; '
                                      'playing anyway')
        start = time.monotonic()
        replayer.start()
        while rclpy.ok() and not replayer.done:
            executor.spin_once(timeout_sec=0.1)
        for publisher in replayer.publishers.values():
            publisher.wait_for_all_acked(Duration(seconds=ACK_TIMEOUT_S))
        total = sum(replayer.published.values())
        print(f'replay: published {total} messages on {len(replayer.publishers)} topics in '
              f'{time.monotonic() - start:.2f} s')
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if replayer is not None:
            replayer.close()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def main(argv: list[str] | None = None) -> int:
    """Console entry point `replay BAG [--rate R] [--loop] [--remap /a=/b ...]`."""
    from rclpy.utilities import remove_ros_args
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog='replay', description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(remove_ros_args(['replay', *argv])[1:]))


if __name__ == '__main__':
    raise SystemExit(main())
