"""Property-based checks of the codec and the contract: random rows and layouts never crash it, never slip through.

Hypothesis builds step and action messages from random rows (ids, flags,
rewards, actions and observations, now and then junk: NaN, infinities,
fractions, negative and huge values) under random layouts, and a random env
description and set of announced env ranges. For every message:

- ``accept_steps`` / ``accept_actions`` raise nothing but InvalidMessage, and
  raise it exactly when the layout itself is broken or differs from the env's;
- otherwise the rows they keep are exactly the sent rows that satisfy the
  documented rules, as an independent per-row predicate written here states
  them, and every dropped row breaks at least one rule: the one its kind names;
- ``decode_step`` / ``decode_action`` (strict) raise exactly when a row is bad.

Half the messages are good rows but for one junk cell or a near miss of a
reset, and a third test feeds such rows to ``step_faults`` directly: a lone
fault is what the contract's quick whole-array check of a clean message must
not wave through. Bounded in CI (300 examples each, a few seconds);
``HYPOTHESIS_EXAMPLES=5000`` runs more.
"""

from __future__ import annotations

import array
import math
import os
import re
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from msg_bridge.codec import accept_actions, accept_steps, decode_action, decode_step
from msg_bridge.contract import (
    ACTION,
    ACTION_COLUMNS,
    ACTION_TRAILING,
    EPISODE,
    REWARD,
    STEP,
    STEP_COLUMNS,
    TERMINATED,
    TRUNCATED,
    EnvInfo,
    EnvRanges,
    action_columns_label,
    step_columns_label,
    step_faults,
)
from msg_bridge.errors import InvalidMessage

EXAMPLES = int(os.environ.get('HYPOTHESIS_EXAMPLES', '300'))
NAN, INF = float('nan'), float('inf')
ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True, width=64)
JUNK_ID = st.sampled_from([-1.0, 0.5, 2.0**53, 2.0**53 - 1, -0.0, NAN, INF, -INF, 1e300])
JUNK_FLAG = st.sampled_from([0.5, 2.0, -1.0, NAN, INF, 1.0])  # 1.0 is junk on step 0 only
JUNK_REWARD = st.sampled_from([NAN, INF, -INF, 1e308, 1.5])  # 1.5 is junk on step 0 only
JUNK_STATE = st.sampled_from([-1.0, 0.5, 2.5, 6.0, 1e300, NAN, -INF])
JUNK_VALUE = st.sampled_from([NAN, INF, -INF, -1.0, 0.5, 1.2, 2.5, 3.0, 6.0, -3.0, -6.0, 1e300])
JUNK_SCALAR = {'episode': JUNK_ID, 'step': JUNK_ID, 'reward': JUNK_REWARD, 'terminated': JUNK_FLAG,
               'truncated': JUNK_FLAG}
"""Junk by column name (env_index has its own); a scalar column not named here gets ``JUNK_VALUE``."""
RESET_COLUMNS = (REWARD, TERMINATED, TRUNCATED)
"""The scalar columns a reset (step 0) holds at zero."""


@dataclass(frozen=True)
class Problem:
    """What the receiver knows: the sizes, the env description (if any) and the announced env ranges."""

    action_size: int
    observation_size: int
    info: EnvInfo | None
    envs: EnvRanges | None
    ranges: list[tuple[int, int]] | None
    """The env index ranges rows must fall in, as the test built them (None: no range known)."""


