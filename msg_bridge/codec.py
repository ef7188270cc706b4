"""The one codec between numpy arrays and the ros2_rl messages.

Both messages are ``std_msgs/msg/Float64MultiArray`` (standard types only, so
``ros2 topic echo``, rosbag2 and Foxglove show them) holding a row per env and a
self-describing layout: ``dim[0]`` is labelled ``env`` and counts the rows,
``dim[1]`` names the columns, e.g.
``env_index,episode,step,reward,terminated,truncated,action[1],obs[4]``.
Float64 holds every id exactly (below 2**53), so decode(encode(x)) == x.

This module is the only place that knows those layouts: nodes, the recorder,
the player and the offline trainer all go through it.
"""

from __future__ import annotations

import array
import json
import re
from dataclasses import asdict, dataclass, field

import numpy as np
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String

from msg_bridge.errors import InvalidMessage
from msg_bridge.transitions import Transitions

__all__ = [
    'STEP_COLUMNS',
    'ACTION_COLUMNS',
    'StepBatch',
    'ActionBatch',
    'step_columns_label',
    'action_columns_label',
    'encode_step',
    'decode_step',
    'step_array',
    'step_from_array',
    'encode_action',
    'decode_action',
    'EnvInfo',
    'encode_env_info',
    'decode_env_info',
    'BATCH_REQUEST_COLUMNS',
    'REPLAY_BATCH_COLUMNS',
    'BatchRequest',
    'ReplayBatch',
    'encode_batch_request',
    'decode_batch_request',
    'replay_batch_columns_label',
    'encode_replay_batch',
    'decode_replay_batch',
    'GROUND_TRUTH_COLUMNS',
    'GroundTruthBatch',
    'encode_ground_truth',
    'decode_ground_truth',
]

STEP_COLUMNS = ('env_index', 'episode', 'step', 'reward', 'terminated', 'truncated')
"""Scalar columns of a step row, before ``action[K]`` and ``obs[D]``."""
ACTION_COLUMNS = ('env_index', 'episode', 'step')
"""Scalar columns of an action row, before ``action[K]``."""
ROW_LABEL = 'env'
MAX_EXACT_ID = 2**53
_VECTOR = re.compile(r'^(\w+)\[(\d+)\]$')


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


@dataclass(frozen=True)
class ActionBatch:
    """Actions for N envs, each naming the (episode, step) it answers."""

    env_index: np.ndarray
    episode: np.ndarray
    step: np.ndarray
    action: np.ndarray

    def __len__(self) -> int:
        return len(self.env_index)


def step_columns_label(action_size: int, observation_size: int) -> str:
    return ','.join(STEP_COLUMNS + (f'action[{action_size}]', f'obs[{observation_size}]'))


def action_columns_label(action_size: int) -> str:
    return ','.join(ACTION_COLUMNS + (f'action[{action_size}]',))


def _message(rows: np.ndarray, columns_label: str, row_label: str = ROW_LABEL) -> Float64MultiArray:
    count, width = rows.shape
    msg = Float64MultiArray()
    msg.layout.dim = [
        MultiArrayDimension(label=row_label, size=count, stride=count * width),
        MultiArrayDimension(label=columns_label, size=width, stride=width),
    ]
    msg.layout.data_offset = 0
    # array.array from bytes skips the per-element checks of the generated setter.
    msg.data = array.array('d', np.ascontiguousarray(rows, dtype=np.float64).tobytes())
    return msg


def _parse_columns(label: str, scalars: tuple[str, ...], vectors: tuple[str, ...], what: str) -> list[int]:
    """Check a column label and return the sizes of its vector columns."""
    parts = label.split(',')
    expected = len(scalars) + len(vectors)
    if len(parts) != expected or tuple(parts[: len(scalars)]) != scalars:
        raise InvalidMessage(
            f'{what}: layout.dim[1].label is {label!r}, expected '
            f'{",".join(scalars + tuple(v + "[n]" for v in vectors))!r}'
        )
    sizes = []
    for part, name in zip(parts[len(scalars):], vectors):
        match = _VECTOR.match(part)
        if match is None or match.group(1) != name:
            raise InvalidMessage(f'{what}: layout.dim[1].label column {part!r}, expected {name}[n]')
        sizes.append(int(match.group(2)))
    return sizes


