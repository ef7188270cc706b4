"""Boosted models of several actions fitted side by side in worker processes, one core each.

Why processes: on a few thousand rows, scikit-learn's histogram-based
boosting spends most of a fit in its tree grower's Python, which holds the
GIL, so two threads fitting two actions' models take longer than one thread
fitting both, while two processes take about half. Each fit is the same
deterministic call as in this process; only where it runs differs, so the
fitted models are the same.

A worker is a fresh interpreter running this module's ``_serve``, which
reads a job (settings, inputs, target) from its stdin and writes the fitted
model to its stdout, both pickled. Nothing of the calling process is forked
or re-imported (safe in a ROS node whose middleware runs threads, and in a
script without a ``__main__`` guard). A process starts its workers on first
use and keeps them for every later fit; until they have imported
scikit-learn (about a second) the fits run here, so a short run is never
slower for their start. They ignore SIGINT, so a Ctrl-C is handled by their
owner alone, and they exit when their stdin closes: at the owner's exit, or
its death. A worker that dies is dropped and its fit runs here instead.
"""

from __future__ import annotations

import atexit
import os
import pickle
import select
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np

__all__ = ['fit_boosting', 'fit_each']

PACKAGE_ROOT = Path(__file__).resolve().parents[3]
"""The directory holding ``rl_agent``: on the workers' path whatever the owner's path is."""
READY = b'R'
ONE_THREAD = {'OMP_NUM_THREADS': '1'}
"""A worker's OpenMP: one thread, as the workers share the cores (two OpenMP teams on one core each wait
out the other's time slice at every barrier: seconds instead of 50 ms a fit)."""


def fit_boosting(settings: dict, inputs: np.ndarray, target: np.ndarray):
    """One scikit-learn histogram-based boosting model fitted on (inputs, target): what a worker runs."""
    from sklearn.ensemble import HistGradientBoostingRegressor

    return HistGradientBoostingRegressor(**settings).fit(inputs, target)


class Worker:
    """One worker process and its two pipes."""

    def __init__(self) -> None:
        path = os.pathsep.join(filter(None, [str(PACKAGE_ROOT), os.environ.get('PYTHONPATH')]))
        command = [sys.executable, '-c', f'from {__name__} import _serve; _serve()']
        self.process = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                        env={**os.environ, 'PYTHONPATH': path, **ONE_THREAD})
        self.started = False

    def ready(self) -> bool:
        """Whether it has imported scikit-learn (said by one byte), without waiting for it."""
        if not self.started and select.select([self.process.stdout], [], [], 0)[0]:
            self.started = self.process.stdout.read(1) == READY
        return self.started

    def send(self, job: tuple) -> None:
        pickle.dump(job, self.process.stdin, protocol=pickle.HIGHEST_PROTOCOL)
        self.process.stdin.flush()

    def receive(self):
        succeeded, value = pickle.load(self.process.stdout)
        if not succeeded:
            raise value
        return value

    def stop(self) -> None:
        for pipe in (self.process.stdin, self.process.stdout):
            try:
                pipe.close()
            except OSError:  # a dead worker's unflushed stdin
                pass
        try:
            self.process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()


_WORKERS: dict[int, list[Worker]] = {}


def _workers(count: int) -> list[Worker]:
    """This process's workers, the dead replaced, started up to ``count`` (a forked child starts its own)."""
    workers = _WORKERS.setdefault(os.getpid(), [])
    for dead in [worker for worker in workers if worker.process.poll() is not None]:
        _drop(dead)
    while len(workers) < count:
        workers.append(Worker())
    return workers[:count]


def _drop(worker: Worker) -> None:
    _WORKERS[os.getpid()].remove(worker)
    worker.stop()


@atexit.register
def _stop_all() -> None:
    for worker in _WORKERS.pop(os.getpid(), []):
        worker.stop()


def fit_each(jobs: list[tuple[dict, np.ndarray, np.ndarray]], workers: int) -> list:
    """``fit_boosting`` of each (settings, inputs, target), on up to ``workers`` processes, in order.

    In waves of one job a worker, each sent whole before any answer is read, so no pipe can fill both ways.
    """
    try:
        started = _workers(min(workers, len(jobs)))
    except OSError:  # no interpreter to start (an embedded Python), no processes left: the fits run here
        started = []
    if not started or not all(worker.ready() for worker in started):
        return [fit_boosting(*job) for job in jobs]
    models: list = []
    for start in range(0, len(jobs), len(started)):
        wave = jobs[start:start + len(started)]
        sent = []
        for worker, job in zip(started, wave):
            try:
                worker.send(job)
                sent.append(worker)
            except OSError:  # BrokenPipeError: it died
                _drop(worker)
                sent.append(None)
        for worker, job in zip(sent, wave):
            models.append(_answer(worker, job))
    return models


def _answer(worker: Worker | None, job: tuple):
    if worker is not None:
        try:
            return worker.receive()
        except (EOFError, OSError, pickle.UnpicklingError):  # it died mid-fit
            _drop(worker)
    return fit_boosting(*job)


def _serve() -> None:
    """A worker's loop: a job in, its model (or its exception) out, until stdin closes."""
    import sklearn.ensemble  # noqa: F401 - before saying it is ready

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    answers = os.fdopen(os.dup(1), 'wb')
    os.dup2(2, 1)  # anything else printed goes to stderr, not into the answers
    _say(answers, READY)
    jobs = sys.stdin.buffer
    while True:
        try:
            job = pickle.load(jobs)
        except EOFError:
            return
        try:
            answer = (True, fit_boosting(*job))
        except Exception as error:  # noqa: BLE001 - raised again in the owner, as an in-process fit would
            answer = (False, error)
        _say(answers, pickle.dumps(answer, protocol=pickle.HIGHEST_PROTOCOL))


def _say(answers, data: bytes) -> None:
    """Write to the owner; if it is gone (done before this worker started, killed, failed), exit quietly."""
    try:
        answers.write(data)
        answers.flush()
    except BrokenPipeError:
        os._exit(0)  # nothing left to flush, nobody to tell