@st.composite
def problems(draw, with_info: bool = False) -> Problem:
    action_size, observation_size = draw(st.integers(1, 2)), draw(st.integers(1, 2))
    spans = draw(st.lists(st.tuples(st.integers(0, 6), st.integers(1, 3)), min_size=1, max_size=3))
    info = None
    if with_info or draw(st.integers(0, 4)):
        num_actions = draw(st.sampled_from([3, None, 3]))
        box = None if num_actions else draw(st.sampled_from([None, (-2.0, 2.0), (-5.0, 0.5)]))  # continuous: a box?
        info = EnvInfo(env='prop', num_envs=spans[0][1], first_env_index=spans[0][0],
                       observation_size=observation_size, action_size=action_size, num_actions=num_actions,
                       num_states=draw(st.sampled_from([6, None, 6])),
                       action_low=None if box is None else [box[0]] * action_size,
                       action_high=None if box is None else [box[1]] * action_size)
    envs, ranges = None, None
    if draw(st.booleans()):
        envs = EnvRanges()
        for first, count in spans:
            envs.add(EnvInfo(env='prop', num_envs=count, first_env_index=first, observation_size=observation_size))
        ranges = [(first, first + count) for first, count in spans]
    elif info is not None:
        ranges = [(info.first_env_index, info.env_limit)]
    return Problem(action_size, observation_size, info, envs, ranges)


def rarely(draw) -> bool:
    """True about one time in thirty, so that whole messages are often well formed."""
    return draw(st.integers(0, 29)) == 29


def cell(draw, good: st.SearchStrategy, junk: st.SearchStrategy, noisy: bool) -> float:
    """A good value; in a noisy message, one time in ten a junk one."""
    return draw(junk if noisy and draw(st.integers(0, 9)) == 0 else good)


def junk_for(column: int, kind: str, action_size: int = 1, ranges: list | None = None) -> st.SearchStrategy:
    """Junk fit for a column: ids, flags, rewards and states get their own near misses."""
    scalars = STEP_COLUMNS if kind == 'step' else ACTION_COLUMNS  # a junk layout: judged as ids, then values
    name = scalars[column] if column < len(scalars) else None
    if name == 'env_index':
        edges = [float(edge) for first, limit in ranges or [] for edge in (first - 1, limit) if edge >= 0]
        return st.one_of(JUNK_ID, st.sampled_from(edges or [0.0]), st.integers(0, 10).map(float))
    if name is not None:
        return JUNK_SCALAR.get(name, JUNK_VALUE)
    return JUNK_STATE if kind == 'step' and column >= ACTION + action_size else JUNK_VALUE


def env_index(problem: Problem) -> st.SearchStrategy:
    """An announced env index, so that the later rules get rows to judge (junk: any small one, or worse)."""
    if problem.ranges is None:
        return st.integers(0, 8).map(float)
    return st.sampled_from([float(index) for first, limit in problem.ranges for index in range(first, limit)])


def good_action(info: EnvInfo | None) -> st.SearchStrategy:
    """A discrete action in range, or a continuous one inside the box when there is one."""
    if info and info.num_actions:
        return st.sampled_from([0.0, 1.0, 2.0])
    return st.floats(-5, 5) if info is None or info.action_low is None else st.floats(info.action_low[0],
                                                                                       info.action_high[0])


def step_row(draw, problem: Problem, action_size: int, observation_size: int, noisy: bool) -> list[float]:
    info = problem.info
    # Step 0 (a reset) one row in six: hypothesis leans to small integers, so they are listed.
    small_id, step = st.integers(0, 8).map(float), st.sampled_from([3.0, 1.0, 2.0, 5.0, 0.0, 2.0**53 - 1])
    flag = st.sampled_from([0.0, 1.0])
    action = good_action(info)
    observation = st.integers(0, 5).map(float) if info and info.num_states else st.floats(-5, 5)
    good = {'env_index': env_index(problem), 'episode': small_id, 'step': step, 'terminated': flag, 'truncated': flag}
    return ([cell(draw, good.get(name, st.floats(-10, 10)), junk_for(column, 'step'), noisy)
             for column, name in enumerate(STEP_COLUMNS)]
            + [cell(draw, action, JUNK_VALUE, noisy) for _ in range(action_size)]
            + [cell(draw, observation, JUNK_STATE, noisy) for _ in range(observation_size)])