def _rows(msg: Float64MultiArray, scalars: tuple[str, ...], vectors: tuple[str, ...], what: str,
          row_label: str = ROW_LABEL):
    dims = msg.layout.dim
    if len(dims) != 2:
        raise InvalidMessage(f'{what}: layout.dim has {len(dims)} dimensions, expected 2 (env, columns)')
    if dims[0].label != row_label:
        raise InvalidMessage(f'{what}: layout.dim[0].label is {dims[0].label!r}, expected {row_label!r}')
    sizes = _parse_columns(dims[1].label, scalars, vectors, what)
    count, width = dims[0].size, dims[1].size
    if width != len(scalars) + sum(sizes):
        raise InvalidMessage(
            f'{what}: layout.dim[1].size is {width}, but the columns {dims[1].label!r} need '
            f'{len(scalars) + sum(sizes)}'
        )
    if msg.layout.data_offset != 0:
        raise InvalidMessage(f'{what}: layout.data_offset is {msg.layout.data_offset}, expected 0')
    if dims[0].stride != count * width or dims[1].stride != width:
        raise InvalidMessage(
            f'{what}: layout strides are ({dims[0].stride}, {dims[1].stride}), '
            f'expected ({count * width}, {width})'
        )
    data = np.frombuffer(msg.data, dtype=np.float64) if len(msg.data) else np.empty(0)
    if data.size != count * width:
        raise InvalidMessage(f'{what}: data has {data.size} values, layout says {count} x {width}')
    return data.reshape(count, width), sizes


def _ids(rows: np.ndarray, column: int, name: str, what: str, upper: int | None = None) -> np.ndarray:
    values = rows[:, column]
    bad = ~np.isfinite(values) | (values < 0) | (values >= MAX_EXACT_ID) | (values != np.floor(values))
    if upper is not None:
        bad |= values >= upper
    if bad.any():
        row = int(np.argmax(bad))
        allowed = f'an integer in [0, {upper})' if upper is not None else 'a non-negative integer'
        raise InvalidMessage(f'{what}: {name} is {float(values[row])!r} in row {row}, expected {allowed}',
                             kind=f'{name} invalid')
    return values.astype(np.int64)


def _flags(rows: np.ndarray, column: int, name: str, what: str) -> np.ndarray:
    values = rows[:, column]
    bad = (values != 0.0) & (values != 1.0)
    if bad.any():
        row = int(np.argmax(bad))
        raise InvalidMessage(f'{what}: {name} is {float(values[row])!r} in row {row}, expected 0 or 1',
                             kind=f'{name} not a flag')
    return values == 1.0


def _check_finite(values: np.ndarray, name: str, what: str) -> None:
    bad = ~np.isfinite(values)
    if bad.any():
        row = int(np.argwhere(bad)[0][0])
        raise InvalidMessage(f'{what}: {name} in row {row} is {float(values[bad][0])!r}, expected a finite number',
                             kind=f'{name} not finite')


def _check_actions(action: np.ndarray, num_actions: int | None, name: str, what: str) -> None:
    """Discrete actions are integers in [0, num_actions); NaN is checked by the caller."""
    if num_actions is None:
        return
    bad = (action < 0) | (action >= num_actions) | (action != np.floor(action))
    if bad.any():
        row = int(np.argwhere(bad)[0][0])
        raise InvalidMessage(
            f'{what}: {name} in row {row} is {float(action[bad][0])!r}, expected an integer in [0, {num_actions})',
            kind=f'{name} out of range',
        )


def step_array(batch: StepBatch) -> np.ndarray:
    """The (N, 6 + K + D) float64 rows of a step batch, as they travel."""
    count = len(batch.env_index)
    action = np.asarray(batch.action, dtype=np.float64).reshape(count, -1)
    observation = np.asarray(batch.observation, dtype=np.float64).reshape(count, -1)
    scalars = np.column_stack(
        [batch.env_index, batch.episode, batch.step, batch.reward, batch.terminated, batch.truncated]
    ).astype(np.float64)
    return np.hstack([scalars.reshape(count, len(STEP_COLUMNS)), action, observation])


