"""The learner's metrics: rows for ``rl/metrics`` and, when asked, TensorBoard scalars of the same numbers.

The columns are the contract's (``msg_bridge.contract.METRICS_COLUMNS``), so the
node, this writer and ``bag plot`` name them the same way. The TensorBoard tags
are CleanRL's flat names (``charts/episodic_return``, ``losses/td_loss``,
``charts/sps``); an episode's return and length are written at the step "n-th
finished episode", so the curve in TensorBoard is return per episode, as in
``bag plot``; the learner's counters and the agent's own update metrics at the
env step count. Event files go through ``tensorboard.summary.Writer``, the
TensorBoard package's numpy-only writer (no TensorFlow or torch); it is
imported only when a directory is given, so a learner without one starts as
fast as before. No ROS import here.
"""

from __future__ import annotations

import math

import numpy as np

from msg_bridge.contract import METRICS_COLUMNS
from msg_bridge.errors import ConfigError
from msg_bridge.outputs import check_writable
from rl_agent.algorithms import Explores
from rl_agent.episode_stats import FINISHED_COLUMNS
from rl_agent.learner_session import LearnerSession

__all__ = ['MetricsLog', 'EPISODE_TAGS', 'COUNTER_TAGS', 'open_writer']

EPISODE_TAGS = {'episode_return': 'charts/episodic_return', 'episode_length': 'charts/episodic_length'}
"""Columns written once per finished episode, at the episode's number (1, 2, ...)."""
COUNTER_TAGS = {'epsilon': 'charts/epsilon', 'loss': 'losses/loss', 'steps_per_second': 'charts/sps',
                'gaps': 'charts/gaps', 'dropped': 'charts/dropped'}
"""Columns written once per metrics message, at the env step count (NaN, an agent without it: not written)."""
_COUNTERS = METRICS_COLUMNS[len(FINISHED_COLUMNS):]
_COLUMN = {name: index for index, name in enumerate(METRICS_COLUMNS)}


def open_writer(directory: str, what: str):
    """A ``tensorboard.summary.Writer`` into ``directory``, proven writable first (ConfigError naming ``what``)."""
    check_writable(directory, what, directory=True)
    from tensorboard.summary import Writer  # a second of imports, paid only by runs that write event files

    try:
        return Writer(directory)
    except OSError as error:
        raise ConfigError(f'{what}: cannot write event files in {directory} ({error.strerror or error})') from None


class MetricsLog:
    """:param tensorboard_dir: where event files go; empty: nowhere."""

    def __init__(self, tensorboard_dir: str = '', what: str = 'parameter tensorboard_dir') -> None:
        self.writer = open_writer(tensorboard_dir, what) if tensorboard_dir else None
        self.episodes = 0

    def rows(self, session: LearnerSession, dropped: int) -> np.ndarray:
        """The metrics rows of the episodes the session's last step message finished (none: zero rows)."""
        finished = session.stats.take_finished()
        if not len(finished):
            return np.empty((0, len(METRICS_COLUMNS)))
        rows = np.empty((len(finished), len(METRICS_COLUMNS)))
        rows[:, :len(FINISHED_COLUMNS)] = finished
        rows[:, len(FINISHED_COLUMNS):] = [self._counter(session, name, dropped) for name in _COUNTERS]
        if self.writer is not None:
            self._write(rows, session)
        self.episodes += len(rows)
        return rows

    @staticmethod
    def _counter(session: LearnerSession, name: str, dropped: int) -> float:
        if name == 'env_steps':
            return float(session.stats.steps)
        if name == 'epsilon':
            explores = session.plan.train and session.entry.offers(Explores)  # the last batch's too
            return float(session.agent.epsilon) if explores else math.nan
        if name == 'loss':
            losses = [value for key, value in session.last_update.items() if key.startswith('losses/')]
            return float(losses[0]) if losses else math.nan
        if name == 'steps_per_second':
            return session.stats.steps / max(session.seconds_since_first_step(), 1e-9)
        if name == 'gaps':
            return float(session.builder.gaps.missing)
        return float(dropped)

    def _write(self, rows: np.ndarray, session: LearnerSession) -> None:
        for number, row in enumerate(rows, start=self.episodes + 1):
            for column, tag in EPISODE_TAGS.items():
                self.writer.add_scalar(tag, row[_COLUMN[column]], number)
        steps = session.stats.steps
        for column, tag in COUNTER_TAGS.items():
            value = rows[-1, _COLUMN[column]]
            if not math.isnan(value):
                self.writer.add_scalar(tag, value, steps)
        for tag, value in session.last_update.items():
            self.writer.add_scalar(tag, value, steps)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