def action_row(draw, problem: Problem, action_size: int, noisy: bool) -> list[float]:
    info = problem.info
    action = good_action(info)
    propensity = st.sampled_from([NAN, 0.025, 0.5, 1.0]) if info and info.num_actions else st.floats(0, 5)
    exploration = st.sampled_from([NAN, 0.0, 0.1, 1.0])
    return ([cell(draw, st.integers(0, 8).map(float), JUNK_ID, noisy) for _ in ACTION_COLUMNS]
            + [cell(draw, action, JUNK_VALUE, noisy) for _ in range(action_size)]
            + [cell(draw, propensity, JUNK_VALUE, noisy), cell(draw, exploration, JUNK_VALUE, noisy)])


def keep_the_reset_rule(data: np.ndarray, action_size: int) -> None:
    """Make step-0 rows resets and give later rows an action, so that whole messages are often accepted."""
    first, actions = data[:, STEP] == 0, slice(ACTION, ACTION + action_size)
    for column in RESET_COLUMNS:
        data[first, column] = 0.0
    data[first, actions] = NAN
    later = data[~first]
    later[:, actions] = np.where(np.isnan(later[:, actions]), 1.0, later[:, actions])
    data[~first] = later


def near_miss_reset(draw, row: np.ndarray, action_size: int) -> None:
    """Make a row a reset (step 0), then perhaps spoil it: a reward, a flag or an action where none belongs."""
    row[[STEP, *RESET_COLUMNS]] = 0.0
    row[ACTION:ACTION + action_size] = NAN
    spoiled = draw(st.sampled_from([*RESET_COLUMNS, *range(ACTION, ACTION + action_size)]))
    row[spoiled] = draw(st.sampled_from([1.0, 1.5, -0.0, 0.0, -2.0]))


def spoil_one(draw, data: np.ndarray, kind: str, action_size: int, problem: Problem) -> None:
    """Put one junk cell (or, in a step row, a near miss of a reset) in otherwise good rows."""
    row, column = draw(st.integers(0, len(data) - 1)), draw(st.integers(0, data.shape[1] - 1))
    if kind == 'step' and draw(st.integers(0, 3)) == 0:
        near_miss_reset(draw, data[row], action_size)
    else:
        data[row, column] = draw(junk_for(column, kind, action_size, problem.ranges))


@st.composite
def lone_faults(draw):
    """Good step rows of a problem with an env description, but for one junk cell: the quick path's case."""
    problem = draw(problems(with_info=True))
    data = np.array([step_row(draw, problem, problem.action_size, problem.observation_size, False)
                     for _ in range(draw(st.integers(1, 6)))])
    keep_the_reset_rule(data, problem.action_size)
    spoil_one(draw, data, 'step', problem.action_size, problem)
    return problem, data


@st.composite
def messages(draw, kind: str):
    """A step or action message for a random problem: (problem, msg, rows sent, action size, layout broken)."""
    problem = draw(problems())
    action_size, observation_size = problem.action_size + rarely(draw), problem.observation_size + rarely(draw)
    info = problem.info  # a layout differing from the env's is refused whole (an action message has no obs)
    broken = info is not None and (action_size != info.action_size
                                   or (kind == 'step' and observation_size != info.observation_size))
    count = draw(st.integers(0, 6))
    # Clean, one junk cell (a lone fault in a message that is otherwise good), or junk anywhere.
    mode = draw(st.sampled_from(['one', 'clean', 'one', 'many']))
    spoil_kind, older = kind, 0
    if rarely(draw):
        label = draw(st.text(alphabet='abenvx_,[]0123456789', max_size=60))  # never a valid label: no 'p'
        width, broken, spoil_kind = draw(st.integers(0, 9)), True, 'junk'
        data = np.array([[draw(ANY_FLOAT) for _ in range(width)] for _ in range(count)]).reshape(count, width)
    elif kind == 'step':
        label = step_columns_label(action_size, observation_size)
        data = np.array([step_row(draw, problem, action_size, observation_size, mode == 'many')
                         for _ in range(count)])
        data = data.reshape(count, len(STEP_COLUMNS) + action_size + observation_size)
        if draw(st.integers(0, 3)):
            keep_the_reset_rule(data, action_size)
    else:
        label = action_columns_label(action_size)
        data = np.array([action_row(draw, problem, action_size, mode == 'many') for _ in range(count)])
        data = data.reshape(count, len(ACTION_COLUMNS) + action_size + len(ACTION_TRAILING))
        older = draw(st.integers(0, len(ACTION_TRAILING)))  # trailing columns a peer of an older layout lacks
        if older:  # before exploration rates, or before propensities too: read with NaN
            label, data = label.rsplit(',', older)[0], data[:, :data.shape[1] - older]
    if mode == 'one' and data.size:
        spoil_one(draw, data, spoil_kind, action_size, problem)
    width = data.shape[1]
    row_label, count_delta, width_delta = 'rows' if rarely(draw) else 'env', rarely(draw), rarely(draw)
    one_dim, offset = rarely(draw), int(rarely(draw))
    broken = broken or row_label != 'env' or count_delta or width_delta or one_dim or offset
    msg = Float64MultiArray()
    dims = [MultiArrayDimension(label=row_label, size=count + count_delta, stride=count * width),
            MultiArrayDimension(label=label, size=width + width_delta, stride=width)]
    msg.layout.dim = dims[:1] if one_dim else dims
    msg.layout.data_offset = offset
    msg.data = array.array('d', data.tobytes())
    if kind == 'action' and older and not broken:
        data = np.column_stack([data, np.full((count, older), NAN)])  # the rows as read: what they lack unknown
    return problem, msg, data, action_size, bool(broken)


