"""NodeProcess.wait_for: a node that keeps logging is waited for, a silent one fails with the end of its log.

The processes here are plain Python scripts printing on a schedule, not ROS nodes: what is under test is
the wait, and its clock is the script's output.
"""

from __future__ import annotations

import os
import re
import sys
import time
from collections.abc import Iterator

import pytest

from rl_agent.processes import PATIENCE, NodeProcess, cpu_seconds


@pytest.fixture
def script(tmp_path) -> Iterator:
    started: list[NodeProcess] = []

    def run(source: str) -> NodeProcess:
        process = NodeProcess([sys.executable, '-u', '-c', source], dict(os.environ), tmp_path / f'{len(started)}.log')
        started.append(process)
        return process

    yield run
    for process in started:
        process.stop()


def test_wait_for_a_node_that_keeps_logging_outlasts_its_timeout(script):
    ticking = script('import time\nfor i in range(20):\n    print(f"tick {i}")\n    time.sleep(0.2)\nprint("done")')
    ticking.wait_for('tick 0', timeout=60)  # the interpreter's start, however slow, is not the wait under test
    match = ticking.wait_for('done', timeout=2.0)  # about 4 s of ticks: more than the timeout, never 2 s silent
    assert match.group(0) == 'done' and ticking.output().count('tick') == 20


def test_wait_for_a_silent_node_fails_with_the_end_of_its_log(script):
    silent = script('import time\nprint("last words before the hang")\ntime.sleep(600)')
    silent.wait_for('last words', timeout=60)
    with pytest.raises(TimeoutError, match=r"s without output\) waiting for 'never' in 0\.log; it ends:\n"
                                           r'last words before the hang'):
        silent.wait_for('never', timeout=0.5)


def test_wait_for_a_node_that_logs_forever_ends_at_patience_times_its_timeout(script):
    chatty = script('import time\nwhile True:\n    print("still here")\n    time.sleep(0.05)')
    chatty.wait_for('still here', timeout=60)
    with pytest.raises(TimeoutError) as raised:
        chatty.wait_for('never', timeout=2.0)
    waited = re.match(r'timed out after (\d+) s', str(raised.value))
    assert waited is not None and int(waited.group(1)) == PATIENCE * 2  # bounded, though the node never went quiet


def test_cpu_seconds_grow_with_the_work_of_a_process_and_of_its_main_thread():
    pid = os.getpid()
    before, main_before = cpu_seconds(pid), cpu_seconds(pid, thread=pid)
    deadline = time.process_time() + 0.3
    while time.process_time() < deadline:  # 0.3 s of this thread's CPU, by the kernel's own count
        pass
    after, main_after = cpu_seconds(pid), cpu_seconds(pid, thread=pid)
    assert main_after - main_before >= 0.25 and after - before >= main_after - main_before - 0.02
    assert after >= main_after
