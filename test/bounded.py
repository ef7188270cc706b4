"""Run a Python snippet or a command in a child process with a deadline; measure its peak memory and wall time.

Tests of hostile inputs (bombs, corrupt files, bad messages) must show that a reader stays bounded, and
must not take the test process down with it when it does not. So the work runs in a child process:

    from bounded import run_python, run_command
    result = run_python('import numpy; print(numpy.zeros(10).sum())', timeout=10.0)
    returncode, stdout, stderr, peak_mb, seconds = result
    result = run_command([sys.executable, '-m', 'msg_bridge.bag_cli', 'info', str(path)], timeout=10.0)
    assert result.returncode == 2 and result.peak_mb < 300 and result.seconds < 10

- ``peak_mb`` is the child's peak resident set size (``ru_maxrss``) in MiB, read with ``os.wait4`` on that
  one child, so earlier children of the test process do not leak into it (``RUSAGE_CHILDREN`` would give the
  maximum over every child ever waited for). It includes the child's own waited-for descendants.
- ``seconds`` is wall time from start to exit.
- On timeout the child's whole process group (it runs in a new session) gets SIGKILL and ``returncode`` is
  ``None``; ``stdout``/``stderr`` hold what it wrote until then.
- ``memory_limit_mb`` (optional) sets RLIMIT_AS in the child, so a reader that is not bounded fails with
  MemoryError instead of exhausting the shared machine. Leave it off for anything that maps large virtual
  areas on purpose (DDS, OpenBLAS thread pools): it limits address space, not resident memory.
"""

from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from typing import NamedTuple


class Bounded(NamedTuple):
    """What a bounded child run gave; unpacks as ``(returncode, stdout, stderr, peak_mb, seconds)``."""

    returncode: int | None
    """exit status (negative: killed by that signal), None when the deadline killed it"""
    stdout: str
    stderr: str
    peak_mb: float
    """peak resident set size of the child, MiB"""
    seconds: float
    """wall time from start to exit"""


def run_command(argv: Sequence[str], timeout: float, *, env: Mapping[str, str] | None = None,
                cwd: str | os.PathLike | None = None, stdin: str | None = None,
                memory_limit_mb: int | None = None) -> Bounded:
    """
    Run ``argv`` with a deadline and return its output, peak memory and wall time.

    :param argv: the command and its arguments
    :param timeout: seconds before the child's process group is killed
    :param env: the child's environment (default: this process's)
    :param cwd: the child's working directory
    :param stdin: text written to the child's standard input (default: none, stdin is /dev/null)
    :param memory_limit_mb: RLIMIT_AS for the child, MiB (default: no limit)
    :return: returncode (None on timeout), stdout, stderr, peak_mb, seconds
    """
    limit = None if memory_limit_mb is None else memory_limit_mb * 1024 * 1024
    start = time.monotonic()
    child = subprocess.Popen(
        list(argv), env=None if env is None else dict(env), cwd=cwd, start_new_session=True,
        stdin=subprocess.PIPE if stdin is not None else subprocess.DEVNULL,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        preexec_fn=None if limit is None else lambda: resource.setrlimit(resource.RLIMIT_AS, (limit, limit)))
    outputs = {'stdout': b'', 'stderr': b''}
    readers = [threading.Thread(target=_drain, args=(getattr(child, name), outputs, name), daemon=True)
               for name in outputs]
    for reader in readers:
        reader.start()
    if stdin is not None:
        _feed(child, stdin)
    killed = threading.Event()
    timer = threading.Timer(timeout, _kill_group, args=(child.pid, killed))
    timer.start()
    try:
        _, status, usage = os.wait4(child.pid, 0)
    finally:
        timer.cancel()
    seconds = time.monotonic() - start
    _kill_group(child.pid, None)  # what it left behind would hold the pipes open
    child.returncode = os.waitstatus_to_exitcode(status)
    for reader in readers:
        reader.join()
    returncode = None if killed.is_set() else child.returncode
    return Bounded(returncode, _text(outputs['stdout']), _text(outputs['stderr']), usage.ru_maxrss / 1024.0,
                   seconds)


def run_python(code: str, timeout: float, *, env: Mapping[str, str] | None = None,
               cwd: str | os.PathLike | None = None, memory_limit_mb: int | None = None) -> Bounded:
    """
    Run a Python snippet (``python -c code``, this interpreter) with a deadline; see :func:`run_command`.

    :param code: Python source run as ``-c``
    :param timeout: seconds before the child is killed
    :return: returncode (None on timeout), stdout, stderr, peak_mb, seconds
    """
    return run_command([sys.executable, '-c', code], timeout, env=env, cwd=cwd, memory_limit_mb=memory_limit_mb)


def _drain(stream, outputs: dict[str, bytes], name: str) -> None:
    outputs[name] = stream.read()
    stream.close()


def _feed(child: subprocess.Popen, text: str) -> None:
    try:
        child.stdin.write(text.encode())
        child.stdin.close()
    except BrokenPipeError:
        pass


def _kill_group(pid: int, killed: threading.Event | None) -> None:
    try:
        os.killpg(pid, signal.SIGKILL)
    except ProcessLookupError:
        return
    if killed is not None:
        killed.set()


def _text(data: bytes) -> str:
    return data.decode(errors='replace')