def is_id(value: float) -> bool:
    return math.isfinite(value) and 0 <= value < 2**53 and value == math.floor(value)


def below(values, limit: int | None) -> bool:
    """Every value an integer in [0, limit); any finite value when there is no limit."""
    return all(math.isfinite(v) and (limit is None or (0 <= v < limit and v == math.floor(v))) for v in values)


def step_rules_broken(row: np.ndarray, problem: Problem, action_size: int) -> set[str]:
    """The documented rules a step row breaks, by the kind the contract reports them under (empty: a good row)."""
    info = problem.info
    value = {name: float(row[column]) for column, name in enumerate(STEP_COLUMNS)}
    env, episode, step, reward = value['env_index'], value['episode'], value['step'], value['reward']
    terminated, truncated = value['terminated'], value['truncated']
    action = [float(v) for v in row[ACTION:ACTION + action_size]]
    observation = [float(v) for v in row[ACTION + action_size:]]
    broken = {f'{name} invalid' for name, value in (('env_index', env), ('episode', episode), ('step', step))
              if not is_id(value)}
    if problem.ranges is not None and not any(first <= env < limit for first, limit in problem.ranges):
        broken.add('env_index out of range')
    if not math.isfinite(reward):
        broken.add('reward not finite')
    broken |= {f'{name} not a flag' for name, value in (('terminated', terminated), ('truncated', truncated))
               if value not in (0.0, 1.0)}
    if step == 0:
        if not all(math.isnan(a) for a in action) or reward != 0 or terminated != 0 or truncated != 0:
            broken.add('step 0 not a reset')
    else:
        broken |= action_space_broken(action, info)
    if not below(observation, None):
        broken.add('obs not finite')
    if info is not None and not below(observation, info.num_states):
        broken.add('obs outside the space')
    return broken


def action_rules_broken(row: np.ndarray, problem: Problem) -> set[str]:
    """Rules of an action row; its env index may be any other env node's, that is for the env node to sort out."""
    broken = {f'{name} invalid' for name, value in zip(ACTION_COLUMNS, row) if not is_id(value)}
    broken |= action_space_broken([float(v) for v in row[len(ACTION_COLUMNS):-2]], problem.info)
    propensity, exploration = float(row[-2]), float(row[-1])
    limit = 1.0 + 1e-9 if problem.info is not None and problem.info.num_actions else math.inf
    if not (math.isnan(propensity) or 0 <= propensity <= limit and math.isfinite(propensity)):
        broken.add('propensity invalid')
    if not (math.isnan(exploration) or 0 <= exploration <= 1):
        broken.add('exploration invalid')
    return broken


