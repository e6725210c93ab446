"""Node shutdown waits for the callbacks still running (rclpy 7.1's shutdown does not)."""
import threading
import time

import pytest

pytest.importorskip('rclpy')


def test_shutdown_executor_waits_for_a_running_callback():
    import rclpy
    from rclpy.executors import MultiThreadedExecutor

    from mmdslam_ros.nodes.common import shutdown_executor
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node('slow_callback', context=context)
        executor = MultiThreadedExecutor(num_threads=2, context=context)
        executor.add_node(node)
        started, finished = threading.Event(), threading.Event()

        def slow():
            if started.is_set():
                return
            started.set()
            time.sleep(1.0)             # e.g. a map save on a busy machine
            finished.set()
        node.create_timer(0.01, slow)
        spin = threading.Thread(target=executor.spin, daemon=True)
        spin.start()
        assert started.wait(10.0)
        t0 = time.monotonic()
        assert shutdown_executor(executor, 30.0)
        # The callback had finished when shutdown returned, so the node may go now.
        assert finished.is_set()
        assert 0.5 < time.monotonic() - t0 < 10.0
        spin.join(timeout=5.0)
        assert not spin.is_alive()
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
