"""msg_bridge.wire against rclpy's own serialization and the codec: the same bytes, the same rows, the same faults.

The ground truth is ``rclpy.serialization`` (the middleware's CDR) of the codec's message, and the codec's reading
of the deserialized message; the wire must match both for every layout it reads, and hand every other message to
the codec.
"""

from __future__ import annotations

import numpy as np
import pytest
from rclpy.serialization import serialize_message

from msg_bridge.codec import (
    ActionBatch,
    StepBatch,
    accept_actions,
    accept_steps,
    encode_action,
    encode_metrics,
    encode_step,
)
from msg_bridge.contract import EnvInfo
from msg_bridge.errors import InvalidMessage
from msg_bridge.wire import Wires, accept_action_bytes, accept_step_bytes, action_wire, metrics_wire, step_wire

FIELDS = ('env_index', 'episode', 'step', 'reward', 'terminated', 'truncated', 'action', 'observation')


def infos() -> list[EnvInfo]:
    return [EnvInfo(env='CartPole-v1', num_envs=count, observation_size=4, action_size=1, num_actions=2)
            for count in (1, 3, 64)] + [
        EnvInfo(env='FrozenLake-v1', num_envs=5, observation_size=1, action_size=1, num_actions=4, num_states=16),
        EnvInfo(env='Box', num_envs=4, observation_size=3, action_size=2, action_low=[-1.0, -2.0],
                action_high=[1.0, 2.0]),
    ]


def a_step(info: EnvInfo, seed: int) -> StepBatch:
    rng, count = np.random.default_rng(seed), info.num_envs
    step = rng.integers(0, 3, count)
    if info.num_actions is not None:
        action = rng.integers(info.num_actions, size=(count, info.action_size)).astype(float)
    else:
        action = rng.uniform(info.action_low, info.action_high, size=(count, info.action_size))
    action[step == 0] = np.nan
    observation = (rng.integers(info.num_states, size=(count, 1)).astype(float) if info.num_states
                   else rng.normal(size=(count, info.observation_size)))
    return StepBatch(np.arange(count), np.full(count, 7), step, np.where(step == 0, 0.0, rng.normal(size=count)),
                     np.zeros(count, dtype=bool), np.zeros(count, dtype=bool), action, observation)


def an_action(info: EnvInfo, step: StepBatch) -> ActionBatch:
    action = np.clip(np.nan_to_num(step.action), info.action_low or 0, info.action_high or 0) \
        if info.num_actions is None else np.zeros((info.num_envs, info.action_size))
    return ActionBatch(step.env_index, step.episode, step.step, action, np.full(info.num_envs, 0.5))


def same_batch(a, b) -> bool:
    return all(np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True) for name in a.__dataclass_fields__
               if name != 'rows')


@pytest.mark.parametrize('info', infos(), ids=lambda info: f'{info.env}x{info.num_envs}')
@pytest.mark.parametrize('seed', [0, 1, 2])
def test_the_wire_sends_the_bytes_rclpy_serializes_and_reads_what_the_codec_reads(info, seed):
    step, wire = a_step(info, seed), step_wire(info)
    serialized = serialize_message(encode_step(step))
    encoded = wire.encode(step.to_rows())
    assert all(encoded[start:end] == serialized[start:end] for start, end in wire.pieces)  # padding aside
    assert wire.encode(step.to_rows())[-8 * step.to_rows().size:] == serialized[-8 * step.to_rows().size:]
    fast, fast_faults = accept_step_bytes(serialized, wire, info)
    slow, slow_faults = accept_steps(encode_step(step), info)
    assert wire.rows(serialized) is not None and same_batch(fast, slow) and not fast_faults and not slow_faults
    actions = an_action(info, step)
    fast, _ = accept_action_bytes(serialize_message(encode_action(actions)), action_wire(info), info)
    assert action_wire(info).rows(serialize_message(encode_action(actions))) is not None
    assert same_batch(fast, accept_actions(encode_action(actions), info)[0])


def test_padding_bytes_before_the_rows_are_not_part_of_the_layout():
    info = infos()[2]
    wire, serialized = step_wire(info), bytearray(serialize_message(encode_step(a_step(info, 0))))
    serialized[wire.head_size:len(wire.prefix)] = b'\xab' * (len(wire.prefix) - wire.head_size)
    for (_, end), (start, _) in zip(wire.pieces, wire.pieces[1:]):  # after a label, up to its size
        serialized[end:start] = b'\xcd' * (start - end)
    assert wire.rows(bytes(serialized)) is not None