def action_space_broken(action: list[float], info: EnvInfo | None) -> set[str]:
    broken = set() if below(action, None) else {'action not finite'}
    if info is not None and not below(action, info.num_actions):
        broken.add('action out of range')
    if info is not None and info.action_low is not None and any(
            value < low or value > high for value, low, high in zip(action, info.action_low, info.action_high)):
        broken.add('action out of bounds')  # NaN is outside no box: it is only not finite
    return broken


def assert_faults_match(faults, sent: np.ndarray, broken: list[set[str]]) -> np.ndarray:
    """Kept rows are exactly the good ones; each kind counted is one its first named row breaks."""
    good = np.array([not rules for rules in broken], dtype=bool)
    event('every row good' if good.all() else 'some rows dropped')
    for kind in faults.counts:
        event(f'dropped: {kind}')
    assert faults.ok.tolist() == good.tolist(), broken
    assert sum(faults.counts.values()) == int((~good).sum())
    for kind, text in faults.first.items():
        row = int(re.search(r'row (\d+)', text).group(1))
        assert kind in broken[row], (kind, text, broken[row])
    return good


@pytest.mark.filterwarnings('error')
@settings(max_examples=EXAMPLES, deadline=None)
@given(messages('step'))
def test_accept_steps_keeps_exactly_the_rows_that_keep_the_rules(case):
    problem, msg, sent, action_size, layout_broken = case
    try:
        batch, faults = accept_steps(msg, problem.info, problem.envs)
    except InvalidMessage as error:
        assert layout_broken, error
        event(f'refused whole: {error.kind}')
        return
    assert not layout_broken
    good = assert_faults_match(faults, sent, [step_rules_broken(row, problem, action_size) for row in sent])
    assert np.array_equal(batch.rows, sent[good], equal_nan=True)
    assert batch.env_index.dtype == np.int64 and batch.terminated.dtype == bool
    assert np.array_equal(batch.episode, sent[good, EPISODE])
    assert np.array_equal(batch.truncated, sent[good, TRUNCATED] == 1)
    if good.all():
        assert np.array_equal(decode_step(msg, problem.info, problem.envs).rows, sent, equal_nan=True)
    else:
        with pytest.raises(InvalidMessage):
            decode_step(msg, problem.info, problem.envs)


@pytest.mark.filterwarnings('error')
@settings(max_examples=EXAMPLES, deadline=None)
@given(messages('action'))
def test_accept_actions_keeps_exactly_the_rows_that_keep_the_rules(case):
    problem, msg, sent, _, layout_broken = case
    try:
        batch, faults = accept_actions(msg, problem.info)
    except InvalidMessage as error:
        assert layout_broken, error
        event(f'refused whole: {error.kind}')
        return
    assert not layout_broken
    good = assert_faults_match(faults, sent, [action_rules_broken(row, problem) for row in sent])
    ids = np.column_stack([batch.env_index, batch.episode, batch.step])
    assert ids.dtype == np.int64 and np.array_equal(ids, sent[good, :len(ACTION_COLUMNS)])
    assert np.array_equal(batch.action, sent[good, len(ACTION_COLUMNS):-2])
    assert np.array_equal(batch.propensities(), sent[good, -2], equal_nan=True)
    assert np.array_equal(batch.explorations(), sent[good, -1], equal_nan=True)
    if good.all():
        assert len(decode_action(msg, problem.info)) == len(sent)
    else:
        with pytest.raises(InvalidMessage):
            decode_action(msg, problem.info)


@pytest.mark.filterwarnings('error')
@settings(max_examples=EXAMPLES, deadline=None)
@given(lone_faults())
def test_step_faults_judges_a_lone_fault_as_the_rules_do(case):
    problem, rows = case
    faults = step_faults(rows, problem.action_size, problem.info, problem.envs)
    assert_faults_match(faults, rows, [step_rules_broken(row, problem, problem.action_size) for row in rows])
    assert len(faults.counts) <= 1 and sum(faults.counts.values()) <= 1
