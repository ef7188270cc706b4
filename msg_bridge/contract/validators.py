"""Validators: rows checked against the layout and the env description, faults counted by kind.

Every check of a row lives here: step, action, transition, replay request,
replay batch and ground-truth rows; the codec only moves rows in and out of
messages and checks their framing (dimensions, labels, sizes).

Each validator returns a ``RowFaults``: a mask of the good rows and, per kind
of fault, a count and one sentence naming the field, the row and the value. A
node keeps the good rows, drops the rest and warns once per kind; a strict
reader raises the first fault.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from msg_bridge.contract.env_info import EnvInfo, EnvRanges
from msg_bridge.contract.layouts import (
    ACTION,
    ACTION_COLUMNS,
    ACTION_TRAILING,
    BATCH_REQUEST_COLUMNS,
    ENV_INDEX,
    EPISODE,
    EXPLORATION,
    GROUND_TRUTH_COLUMNS,
    MAX_EXACT_ID,
    PROPENSITY,
    REPLAY_BATCH_COLUMNS,
    REWARD,
    STEP,
    TERMINATED,
    TRUNCATED,
)
from msg_bridge.contract.quick_checks import PROBABILITY_SLACK, actions_clean, steps_clean
from msg_bridge.errors import InvalidMessage


@dataclass
class RowFaults:
    """What a validator found: ``ok`` marks the good rows; per kind, a count and the first explanation."""

    ok: np.ndarray
    counts: dict[str, int] = field(default_factory=dict)
    first: dict[str, str] = field(default_factory=dict)

    def __bool__(self) -> bool:
        return bool(self.counts)

    def raise_first(self) -> None:
        """:raises InvalidMessage: the first fault found, if any."""
        for kind, text in self.first.items():
            raise InvalidMessage(text, kind=kind)


class _Faults:
    """Collects the bad rows of each kind for one validator call."""

    def __init__(self, count: int, what: str) -> None:
        self.result = RowFaults(np.ones(count, dtype=bool))
        self.what = what

    def add(self, kind: str, bad: np.ndarray, explain: Callable[[int], str]) -> None:
        """Mark the rows ``bad`` (a row mask) as faulty of ``kind``, unless an earlier kind already did."""
        bad = bad & self.result.ok
        if not bad.any():
            return
        row = int(np.argmax(bad))
        self.result.ok &= ~bad
        self.result.counts[kind] = int(np.count_nonzero(bad))
        self.result.first[kind] = f'{self.what}: {explain(row)}'

    def ids(self, values: np.ndarray, name: str, upper: int | None = None) -> None:
        """Rows whose ``values`` are not integers in [0, upper), and never at or past ``MAX_EXACT_ID``."""
        limit = MAX_EXACT_ID if upper is None else min(upper, MAX_EXACT_ID)
        bad = ~((values >= 0) & (values < limit) & (values == np.floor(values)))  # NaN is bad too
        allowed = '2**53' if upper is None else str(upper)
        self.add(f'{name} invalid', bad,
                 lambda row: f'{name} is {float(values[row])!r} in row {row}, expected an integer in [0, {allowed})')

    def flags(self, values: np.ndarray, name: str) -> None:
        self.add(f'{name} not a flag', (values != 0.0) & (values != 1.0),
                 lambda row: f'{name} is {float(values[row])!r} in row {row}, expected 0 or 1')

    def finite(self, values: np.ndarray, name: str, rows: np.ndarray | None = None) -> None:
        """Rows whose ``values`` (one or more columns) hold NaN or infinity; only ``rows`` when given."""
        bad = ~_per_row(np.isfinite(values))
        if rows is not None:
            bad &= rows
        self.add(f'{name} not finite', bad,
                 lambda row: f'{name} in row {row} is {_first_bad(values[row])!r}, expected finite numbers')

    def discrete(self, values: np.ndarray, name: str, limit: int | None, rows: np.ndarray, kind: str) -> None:
        """Rows (of ``rows``) whose ``values`` are not integers in [0, limit)."""
        if limit is None:
            return
        inside = (values >= 0) & (values < limit) & (values == np.floor(values))
        bad = rows & ~_per_row(inside)
        self.add(kind, bad, lambda row: f'{name} in row {row} is {values[row].tolist()!r}, '
                                        f'expected an integer in [0, {limit})')

    def bounded(self, values: np.ndarray, name: str, info: EnvInfo | None, rows: np.ndarray) -> None:
        """Rows (of ``rows``) whose continuous ``values`` leave the env's action box (NaN is the finite check's)."""
        if info is None or info.action_low is None or values.shape[1] != len(info.action_low):
            return
        low, high = np.asarray(info.action_low), np.asarray(info.action_high)
        outside = (values < low) | (values > high)
        bad = rows & outside.any(axis=1)
        self.add('action out of bounds', bad, lambda row: f'{name} in row {row} is {values[row].tolist()!r}, '
                                                          f'expected within [{info.action_low}, {info.action_high}]')


def _per_row(holds: np.ndarray) -> np.ndarray:
    """Whether a condition holds in every column of each row, for one column or several."""
    return holds if holds.ndim == 1 else holds.all(axis=1)


def _first_bad(values: np.ndarray) -> float:
    values = np.atleast_1d(values)
    return float(values[~np.isfinite(values)][0])


def check_layout(action_size: int, observation_size: int | None, info: EnvInfo | None, what: str) -> None:
    """The vector sizes a message announces must be the env's.

    :raises InvalidMessage: of kind ``layout differs from env_info``.
    """
    if info is None:
        return
    if action_size != info.action_size or observation_size not in (None, info.observation_size):
        got = f'action[{action_size}]' + ('' if observation_size is None else f', obs[{observation_size}]')
        expected = f'action[{info.action_size}]' + ('' if observation_size is None else
                                                     f', obs[{info.observation_size}]')
        raise InvalidMessage(f'{what}: columns {got}, but env_info of {info.env!r} announces {expected}',
                             kind='layout differs from env_info')


def _env_range(faults: _Faults, env_index: np.ndarray, info: EnvInfo | None, envs: EnvRanges | None) -> None:
    if envs is not None:
        inside, allowed = envs.contains(env_index), str(envs)
    elif info is not None:
        inside = (env_index >= info.first_env_index) & (env_index < info.env_limit)
        allowed = f'[{info.first_env_index}, {info.env_limit})'
    else:
        return
    faults.add('env_index out of range', ~inside,
               lambda row: f'env_index is {float(env_index[row])!r} in row {row}, outside the announced {allowed}')


def _observation_space(faults: _Faults, observation: np.ndarray, info: EnvInfo | None, name: str) -> None:
    if info is None or info.num_states is None:
        return
    faults.discrete(observation, name, info.num_states, np.ones(len(observation), dtype=bool),
                    f'{name} outside the space')


def step_faults(rows: np.ndarray, action_size: int, info: EnvInfo | None = None, envs: EnvRanges | None = None,
                what: str = 'step message') -> RowFaults:
    """Check step rows (N, 6 + K + D), each against the layout and, when given, the env description.

    :param envs: the env index ranges to accept (a learner hearing several env nodes); else ``info``'s own.
    """
    if steps_clean(rows, action_size, info, envs):
        return RowFaults(np.ones(len(rows), dtype=bool))
    faults = _Faults(len(rows), what)
    faults.ids(rows[:, ENV_INDEX], 'env_index')
    faults.ids(rows[:, EPISODE], 'episode')
    faults.ids(rows[:, STEP], 'step')
    _env_range(faults, rows[:, ENV_INDEX], info, envs)
    faults.finite(rows[:, REWARD], 'reward')
    faults.flags(rows[:, TERMINATED], 'terminated')
    faults.flags(rows[:, TRUNCATED], 'truncated')
    action = rows[:, ACTION:ACTION + action_size]
    first = rows[:, STEP] == 0
    reset_broken = first & (~np.isnan(action).all(axis=1) | rows[:, REWARD:TRUNCATED + 1].any(axis=1))
    faults.add('step 0 not a reset', reset_broken,
               lambda row: f'row {row} is step 0 but has an action, a reward or a flag '
                           '(step 0 has action NaN, reward 0, neither terminated nor truncated)')
    faults.finite(action, 'action', ~first)
    faults.discrete(action, 'action', info.num_actions if info else None, ~first, 'action out of range')
    faults.bounded(action, 'action', info, ~first)
    observation = rows[:, ACTION + action_size:]
    faults.finite(observation, 'obs')
    _observation_space(faults, observation, info, 'obs')
    return faults.result


def _propensity_bad(propensity: np.ndarray, info: EnvInfo | None) -> np.ndarray:
    """Rows whose propensity is neither NaN (unknown) nor a finite number >= 0 (<= 1 for discrete actions)."""
    limit = 1.0 + PROBABILITY_SLACK if info is not None and info.num_actions is not None else np.inf
    return ~(np.isnan(propensity) | ((propensity >= 0.0) & (propensity <= limit) & np.isfinite(propensity)))


def _exploration_bad(exploration: np.ndarray) -> np.ndarray:
    """Rows whose exploration rate is neither NaN (unknown) nor in [0, 1]."""
    return ~(np.isnan(exploration) | ((exploration >= 0.0) & (exploration <= 1.0)))


def action_faults(rows: np.ndarray, info: EnvInfo | None = None, what: str = 'action message') -> RowFaults:
    """Check action rows (N, 3 + K + 2): integral ids, actions finite and, when discrete, in range, the
    propensity NaN (unknown) or a number >= 0, at most 1 for discrete actions, and the exploration rate NaN
    (unknown) or in [0, 1]."""
    if actions_clean(rows, info):
        return RowFaults(np.ones(len(rows), dtype=bool))
    faults = _Faults(len(rows), what)
    faults.ids(rows[:, ENV_INDEX], 'env_index')
    faults.ids(rows[:, EPISODE], 'episode')
    faults.ids(rows[:, STEP], 'step')
    action = rows[:, len(ACTION_COLUMNS):-len(ACTION_TRAILING)]
    everywhere = np.ones(len(rows), dtype=bool)
    faults.finite(action, 'action')
    faults.discrete(action, 'action', info.num_actions if info else None, everywhere, 'action out of range')
    faults.bounded(action, 'action', info, everywhere)
    propensity, exploration = rows[:, PROPENSITY], rows[:, EXPLORATION]
    upper = 'a probability, in [0, 1]' if info is not None and info.num_actions is not None else 'at least 0'
    faults.add('propensity invalid', _propensity_bad(propensity, info),
               lambda row: f'propensity is {float(propensity[row])!r} in row {row}, expected NaN (unknown) or '
                           f'{upper}')
    faults.add('exploration invalid', _exploration_bad(exploration),
               lambda row: f'exploration is {float(exploration[row])!r} in row {row}, expected NaN (unknown) or '
                           'a rate in [0, 1]')
    return faults.result


def transition_faults(transitions, info: EnvInfo | None, what: str = 'transitions') -> RowFaults:
    """Check transitions (a replay batch, a stored window) against the env: finite, actions and states in range.

    :param transitions: a ``msg_bridge.transitions.Transitions``.
    """
    faults = _Faults(len(transitions), what)
    _transitions(faults, transitions.reward, transitions.action, transitions.observation,
                 transitions.next_observation, info)
    return faults.result


def _transitions(faults: _Faults, reward: np.ndarray, action: np.ndarray, observation: np.ndarray,
                 next_observation: np.ndarray, info: EnvInfo | None) -> None:
    everywhere = np.ones(len(reward), dtype=bool)
    faults.finite(reward, 'reward')
    faults.finite(action, 'action')
    faults.discrete(action, 'action', info.num_actions if info else None, everywhere, 'action out of range')
    faults.bounded(action, 'action', info, everywhere)
    faults.finite(observation, 'obs')
    faults.finite(next_observation, 'next_obs')
    _observation_space(faults, observation, info, 'obs')
    _observation_space(faults, next_observation, info, 'next_obs')


def request_faults(rows: np.ndarray, max_batch_size: int | None = None,
                   what: str = 'replay request message') -> RowFaults:
    """Check batch request rows: integral client and request ids, a batch size of at most ``max_batch_size``."""
    faults = _Faults(len(rows), what)
    column = dict(zip(BATCH_REQUEST_COLUMNS, rows.T))
    faults.ids(column['client'], 'client')
    faults.ids(column['request'], 'request')
    faults.ids(column['batch_size'], 'batch_size', None if max_batch_size is None else max_batch_size + 1)
    return faults.result


def replay_batch_faults(rows: np.ndarray, action_size: int, info: EnvInfo | None = None,
                        what: str = 'replay batch message') -> RowFaults:
    """Check replay batch rows (N, 9 + K + 2D): ids, one (client, request) for all, flags, and the transitions.

    With ``info``, every transition must fit the env (``transition_faults``' checks).
    """
    faults = _Faults(len(rows), what)
    column = dict(zip(REPLAY_BATCH_COLUMNS, rows.T))
    faults.ids(column['client'], 'client')
    faults.ids(column['request'], 'request')
    if len(rows):
        mixed = (column['client'] != column['client'][0]) | (column['request'] != column['request'][0])
        faults.add('rows', mixed, lambda _: 'rows answer different (client, request) pairs')
    faults.ids(column['slot'], 'slot')
    faults.finite(column['weight'], 'weight')
    faults.finite(rows[:, REPLAY_BATCH_COLUMNS.index('reward'):], 'reward, action, obs and next_obs')
    faults.flags(column['terminated'], 'terminated')
    faults.flags(column['truncated'], 'truncated')
    faults.ids(column['env_index'], 'env_index')
    faults.ids(column['episode'], 'episode')
    start = len(REPLAY_BATCH_COLUMNS)
    observation_size = (rows.shape[1] - start - action_size) // 2
    action, vectors = rows[:, start:start + action_size], rows[:, start + action_size:]
    _transitions(faults, column['reward'], action, vectors[:, :observation_size], vectors[:, observation_size:],
                 info)
    return faults.result


def ground_truth_faults(rows: np.ndarray, num_envs: int | None = None,
                        what: str = 'ground truth message') -> RowFaults:
    """Check ground-truth rows: a finite regret, integral ids, env indices below ``num_envs`` when given."""
    faults = _Faults(len(rows), what)
    column = dict(zip(GROUND_TRUTH_COLUMNS, rows.T))
    faults.finite(column['regret'], 'regret')
    faults.ids(column['env_index'], 'env_index', num_envs)
    faults.ids(column['episode'], 'episode')
    faults.ids(column['step'], 'step')
    return faults.result
