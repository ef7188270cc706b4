"""Node processes started, watched and stopped from Python: the demo's and the tests' launcher.

There is no ``ros2 launch`` on PyPI, so the demo and the integration tests
start each node as its own OS process. ``NodeProcess`` writes the child's
output to a file, waits on a line or a condition with a deadline (never a
bare sleep), and stops the child with SIGINT, then SIGKILL, so no process is
left behind.
"""

from __future__ import annotations

import fcntl
import itertools
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO

from msg_bridge.config import parameter_arguments

__all__ = ['claim_domain', 'release_domain', 'NodeProcess', 'wait_until', 'executable', 'local_ros_environment',
           'cpu_seconds']


DOMAIN_LOCKS = Path(tempfile.gettempdir()) / 'ros2_rl-domains'
_claimed: dict[int, IO[str]] = {}
PATIENCE = 3
"""How many times its ``timeout`` a wait on a node that keeps logging may last."""


def claim_domain(first: int | None = None) -> int:
    """A DDS domain (1-100) that no other process on this machine has claimed, held until released or exit.

    Two test runs, or a test run and a benchmark, on one machine would otherwise meet
    on a domain drawn alike and hear each other's nodes. The claim is an flock on a file
    per domain, so the kernel drops it when the process ends, however it ends.

    :param first: the domain to try first (the next ones follow); random when None.
    """
    DOMAIN_LOCKS.mkdir(exist_ok=True)
    start = random.randrange(100) if first is None else first
    for offset in range(100):
        domain = 1 + (start + offset) % 100
        if domain in _claimed:
            continue
        handle = open(DOMAIN_LOCKS / f'{domain}.lock', 'w')  # held open: the lock lives with it
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.close()
            continue
        _claimed[domain] = handle
        return domain
    raise RuntimeError(f'all 100 DDS domains are claimed by processes on this machine ({DOMAIN_LOCKS})')


def release_domain(domain: int) -> None:
    """Give back a domain ``claim_domain`` returned."""
    handle = _claimed.pop(domain, None)
    if handle is not None:
        handle.close()


def local_ros_environment(fresh_domain: bool = False) -> dict[str, str]:
    """The environment for nodes started from here: DDS kept on this machine.

    :param fresh_domain: a domain of its own even when ROS_DOMAIN_ID is set (a
        benchmark must not meet other nodes); else only when it is unset.
    """
    environment = dict(os.environ)
    if fresh_domain or 'ROS_DOMAIN_ID' not in environment:
        environment['ROS_DOMAIN_ID'] = str(claim_domain())
    environment.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    environment.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    environment['PYTHONUNBUFFERED'] = '1'
    return environment


def executable(name: str) -> str:
    """The installed console script: beside the running interpreter, else on PATH."""
    candidate = Path(sys.executable).parent / name
    found = str(candidate) if candidate.exists() else shutil.which(name)
    if found is None:
        raise FileNotFoundError(f'executable {name!r} is not installed; run `make test` or `make demo`')
    return found


def cpu_seconds(pid: int, thread: int | None = None) -> float:
    """The CPU seconds (user and system) a process has used, all its threads, or only ``thread`` of it (Linux)."""
    stat = Path(f'/proc/{pid}/stat' if thread is None else f'/proc/{pid}/task/{thread}/stat')
    fields = stat.read_text().rsplit(')', 1)[1].split()  # after the command, which may hold spaces
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def wait_until(condition: Callable[[], bool], timeout: float, what: str, poll: float = 0.02) -> None:
    """Poll ``condition`` until it holds; fail the test naming ``what`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError(f'timed out after {timeout} s waiting for {what}')
        time.sleep(poll)


class NodeProcess:
    """One node process; its stdout and stderr go to ``log_path``."""

    def __init__(self, command: list[str], environment: dict[str, str], log_path: Path) -> None:
        self.command = command
        self.log_path = log_path
        self._log = open(log_path, 'wb')
        self.process = subprocess.Popen(
            command, env=environment, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        )

    @classmethod
    def node(cls, name: str, parameters: dict, environment: dict[str, str], log_dir: Path,
             extra: list[str] | None = None) -> NodeProcess:
        arguments = [executable(name), *(extra or []), '--ros-args', *parameter_arguments(parameters)]
        log_path = log_dir / f'{name}.log'
        for number in itertools.count(2):
            if not log_path.exists():
                break
            log_path = log_dir / f'{name}-{number}.log'
        return cls(arguments, environment, log_path)

    def output(self) -> str:
        return self.log_path.read_text(errors='replace')

    def wait_for(self, pattern: str, timeout: float) -> re.Match:
        """Wait for a line of output matching ``pattern``; fail if the process exits first.

        ``timeout`` counts from the node's latest output, not from the call: a learner that keeps
        logging its progress is slow on a loaded machine, not stuck. A node silent for ``timeout``
        seconds, or a wait longer than ``PATIENCE`` times ``timeout`` in all, fails with the end
        of the node's log, so a failure in CI says what the node was doing.
        """
        regex = re.compile(pattern)
        start = quiet_since = time.monotonic()
        size = -1
        while True:
            text = self.output()
            match = regex.search(text)
            if match:
                return match
            if self.process.poll() is not None:
                raise RuntimeError(f'{self.command[0]} exited with {self.process.returncode} before '
                                   f'{pattern!r}:\n{text[-3000:]}')
            now = time.monotonic()
            if len(text) != size:
                size, quiet_since = len(text), now
            if now - quiet_since > timeout or now - start > PATIENCE * timeout:
                raise TimeoutError(f'timed out after {now - start:.0f} s ({now - quiet_since:.0f} s without output) '
                                   f'waiting for {pattern!r} in {self.log_path.name}; it ends:\n{text[-2000:]}')
            time.sleep(0.02)

    def interrupt(self, timeout: float = 2.0) -> float:
        """SIGINT and wait; returns the seconds it took to exit, or raises if it did not."""
        start = time.monotonic()
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
        self.process.wait(timeout=timeout)
        return time.monotonic() - start

    def stop(self) -> None:
        """Teardown: SIGINT, then SIGKILL after a grace period."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(timeout=3.0)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self._log.close()
