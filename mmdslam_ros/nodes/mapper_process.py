"""The mapper node in its own OS process, driven over loopback DDS (DESIGN §4).

`run_ros` keeps the tracker and the bag replayer in its process and starts the mapper
node as `python -m mmdslam_ros.nodes.mapper_node --ros-args --params-file <yaml>`, so the
mapper's Python-heavy training loop no longer shares a GIL with tracking and BA. The
parent reads the node's `~/stats` (JSON String) for its counters and calls
`~/save_map` (Trigger -> PLY path) at the end; the child is stopped with SIGINT, and
killed if it does not exit in time.
"""
from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import yaml
from std_msgs.msg import String
from std_srvs.srv import Trigger

from mmdslam_ros.nodes.common import reliable_qos

NODE_NAME = 'mapper'


class MapperDied(RuntimeError):
    """The mapper process exited before it was stopped; `code` is its exit status."""

    def __init__(self, code: int, log_tail: str):
        how = (f'was killed by {signal.Signals(-code).name}' if code < 0 and
               -code in signal.valid_signals() else f'exited with code {code}')
        super().__init__(f'the mapper process {how}: {log_tail}')
        self.code = code
        self.how = how


class MapperProcess:
    """Start, watch and stop a mapper node process.

    Args:
        node: an rclpy node of the parent, spun by an executor (stats and the service
            client live on it).
        mapper_cfg: MapperConfig of the core, passed as parameters.
        node_values: MapperNodeConfig values (e.g. output_dir, train_when_idle).
        work_dir: where the parameter file and mapper.log go.
    """

    def __init__(self, node, mapper_cfg, node_values: dict, work_dir: str | Path):
        self.node = node
        self.work_dir = Path(work_dir)
        self.values = {**dataclasses.asdict(mapper_cfg), **node_values}
        self.proc: subprocess.Popen | None = None
        self.log_path = self.work_dir / 'mapper.log'
        self._log = None
        self._lock = threading.Lock()
        self._stats: dict | None = None
        self._n_stats = 0
        node.create_subscription(String, f'/{NODE_NAME}/stats', self._on_stats,
                                 reliable_qos(10))
        self._save = node.create_client(Trigger, f'/{NODE_NAME}/save_map')
        from rclpy.parameter_client import AsyncParameterClient
        self._params = AsyncParameterClient(node, f'/{NODE_NAME}')

    def _on_stats(self, msg: String) -> None:
        try:
            stats = json.loads(msg.data)
        except json.JSONDecodeError:
            return
        if self.proc is None or stats.get('pid') != self.proc.pid:
            return      # another run's mapper on the same (random) domain
        with self._lock:
            self._stats = stats
            self._n_stats += 1

    def start(self) -> None:
        """Write the parameter file and start the node; the environment is inherited."""
        self.work_dir.mkdir(parents=True, exist_ok=True)
        params = self.work_dir / 'mapper_params.yaml'
        params.write_text(yaml.safe_dump({NODE_NAME: {'ros__parameters': self.values}},
                                         sort_keys=False))
        env = dict(os.environ)     # the loopback DDS settings travel with it
        threads = int(self.values.get('torch_threads', 0) or 0)
        if threads > 0:
            env.setdefault('OMP_NUM_THREADS', str(threads))
        self._log = open(self.log_path, 'w')
        self.proc = subprocess.Popen(
            [sys.executable, '-m', 'mmdslam_ros.nodes.mapper_node', '--ros-args',
             '--params-file', str(params)],
            env=env, stdout=self._log, stderr=subprocess.STDOUT,
            # Its own session: Ctrl-C on the terminal reaches the parent only, which saves
            # the map over ~/save_map before it stops the child (issue 25).
            start_new_session=True)

    def stats(self) -> dict | None:
        """Return the latest ~/stats message (None before the first)."""
        with self._lock:
            return self._stats

    def count(self, name: str, default=0):
        """Return counter `name` of the latest ~/stats (`default` before it or without it)."""
        return (self.stats() or {}).get('counts', {}).get(name, default)

    def stats_count(self) -> int:
        """Return how many ~/stats messages have arrived."""
        with self._lock:
            return self._n_stats

    def check_alive(self) -> None:
        """Raise MapperDied with the log's tail if the process has exited."""
        if self.proc is not None and self.proc.poll() is not None:
            raise MapperDied(self.proc.returncode, self.log_tail())

    def alive(self) -> bool:
        """Return whether the process was started and has not exited."""
        return self.proc is not None and self.proc.poll() is None

    def log_tail(self, n: int = 2000) -> str:
        """Return the last `n` characters of mapper.log."""
        try:
            return self.log_path.read_text(errors='replace')[-n:]
        except OSError:
            return '(no mapper log)'

    def wait_ready(self, timeout_s: float) -> dict:
        """Wait for the first ~/stats; return it.

        Raises:
            RuntimeError: the process exited, or said nothing within `timeout_s`.
        """
        if not self.wait_stats(lambda stats: True, timeout_s):
            raise RuntimeError(f'the mapper process published no ~/stats in '
                               f'{timeout_s:.0f} s: {self.log_tail()}')
        return self.stats()

    def wait_stats(self, predicate, timeout_s: float) -> bool:
        """Wait until `predicate(stats)` holds on a ~/stats message; False on timeout."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self.check_alive()
            stats = self.stats()
            if stats is not None and predicate(stats):
                return True
            time.sleep(0.05)
        return False

    def next_stats(self, timeout_s: float = 3.0) -> dict | None:
        """Wait for a ~/stats message newer than now; return it (the latest on timeout)."""
        n = self.stats_count()
        end = time.monotonic() + timeout_s
        while self.stats_count() <= n and time.monotonic() < end:
            time.sleep(0.05)
        return self.stats()

    def set_parameters(self, values: dict, timeout_s: float = 10.0) -> bool:
        """Set node parameters {name: value}; return whether every one was accepted."""
        from rclpy.parameter import Parameter
        self.check_alive()
        if not self._params.wait_for_services(timeout_sec=timeout_s):
            return False
        future = self._params.set_parameters([Parameter(k, value=v) for k, v in values.items()])
        end = time.monotonic() + timeout_s
        while not future.done() and time.monotonic() < end:
            time.sleep(0.02)
        res = future.result() if future.done() else None
        return bool(res and res.results and all(r.successful for r in res.results))

    def save_map(self, timeout_s: float = 60.0) -> Path:
        """Call ~/save_map; return the PLY path the node wrote.

        Raises:
            RuntimeError: no service, no answer in time, or the node failed to save.
        """
        self.check_alive()
        if not self._save.wait_for_service(timeout_sec=min(timeout_s, 30.0)):
            raise RuntimeError(f'/{NODE_NAME}/save_map is not available')
        future = self._save.call_async(Trigger.Request())
        end = time.monotonic() + timeout_s
        while not future.done():
            self.check_alive()
            if time.monotonic() > end:
                raise RuntimeError(f'/{NODE_NAME}/save_map gave no answer in {timeout_s:.0f} s')
            time.sleep(0.05)
        res = future.result()
        if res is None or not res.success:
            raise RuntimeError(f'/{NODE_NAME}/save_map failed: '
                               f'{res.message if res else "no response"}')
        path = Path(res.message)
        expected = Path(self.values['output_dir']) / 'map.ply'
        if not path.is_file() or path.resolve() != expected.resolve():
            raise RuntimeError(f'/{NODE_NAME}/save_map answered {path}, not an existing '
                               f'{expected}')
        return path

    def stop(self, timeout_s: float = 30.0) -> int | None:
        """SIGINT the process, kill it after `timeout_s`; return its exit code."""
        code = None
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGINT)
            try:
                code = self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10.0)
        if self._log is not None:
            self._log.close()
            self._log = None
        return code
