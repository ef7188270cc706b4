"""The batched envs: the hallway and grid worlds as specified, the Gymnasium adapter's true model."""

from __future__ import annotations

import re
import sys

import gymnasium as gym
import numpy as np
import pytest

from msg_bridge.codec import ActionBatch
from msg_bridge.errors import ConfigError
from rl_env_sim.envs import ENVS, GYMNASIUM, env_entry, make_env, observation_box
from rl_env_sim.envs.hallway import LEFT, RIGHT
from rl_env_sim.session import EnvSession


def test_hallway_follows_the_course_notes():
    env = make_env('hallway', 2)
    assert env.reset(seed=0)[:, 0].tolist() == [0, 0]
    result = env.step(np.array([LEFT, RIGHT]))
    assert result.reward.tolist() == [1.0, 0.0]
    assert result.terminated.tolist() == [True, False]
    assert result.observation[1, 0] == 1
    for state in range(2, 10):
        result = env.step(np.array([RIGHT, RIGHT]))
        assert result.observation[1, 0] == state and result.reward[1] == 0
    result = env.step(np.array([RIGHT, RIGHT]))
    assert result.observation[1, 0] == 10 and result.reward[1] == 1000 and result.terminated[1]
    result = env.step(np.array([LEFT, LEFT]))  # env 1 restarts: reward 0, state 0, flagged as started
    assert result.started[1] and result.observation[1, 0] == 0 and result.reward[1] == 0


def test_hallway_left_from_a_middle_state_moves_back():
    env = make_env('hallway', 1)
    env.reset(seed=0)
    env.step(np.array([RIGHT]))
    env.step(np.array([RIGHT]))
    result = env.step(np.array([LEFT]))
    assert result.observation[0, 0] == 1 and result.reward[0] == 0 and not result.terminated[0]


def test_gridworld_walls_goal_pit_and_slip():
    env = make_env('gridworld', 1, options={'map': ['S#G', '.P.'], 'slip': 0.0})
    model = env.model
    # From S (cell 0): right bumps the wall (stay), down goes to cell 3.
    assert model.next_state[0, 2, 0] == 0 and model.next_state[0, 1, 0] == 3
    # From cell 3, right is the pit: reward -1, episode ends.
    assert model.next_state[3, 2, 0] == 4 and model.reward[3, 2, 0] == -1 and model.terminated[3, 2, 0]
    slippery = make_env('gridworld', 1, options={'map': ['S.G'], 'slip': 0.2}).model
    np.testing.assert_allclose(slippery.probability[1, 2, :3], [0.8, 0.1, 0.1])
    assert slippery.reward[1, 2, 0] == 1.0


def test_gridworld_map_errors_name_the_problem():
    with pytest.raises(ConfigError, match=r"row 1 '.x.': unknown cells \['x'\]"):
        make_env('gridworld', 1, options={'map': ['S..', '.x.']})
    with pytest.raises(ConfigError, match='unknown, use one of'):
        make_env('gridworld', 1, options={'map': 'nowhere'})
    with pytest.raises(ConfigError, match='slip'):
        make_env('gridworld', 1, options={'map': 'corridor', 'slip': 2.0})


@pytest.mark.parametrize('env_id', ['FrozenLake-v1', 'CliffWalking-v1', 'Taxi-v4'])
def test_gym_adapter_exposes_the_true_model(env_id):
    env = make_env(env_id, 3)
    reference = gym.make(env_id).unwrapped
    for state in range(0, env.num_states, 7):
        for action in range(env.num_actions):
            outcomes = reference.P[state][action]
            expected = {}
            for probability, next_state, reward, done in outcomes:
                key = (next_state, reward, done)
                expected[key] = expected.get(key, 0.0) + probability
            got = {}
            for m in range(env.model.probability.shape[2]):
                if env.model.probability[state, action, m] > 0:
                    key = (env.model.next_state[state, action, m], env.model.reward[state, action, m],
                           env.model.terminated[state, action, m])
                    got[key] = got.get(key, 0.0) + env.model.probability[state, action, m]
            assert got.keys() == expected.keys()
            for key in got:
                assert got[key] == pytest.approx(expected[key])