def test_a_message_of_another_layout_is_read_by_the_codec():
    info = infos()[2]
    step = a_step(info, 1)
    fewer = StepBatch(*(getattr(step, name)[:5] for name in FIELDS))
    serialized = serialize_message(encode_step(fewer))
    assert step_wire(info).rows(serialized) is None
    batch, faults = accept_step_bytes(serialized, step_wire(info), info)
    assert len(batch) == 5 and not faults and same_batch(batch, accept_steps(encode_step(fewer), info)[0])


def test_a_bad_row_in_the_wires_layout_is_found_and_named_as_by_the_codec():
    info = infos()[2]
    step = a_step(info, 2)
    action = step.action.copy()
    action[np.flatnonzero(step.step > 0)[0]] = 5.0  # CartPole has actions 0 and 1
    bad = StepBatch(step.env_index, step.episode, step.step, step.reward, step.terminated, step.truncated, action,
                    step.observation)
    batch, faults = accept_step_bytes(serialize_message(encode_step(bad)), step_wire(info), info)
    expected, expected_faults = accept_steps(encode_step(bad), info)
    assert faults.counts == expected_faults.counts == {'action out of range': 1}
    assert faults.first == expected_faults.first and len(batch) == info.num_envs - 1


def test_bytes_no_float64_multi_array_serializes_to_are_an_invalid_message_of_kind_layout():
    with pytest.raises(InvalidMessage, match='action message: not a Float64MultiArray') as error:
        accept_action_bytes(b'\x00\x01\x00\x00\xff\xff\xff\xff', action_wire(infos()[0]), infos()[0])
    assert error.value.kind == 'layout'


def test_the_wire_refuses_rows_of_another_shape():
    wire = step_wire(infos()[1])
    width = wire.shape[1]  # the step columns, action[1] and obs[4]
    with pytest.raises(ValueError, match=rf'rows of shape \(2, {width}\) on a wire of \(3, {width}\)'):
        wire.encode(np.zeros((2, width)))


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_metrics_rows_one_by_one_are_the_bytes_rclpy_serializes_of_each_row(seed):
    """``encode_each``: message i is the middleware's bytes of the codec's metrics message of row i alone."""
    wire = metrics_wire()
    rows = np.random.default_rng(seed).normal(size=(1 + seed * 7, wire.shape[1]))
    rows[0, -1] = np.nan
    messages = wire.encode_each(rows)
    assert len(messages) == len(rows)
    for message, row in zip(messages, rows):
        expected = serialize_message(encode_metrics(row[None]))
        assert message[-8 * len(row):] == expected[-8 * len(row):] and len(message) == len(expected)
        assert wire.rows(message).tobytes() == row.tobytes()
    assert wire.encode_each(rows[:0]) == []
    with pytest.raises(ValueError, match=r'rows of shape \(2, 3\) one by one on a wire of \(1, 10\)'):
        wire.encode_each(np.zeros((2, 3)))


def test_the_wires_of_several_env_nodes_find_a_step_by_its_size_and_an_answer_by_its_shape():
    """Two env nodes of 3 and 64 envs of one problem: each one's messages take its wire, any other the codec."""
    small, large = infos()[1], infos()[2]
    wires = Wires()
    for info in (small, large, small):
        wires.add(info)
    for info in (small, large):
        step = a_step(info, 0)
        serialized = serialize_message(encode_step(step))
        assert wires.step(serialized) is not None and wires.step(serialized).rows(serialized) is not None
        answer = wires.answer(an_action(info, step))
        expected = serialize_message(encode_action(an_action(info, step)))
        assert isinstance(answer, bytes) and len(answer) == len(expected)
        assert all(answer[start:end] == expected[start:end] for start, end in action_wire(info).pieces)
    fewer = an_action(small, a_step(small, 1)).select(np.array([True, False, True]))
    assert wires.step(serialize_message(encode_step(a_step(infos()[0], 0)))) is None  # 1 env: no node of it
    answer = wires.answer(fewer)
    assert not isinstance(answer, bytes) and same_batch(accept_actions(answer, small)[0],
                                                        accept_actions(encode_action(fewer), small)[0])


def test_an_env_node_too_large_for_a_wire_is_read_and_answered_by_the_codec():
    """A description of 2**24 envs (what a hostile peer may send) builds nothing: no 1 GB template."""
    huge = EnvInfo(env='CartPole-v1', num_envs=1 << 24, observation_size=4, action_size=1, num_actions=2)
    wires = Wires()
    wires.add(huge)
    assert not wires.steps and not wires.actions
    step = a_step(infos()[1], 0)
    assert wires.step(serialize_message(encode_step(step))) is None
    assert not isinstance(wires.answer(an_action(infos()[1], step)), bytes)
