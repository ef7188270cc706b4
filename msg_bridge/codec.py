"""The one codec between the contract's rows and the ros2_rl ROS messages.

Rows travel as ``std_msgs/msg/Float64MultiArray`` (standard types only, so
``ros2 topic echo``, rosbag2 and Foxglove show them) with a self-describing
layout: ``dim[0]`` is labelled ``env`` and counts the rows, ``dim[1]`` names
the columns, e.g. ``env_index,episode,step,reward,terminated,truncated,action[1],obs[4]``.
Float64 holds every id exactly (below 2**53), so decode(encode(x)) == x.

The layouts and every check of a row live in ``msg_bridge.contract``; this
module only moves rows in and out of messages and checks their framing. ``accept_steps`` and ``accept_actions``
keep the good rows of a message and report the others, for nodes that drop
and count; ``decode_step`` and ``decode_action`` raise on the first bad row.
A step or action message of an older layout (an older peer's) is read by the bags' rule:
the columns it lacks get the contract's defaults (``STEP_DEFAULTS``, ``ACTION_DEFAULTS``): an action row
without ``propensity`` or ``exploration`` is read with NaN, unknown.
"""

from __future__ import annotations

import array
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String

from msg_bridge.contract import (
    ACTION_COLUMNS,
    ACTION_DEFAULTS,
    ACTION_TRAILING,
    BATCH_REQUEST_COLUMNS,
    ENV_INDEX,
    EPISODE,
    EXPLORATION,
    GROUND_TRUTH_COLUMNS,
    METRICS_COLUMNS,
    METRICS_ROW_LABEL,
    PROPENSITY,
    REPLAY_BATCH_COLUMNS,
    REQUEST_ROW_LABEL,
    ROW_LABEL,
    STEP,
    STEP_COLUMNS,
    STEP_DEFAULTS,
    TRANSITION_ROW_LABEL,
    ActionBatch,
    EnvInfo,
    EnvRanges,
    GroundTruthBatch,
    RowFaults,
    StepBatch,
    action_columns_label,
    action_faults,
    check_layout,
    ground_truth_faults,
    metrics_columns_label,
    read_columns_label,
    replay_batch_columns_label,
    replay_batch_faults,
    request_faults,
    split_step_rows,
    step_columns_label,
    step_faults,
)
from msg_bridge.errors import InvalidMessage
from msg_bridge.transitions import Transitions

__all__ = [
    'StepBatch', 'ActionBatch', 'EnvInfo', 'GroundTruthBatch', 'BatchRequest', 'ReplayBatch',
    'STEP_COLUMNS', 'ACTION_COLUMNS', 'step_columns_label', 'action_columns_label',
    'encode_step', 'accept_steps', 'accept_step_rows', 'decode_step', 'step_array',
    'encode_action', 'action_message', 'action_rows', 'accept_actions', 'accept_action_rows', 'decode_action',
    'rows_message',
    'encode_env_info', 'decode_env_info',
    'encode_batch_request', 'decode_batch_request', 'encode_replay_batch', 'decode_replay_batch',
    'encode_ground_truth', 'decode_ground_truth', 'encode_metrics', 'decode_metrics',
]


def rows_message(rows: np.ndarray, columns_label: str, row_label: str = ROW_LABEL) -> Float64MultiArray:
    """The message of (count, width) ``rows`` under ``columns_label``, in the self-describing layout."""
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