def test_tabular_env_steps_all_copies_with_the_model_frequencies():
    env = make_env('FrozenLake-v1', 20_000)
    env.reset(seed=1)
    result = env.step(np.full(20_000, 2))  # right from the start state 0, slippery
    frequencies = np.bincount(result.observation[:, 0].astype(int), minlength=16) / 20_000
    assert frequencies[[0, 1, 4]] == pytest.approx([1 / 3, 1 / 3, 1 / 3], abs=0.02)


def test_time_limit_truncates_and_not_terminates():
    env = make_env('hallway', 1, max_episode_steps=3)
    env.reset(seed=0)
    flags = [env.step(np.array([RIGHT])) for _ in range(3)]
    assert [f.truncated[0] for f in flags] == [False, False, True]
    assert not any(f.terminated[0] for f in flags)


def test_same_seed_same_run():
    runs = []
    for _ in range(2):
        env = make_env('FrozenLake-v1', 8)
        env.reset(seed=5)
        runs.append(np.concatenate([env.step(np.full(8, 1)).observation for _ in range(20)]))
    np.testing.assert_array_equal(*runs)


def test_cartpole_runs_through_the_loop_adapter():
    env = make_env('CartPole-v1', 3)
    assert env.reset(seed=0).shape == (3, 4) and env.model is None and env.max_episode_steps == 500
    result = env.step(np.array([0, 1, 0]))
    assert result.reward.tolist() == [1.0, 1.0, 1.0]


def test_every_registered_env_builds_under_its_own_name():
    for name in ENVS:
        env = make_env(name, 2)
        assert env.name == name and env.reset(seed=0).shape == (2, env.observation_size)
        assert env.has_regret == name.endswith('_bandit')  # only a bandit knows what each pull cost
    assert env_entry('CartPole-v1') is GYMNASIUM and observation_box('hallway') is None


@pytest.mark.parametrize('env_id', sorted(GYMNASIUM.boxes))
def test_a_known_box_fits_the_env_and_its_limits(env_id):
    low, high = observation_box(env_id)
    env = make_env(env_id, 8)
    start = env.reset(seed=0)
    assert len(low) == len(high) == env.observation_size and np.all(np.less(low, high))
    assert np.all((start >= low) & (start <= high))
    space = gym.make(env_id).observation_space  # within the limits the space does give
    finite = np.isfinite(space.high) & (space.high < 1e30)
    assert np.all(np.asarray(high)[finite] <= space.high[finite])
    assert np.all(np.asarray(low)[finite] >= space.low[finite])


def test_unknown_env_is_a_config_error():
    with pytest.raises(ConfigError, match="env 'NoSuchEnv-v0'"):
        make_env('NoSuchEnv-v0', 1)


def test_session_drops_stale_and_duplicate_actions_and_steps_in_lockstep():
    session = EnvSession(make_env('hallway', 2), seed=0)
    first = session.reset()

    def answer(envs, episode, step, action=RIGHT):
        count = len(envs)
        return ActionBatch(np.array(envs), np.full(count, episode), np.full(count, step), np.full((count, 1), action))

    assert session.offer(answer([0], 0, 0)) is None          # env 1 has no action yet
    assert session.offer(answer([0], 0, 0)) is None          # a second answer: duplicate
    assert session.offer(answer([1], 0, 5)) is None          # answers a step that is not current: stale
    batch = session.offer(answer([1], 0, 0))
    assert batch is not None and batch.step.tolist() == [1, 1]
    assert session.stats.duplicate_actions == 1 and session.stats.stale_actions == 1
    assert first.step.tolist() == [0, 0] and np.isnan(first.action).all()
    assert batch.action[:, 0].tolist() == [RIGHT, RIGHT]
    assert session.offer(answer([0, 1], 0, 0)) is None  # step 0 answered again after the move: duplicate
    assert session.stats.duplicate_actions == 3 and session.stats.stale_actions == 1


