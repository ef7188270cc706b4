"""Shared fixtures: an isolated DDS environment and process cleanup for integration tests."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from launch import NodeProcess, ros_environment  # noqa: E402


@pytest.fixture
def ros_env() -> dict[str, str]:
    return ros_environment()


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
