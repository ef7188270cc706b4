"""Policy search: both gradient estimates turn the hallway's uniform policy into going right."""

from __future__ import annotations

import numpy as np
import pytest

from msg_bridge.codec import EnvInfo
from msg_bridge.errors import ConfigError
from msg_bridge.transitions import Transitions
from rl_agent.algorithms import algorithm_entry
from rl_agent.algorithms.policy_search import Features, PolicySearch, PolicySearchConfig, build_policy_search, softmax
from rl_agent.evaluation import run_loop
from rl_agent.policy_file import load_arrays
from rl_env_sim.envs import make_env
from rl_env_sim.envs.hallway import RIGHT

GAMMA = 0.99
STEPS = 20_000
TRAINED = r'training done after (\d+) steps'
ESTIMATORS = {
    'reinforce': {'estimator': 'reinforce', 'learning_rate': 0.01, 'episodes_per_update': 16},
    'finite_difference_coordinate': {'estimator': 'finite_difference', 'learning_rate': 0.01,
                                     'episodes_per_update': 2, 'perturbation': 1.0},
    'finite_difference_random': {'estimator': 'finite_difference', 'directions': 'random',
                                 'learning_rate': 0.01, 'episodes_per_update': 2, 'perturbation': 0.5},
}


def start_value(probabilities: np.ndarray) -> float:
    """Exact discounted start value of a stochastic policy (S, A) on the hallway's true model."""
    model = make_env('hallway').model
    transition, reward = model.transition_matrix(), model.expected_reward()
    p_pi = np.einsum('sa,sat->st', probabilities, transition)
    r_pi = (probabilities * reward).sum(axis=1)
    return float(model.initial @ np.linalg.solve(np.eye(len(r_pi)) - GAMMA * p_pi, r_pi))


def hallway_probabilities(agent: PolicySearch) -> np.ndarray:
    return agent.probabilities(np.arange(11, dtype=np.float64)[:, None])


@pytest.mark.parametrize('name', sorted(ESTIMATORS))
def test_policy_search_hallway_improves_from_uniform_to_going_right(name):
    env = make_env('hallway', 16)
    agent = build_policy_search(EnvInfo('hallway', 16, 1, num_actions=2, num_states=11),
                                PolicySearchConfig(gamma=GAMMA, seed=0, **ESTIMATORS[name]))
    uniform = hallway_probabilities(agent)
    np.testing.assert_allclose(uniform, 0.5)
    run_loop(agent, env, steps=STEPS, seed=0)
    learned = hallway_probabilities(agent)
    before, after, optimal = start_value(uniform), start_value(learned), 1000 * GAMMA**9
    print(f'{name}: start value {before:.1f} (uniform) -> {after:.1f} after {agent.updates} updates, '
          f'optimal {optimal:.1f}, P(right | 0) = {learned[0, RIGHT]:.3f}')
    assert agent.act(np.array([[0.0]]), explore=False)[0] == RIGHT
    assert learned[0, RIGHT] > 0.95
    assert after > 10 * before and after > 0.9 * optimal


def test_finite_difference_runs_antithetic_pairs_on_the_envs_of_a_batch():
    config = PolicySearchConfig(estimator='finite_difference', perturbation=2.0)
    agent = PolicySearch(Features(11, 1), 2, 4, config)
    theta = agent._row_theta(np.arange(4))
    np.testing.assert_allclose(theta[0] + theta[1], 0.0)  # env 0 at +epsilon d_0, env 1 at -epsilon d_0
    np.testing.assert_allclose(np.abs(theta[0]).sum(), 2.0)  # one coordinate, moved by epsilon
    assert not np.allclose(theta[0], theta[2])  # the second pair perturbs another coordinate


def moves(env: int, episode: int, rewards: list[float], terminated: bool) -> Transitions:
    count = len(rewards)
    return Transitions(np.zeros((count, 1)), np.ones((count, 1)), np.array(rewards), np.zeros((count, 1)),
                       np.arange(count) == count - 1 if terminated else np.zeros(count, bool),
                       np.zeros(count, bool), np.full(count, env), np.full(count, episode))


def test_policy_search_drops_episodes_begun_under_an_older_theta():
    agent = PolicySearch(Features(11, 1), 2, 2, PolicySearchConfig(episodes_per_update=1))
    agent.update(moves(1, 0, [0.0, 0.0], terminated=False))  # env 1 is mid-episode
    agent.update(moves(0, 0, [5.0], terminated=True))  # env 0 finishes: one episode, an update
    assert agent.updates == 1
    agent.update(moves(1, 0, [7.0], terminated=True))  # env 1's episode straddled the update
    assert agent.updates == 1 and not agent.finished
    agent.update(moves(1, 1, [7.0], terminated=True))  # its next episode counts
    assert agent.updates == 2


