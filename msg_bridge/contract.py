"""The contract between env, learner, replay, recorder and offline tools, without ROS.

Every row that crosses a process boundary is a float64 row in one of a few
column layouts: a step row (``env_index, episode, step, reward, terminated,
truncated, action[K], obs[D]``), an action row (``env_index, episode, step,
action[K]``), a replay batch row and a ground-truth row. This module is the
only place that spells those layouts and the env description (``EnvInfo``)
that gives them meaning: the codec (ROS messages), the transitions pairing,
the bags, the replay buffer, the learner and env sessions and the spec bridge
all build and check rows through it.

The validators check rows against the announced env description and return a
``RowFaults``: a mask of the good rows and, per kind of fault, a count and one
sentence naming the field and the value. A node keeps the good rows, drops the
rest and warns once per kind; a strict reader raises the first fault. No
ROS import here, so the pure cores can use the contract at full speed.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from msg_bridge.errors import InvalidMessage

__all__ = [
    'MAX_EXACT_ID', 'ENV_INDEX', 'EPISODE', 'STEP', 'REWARD', 'TERMINATED', 'TRUNCATED', 'ACTION',
    'STEP_COLUMNS', 'ACTION_COLUMNS', 'BATCH_REQUEST_COLUMNS', 'REPLAY_BATCH_COLUMNS', 'GROUND_TRUTH_COLUMNS',
    'ROW_LABEL', 'REQUEST_ROW_LABEL', 'TRANSITION_ROW_LABEL',
    'step_columns_label', 'action_columns_label', 'replay_batch_columns_label', 'parse_columns_label',
    'StepBatch', 'ActionBatch', 'GroundTruthBatch', 'EnvInfo', 'EnvRanges', 'RowFaults',
    'step_faults', 'action_faults', 'transition_faults', 'check_layout', 'split_step_rows',
]

MAX_EXACT_ID = 2**53
"""Ids travel as float64, which holds every integer below this exactly."""

ENV_INDEX, EPISODE, STEP, REWARD, TERMINATED, TRUNCATED, ACTION = range(7)
"""Column positions in a step row; ``ACTION`` is where ``action[K]`` starts, ``obs[D]`` follows it."""
STEP_COLUMNS = ('env_index', 'episode', 'step', 'reward', 'terminated', 'truncated')
"""Scalar columns of a step row, before ``action[K]`` and ``obs[D]``."""
ACTION_COLUMNS = ('env_index', 'episode', 'step')
"""Scalar columns of an action row, before ``action[K]``."""
BATCH_REQUEST_COLUMNS = ('client', 'request', 'batch_size')
"""Columns of the one row of a replay batch request."""
REPLAY_BATCH_COLUMNS = (
    'client', 'request', 'slot', 'weight', 'env_index', 'episode', 'reward', 'terminated', 'truncated'
)
"""Scalar columns of a replay batch row, before ``action[K]``, ``obs[D]`` and ``next_obs[D]``."""
GROUND_TRUTH_COLUMNS = ('env_index', 'episode', 'step', 'regret')
"""Columns of a ground-truth row: what the env knows about the move into step row (env_index, episode, step)."""
ROW_LABEL = 'env'
REQUEST_ROW_LABEL = 'request'
TRANSITION_ROW_LABEL = 'transition'
MAX_VECTOR_SIZE = 1 << 20
"""Widest action or observation vector a label may announce."""
_VECTOR = re.compile(r'^(\w+)\[(\d{1,8})\]$')


def step_columns_label(action_size: int, observation_size: int) -> str:
    return ','.join(STEP_COLUMNS + (f'action[{action_size}]', f'obs[{observation_size}]'))


def action_columns_label(action_size: int) -> str:
    return ','.join(ACTION_COLUMNS + (f'action[{action_size}]',))


def replay_batch_columns_label(action_size: int, observation_size: int) -> str:
    return ','.join(REPLAY_BATCH_COLUMNS + (
        f'action[{action_size}]', f'obs[{observation_size}]', f'next_obs[{observation_size}]'
    ))


def parse_columns_label(label: str, scalars: tuple[str, ...], vectors: tuple[str, ...], what: str) -> list[int]:
    """Check a column label such as ``env_index,...,action[1],obs[4]``; return the vector sizes.

    :raises InvalidMessage: naming the label and what was expected.
    """
    parts = label.split(',')
    if len(parts) != len(scalars) + len(vectors) or tuple(parts[: len(scalars)]) != scalars:
        expected = ','.join(scalars + tuple(f'{name}[n]' for name in vectors))
        raise InvalidMessage(f'{what}: layout.dim[1].label is {label[:200]!r}, expected {expected!r}',
                             kind='layout')
    sizes = []
    for part, name in zip(parts[len(scalars):], vectors):
        match = _VECTOR.match(part)
        if match is None or match.group(1) != name or int(match.group(2)) > MAX_VECTOR_SIZE:
            raise InvalidMessage(f'{what}: layout.dim[1].label column {part[:100]!r}, expected {name}[n] '
                                 f'with n <= {MAX_VECTOR_SIZE}', kind='layout')
        sizes.append(int(match.group(2)))
    return sizes


@dataclass(frozen=True)
class StepBatch:
    """One step of N envs, as the env publishes it (DESIGN rule 3).

    Row i is env ``env_index[i]`` at ``step[i]`` of ``episode[i]``: the
    observation it reached, the reward and flags of the transition into it, and
    the action that produced it (NaN on step 0, where no action led there).
    """

    env_index: np.ndarray
    episode: np.ndarray
    step: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    action: np.ndarray
    observation: np.ndarray
    rows: np.ndarray | None = field(default=None, compare=False, repr=False)
    """The (N, 6 + K + D) rows these columns are views of, when decoded."""

    def __len__(self) -> int:
        return len(self.env_index)

    def to_rows(self) -> np.ndarray:
        """The (N, 6 + K + D) float64 rows of the batch, as they travel."""
        count = len(self.env_index)
        action = np.asarray(self.action, dtype=np.float64).reshape(count, -1)
        observation = np.asarray(self.observation, dtype=np.float64).reshape(count, -1)
        scalars = np.column_stack(
            [self.env_index, self.episode, self.step, self.reward, self.terminated, self.truncated]
        ).astype(np.float64)
        return np.hstack([scalars.reshape(count, len(STEP_COLUMNS)), action, observation])


@dataclass(frozen=True)
class ActionBatch:
    """Actions for N envs, each naming the (episode, step) it answers."""

    env_index: np.ndarray
    episode: np.ndarray
    step: np.ndarray
    action: np.ndarray

    def __len__(self) -> int:
        return len(self.env_index)

    def select(self, mask: np.ndarray) -> ActionBatch:
        return ActionBatch(self.env_index[mask], self.episode[mask], self.step[mask], self.action[mask])


@dataclass(frozen=True)
class GroundTruthBatch:
    """What only the env knows about the last moves: the expected regret of each pull.

    Row i belongs to the step row ``(env_index[i], episode[i], step[i])``, the
    one that carries the action and reward of that pull. Envs that know no
    such truth (every env but the bandits) publish none.
    """

    env_index: np.ndarray
    episode: np.ndarray
    step: np.ndarray
    regret: np.ndarray

    def __len__(self) -> int:
        return len(self.env_index)


def _integer(value: object, name: str, what: str, low: int, high: int, optional: bool = False) -> None:
    if value is None and optional:
        return
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        allowed = f'an integer in [{low}, {high}]' + (' or null' if optional else '')
        raise InvalidMessage(f'{what}: {name} is {value!r}, expected {allowed}', kind='env_info invalid')


@dataclass(frozen=True)
class EnvInfo:
    """What a learner (or a bag reader) needs to know about the env behind a step topic.

    Published once, latched (transient local), as JSON in a ``std_msgs/String`` on
    ``rl/env_info``; a bag that records it names its env. Rows are checked
    against it: env indices in ``[first_env_index, env_limit)``, ``action[K]``
    and ``obs[D]`` of these sizes, discrete actions below ``num_actions`` and,
    for a tabular env, observations that are state indices below ``num_states``.
    """

    env: str
    num_envs: int
    observation_size: int
    action_size: int = 1
    first_env_index: int = 0
    num_actions: int | None = None
    num_states: int | None = None
    max_episode_steps: int | None = None
    seed: int | None = None
    options: dict = field(default_factory=dict)

    @property
    def env_limit(self) -> int:
        """One past the last env index this env node hosts."""
        return self.first_env_index + self.num_envs

    def same_problem(self, other: EnvInfo) -> bool:
        """Whether two env nodes serve the same MDP, so one learner can learn from both."""
        keys = ('env', 'observation_size', 'action_size', 'num_actions', 'num_states', 'options')
        return all(getattr(self, key) == getattr(other, key) for key in keys)

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, values: object, what: str = 'env_info') -> EnvInfo:
        """Build and check an env description from decoded JSON.

        :raises InvalidMessage: naming the key and value that break it.
        """
        if not isinstance(values, dict):
            raise InvalidMessage(f'{what}: expected a JSON object, got {type(values).__name__}',
                                 kind='env_info invalid')
        known = {item.name for item in fields(cls)}
        unknown = sorted(set(values) - known)
        missing = sorted(name for name in ('env', 'num_envs', 'observation_size') if name not in values)
        if unknown or missing:
            raise InvalidMessage(f'{what}: unknown keys {unknown}, missing keys {missing}', kind='env_info invalid')
        if not isinstance(values['env'], str):
            raise InvalidMessage(f'{what}: env is {values["env"]!r}, expected a string', kind='env_info invalid')
        if not isinstance(values.get('options', {}), dict):
            raise InvalidMessage(f'{what}: options is {values["options"]!r}, expected a mapping',
                                 kind='env_info invalid')
        _integer(values['num_envs'], 'num_envs', what, 1, 1 << 24)
        _integer(values['observation_size'], 'observation_size', what, 0, MAX_VECTOR_SIZE)
        _integer(values.get('action_size', 1), 'action_size', what, 1, MAX_VECTOR_SIZE)
        _integer(values.get('first_env_index', 0), 'first_env_index', what, 0, MAX_EXACT_ID - (1 << 25))
        for name in ('num_actions', 'num_states', 'max_episode_steps'):
            _integer(values.get(name), name, what, 1, 1 << 31, optional=True)
        _integer(values.get('seed'), 'seed', what, -(1 << 63), 1 << 64, optional=True)
        return cls(**values)

    @classmethod
    def from_json(cls, text: str, what: str = 'env_info') -> EnvInfo:
        """:raises InvalidMessage: when the text is not the JSON object EnvInfo describes."""
        try:
            values = json.loads(text)
        except (json.JSONDecodeError, RecursionError) as error:
            raise InvalidMessage(f'{what}: not JSON ({error}): {text[:200]!r}', kind='env_info invalid') from None
        return cls.from_dict(values, what)


class EnvRanges:
    """The env indices announced by the env nodes of one problem: a few ``[first, limit)`` ranges."""

    def __init__(self) -> None:
        self.ranges: list[tuple[int, int]] = []

    def add(self, info: EnvInfo) -> bool:
        """Take an env node's range; False when it was known already."""
        span = (info.first_env_index, info.env_limit)
        if span in self.ranges:
            return False
        self.ranges.append(span)
        return True

    @property
    def limit(self) -> int:
        """One past the highest announced env index."""
        return max((stop for _, stop in self.ranges), default=0)

    def contains(self, env_index: np.ndarray) -> np.ndarray:
        inside = np.zeros(len(env_index), dtype=bool)
        for start, stop in self.ranges:
            inside |= (env_index >= start) & (env_index < stop)
        return inside

    def __str__(self) -> str:
        return ', '.join(f'[{start}, {stop})' for start, stop in self.ranges) or 'none'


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

    def ids(self, values: np.ndarray, name: str) -> None:
        bad = ~((values >= 0) & (values < MAX_EXACT_ID) & (values == np.floor(values)))  # NaN is bad too
        self.add(f'{name} invalid', bad,
                 lambda row: f'{name} is {float(values[row])!r} in row {row}, expected an integer in [0, 2**53)')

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
    observation = rows[:, ACTION + action_size:]
    faults.finite(observation, 'obs')
    _observation_space(faults, observation, info, 'obs')
    return faults.result