@pytest.mark.parametrize('name,options,match', [
    ('', {}, r"env '': empty, use one of hallway, gridworld"),
    ('nope', {}, r"env 'nope': unknown, use hallway, gridworld, a bandit or a registered Gymnasium id"),
    ('FrozenLake', {}, r'did you mean FrozenLake-v1'),
    ('gridworld', {'map': 'nope'}, r"gridworld map 'nope': unknown, use one of \['cliff', 'corridor', 'rooms'\]"),
    ('gridworld', {'map': 5}, r'grid map 5: expected a map name or a list of rows'),
    ('gridworld', {'map': ['S' * 300] * 300}, r'grid map of 300 x 300 cells: at most 65536 cells'),
    ('gridworld', {'walls': 1}, r"gridworld options \['walls'\]: unknown, allowed are map, slip"),
    ('gridworld', {'slip': 'x'}, r"grid slip = 'x': expected a finite number"),
    ('gridworld', {'goal_reward': float('nan')}, r'grid goal_reward = nan: expected a finite number'),
    ('FrozenLake-v1', {'map_name': '9x9'}, r"env 'FrozenLake-v1': options \{'map_name': '9x9'\} refused \(KeyError"),
    ('FrozenLake-v1', {'desc': 5}, r"env 'FrozenLake-v1': options \{'desc': 5\} refused \(ValueError"),
    ('gaussian_bandit', {'num_arms': 10**9}, r'num_arms = 1000000000: expected a positive int up to 10000'),
    ('gaussian_bandit', {'noise': float('inf')}, r'noise = inf: expected a positive float'),
    ('bernoulli_bandit', {'means': [float('nan'), 0.5]}, r'means = \[nan, 0.5\]: expected a list of 2 to 10000'),
])
def test_a_bad_env_name_or_option_is_one_config_error_line(name, options, match):
    with pytest.raises(ConfigError, match=match) as error:
        make_env(name, 2, options=options)
    assert '\n' not in str(error.value) and len(str(error.value)) < 400


def test_a_bandit_too_large_to_allocate_is_refused():
    with pytest.raises(ConfigError, match=r'1000000 envs of 10000 arm parameters each are more than'):
        make_env('gaussian_bandit', 1_000_000, options={'num_arms': 10_000})


def test_an_env_name_never_imports_a_module():
    assert 'this' not in sys.modules  # `import this` prints the Zen of Python: a module no test imports
    with pytest.raises(ConfigError, match="env 'this:Zen-v0': unknown"):
        make_env('this:Zen-v0')
    assert 'this' not in sys.modules


@pytest.mark.parametrize('parameters,match', [
    ({'env': "''"}, r"env '': empty"),
    ({'env': 'gridworld', 'env_options': "'{map: nope}'"}, r"gridworld map 'nope': unknown"),
    ({'env': 'FrozenLake-v1', 'env_options': "'{map_name: 9x9}'"}, r'refused \(KeyError'),
    ({'env': 'this:Zen-v0'}, r"env 'this:Zen-v0': unknown"),
])
def test_env_sim_exits_2_with_one_line_for_a_bad_env(launch, parameters, match):
    node = launch('env_sim', parameters)
    node.process.wait(timeout=30)
    output = node.output()
    errors = [line for line in output.splitlines() if line.startswith('error: ')]
    assert node.process.returncode == 2 and 'Traceback' not in output, output
    assert len(errors) == 1 and re.search(match, errors[0]), output
    assert 'Zen of Python' not in output


def test_env_sim_exits_2_with_one_line_for_an_empty_parameter_value(launch):
    node = launch('env_sim', {'env': ''})
    node.process.wait(timeout=30)
    output = node.output()
    assert node.process.returncode == 2 and 'Traceback' not in output, output
    assert len([line for line in output.splitlines() if line.startswith('error: ')]) == 1, output


