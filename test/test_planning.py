"""Planning: value iteration against an independent Bellman solve, expectimax, and the evaluation report."""

from __future__ import annotations

import json
from dataclasses import asdict

import gymnasium as gym
import numpy as np
import pytest

from msg_bridge.codec import EnvInfo
from rl_agent import evaluation
from rl_agent.algorithms import policy_metadata
from rl_agent.algorithms.model_based import ModelBased, ModelBasedConfig
from rl_agent.algorithms.planning import expectimax, greedy, value_iteration
from rl_agent.evaluation import evaluate, run_loop
from rl_agent.policy_file import save_arrays
from rl_env_sim.envs import make_env

GAMMA = 0.99


def gym_arrays(env_id: str) -> tuple[np.ndarray, np.ndarray]:
    """T[s, a, s'] of continuing moves and R[s, a], read straight from Gymnasium's ``P``."""
    unwrapped = gym.make(env_id).unwrapped
    num_states, num_actions = unwrapped.observation_space.n, unwrapped.action_space.n
    transition = np.zeros((num_states, num_actions, num_states))
    reward = np.zeros((num_states, num_actions))
    for state in range(num_states):
        for action in range(num_actions):
            for probability, next_state, step_reward, terminated in unwrapped.P[state][action]:
                reward[state, action] += probability * step_reward
                if not terminated:
                    transition[state, action, next_state] += probability
    return transition, reward


@pytest.mark.parametrize('env_id', ['FrozenLake8x8-v1', 'Taxi-v4'])
def test_value_iteration_matches_a_direct_bellman_solve_of_its_greedy_policy(env_id):
    model = make_env(env_id).model
    result = value_iteration(model.transition_matrix(), model.expected_reward(), GAMMA, tolerance=1e-10)
    assert result.converged
    transition, reward = gym_arrays(env_id)
    states = np.arange(len(reward))
    policy = greedy(result.q_values)
    # V_pi = (I - gamma P_pi)^-1 r_pi, on arrays built independently of the env package.
    exact = np.linalg.solve(np.eye(len(states)) - GAMMA * transition[states, policy], reward[states, policy])
    np.testing.assert_allclose(result.values, exact, rtol=0, atol=1e-6)
    # And the greedy policy is optimal: its values satisfy the Bellman optimality equation.
    np.testing.assert_allclose((reward + GAMMA * transition @ exact).max(axis=1), exact, rtol=0, atol=1e-6)


def random_mdp(num_states: int, num_actions: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    transition = rng.random((num_states, num_actions, num_states)) * (rng.random((num_states, 1, num_states)) < 0.3)
    transition /= transition.sum(axis=2, keepdims=True) + 0.2  # leaves some mass for termination
    return transition, rng.normal(size=(num_states, num_actions))


@pytest.mark.parametrize('horizon', [1, 2, 5, 12])
def test_expectimax_equals_horizon_sweeps_of_value_iteration(horizon):
    cases = [random_mdp(30, 3, seed=horizon)]
    for name in ('FrozenLake-v1', 'hallway'):
        model = make_env(name).model
        cases.append((model.transition_matrix(), model.expected_reward()))
    for transition, reward in cases:
        sweeps = value_iteration(transition, reward, GAMMA, tolerance=0.0, max_iterations=horizon)
        assert sweeps.iterations == horizon and not sweeps.converged
        roots = np.array([0, 0, len(reward) - 1])
        searched = expectimax(transition, reward, GAMMA, roots, horizon)
        np.testing.assert_allclose(searched, sweeps.q_values[roots], rtol=0, atol=1e-12)
        assert searched.max(axis=1)[0] == pytest.approx(sweeps.values[0], abs=1e-12)


def test_expectimax_stays_within_the_states_reachable_from_the_root():
    model = make_env('hallway').model
    transition, reward = model.transition_matrix(), model.expected_reward()
    # Nine moves from state 0 cannot reach the goal reward: the search sees only states 0..8.
    assert expectimax(transition, reward, GAMMA, np.array([0]), 9).max() == pytest.approx(1.0)
    assert expectimax(transition, reward, GAMMA, np.array([0]), 10).max() == pytest.approx(1000 * GAMMA**9)


def test_value_iteration_span_rule_and_sparse_matrix_give_the_same_solution():
    sparse = pytest.importorskip('scipy.sparse')
    transition, reward = random_mdp(40, 4, seed=7)
    dense = value_iteration(transition, reward, 0.9, tolerance=1e-12, stopping='span')
    flat = sparse.csr_array(transition.reshape(-1, 40))
    solved = value_iteration(flat, reward, 0.9, tolerance=1e-12, stopping='span')
    assert solved.iterations == dense.iterations
    np.testing.assert_allclose(solved.values, dense.values, rtol=0, atol=1e-12)
    max_change = value_iteration(transition, reward, 0.9, tolerance=1e-12)
    # The span of V_new - V is never above its largest |entry|, so the span rule stops no later.
    assert dense.iterations <= max_change.iterations
    np.testing.assert_allclose(greedy(dense.q_values), greedy(max_change.q_values))


class Constant:
    """An agent that always takes the same action (enough to exercise the episode path)."""

    def __init__(self, action: int) -> None:
        self.action = action

    def act(self, observation: np.ndarray, explore: bool = True, env_index: np.ndarray | None = None) -> np.ndarray:
        return np.full(len(observation), self.action)


def test_evaluation_is_exact_on_a_known_model():
    env = make_env('hallway')
    report = evaluate(Constant(1), env, GAMMA)
    assert report.method == 'exact'
    assert report.value == pytest.approx(1000 * GAMMA**9) and report.ratio == pytest.approx(1.0)
    assert evaluate(Constant(0), env, GAMMA).value == pytest.approx(1.0)


def test_evaluation_runs_greedy_episodes_without_a_model():
    env = make_env('CartPole-v1', 4)
    assert env.model is None
    report = evaluate(Constant(0), env, GAMMA, episodes=20)
    # Pushing left all the time topples the pole within a dozen steps (+1 per step).
    assert report.method == 'episodes' and report.episodes == 20
    assert 7.0 <= report.value <= 12.0


def test_evaluation_cli_reports_a_saved_policy(tmp_path, capsys):
    env = make_env('FrozenLake-v1', 16)
    agent = ModelBased(env.num_states, env.num_actions, ModelBasedConfig(epsilon_decay_steps=5_000))
    run_loop(agent, env, steps=20_000, seed=5)
    info = EnvInfo(env='FrozenLake-v1', num_envs=16, observation_size=1, num_actions=4, num_states=16,
                   max_episode_steps=100)
    save_arrays(tmp_path / 'policy', agent.state(), {**policy_metadata('model_based', agent), 'env': asdict(info)})
    assert evaluation.main([str(tmp_path / 'policy')]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report['method'] == 'exact' and report['algorithm'] == 'model_based'
    assert report['ratio'] >= 0.95