def _rows(msg: Float64MultiArray, scalars: tuple[str, ...], vectors: tuple[str, ...], what: str,
          row_label: str = ROW_LABEL, defaults: Mapping[str, float] | None = None, trailing: tuple[str, ...] = ()):
    """The rows of a message in the current layout (columns in ``defaults`` its label lacks filled in), and sizes."""
    dims = msg.layout.dim
    if len(dims) != 2:
        raise InvalidMessage(f'{what}: layout.dim has {len(dims)} dimensions, expected 2 (env, columns)')
    if dims[0].label != row_label:
        raise InvalidMessage(f'{what}: layout.dim[0].label is {dims[0].label!r}, expected {row_label!r}')
    columns = read_columns_label(dims[1].label, scalars, vectors, what, defaults, trailing)
    count, width = dims[0].size, dims[1].size
    if width != columns.width:
        raise InvalidMessage(
            f'{what}: layout.dim[1].size is {width}, but the columns {dims[1].label!r} need {columns.width}'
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
    return columns.current(data.reshape(count, width)), columns.sizes


def step_array(batch: StepBatch) -> np.ndarray:
    """The (N, 6 + K + D) float64 rows of a step batch, as they travel."""
    return batch.to_rows()


def encode_step(batch: StepBatch) -> Float64MultiArray:
    """Build the step message of a batch."""
    count = len(batch.env_index)
    action_size = np.asarray(batch.action).reshape(count, -1).shape[1] if count else np.shape(batch.action)[-1]
    obs_size = (
        np.asarray(batch.observation).reshape(count, -1).shape[1] if count else np.shape(batch.observation)[-1]
    )
    rows = batch.to_rows() if count else np.empty((0, len(STEP_COLUMNS) + action_size + obs_size))
    return rows_message(rows, step_columns_label(action_size, obs_size))


def accept_steps(msg: Float64MultiArray, info: EnvInfo | None = None, envs: EnvRanges | None = None,
                 ) -> tuple[StepBatch, RowFaults]:
    """Parse a step message and keep its good rows.

    :param info: the env description the rows must fit (sizes, ranges, spaces).
    :param envs: the env index ranges to accept, when several env nodes share the topic.
    :return: the batch of good rows, and what was wrong with the others.
    :raises InvalidMessage: when the layout itself is broken or differs from ``info``.
    """
    rows, (action_size, obs_size) = _rows(msg, STEP_COLUMNS, ('action', 'obs'), 'step message',
                                          defaults=STEP_DEFAULTS)
    return accept_step_rows(rows, action_size, obs_size, info, envs)


def accept_step_rows(rows: np.ndarray, action_size: int, obs_size: int, info: EnvInfo | None = None,
                     envs: EnvRanges | None = None) -> tuple[StepBatch, RowFaults]:
    """``accept_steps`` for the rows of a message already read (``msg_bridge.wire`` reads them from its bytes)."""
    what = 'step message'
    check_layout(action_size, obs_size, info, what)
    faults = step_faults(rows, action_size, info, envs, what)
    if faults:
        rows = rows[faults.ok]
    return split_step_rows(rows, action_size), faults


def decode_step(msg: Float64MultiArray, info: EnvInfo | None = None, envs: EnvRanges | None = None) -> StepBatch:
    """Parse a step message whose every row must be good.

    :raises InvalidMessage: naming the field and value that break the layout.
    """
    batch, faults = accept_steps(msg, info, envs)
    faults.raise_first()
    return batch


def encode_action(batch: ActionBatch) -> Float64MultiArray:
    """Build the action message answering some rows of a step batch (propensity and exploration NaN where the
    batch has none)."""
    return action_message(action_rows(batch))


def action_message(rows: np.ndarray) -> Float64MultiArray:
    """The action message of rows ``action_rows`` built, labelled by their action width."""
    return rows_message(rows, action_columns_label(rows.shape[1] - len(ACTION_COLUMNS) - len(ACTION_TRAILING)))


def action_rows(batch: ActionBatch) -> np.ndarray:
    """The (N, 3 + K + 2) float64 rows of an action batch, as they travel."""
    count = len(batch.env_index)
    action = np.asarray(batch.action, dtype=np.float64).reshape(count, -1) if count else np.empty((0, 1))
    rows = np.empty((count, len(ACTION_COLUMNS) + action.shape[1] + len(ACTION_TRAILING)))  # one array, in place
    rows[:, ENV_INDEX], rows[:, EPISODE], rows[:, STEP] = batch.env_index, batch.episode, batch.step
    rows[:, len(ACTION_COLUMNS):-len(ACTION_TRAILING)] = action
    rows[:, PROPENSITY] = np.nan if batch.propensity is None else batch.propensity
    rows[:, EXPLORATION] = np.nan if batch.exploration is None else batch.exploration
    return rows


def accept_actions(msg: Float64MultiArray, info: EnvInfo | None = None) -> tuple[ActionBatch, RowFaults]:
    """Parse an action message and keep its good rows; a row of an older layout gets NaN for what it lacks.

    :raises InvalidMessage: when the layout is broken or its action width differs from ``info``.
    """
    rows, (action_size,) = _rows(msg, ACTION_COLUMNS, ('action',), 'action message', defaults=ACTION_DEFAULTS,
                                 trailing=ACTION_TRAILING)
    return accept_action_rows(rows, action_size, info)


def accept_action_rows(rows: np.ndarray, action_size: int, info: EnvInfo | None = None,
                       ) -> tuple[ActionBatch, RowFaults]:
    """``accept_actions`` for the rows of a message already read, in the current layout."""
    what = 'action message'
    check_layout(action_size, None, info, what)
    faults = action_faults(rows, info, what)
    if faults:
        rows = rows[faults.ok]
    ids = rows[:, :len(ACTION_COLUMNS)].astype(np.int64)
    return ActionBatch(ids[:, 0], ids[:, 1], ids[:, 2], rows[:, len(ACTION_COLUMNS):-len(ACTION_TRAILING)],
                       rows[:, PROPENSITY], rows[:, EXPLORATION]), faults


def decode_action(msg: Float64MultiArray, info: EnvInfo | None = None) -> ActionBatch:
    """Parse an action message whose every row must be good.

    :raises InvalidMessage: naming the field and value that break the layout.
    """
    batch, faults = accept_actions(msg, info)
    faults.raise_first()
    return batch


def encode_env_info(info: EnvInfo) -> String:
    return String(data=info.to_json())


def decode_env_info(msg: String) -> EnvInfo:
    """Parse and check the env description.

    :raises InvalidMessage: when it is not the JSON object EnvInfo describes.
    """
    return EnvInfo.from_json(msg.data, 'env_info message')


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
    return rows_message(row, ','.join(BATCH_REQUEST_COLUMNS), REQUEST_ROW_LABEL)


def decode_batch_request(msg: Float64MultiArray, *, max_batch_size: int | None = None) -> BatchRequest:
    """Parse and validate a batch request.

    :param max_batch_size: when given, batch_size must not exceed it.
    :raises InvalidMessage: naming the field and value that break the layout.
    """
    what = 'replay request message'
    rows, _ = _rows(msg, BATCH_REQUEST_COLUMNS, (), what, REQUEST_ROW_LABEL)
    if len(rows) != 1:
        raise InvalidMessage(f'{what}: has {len(rows)} rows, expected 1')
    request_faults(rows, max_batch_size, what).raise_first()
    client, request, batch_size = (int(value) for value in rows[0])
    return BatchRequest(client, request, batch_size)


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
    return rows_message(rows, replay_batch_columns_label(action_size, observation_size), TRANSITION_ROW_LABEL)


_REPLAY = {name: index for index, name in enumerate(REPLAY_BATCH_COLUMNS)}


def decode_replay_batch(msg: Float64MultiArray, info: EnvInfo | None = None) -> ReplayBatch:
    """Parse and validate a replay batch reply; with ``info``, every transition must fit the env.

    :raises InvalidMessage: naming the field and value that break the layout.
    """
    what = 'replay batch message'
    rows, (action_size, obs_size, next_size) = _rows(
        msg, REPLAY_BATCH_COLUMNS, ('action', 'obs', 'next_obs'), what, TRANSITION_ROW_LABEL
    )
    if obs_size != next_size:
        raise InvalidMessage(f'{what}: obs[{obs_size}] and next_obs[{next_size}] differ in size')
    check_layout(action_size, obs_size, info, what)
    if not len(rows):
        raise InvalidMessage(f'{what}: has no rows, expected at least one (an empty store does not answer)')
    replay_batch_faults(rows, action_size, info, what).raise_first()
    column = _REPLAY.__getitem__
    ids = rows[:, :len(REPLAY_BATCH_COLUMNS)].astype(np.int64)
    start = len(REPLAY_BATCH_COLUMNS)
    transitions = Transitions(
        observation=rows[:, start + action_size:start + action_size + obs_size],
        action=rows[:, start:start + action_size],
        reward=rows[:, column('reward')],
        next_observation=rows[:, start + action_size + obs_size:],
        terminated=rows[:, column('terminated')] == 1.0,
        truncated=rows[:, column('truncated')] == 1.0,
        env_index=ids[:, column('env_index')],
        episode=ids[:, column('episode')],
    )
    client, request = ids[0, column('client')], ids[0, column('request')]
    return ReplayBatch(int(client), int(request), transitions, ids[:, column('slot')], rows[:, column('weight')])


def encode_ground_truth(batch: GroundTruthBatch) -> Float64MultiArray:
    """Build the ground-truth message of some rows of a step batch."""
    columns = [batch.env_index, batch.episode, batch.step, batch.regret]
    rows = np.column_stack(columns).astype(np.float64).reshape(len(batch.env_index), len(GROUND_TRUTH_COLUMNS))
    return rows_message(rows, ','.join(GROUND_TRUTH_COLUMNS))


def decode_ground_truth(msg: Float64MultiArray, *, num_envs: int | None = None) -> GroundTruthBatch:
    """Parse and validate a ground-truth message.

    :param num_envs: when given, env_index must be below it.
    :raises InvalidMessage: naming the field and value that break the layout.
    """
    what = 'ground truth message'
    rows, _ = _rows(msg, GROUND_TRUTH_COLUMNS, (), what)
    ground_truth_faults(rows, num_envs, what).raise_first()
    ids = rows[:, [ENV_INDEX, EPISODE, STEP]].astype(np.int64)
    return GroundTruthBatch(ids[:, 0], ids[:, 1], ids[:, 2], rows[:, GROUND_TRUTH_COLUMNS.index('regret')].copy())


def encode_metrics(rows: np.ndarray) -> Float64MultiArray:
    """Build an ``rl/metrics`` message of (episodes, ``METRICS_COLUMNS``) rows."""
    return rows_message(np.asarray(rows, dtype=np.float64).reshape(-1, len(METRICS_COLUMNS)),
                    metrics_columns_label(), METRICS_ROW_LABEL)


def decode_metrics(msg: Float64MultiArray) -> np.ndarray:
    """The rows of an ``rl/metrics`` message (a copy), columns as ``METRICS_COLUMNS`` names them.

    :raises InvalidMessage: naming the part of the layout that differs.
    """
    rows, _ = _rows(msg, METRICS_COLUMNS, (), 'metrics message', METRICS_ROW_LABEL)
    return rows.copy()
