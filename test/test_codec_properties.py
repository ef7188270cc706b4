"""Property-based checks of the codec: random arrays and layouts never crash it, never slip through.

Hypothesis builds step and action messages from random rows and random
layouts. Every message either decodes to exactly the rows that were sent and
satisfy the documented rules, or is refused with InvalidMessage; any other
exception, or an accepted message that breaks a rule, fails the test.
"""

from __future__ import annotations

import array

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from msg_bridge.codec import decode_action, decode_step
from msg_bridge.errors import InvalidMessage

JUNK = st.sampled_from([-1.0, 0.5, 2.0**53, np.nan, np.inf, -np.inf, 7.0])
ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True, width=64)
STEP_LABEL = 'env_index,episode,step,reward,terminated,truncated,action[1],obs[2]'
ACTION_LABEL = 'env_index,episode,step,action[1]'


def rarely(draw) -> bool:
    """True about one time in thirty, so that whole messages are often well formed."""
    return draw(st.integers(0, 29)) == 29


def column_values(label: str) -> list[st.SearchStrategy]:
    small_id = st.integers(0, 5).map(float)
    if label == STEP_LABEL:
        flag = st.sampled_from([0.0, 1.0])
        return [small_id, small_id, small_id, st.floats(-10, 10), flag, flag,
                st.sampled_from([0.0, 1.0, 2.0, np.nan]), st.floats(-5, 5), st.floats(-5, 5)]
    return [small_id, small_id, small_id, st.sampled_from([0.0, 1.0, 2.0])]


@st.composite
def messages(draw):
    """A step or action message, well formed or broken in one or more places."""
    if rarely(draw):
        label = draw(st.text(alphabet='abenvx_,[]0123456789', max_size=60))
        columns = [ANY_FLOAT] * draw(st.integers(0, 9))
    else:
        label = draw(st.sampled_from([STEP_LABEL, ACTION_LABEL]))
        columns = column_values(label)
    count, width = draw(st.integers(0, 6)), len(columns)
    data = np.array([[draw(JUNK if rarely(draw) else column) for column in columns] for _ in range(count)])
    data = data.reshape(count, width)
    if label == STEP_LABEL and not rarely(draw):  # mostly keep the step-0 rule, to reach acceptance
        first = data[:, 2] == 0
        data[first, 3:6] = 0.0
        data[first, 6] = np.nan
        data[~first & np.isnan(data[:, 6]), 6] = 1.0
    msg = Float64MultiArray()
    dims = [
        MultiArrayDimension(label='rows' if rarely(draw) else 'env', size=count + rarely(draw), stride=count * width),
        MultiArrayDimension(label=label, size=width + rarely(draw), stride=width),
    ]
    msg.layout.dim = dims[:1] if rarely(draw) else dims
    msg.layout.data_offset = int(rarely(draw))
    msg.data = array.array('d', data.tobytes())
    return msg, data


def is_id(values: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(values) & (values >= 0) & (values == np.floor(values)) & (values < 2**53)))


@settings(max_examples=400, deadline=None)
@given(messages(), st.sampled_from([None, 2, 4]), st.sampled_from([None, 3]))
def test_step_decoding_never_crashes_and_never_accepts_a_broken_row(message, num_envs, num_actions):
    msg, sent = message
    try:
        batch = decode_step(msg, num_envs=num_envs, num_actions=num_actions)
    except InvalidMessage:
        return
    assert batch.rows.shape == sent.shape and np.array_equal(batch.rows, sent, equal_nan=True)
    assert is_id(sent[:, :3])
    assert np.isin(sent[:, 4:6], (0.0, 1.0)).all()
    assert np.isfinite(sent[:, 3]).all() and np.isfinite(batch.observation).all()
    first = batch.step == 0
    assert np.isnan(batch.action[first]).all() and np.isfinite(batch.action[~first]).all()
    if num_envs is not None:
        assert (batch.env_index < num_envs).all()
    if num_actions is not None:
        assert np.isin(batch.action[~first], np.arange(num_actions)).all()


@settings(max_examples=400, deadline=None)
@given(messages(), st.sampled_from([None, 2]), st.sampled_from([None, 3]))
def test_action_decoding_never_crashes_and_never_accepts_a_broken_row(message, num_envs, num_actions):
    msg, sent = message
    try:
        batch = decode_action(msg, num_envs=num_envs, num_actions=num_actions)
    except InvalidMessage:
        return
    assert is_id(sent[:, :3]) and np.isfinite(batch.action).all()
    assert np.array_equal(np.column_stack([batch.env_index, batch.episode, batch.step]), sent[:, :3])
    if num_actions is not None:
        assert np.isin(batch.action, np.arange(num_actions)).all()
