"""The contract's quick yes (``msg_bridge.contract.quick_checks``) never waves a bad row through.

For each kind of env (discrete actions and states, continuous actions without bounds, continuous
actions in a box) a good step message and a good action message are spoiled in one cell at a time,
every cell with every value of a list of near misses and junk written here. Whenever the spoiled cell
breaks a rule of a good row, as the property tests' own per-row predicates state the rules, the quick
check must say no; and it must say yes to the good messages themselves, or it would save nothing.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from step_rows import step_row, step_rows
from test_codec_properties import Problem, action_rules_broken, step_rules_broken

from msg_bridge.contract import EnvInfo, EnvRanges
from msg_bridge.contract.quick_checks import actions_clean, steps_clean

NAN, INF = float('nan'), float('inf')
JUNK = [NAN, INF, -INF, -1.0, -0.5, 0.5, 1.0, 1.2, 1.0 + 2e-9, 2.0, 2.5, 3.0, 4.0, -3.0, -6.0, 1e300,
        2.0**53, 2.0**53 - 1]

DISCRETE = EnvInfo(env='FrozenLake-v1', num_envs=4, observation_size=1, first_env_index=2, num_actions=4,
                   num_states=16)
UNBOUNDED = EnvInfo(env='spec', num_envs=4, observation_size=2, action_size=2, first_env_index=2)
BOX = EnvInfo(env='Pendulum-v1', num_envs=4, observation_size=3, action_size=1, first_env_index=2,
              action_low=[-2.0], action_high=[2.0])


def good_steps(info: EnvInfo) -> np.ndarray:
    """One row per env: a reset (step 0, action NaN) and three steps on, with actions inside the space."""
    action = [1.0] * info.action_size if info.num_actions else [-1.5] * info.action_size
    observation = [3.0] * info.observation_size
    return step_rows(step_row(2, 7, 0, observation=observation, action=[NAN] * info.action_size),
                     *(step_row(env, 7, 4, 1.0, action=action, observation=observation, terminated=env == 4)
                       for env in (3, 4, 5)))


def good_actions(info: EnvInfo, propensity: float, exploration: float) -> np.ndarray:
    action = [3.0] * info.action_size if info.num_actions else [1.75] * info.action_size
    return np.array([[env, 7, 4, *action, propensity, exploration] for env in (2, 3, 4, 5)], dtype=np.float64)


def problem(info: EnvInfo) -> Problem:
    return Problem(info.action_size, info.observation_size, info, None, [(info.first_env_index, info.env_limit)])


def spoiled(rows: np.ndarray):
    """Every copy of ``rows`` with one cell set to one junk value."""
    for (row, column), value in itertools.product(np.ndindex(rows.shape), JUNK):
        copy = rows.copy()
        copy[row, column] = value
        yield copy


@pytest.mark.parametrize('info', [DISCRETE, UNBOUNDED, BOX], ids=['discrete', 'unbounded', 'box'])
def test_the_quick_step_check_passes_only_messages_without_a_fault(info):
    rows = good_steps(info)
    assert not any(step_rules_broken(row, problem(info), info.action_size) for row in rows)
    assert steps_clean(rows, info.action_size, info, None) is (info.num_actions is not None)  # discrete only
    judged = 0
    for bad in spoiled(rows):
        if any(step_rules_broken(row, problem(info), info.action_size) for row in bad):
            judged += 1
            assert not steps_clean(bad, info.action_size, info, None), bad
    assert judged > 100


@pytest.mark.parametrize('others', [[], [(100, 104)], [(0, 1), (9, 12)]], ids=['one', 'two', 'three'])
def test_the_quick_step_check_of_a_learners_env_ranges_passes_only_indices_inside_one(others):
    """With the ranges a learner accepts (one range in the bounds, several looked up): every env index near
    or inside a range, and the junk, in each row."""
    envs = EnvRanges()
    envs.add(DISCRETE)
    for first, limit in others:
        envs.add(EnvInfo(env='FrozenLake-v1', num_envs=limit - first, observation_size=1, first_env_index=first,
                         num_actions=4, num_states=16))
    ranges = envs.ranges
    known = Problem(1, 1, DISCRETE, envs, ranges)
    rows = good_steps(DISCRETE)
    assert steps_clean(rows, 1, DISCRETE, envs)
    judged = 0
    for row, value in itertools.product(range(len(rows)), [*JUNK, 1.0, 6.0, 7.0, 8.0, 9.0, 11.0, 12.0, 99.0, 100.0,
                                                           103.0, 104.0, 0.0]):
        bad = rows.copy()
        bad[row, 0] = value
        broken = any(step_rules_broken(each, known, 1) for each in bad)
        judged += broken
        assert steps_clean(bad, 1, DISCRETE, envs) is not broken, (bad, ranges)
    assert judged > 40


@pytest.mark.parametrize('trailing', [(0.25, 0.1), (NAN, NAN), (1.0, 0.0)])
@pytest.mark.parametrize('info', [DISCRETE, UNBOUNDED, BOX], ids=['discrete', 'unbounded', 'box'])
def test_the_quick_action_check_passes_only_messages_without_a_fault(info, trailing):
    rows = good_actions(info, *trailing)
    assert not any(action_rules_broken(row, problem(info)) for row in rows) and actions_clean(rows, info)
    judged = 0
    for bad in spoiled(rows):
        if any(action_rules_broken(row, problem(info)) for row in bad):
            judged += 1
            assert not actions_clean(bad, info), bad
    assert judged > 50
