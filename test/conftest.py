"""Shared fixtures: DDS on loopback, a private ROS domain, rclpy contexts and processes."""

import os
import pathlib
import signal
import subprocess
import sys
import tempfile
import threading
import time

from hypothesis import settings
from hypothesis.configuration import set_hypothesis_home_dir
import pytest

TOP = pathlib.Path(__file__).resolve().parents[1]
# Before rclpy loads: loopback-only DDS and a domain of this run's own.
os.environ.setdefault('FASTDDS_DEFAULT_PROFILES_FILE', str(TOP / 'config/fastdds_loopback.xml'))
os.environ.setdefault('FASTRTPS_DEFAULT_PROFILES_FILE',
                      os.environ['FASTDDS_DEFAULT_PROFILES_FILE'])
os.environ.setdefault('ROS_DOMAIN_ID', str(10 + os.getpid() % 90))
os.environ.setdefault('RCUTILS_COLORIZED_OUTPUT', '0')
# Examples are derandomised per test; hypothesis keeps no database, and its caches go to
# /tmp rather than into the work tree.
set_hypothesis_home_dir(os.path.join(tempfile.gettempdir(), 'bowden_servo_hypothesis'))
settings.register_profile('bowden_servo', database=None)
settings.load_profile('bowden_servo')


def executable(name):
    """Path of an installed executable of bowden_servo_ros (lib/bowden_servo_ros/<name>)."""
    from ament_index_python.packages import get_package_prefix
    path = pathlib.Path(get_package_prefix('bowden_servo_ros')) / 'lib/bowden_servo_ros' / name
    if not path.exists():
        raise FileNotFoundError(f'{path} is not installed: run .ci/setup')
    return path


class Process:
    """A child process whose output is collected line by line, so tests can wait on it."""

    def __init__(self, argv, env=None):
        self.argv = [str(a) for a in argv]
        self.lines = []
        self._cond = threading.Condition()
        self.popen = subprocess.Popen(self.argv, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True,
                                      env={**os.environ, **(env or {})},
                                      start_new_session=True)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.popen.stdout:
            with self._cond:
                self.lines.append(line.rstrip('\n'))
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def wait_for_line(self, predicate, timeout=10.0):
        """Wait until an output line satisfies ``predicate``; return it (None on timeout)."""
        deadline = time.monotonic() + timeout
        seen = 0
        with self._cond:
            while True:
                for line in self.lines[seen:]:
                    if predicate(line):
                        return line
                seen = len(self.lines)
                left = deadline - time.monotonic()
                if left <= 0 or (self.popen.poll() is not None and not self._reader.is_alive()):
                    return None
                self._cond.wait(min(left, 0.1))

    def output(self):
        with self._cond:
            return '\n'.join(self.lines)

    def stop(self, sig=signal.SIGINT, timeout=10.0):
        """Send ``sig`` and wait; kill after ``timeout``. Return the exit code."""
        if self.popen.poll() is None:
            self.popen.send_signal(sig)
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()
        self._reader.join(5.0)
        return self.popen.returncode


@pytest.fixture
def process():
    """Start processes with ``process(argv)``; all are stopped after the test."""
    started = []

    def start(argv, env=None):
        p = Process(argv, env)
        started.append(p)
        return p

    yield start
    for p in started:
        p.stop()


@pytest.fixture
def ros():
    """An rclpy context of the test's own, with an executor; yields a `RosHarness`."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    context = rclpy.Context()
    rclpy.init(context=context)
    executor = SingleThreadedExecutor(context=context)
    harness = RosHarness(context, executor)
    yield harness
    for node in harness.nodes:
        executor.remove_node(node)
        node.destroy_node()
    executor.shutdown()
    rclpy.shutdown(context=context)


class RosHarness:
    """Nodes in a private context, spun until a condition holds."""

    def __init__(self, context, executor):
        self.context = context
        self.executor = executor
        self.nodes = []

    def node(self, name, **kwargs):
        import rclpy.node
        node = rclpy.node.Node(name, context=self.context, **kwargs)
        return self.add(node)

    def add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def spin_until(self, predicate, timeout=10.0):
        """Spin until ``predicate()`` is true; return whether it became true."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            self.executor.spin_once(timeout_sec=0.02)
        return bool(predicate())


@pytest.fixture
def python():
    return sys.executable


def trigger(ros, node, service):
    """Call the std_srvs/Trigger ``service`` from ``node``; its response."""
    from std_srvs.srv import Trigger
    client = node.create_client(Trigger, service)
    assert ros.spin_until(client.service_is_ready, 20), service
    future = client.call_async(Trigger.Request())
    assert ros.spin_until(future.done, 10)
    node.destroy_client(client)
    return future.result()
