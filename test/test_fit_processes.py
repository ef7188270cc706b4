"""Boosted fits in worker processes: the same models as in this process, through a worker's death, its owner's
exit and its owner's death, with nothing left running and nothing printed.

The ground truth is scikit-learn's model fitted here, in this process, on the same seeded random data.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from sklearn.ensemble import HistGradientBoostingRegressor

from rl_agent.algorithms.fitted_q import fit_processes
from rl_agent.processes import wait_until

SETTINGS = {'max_iter': 8, 'max_leaf_nodes': 15, 'learning_rate': 0.3, 'early_stopping': False}


def jobs(seed: int, count: int = 2) -> list[tuple[dict, np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [(SETTINGS, rng.normal(size=(500, 3)), rng.normal(size=500)) for _ in range(count)]


def assert_same_models(models: list, wanted: list[tuple]) -> None:
    probe = np.random.default_rng(99).normal(size=(200, 3))
    assert len(models) == len(wanted)
    for model, (settings, inputs, target) in zip(models, wanted):
        here = HistGradientBoostingRegressor(**settings).fit(inputs, target)
        np.testing.assert_array_equal(model.predict(probe), here.predict(probe))


def started_workers(count: int = 2) -> None:
    """Until its workers are ready, fit_each fits here: wait for them, so the fits below are theirs."""
    wait_until(lambda: all(worker.ready() for worker in fit_processes._workers(count)), 60, 'the workers to start')


def alive(pid: int) -> bool:
    try:
        state = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != 'Z'  # a zombie has exited; only its parent's wait is missing


@pytest.mark.parametrize('seed', [0, 1])
def test_workers_fit_the_models_this_process_fits_more_jobs_than_workers_included(seed):
    started_workers()
    wanted = jobs(seed, count=3)
    assert_same_models(fit_processes.fit_each(wanted, 2), wanted)


def test_a_killed_worker_is_replaced_and_the_fit_is_the_same():
    started_workers()
    victim = fit_processes._workers(2)[0]
    os.kill(victim.process.pid, signal.SIGKILL)
    victim.process.wait()
    wanted = jobs(3)
    assert_same_models(fit_processes.fit_each(wanted, 2), wanted)  # fitted here: its new worker is starting
    assert victim not in fit_processes._workers(2)
    started_workers()
    assert_same_models(fit_processes.fit_each(wanted, 2), wanted)  # by the new worker


def test_a_fit_that_fails_in_a_worker_raises_here_and_the_worker_goes_on():
    started_workers(1)
    bad = [({**SETTINGS, 'max_iter': 0}, *jobs(4)[0][1:])]
    with pytest.raises(ValueError, match='max_iter'):
        fit_processes.fit_each(bad, 1)
    wanted = jobs(5)
    assert_same_models(fit_processes.fit_each(wanted, 2), wanted)


OWNER = '''
import numpy as np, sys
from rl_agent.algorithms.fitted_q import fit_processes
rng = np.random.default_rng(0)
fit_processes.fit_each([({'max_iter': 3}, rng.normal(size=(100, 2)), rng.normal(size=100))] * 2, 2)
print(*[worker.process.pid for worker in fit_processes._workers(2)], flush=True)
if sys.argv[1] == 'wait':
    sys.stdin.read()
'''


@pytest.mark.parametrize('ending', ['exit', 'SIGKILL'])
def test_no_worker_outlives_its_owner(ending):
    owner = subprocess.Popen([sys.executable, '-c', OWNER, 'wait' if ending == 'SIGKILL' else 'exit'],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pids = [int(pid) for pid in owner.stdout.readline().split()]
    assert len(pids) == 2 and all(alive(pid) for pid in pids)
    if ending == 'SIGKILL':
        owner.kill()
    owner.wait(timeout=30)
    owner.stdin.close()
    owner.stdout.close()
    wait_until(lambda: not any(alive(pid) for pid in pids), 30, f'workers {pids} to exit after their owner\'s {ending}')
    errors = owner.stderr.read()  # the workers' stderr too: they may have been starting when it ended
    owner.stderr.close()
    assert 'Traceback' not in errors and 'Error' not in errors, errors