def encode_step(batch: StepBatch) -> Float64MultiArray:
    """Build the step message of a batch."""
    count = len(batch.env_index)
    action_size = np.asarray(batch.action).reshape(count, -1).shape[1] if count else np.shape(batch.action)[-1]
    obs_size = (
        np.asarray(batch.observation).reshape(count, -1).shape[1] if count else np.shape(batch.observation)[-1]
    )
    rows = step_array(batch) if count else np.empty((0, len(STEP_COLUMNS) + action_size + obs_size))
    return _message(rows, step_columns_label(action_size, obs_size))


def _valid_actions(action: np.ndarray, num_actions: int | None) -> bool:
    if num_actions is None:
        return bool(np.isfinite(action).all())
    return bool(((action >= 0) & (action < num_actions) & (action == np.floor(action))).all())


def _valid_step_rows(rows: np.ndarray, action_size: int, num_envs: int | None, num_actions: int | None) -> bool:
    """One vectorized pass that accepts well-formed rows; the slow checks only explain a rejection."""
    ids = rows[:, :3]
    flags = rows[:, 4:6]
    start = len(STEP_COLUMNS)
    first = rows[:, 2] == 0
    action = rows[:, start:start + action_size]
    return bool(
        (ids >= 0).all() and (ids < MAX_EXACT_ID).all() and (ids == np.floor(ids)).all()
        and (num_envs is None or (rows[:, 0] < num_envs).all())
        and ((flags == 0.0) | (flags == 1.0)).all()
        and np.isfinite(rows[:, 3]).all() and np.isfinite(rows[:, start + action_size:]).all()
        and (not first.any() or (np.isnan(action[first]).all() and not rows[first, 3:6].any()))
        and (first.all() or _valid_actions(action[~first], num_actions))
    )


def _explain_step_rows(
    rows: np.ndarray, action_size: int, num_envs: int | None, num_actions: int | None, what: str
) -> None:
    """Raise InvalidMessage naming the first field of the rows that breaks the layout."""
    _ids(rows, 0, 'env_index', what, num_envs)
    _ids(rows, 1, 'episode', what)
    step = _ids(rows, 2, 'step', what)
    _check_finite(rows[:, 3], 'reward', what)
    _flags(rows, 4, 'terminated', what)
    _flags(rows, 5, 'truncated', what)
    start = len(STEP_COLUMNS)
    action = rows[:, start:start + action_size]
    first = step == 0
    if (~np.isnan(action[first])).any():
        raise InvalidMessage(f'{what}: action on step 0 must be NaN (no action led to a reset)')
    if rows[first, 3:6].any():
        raise InvalidMessage(f'{what}: step 0 must have reward 0 and neither terminated nor truncated')
    _check_finite(action[~first], 'action', what)
    _check_actions(action[~first], num_actions, 'action', what)
    _check_finite(rows[:, start + action_size:], 'obs', what)


def step_from_array(
    rows: np.ndarray, action_size: int, *, num_envs: int | None = None, num_actions: int | None = None,
    what: str = 'step message',
) -> StepBatch:
    """Validate rows laid out as ``step_array`` gives them and split them into a batch."""
    if not _valid_step_rows(rows, action_size, num_envs, num_actions):
        _explain_step_rows(rows, action_size, num_envs, num_actions, what)
        raise InvalidMessage(f'{what}: rows do not follow the step layout')
    start = len(STEP_COLUMNS)
    ids = rows[:, :3].astype(np.int64)
    flags = rows[:, 4:6] == 1.0
    return StepBatch(
        ids[:, 0], ids[:, 1], ids[:, 2], rows[:, 3], flags[:, 0], flags[:, 1],
        rows[:, start:start + action_size], rows[:, start + action_size:], rows,
    )


def decode_step(
    msg: Float64MultiArray, *, num_envs: int | None = None, num_actions: int | None = None
) -> StepBatch:
    """Parse and validate a step message.

    :param num_envs: when given, env_index must be below it.
    :param num_actions: when given, actions must be integers below it.
    :raises InvalidMessage: naming the field and value that break the layout.
    """
    what = 'step message'
    rows, (action_size, _) = _rows(msg, STEP_COLUMNS, ('action', 'obs'), what)
    return step_from_array(rows, action_size, num_envs=num_envs, num_actions=num_actions, what=what)


def encode_action(batch: ActionBatch) -> Float64MultiArray:
    """Build the action message answering some rows of a step batch."""
    count = len(batch.env_index)
    action = np.asarray(batch.action, dtype=np.float64).reshape(count, -1) if count else np.empty((0, 1))
    ids = np.column_stack([batch.env_index, batch.episode, batch.step]).astype(np.float64).reshape(count, 3)
    return _message(np.hstack([ids, action]), action_columns_label(action.shape[1]))