def action_faults(rows: np.ndarray, info: EnvInfo | None = None, what: str = 'action message') -> RowFaults:
    """Check action rows (N, 3 + K): integral ids, actions finite and, when discrete, in range."""
    faults = _Faults(len(rows), what)
    faults.ids(rows[:, ENV_INDEX], 'env_index')
    faults.ids(rows[:, EPISODE], 'episode')
    faults.ids(rows[:, STEP], 'step')
    action = rows[:, len(ACTION_COLUMNS):]
    everywhere = np.ones(len(rows), dtype=bool)
    faults.finite(action, 'action')
    faults.discrete(action, 'action', info.num_actions if info else None, everywhere, 'action out of range')
    return faults.result


def transition_faults(transitions, info: EnvInfo | None, what: str = 'transitions') -> RowFaults:
    """Check transitions (a replay batch, a stored window) against the env: finite, actions and states in range.

    :param transitions: a ``msg_bridge.transitions.Transitions``.
    """
    faults = _Faults(len(transitions), what)
    everywhere = np.ones(len(transitions), dtype=bool)
    faults.finite(transitions.reward, 'reward')
    faults.finite(transitions.action, 'action')
    faults.discrete(transitions.action, 'action', info.num_actions if info else None, everywhere,
                    'action out of range')
    faults.finite(transitions.observation, 'obs')
    faults.finite(transitions.next_observation, 'next_obs')
    _observation_space(faults, transitions.observation, info, 'obs')
    _observation_space(faults, transitions.next_observation, info, 'next_obs')
    return faults.result


def split_step_rows(rows: np.ndarray, action_size: int) -> StepBatch:
    """Split rows that passed ``step_faults`` into the columns of a batch (views where possible)."""
    ids = rows[:, :STEP + 1].astype(np.int64)
    flags = rows[:, TERMINATED:TRUNCATED + 1] == 1.0
    return StepBatch(
        ids[:, ENV_INDEX], ids[:, EPISODE], ids[:, STEP], rows[:, REWARD], flags[:, 0], flags[:, 1],
        rows[:, ACTION:ACTION + action_size], rows[:, ACTION + action_size:], rows,
    )