def test_policy_search_uses_the_observation_and_a_constant_on_continuous_envs():
    env = make_env('CartPole-v1', 4)
    info = EnvInfo('CartPole-v1', 4, env.observation_size, num_actions=env.num_actions)
    agent = build_policy_search(info, PolicySearchConfig(episodes_per_update=4))
    assert agent.theta.shape == (env.observation_size + 1, 2)
    run_loop(agent, env, steps=400, seed=0)
    assert agent.updates >= 1 and np.abs(agent.theta).sum() > 0


def test_policy_search_refuses_finite_differences_on_one_env():
    with pytest.raises(ConfigError, match='num_envs=1'):
        build_policy_search(EnvInfo('hallway', 1, 1, num_actions=2, num_states=11),
                            PolicySearchConfig(estimator='finite_difference'))
    with pytest.raises(ConfigError, match='estimator'):
        PolicySearchConfig(estimator='genetic')


@pytest.mark.slow
def test_policy_search_reinforce_through_ros_goes_right(launch, tmp_path):
    launch('env_sim', {'env': 'hallway', 'num_envs': 16, 'seed': 0})
    learner = launch('learner', {
        'algorithm': 'policy_search', 'policy_path': str(tmp_path / 'policy'), 'max_steps': STEPS,
        'gamma': GAMMA, 'seed': 0, 'exit_when_done': True, **ESTIMATORS['reinforce'],
    })
    learner.wait_for(TRAINED, timeout=60)
    learner.process.wait(timeout=10)
    arrays, metadata = load_arrays(tmp_path / 'policy')
    assert metadata['algorithm'] == 'policy_search' and metadata['updates'] > 10
    entry = algorithm_entry('policy_search')
    agent = entry.build(EnvInfo('hallway', 16, 1, num_actions=2, num_states=11), entry.config())
    agent.load_state(arrays)
    learned = hallway_probabilities(agent)
    print(f'reinforce through ROS: P(right | 0) = {learned[0, RIGHT]:.3f}, start value {start_value(learned):.1f}')
    assert learned[0, RIGHT] > 0.95


OFFSET = 2**40


def test_finite_difference_pairs_follow_env_indices_in_act_and_update():
    # Four envs on two env nodes; the second node (first env index 2**40) is heard first, its rows reversed.
    config = PolicySearchConfig(estimator='finite_difference', perturbation=0.5, learning_rate=0.1,
                                episodes_per_update=1)
    agent = PolicySearch(Features(11, 1), 2, 4, config)
    arrival = [np.array([OFFSET + 1, OFFSET]), np.array([3, 2])]
    slots = {OFFSET: 0, OFFSET + 1: 1, 2: 2, 3: 3}  # slot by first appearance; pair k is slots 2k, 2k + 1
    start = np.zeros((2, 1))
    for envs in arrival:
        probabilities = agent.behaviour(start, env_index=envs)
        for row, env in enumerate(envs):
            slot = slots[int(env)]
            sign = 1.0 if slot % 2 == 0 else -1.0
            theta = np.zeros((11, 2))
            theta.flat[slot // 2] = sign * config.perturbation  # coordinate d_k of pair k, at the first update
            np.testing.assert_allclose(probabilities[row], softmax(theta[0]))
    returns = {OFFSET: 3.0, OFFSET + 1: 1.0, 2: -2.0, 3: 6.0}
    for envs in arrival:
        reward = np.array([returns[int(env)] for env in envs])
        done = np.ones(2, dtype=bool)
        agent.update(Transitions(start, np.zeros((2, 1)), reward, start, done, ~done, envs, np.zeros(2)))
    assert agent.updates == 1
    # (J+ - J-) / (2 epsilon) along each pair's coordinate: pair 0 is the second node's, pair 1 the first's.
    expected = np.zeros((11, 2))
    expected.flat[0] = config.learning_rate * (returns[OFFSET] - returns[OFFSET + 1]) / (2 * config.perturbation)
    expected.flat[1] = config.learning_rate * (returns[2] - returns[3]) / (2 * config.perturbation)
    np.testing.assert_allclose(agent.theta, expected)
    assert len(agent.fresh_from) == 4  # per env seen, not per env index