def decode_action(
    msg: Float64MultiArray, *, num_envs: int | None = None, num_actions: int | None = None
) -> ActionBatch:
    """Parse and validate an action message.

    :raises InvalidMessage: naming the field and value that break the layout.
    """
    what = 'action message'
    rows, _ = _rows(msg, ACTION_COLUMNS, ('action',), what)
    ids = rows[:, :3]
    action = rows[:, len(ACTION_COLUMNS):]
    valid = bool(
        (ids >= 0).all() and (ids < MAX_EXACT_ID).all() and (ids == np.floor(ids)).all()
        and (num_envs is None or (rows[:, 0] < num_envs).all()) and _valid_actions(action, num_actions)
    )
    if not valid:
        _ids(rows, 0, 'env_index', what, num_envs)
        _ids(rows, 1, 'episode', what)
        _ids(rows, 2, 'step', what)
        _check_finite(action, 'action', what)
        _check_actions(action, num_actions, 'action', what)
        raise InvalidMessage(f'{what}: rows do not follow the action layout')
    ids = ids.astype(np.int64)
    return ActionBatch(ids[:, 0], ids[:, 1], ids[:, 2], action)


@dataclass(frozen=True)
class EnvInfo:
    """What a learner (or a bag reader) needs to know about the env behind a step topic.

    Published once, latched (transient local), as JSON in a ``std_msgs/String`` on
    ``/rl/env_info``; a bag that records it names its env.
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


def encode_env_info(info: EnvInfo) -> String:
    return String(data=json.dumps(asdict(info), sort_keys=True))


def decode_env_info(msg: String) -> EnvInfo:
    """Parse the env description.

    :raises InvalidMessage: when it is not the JSON object EnvInfo describes.
    """
    try:
        fields = json.loads(msg.data)
        return EnvInfo(**fields)
    except (json.JSONDecodeError, TypeError) as error:
        raise InvalidMessage(f'env_info message: {error}: {msg.data[:200]!r}', kind='env_info not an EnvInfo') from None


BATCH_REQUEST_COLUMNS = ('client', 'request', 'batch_size')
"""Columns of the one row of a replay batch request."""
REPLAY_BATCH_COLUMNS = (
    'client', 'request', 'slot', 'weight', 'env_index', 'episode', 'reward', 'terminated', 'truncated'
)
"""Scalar columns of a replay batch row, before ``action[K]``, ``obs[D]`` and ``next_obs[D]``."""
REQUEST_ROW_LABEL = 'request'
TRANSITION_ROW_LABEL = 'transition'


@dataclass(frozen=True)
class BatchRequest:
    """A learner's request for one mini-batch from the replay node.

    ``client`` is a random id the learner picks once, ``request`` counts its
    requests, so a learner sharing the reply topic with others keeps only the
    replies to its own requests.
    """

    client: int
    request: int
    batch_size: int


@dataclass(frozen=True)
class ReplayBatch:
    """The replay node's answer: sampled transitions, their store slots and importance weights."""

    client: int
    request: int
    transitions: Transitions
    slot: np.ndarray
    weight: np.ndarray

    def __len__(self) -> int:
        return len(self.slot)


def encode_batch_request(request: BatchRequest) -> Float64MultiArray:
    """Build the one-row request message."""
    row = np.array([[request.client, request.request, request.batch_size]], dtype=np.float64)
    return _message(row, ','.join(BATCH_REQUEST_COLUMNS), REQUEST_ROW_LABEL)


def decode_batch_request(msg: Float64MultiArray, *, max_batch_size: int | None = None) -> BatchRequest:
    """Parse and validate a batch request.

    :param max_batch_size: when given, batch_size must not exceed it.
    :raises InvalidMessage: naming the field and value that break the layout.
    """
    what = 'replay request message'
    rows, _ = _rows(msg, BATCH_REQUEST_COLUMNS, (), what, REQUEST_ROW_LABEL)
    if len(rows) != 1:
        raise InvalidMessage(f'{what}: has {len(rows)} rows, expected 1')
    client, request = _ids(rows, 0, 'client', what)[0], _ids(rows, 1, 'request', what)[0]
    upper = None if max_batch_size is None else max_batch_size + 1
    batch_size = _ids(rows, 2, 'batch_size', what, upper)[0]
    return BatchRequest(int(client), int(request), int(batch_size))


