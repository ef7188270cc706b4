"""Where a node process's wall time goes, from py-spy samples: shares by kind of work, for the benchmarks' JSON.

Why: a closed-loop rate says how far a loop is from the transport, not which side's Python is in the
way. py-spy (pinned in requirements-bench.txt, installed by ``make bench``) samples a running process
from outside: ``--nonblocking`` never pauses it, so the loop runs at its own speed, and ``--idle``
keeps the samples where the main thread waits, so the shares add up to the wall time. Each sample's
Python stack is read from its innermost frame outwards and counted in the first kind one of its frames
names (``KINDS``): a publish inside a callback is ``publish``, a validator inside a decode is
``decode_check``, and a stack that is only the spin loop (``run_node`` inside ``spin_once``, or its
``rclpy.ok()``) is ``executor``: waiting for the next message, and the executor's own C++ take and
dispatch, which py-spy does not see apart. Anything else (callback glue, drop counting, metrics, the
progress log) is ``other``. A non-blocking sample may tear a stack (the process moved on while it was
read); its inner frames still name its kind, and at a few hundred samples the shares are good to a few
points. Without py-spy the benchmark says so instead of a breakdown.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

__all__ = ['KINDS', 'LEGEND', 'SPIN_LOOP', 'py_spy', 'record', 'shares']

LEGEND = {
    'executor': 'in spin_once with no callback running: waiting, and the executor\'s C++ take and dispatch',
    'publish': 'rclpy Publisher.publish (serializing a message object, or handing over bytes, and the DDS write)',
    'decode_check': 'reading a message (msg_bridge.wire or the codec) and the contract\'s checks of its rows',
    'pair_learn': 'learner: pairing steps into transitions, gap and episode counting, the agent\'s update; '
                  'env_sim: matching action rows to its envs',
    'act_step': 'learner: the agent choosing actions; env_sim: the env stepping (BatchEnv.step)',
    'encode': 'building the outgoing rows and their bytes (or message)',
    'other': 'everything else: callback glue, drop counting, metrics rows, logging',
}
KINDS: dict[str, tuple[str, ...]] = {
    'publish': ('Publisher.publish',),
    'decode_check': ('accept_step_bytes', 'accept_action_bytes', 'accept_steps', 'accept_actions',
                     'accept_step_rows', 'accept_action_rows', 'Wire.rows', 'DropCounter.decode', 'DropCounter.accept'),
    'act_step': ('LearnerSession._act', 'BatchEnv.step'),
    'pair_learn': ('TransitionBuilder.add', 'StepGaps.add', 'EpisodeStats.add', 'LearnerSession.account',
                   '.update', '.gradient_step', 'EnvSession.offer'),
    'encode': ('Wire.encode', 'Wires.answer', 'action_rows', 'rows_message', 'encode_action', 'encode_step',
               'StepBatch.to_rows'),
}
"""Frame names (as py-spy prints them, ``Class.method``) of each kind; one starting with a dot is any agent's
method of that name in ``rl_agent/algorithms``."""


def py_spy() -> str | None:
    """The py-spy executable beside this interpreter or on PATH, None when it is not installed."""
    beside = Path(sys.executable).parent / 'py-spy'
    return str(beside) if beside.exists() else shutil.which('py-spy')


def record(pids: dict[str, int], seconds: float, out: Path, rate: int = 200) -> dict[str, Path]:
    """Sample each process for ``seconds`` at once (raw collapsed stacks), one py-spy per process."""
    spy = py_spy()
    paths = {name: out / f'{name}.spy.txt' for name in pids}
    spies = [subprocess.Popen([spy, 'record', '--nonblocking', '--idle', '-f', 'raw', '-r', str(rate),
                               '-d', f'{seconds:g}', '-p', str(pid), '-o', str(paths[name])],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE) for name, pid in pids.items()]
    for name, spy_process in zip(pids, spies):
        _, error = spy_process.communicate(timeout=seconds + 30)
        if spy_process.returncode != 0:
            raise RuntimeError(f'py-spy on {name} exited with {spy_process.returncode}: {error.decode()[-300:]}')
    return paths


SPIN_LOOP = ('run_node', 'ok', 'Context.ok')
"""The frames of the spin loop: a stack that ends in one of them is ``executor``."""


def _names(frame: str, names: tuple[str, ...]) -> bool:
    name, _, where = frame.partition(' (')
    return name in names or any(part.startswith('.') and name.endswith(part) and 'rl_agent/algorithms/' in where
                                for part in names)


def _kind(frames: list[str]) -> str:
    for frame in reversed(frames):
        for kind, names in KINDS.items():
            if _names(frame, names):
                return kind
    return 'executor' if _names(frames[-1], SPIN_LOOP) else 'other'


def shares(path: Path) -> dict[str, float]:
    """The share of each kind (``LEGEND``'s keys) in a raw py-spy file, and the number of samples."""
    counts: Counter[str] = Counter()
    for line in path.read_text().splitlines():
        stack, _, count = line.rpartition(' ')
        if stack and count.isdigit():
            counts[_kind(stack.split(';'))] += int(count)
    total = sum(counts.values())
    result = {kind: round(counts[kind] / total, 3) if total else 0.0 for kind in LEGEND}
    result['samples'] = total
    return result
