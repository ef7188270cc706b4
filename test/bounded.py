"""Run a Python snippet or a command in a child process with a deadline; measure its peak memory and wall time.

Tests of hostile inputs (bombs, corrupt files, bad messages) must show that a reader stays bounded, and
must not take the test process down with it when it does not. So the work runs in a child process:

    from bounded import run_python, run_command
    result = run_python('import numpy; print(numpy.zeros(10).sum())', timeout=10.0)
    returncode, stdout, stderr, peak_mb, seconds = result
    result = run_command([sys.executable, '-m', 'msg_bridge.bags.cli', 'info', str(path)], timeout=10.0)
    assert result.returncode == 2 and result.peak_mb < 300 and result.seconds < 10

- ``peak_mb`` is the child's peak resident set size (``ru_maxrss``) in MiB. A process's ``ru_maxrss`` starts
  from the memory of the process it was forked from (Linux keeps the old image's high-water mark across
  ``exec``), so a child forked straight from a large test process would report that process's size. The
  command therefore runs under a small launcher (``LAUNCHER``): a fresh interpreter that forks the command
  from itself and reports the command's own ``ru_maxrss`` from ``os.wait4``. It includes the command's
  waited-for descendants, never the test process or earlier children.
- ``seconds`` is wall time from start to exit.
- On timeout the child's whole process group (it runs in a new session) gets SIGKILL and ``returncode`` is
  ``None``; ``stdout``/``stderr`` hold what it wrote until then.
- ``memory_limit_mb`` (optional) sets RLIMIT_AS in the child, so a reader that is not bounded fails with
  MemoryError instead of exhausting the shared machine. Leave it off for anything that maps large virtual
  areas on purpose (DDS, OpenBLAS thread pools): it limits address space, not resident memory.
"""

from __future__ import annotations

import os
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


LAUNCHER = """
import os, resource, signal, sys
report, limit, argv = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3:]
child = os.fork()
if child == 0:
    if limit:
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    try:
        os.execvp(argv[0], argv)
    finally:
        os._exit(127)
_, status, usage = os.wait4(child, 0)
os.write(report, str(usage.ru_maxrss).encode())
os.close(report)
if os.WIFSIGNALED(status):
    signal.signal(os.WTERMSIG(status), signal.SIG_DFL)
    os.kill(os.getpid(), os.WTERMSIG(status))
os._exit(os.waitstatus_to_exitcode(status))
"""
"""Forks the command from a small interpreter and writes its peak RSS (KiB) to the report pipe."""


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
    limit = 0 if memory_limit_mb is None else memory_limit_mb * 1024 * 1024
    report_read, report_write = os.pipe()
    start = time.monotonic()
    child = subprocess.Popen(
        [sys.executable, '-S', '-c', LAUNCHER, str(report_write), str(limit), *argv],
        env=None if env is None else dict(env), cwd=cwd, start_new_session=True, pass_fds=(report_write,),
        stdin=subprocess.PIPE if stdin is not None else subprocess.DEVNULL,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    os.close(report_write)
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
        _, status, _ = os.wait4(child.pid, 0)
    finally:
        timer.cancel()
    seconds = time.monotonic() - start
    with os.fdopen(report_read, 'rb') as report:
        peak_kib = int(report.read() or 0)  # empty when the deadline killed the launcher too
    _kill_group(child.pid, None)  # what it left behind would hold the pipes open
    child.returncode = os.waitstatus_to_exitcode(status)
    for reader in readers:
        reader.join()
    returncode = None if killed.is_set() else child.returncode
    return Bounded(returncode, _text(outputs['stdout']), _text(outputs['stderr']), peak_kib / 1024.0, seconds)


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