def replay_batch_columns_label(action_size: int, observation_size: int) -> str:
    return ','.join(REPLAY_BATCH_COLUMNS + (
        f'action[{action_size}]', f'obs[{observation_size}]', f'next_obs[{observation_size}]'
    ))


def encode_replay_batch(batch: ReplayBatch) -> Float64MultiArray:
    """Build the reply message: a row per sampled transition."""
    moves = batch.transitions
    count = len(batch)
    ids = np.column_stack([
        np.full(count, batch.client), np.full(count, batch.request), batch.slot, batch.weight,
        moves.env_index, moves.episode, moves.reward, moves.terminated, moves.truncated,
    ]).astype(np.float64).reshape(count, len(REPLAY_BATCH_COLUMNS))
    action_size, observation_size = moves.action.shape[1], moves.observation.shape[1]
    rows = np.hstack([ids, moves.action, moves.observation, moves.next_observation])
    return _message(rows, replay_batch_columns_label(action_size, observation_size), TRANSITION_ROW_LABEL)


def decode_replay_batch(msg: Float64MultiArray) -> ReplayBatch:
    """Parse and validate a replay batch reply.

    :raises InvalidMessage: naming the field and value that break the layout.
    """
    what = 'replay batch message'
    rows, (action_size, obs_size, next_size) = _rows(
        msg, REPLAY_BATCH_COLUMNS, ('action', 'obs', 'next_obs'), what, TRANSITION_ROW_LABEL
    )
    if obs_size != next_size:
        raise InvalidMessage(f'{what}: obs[{obs_size}] and next_obs[{next_size}] differ in size')
    if not len(rows):
        raise InvalidMessage(f'{what}: has no rows, expected at least one (an empty store does not answer)')
    client, request = _ids(rows, 0, 'client', what), _ids(rows, 1, 'request', what)
    if (client != client[0]).any() or (request != request[0]).any():
        raise InvalidMessage(f'{what}: rows answer different (client, request) pairs')
    slot = _ids(rows, 2, 'slot', what)
    weight = rows[:, 3]
    _check_finite(weight, 'weight', what)
    start = len(REPLAY_BATCH_COLUMNS)
    values = rows[:, 6:]
    _check_finite(values, 'reward, action, obs and next_obs', what)
    transitions = Transitions(
        observation=rows[:, start + action_size:start + action_size + obs_size],
        action=rows[:, start:start + action_size],
        reward=rows[:, 6],
        next_observation=rows[:, start + action_size + obs_size:],
        terminated=_flags(rows, 7, 'terminated', what),
        truncated=_flags(rows, 8, 'truncated', what),
        env_index=_ids(rows, 4, 'env_index', what),
        episode=_ids(rows, 5, 'episode', what),
    )
    return ReplayBatch(int(client[0]), int(request[0]), transitions, slot, weight)


GROUND_TRUTH_COLUMNS = ('env_index', 'episode', 'step', 'regret')
"""Columns of a ground-truth row: what the env knows about the move into step row (env_index, episode, step)."""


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


def encode_ground_truth(batch: GroundTruthBatch) -> Float64MultiArray:
    """Build the ground-truth message of some rows of a step batch."""
    columns = [batch.env_index, batch.episode, batch.step, batch.regret]
    rows = np.column_stack(columns).astype(np.float64).reshape(len(batch.env_index), len(GROUND_TRUTH_COLUMNS))
    return _message(rows, ','.join(GROUND_TRUTH_COLUMNS))


def decode_ground_truth(msg: Float64MultiArray, *, num_envs: int | None = None) -> GroundTruthBatch:
    """Parse and validate a ground-truth message.

    :param num_envs: when given, env_index must be below it.
    :raises InvalidMessage: naming the field and value that break the layout.
    """
    what = 'ground truth message'
    rows, _ = _rows(msg, GROUND_TRUTH_COLUMNS, (), what)
    regret = rows[:, 3]
    _check_finite(regret, 'regret', what)
    return GroundTruthBatch(
        _ids(rows, 0, 'env_index', what, num_envs), _ids(rows, 1, 'episode', what), _ids(rows, 2, 'step', what),
        regret.copy(),
    )
