"""Fitted Q iteration on random-policy data sets: optimality on toy-text envs, CartPole, bad input.

The data sets are made in-process by stepping the sim env with a seeded
random policy and pairing its step rows, the same rows a bag of the env_sim
node holds; exact values come from the env's true model.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from msg_bridge.errors import BagError, ConfigError, PolicyFileError
from msg_bridge.transitions import Transitions, pair_rows
from rl_agent.algorithms.fitted_q import (
    FittedQAgent,
    FittedQConfig,
    check_transitions,
    episode_returns,
    fitted_q_evaluation,
    fitted_q_iteration,
    merge_datasets,
    q_function,
    split_by_episode,
)
from rl_agent.algorithms.planning import evaluate_policy, start_value, value_iteration
from rl_agent.rollouts import collect_rows, monte_carlo_returns
from rl_env_sim.envs import make_env


def random_data(name: str, num_envs: int, steps: int, seed: int = 1) -> tuple[Transitions, object]:
    env = make_env(name, num_envs)
    rng = np.random.default_rng(seed)
    rows = collect_rows(env, lambda observation: rng.integers(env.num_actions, size=len(observation)), steps, seed)
    return pair_rows(rows, 1), env


def exact_values(env, result, gamma: float) -> tuple[float, float]:
    """Exact start-state value of the fitted greedy policy and the optimum, from the true model."""
    model = env.model
    transition, reward = model.transition_matrix(), model.expected_reward()
    policy = result.policy(np.arange(env.num_states, dtype=np.float64)[:, None])
    fitted = start_value(evaluate_policy(transition, reward, policy, gamma), model.initial)
    optimal = start_value(value_iteration(transition, reward, gamma).values, model.initial)
    return fitted, optimal


def test_fitted_q_tabular_frozen_lake_near_optimal():
    # FrozenLake-v1: 4x4, slippery, 100-step limit.
    data, env = random_data('FrozenLake-v1', 32, 500)
    config = FittedQConfig(gamma=0.99, iterations=2000, tolerance=1e-6)
    result = fitted_q_iteration(data, config, env.num_actions, env.num_states)
    fitted, optimal = exact_values(env, result, 0.99)
    assert result.stopped == 'tolerance'
    assert fitted >= 0.99 * optimal
    # FQE of the greedy policy on the held-out episodes agrees with the exact value.
    estimate = fitted_q_evaluation(data.select(result.holdout), result.policy, config, env.num_actions,
                                   env.num_states)
    assert estimate['fqe/start_value'] == pytest.approx(fitted, rel=0.15)


def test_fitted_q_tabular_from_greedy_data_keeps_the_tried_actions():
    # Data of the optimal policy try one action per state; an untried action must not win a tie.
    env = make_env('FrozenLake-v1', 16)
    model = env.model
    optimal = value_iteration(model.transition_matrix(), model.expected_reward(), 0.99).q_values
    rows = collect_rows(env, lambda observation: np.argmax(optimal[observation[:, 0].astype(np.int64)], axis=1),
                        300, seed=2)
    data = pair_rows(rows, 1)
    result = fitted_q_iteration(data, FittedQConfig(gamma=0.99, iterations=2000), env.num_actions, env.num_states)
    fitted, best = exact_values(env, result, 0.99)
    assert fitted >= 0.99 * best


def test_fitted_q_tabular_cliff_walking_optimal():
    data, env = random_data('CliffWalking-v1', 32, 800)
    result = fitted_q_iteration(data, FittedQConfig(gamma=0.99, iterations=500), env.num_actions, env.num_states)
    fitted, optimal = exact_values(env, result, 0.99)
    assert fitted == pytest.approx(optimal)
    returns = monte_carlo_returns(make_env('CliffWalking-v1', 4), result.policy, 4, 0.99, seed=0)
    assert returns['mc/mean_return'] == -13.0


@pytest.mark.slow
@pytest.mark.parametrize('regressor', ['extra_trees', 'linear'])
def test_fitted_q_cart_pole_beats_behaviour(regressor):
    data, _ = random_data('CartPole-v1', 20, 200)
    behaviour = episode_returns(data).mean()
    config = FittedQConfig(regressor=regressor, gamma=0.99, iterations=20 if regressor == 'extra_trees' else 50,
                           trees=10)
    result = fitted_q_iteration(data, config, 2)
    greedy = monte_carlo_returns(make_env('CartPole-v1', 16), result.policy, 16, 0.99, seed=0)['mc/mean_return']
    assert behaviour < 30
    assert greedy > 3 * behaviour


@pytest.mark.parametrize('regressor', ['tabular', 'linear', 'extra_trees', 'hist_boosting', 'neural'])
def test_fitted_q_saved_arrays_rebuild_the_same_q(regressor):
    data, env = random_data('FrozenLake-v1', 8, 100)
    config = FittedQConfig(regressor=regressor, iterations=3, trees=3, epochs=2, hidden=8, boosting_rounds=5)
    result = fitted_q_iteration(data, config, env.num_actions, env.num_states)
    rebuilt = q_function(regressor, {name: np.array(value) for name, value in result.q.state().items()})
    observation = np.arange(env.num_states, dtype=np.float64)[:, None]
    np.testing.assert_allclose(rebuilt.values(observation), result.q.values(observation), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize('regressor', ['linear', 'extra_trees', 'hist_boosting'])
@pytest.mark.parametrize('seed', [0, 1])
def test_fitted_q_an_action_the_data_never_take_is_never_chosen(regressor, seed):
    # The data of a policy that never leaves the car unpushed (as a greedy recording, or a split that held out
    # every episode with that action): before, hist_boosting failed in scikit-learn and extra_trees made every
    # Q NaN. MountainCar-v0's actions: push left, none, push right.
    env = make_env('MountainCar-v0', 4)
    rng = np.random.default_rng(seed)
    data = pair_rows(collect_rows(env, lambda o: np.where(rng.random(len(o)) < 0.5, 0, 2), 100, seed), 1)
    config = FittedQConfig(regressor=regressor, iterations=4, trees=5, boosting_rounds=5, holdout=0.0, seed=seed)
    result = fitted_q_iteration(data, config, 3)  # actions 0 and 2 taken, 1 never
    inside = rng.uniform(data.observation.min(axis=0), data.observation.max(axis=0), size=(200, 2))
    probe = np.vstack([data.observation, inside])  # the data's states and others in their box
    values = result.q.values(probe)
    assert np.isfinite(values).all()
    assert (values[:, 1] < np.minimum(values[:, 0], values[:, 2])).all()
    assert not (result.policy(probe) == 1).any()
    rebuilt = q_function(regressor, {name: np.array(value) for name, value in result.q.state().items()})
    np.testing.assert_allclose(rebuilt.values(probe), values, rtol=1e-12, atol=1e-12)  # saved as fitted


def test_fitted_q_split_keeps_episodes_whole():
    data, _ = random_data('FrozenLake-v1', 8, 200)
    held = split_by_episode(data, 0.25, seed=5)
    keys = data.env_index * 1_000_000 + data.episode
    assert not set(keys[held]) & set(keys[~held])
    episodes = len(np.unique(keys))
    assert len(np.unique(keys[held])) == round(0.25 * episodes)


def test_fitted_q_terminated_not_bootstrapped_truncated_is():
    # One state, one action, reward 1: a terminated move is worth 1, a truncated one 1 / (1 - gamma).
    observation = np.zeros((1, 1))
    for terminated, expected in ((True, 1.0), (False, 10.0)):
        data = Transitions(observation, np.zeros((1, 1)), np.ones(1), observation, np.array([terminated]),
                           np.array([not terminated]), np.zeros(1, np.int64), np.zeros(1, np.int64))
        config = FittedQConfig(gamma=0.9, iterations=1000, tolerance=1e-9, holdout=0.0)
        result = fitted_q_iteration(data, config, 1, 1)
        assert result.q.values(observation)[0, 0] == pytest.approx(expected, rel=1e-6)


def test_fitted_q_patience_keeps_best_holdout_iteration():
    data, env = random_data('FrozenLake-v1', 8, 200)
    config = FittedQConfig(regressor='tabular', iterations=300, patience=3, tolerance=0.0)
    result = fitted_q_iteration(data, config, env.num_actions, env.num_states)
    assert result.stopped == 'patience'
    losses = [record.holdout_relative for record in result.history]
    assert result.best_iteration == int(np.argmin(losses)) + 1
    assert len(result.history) == result.best_iteration + 3


def test_fitted_q_empty_data_named():
    with pytest.raises(BagError, match='run.bag: no transitions'):
        check_transitions(Transitions.empty(1), 'run.bag')


def test_fitted_q_nan_reward_named():
    data, _ = random_data('FrozenLake-v1', 2, 20)
    reward = data.reward.copy()
    reward[3] = np.nan
    with pytest.raises(BagError, match='run.bag: reward in transition 3 is not finite: nan'):
        check_transitions(dataclasses.replace(data, reward=reward), 'run.bag')


def test_fitted_q_action_out_of_range_named():
    data, _ = random_data('FrozenLake-v1', 2, 20)
    with pytest.raises(BagError, match=r'action 3.0 in transition 0 is not a discrete action in \[0, 2\)'):
        check_transitions(dataclasses.replace(data, action=np.full_like(data.action, 3.0)), 'run.bag', 2)


def test_fitted_q_mixed_observation_sizes_named():
    lake, _ = random_data('FrozenLake-v1', 2, 20)
    cart, _ = random_data('CartPole-v1', 2, 20)
    with pytest.raises(BagError, match='observation sizes differ.*lake.bag: 1, cart.bag: 4'):
        merge_datasets([('lake.bag', lake), ('cart.bag', cart)])


def test_fitted_q_merge_keeps_recordings_apart():
    first, _ = random_data('FrozenLake-v1', 2, 30, seed=1)
    second, _ = random_data('FrozenLake-v1', 2, 30, seed=2)
    merged = merge_datasets([('a', first), ('b', second)])
    assert len(merged) == len(first) + len(second)
    assert not set(merged.episode[: len(first)]) & set(merged.episode[len(first):])


def test_fitted_q_unknown_regressor_named():
    with pytest.raises(ConfigError, match="FittedQConfig.regressor = 'svm': must be one of tabular"):
        FittedQConfig(regressor='svm')


def test_fitted_q_tabular_needs_state_count():
    data, _ = random_data('CartPole-v1', 2, 20)
    with pytest.raises(ConfigError, match='regressor tabular needs a discrete state index'):
        fitted_q_iteration(data, FittedQConfig(), 2, None)


def test_fitted_q_online_agent_improves_by_refitting():
    # The notes' online loop, in-process: act epsilon-greedily, refit on all data every 2000 steps.
    from rl_agent.evaluation import evaluate, run_loop

    env = make_env('FrozenLake-v1', 16)
    agent = FittedQAgent(env.num_actions, env.num_states,
                         FittedQConfig(gamma=0.99, iterations=1000, refit_every=2000, epsilon=0.3))
    run_loop(agent, env, steps=8000, seed=4)
    assert agent.fits >= 3
    report = evaluate(agent, env, 0.99)
    assert report.ratio >= 0.9


def test_fitted_q_agent_refuses_a_table_of_another_env():
    agent = FittedQAgent(4, 16, FittedQConfig())
    with pytest.raises(PolicyFileError, match=r'table of shape \[48, 4\], this env needs \[16, 4\]'):
        agent.load_state({'regressor': np.array('tabular'), 'q_values': np.zeros((48, 4))})