def test_a_box_action_env_runs_through_the_loop_adapter_and_announces_its_bounds():
    env = make_env('MountainCarContinuous-v0', 2)
    assert env.num_actions is None and env.action_size == 1
    assert env.action_low.tolist() == [-1.0] and env.action_high.tolist() == [1.0]
    env.reset(seed=0)
    reference = gym.make('MountainCarContinuous-v0')
    first = np.random.default_rng(0).integers(2**31, size=2)[0]  # copy 0's seed, drawn as env_sim draws it
    reference.reset(seed=int(first))
    result = env.step(np.array([[0.7], [-0.3]]))
    observation, reward, *_ = reference.step(np.array([0.7], dtype=np.float32))
    assert np.array_equal(result.observation[0], observation.astype(np.float64)) and result.reward[0] == reward


def _run(env_id: str, num_envs: int, seed: int, early: bool) -> list[np.ndarray]:
    """Every output of 150 random steps, with or without the new episodes begun between steps, and of a reset
    without a seed after every step that ended an episode, one time in four (``RosEnv``'s way)."""
    env = make_env(env_id, num_envs)
    outputs = [env.reset(seed=seed)]
    actions = np.random.default_rng(seed + 1).integers(2, size=(150, num_envs))
    for number, row in enumerate(actions):
        if early:
            env.start_ended_episodes()
        result = env.step(row)
        outputs += [result.observation, result.reward, result.terminated, result.truncated, result.started]
        if (result.terminated | result.truncated).any() and number % 4 == 0:
            if early:
                env.start_ended_episodes()  # env_sim begins them before the reset service's call comes
            outputs.append(env.reset())
    return outputs


@pytest.mark.parametrize('seed', [0, 1, 2])
@pytest.mark.parametrize('env_id', ['CartPole-v1', 'FrozenLake-v1'])
def test_episodes_begun_while_waiting_for_actions_change_no_step(env_id, seed):
    """CartPole restarts early (its restarts and steps draw apart), FrozenLake as before; both alike."""
    early, usual = _run(env_id, 16, seed, early=True), _run(env_id, 16, seed, early=False)
    assert len(early) == len(usual) > 150 * 5 + 10  # resets came between the steps
    assert sum(int(output.sum()) for output in usual if output.dtype == bool) >= 20  # and restarts
    assert all(np.array_equal(mine, theirs) for mine, theirs in zip(early, usual))


@pytest.mark.parametrize('bad', [-1.0, 4.0, 1e300, -1e300, float('nan'), float('inf')])
def test_a_tabular_env_refuses_an_action_outside_its_actions_naming_it(bad):
    """In-process callers (env_sim checks actions first): a wrong action never steps another (s, a) row."""
    env = make_env('FrozenLake-v1', 3)
    env.reset(seed=0)
    before = env.state.copy()
    with pytest.raises(ValueError, match=rf"FrozenLake-v1: action {re.escape(repr(bad))} is not in \[0, 4\)"):
        env.step(np.array([1.0, bad, 2.0]))
    assert np.array_equal(env.state, before)  # nothing stepped
    env.step(np.array([0, 3, 2]))  # the env goes on


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_tabular_start_states_are_the_draws_of_generator_choice(seed):
    """The ground truth: ``Generator.choice(p=initial)`` of a generator of the same seed, row counts 1 to 300."""
    from rl_env_sim.envs.tabular import TabularEnv, TabularModel

    initial = np.array([0.1, 0.2, 0.0, 0.3, 0.4])
    outcomes = [[[(1.0, state, 0.0, False)]] for state in range(len(initial))]
    env = TabularEnv(TabularModel.from_outcomes(outcomes, initial), num_envs=300, max_episode_steps=None,
                     name='five')
    env.reset(seed=seed)
    expected = np.random.default_rng(seed)
    assert env.state.tolist() == expected.choice(len(initial), size=300, p=initial).tolist()
    for count in (1, 7, 300):
        env._reset_rows(np.arange(count))
        assert env.state[:count].tolist() == expected.choice(len(initial), size=count, p=initial).tolist()
    with pytest.raises(ValueError, match='(?i)probabilities'):  # choice's own refusal, at construction
        TabularEnv(TabularModel.from_outcomes(outcomes, initial - 0.05), num_envs=1, max_episode_steps=None,
                   name='five')
