"""Shared fixtures: an isolated DDS environment and process cleanup for integration tests."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from node_processes import NodeProcess, release_domain, ros_environment  # noqa: E402


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Each xdist worker's share longest first: the soak, then the other slow tests, then the quick ones.

    ``make test`` runs pytest-xdist's work-stealing scheduler, which hands worker ``i`` the ``i``-th
    contiguous slice of this order and lets an idle worker steal the tail of the busiest one's queue.
    So the longest-first order is dealt round-robin into one pile per worker (the smaller piles first,
    as the scheduler cuts the slices): every worker starts on its share of the long tests and ends on
    quick ones, and what is stolen at the end is quick. The order depends only on the collection and
    the worker count, so every worker collects the same order, as xdist requires.
    """
    items.sort(key=lambda item: (item.get_closest_marker('soak') is None, item.get_closest_marker('slow') is None))
    workers = int(os.environ.get('PYTEST_XDIST_WORKER_COUNT', '1'))
    piles = [items[worker::workers] for worker in range(workers)]
    items[:] = [item for pile in reversed(piles) for item in pile]


@pytest.fixture
def ros_env():
    environment = ros_environment()
    yield environment
    release_domain(int(environment['ROS_DOMAIN_ID']))


@pytest.fixture
def launch(tmp_path, ros_env):
    """Start nodes with ``launch(name, params)``; all are stopped at teardown."""
    started: list[NodeProcess] = []

    def start(name: str, parameters: dict | None = None, extra: list[str] | None = None) -> NodeProcess:
        process = NodeProcess.node(name, parameters or {}, ros_env, tmp_path, extra)
        started.append(process)
        return process

    yield start
    for process in started:
        process.stop()


class Probe:
    """An rclpy node inside the test process, on the test's own domain: it watches and pokes real nodes."""

    def __init__(self, node, executor) -> None:
        self.node = node
        self.executor = executor

    def spin_until(self, condition, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not condition():
            if time.monotonic() > deadline:
                raise TimeoutError(f'timed out after {timeout} s waiting for {what}')
            self.executor.spin_once(timeout_sec=0.05)

    def call(self, service_type, name: str, request, timeout: float = 10.0):
        """The first answer to ``request``, asked again until ``timeout`` (``call_asking_again``).

        Only for services a second call does not change (resets, queries, pause, resume): in CI a
        ``~/reset`` went unanswered for 10 s, its reply dropped by a server not yet matched to the client.
        """
        from rl_agent.ros_link import call_asking_again

        client = self.node.create_client(service_type, name)
        self.spin_until(client.service_is_ready, timeout, f'service {name}')
        return call_asking_again(client, request, lambda: self.executor.spin_once(timeout_sec=0.05), timeout, name)


@pytest.fixture
def probe(ros_env, monkeypatch):
    """A test-process rclpy node on the same isolated domain as ``launch``'s nodes."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    for key in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE', 'RMW_IMPLEMENTATION'):
        monkeypatch.setenv(key, ros_env[key])
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node('test_probe', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    yield Probe(node, executor)
    executor.shutdown()
    node.destroy_node()
    rclpy.try_shutdown(context=context)
