"""Model-based RL: the Laplace-corrected counts, terminal moves, both planners, and the closed loop."""

from __future__ import annotations

import numpy as np
import pytest

from msg_bridge.errors import ConfigError
from msg_bridge.transitions import Transitions
from rl_agent.algorithms.model_based import CountModel, ModelBased, ModelBasedConfig
from rl_agent.algorithms.planning import evaluate_policy, greedy, start_value, value_iteration
from rl_agent.algorithms.q_learning import QLearning, QLearningConfig
from rl_agent.evaluation import exact_value, run_loop
from rl_agent.policy_file import load_arrays
from rl_env_sim.envs import make_env
from rl_env_sim.envs.hallway import LEFT, RIGHT

GAMMA = 0.99
BUDGET = 12_288  # env steps given to both learners through ROS
TRAINED = r'training done after (\d+) steps'


def moves(rows: list[tuple[int, int, float, int, bool]]) -> Transitions:
    """Transitions from (state, action, reward, next_state, terminated) tuples."""
    state, action, reward, next_state, terminated = (np.array(column) for column in zip(*rows))
    count = len(rows)
    return Transitions(state[:, None].astype(float), action[:, None].astype(float), reward.astype(float),
                       next_state[:, None].astype(float), terminated.astype(bool), np.zeros(count, bool),
                       np.zeros(count, np.int64), np.zeros(count, np.int64))


def test_count_model_applies_the_laplace_correction():
    model = CountModel(num_states=3, num_actions=2)
    batch = moves([(0, 1, 1.0, 1, False), (0, 1, 3.0, 1, False), (0, 1, 2.0, 2, False)])
    model.add(batch.observation[:, 0].astype(int), batch.action[:, 0].astype(int), batch.reward,
              batch.next_observation[:, 0].astype(int), batch.terminated)
    # (#(s,a,s') + 1) / (#(s,a) + |S|) with #(0,1) = 3: s'=0 -> 1/6, s'=1 -> 3/6, s'=2 -> 2/6.
    np.testing.assert_allclose(model.transition()[0, 1], [1 / 6, 3 / 6, 2 / 6])
    np.testing.assert_allclose(model.transition()[1, 0], [1 / 3] * 3)  # never tried: uniform
    assert model.reward()[0, 1] == pytest.approx(2.0)
    assert model.reward()[1, 0] == 0.0


def test_count_model_keeps_terminal_moves_out_of_the_future():
    model = CountModel(num_states=2, num_actions=1)
    batch = moves([(0, 0, 1.0, 1, True)] * 6 + [(0, 0, 0.0, 1, False)] * 2)
    model.add(batch.observation[:, 0].astype(int), batch.action[:, 0].astype(int), batch.reward,
              batch.next_observation[:, 0].astype(int), batch.terminated)
    transition = model.transition()[0, 0]
    # 8 moves: 6 ended, 2 continued to state 1; pseudo-counts go to continuing moves only.
    np.testing.assert_allclose(transition, [1 / 10, 3 / 10])
    assert 1.0 - transition.sum() == pytest.approx(6 / 10)  # the planned probability of ending


def test_model_based_config_names_a_bad_field():
    with pytest.raises(ConfigError, match='replan_every'):
        ModelBasedConfig(replan_every=0)
    with pytest.raises(ConfigError, match='planner'):
        ModelBasedConfig(planner='mcts')


@pytest.mark.parametrize('planner', ['value_iteration', 'expectimax'])
def test_model_based_hallway_learns_to_go_right(planner):
    env = make_env('hallway', 8)
    config = ModelBasedConfig(planner=planner, horizon=12, replan_every=64, epsilon_decay_steps=1_000)
    agent = ModelBased(env.num_states, env.num_actions, config)
    run_loop(agent, env, steps=3_000, seed=1)
    assert agent.plans > 10
    assert agent.act(np.array([[0.0]]), explore=False)[0] == RIGHT
    # The exit move on the left of state 0 was learned as terminal with reward 1.
    assert agent.reward[0, LEFT] == pytest.approx(1.0)
    visits = agent.model.visits[0, LEFT]
    assert visits > 0 and agent.transition[0, LEFT].sum() == pytest.approx(11 / (visits + 11))
    if planner == 'value_iteration':
        learned, optimal = exact_value(agent, env, GAMMA)
        assert learned == pytest.approx(optimal)


def test_model_based_state_round_trips_through_load_state():
    env = make_env('FrozenLake-v1', 16)
    agent = ModelBased(env.num_states, env.num_actions, ModelBasedConfig(seed=2))
    run_loop(agent, env, steps=2_000, seed=2)
    copy = ModelBased(env.num_states, env.num_actions, ModelBasedConfig())
    copy.load_state({name: np.array(value) for name, value in agent.state().items()})
    for name in ('continuing', 'terminations', 'reward_sum'):
        np.testing.assert_array_equal(copy.state()[name], agent.state()[name])
    # Loading plans on the loaded counts (the original last planned up to replan_every steps ago).
    solved = value_iteration(agent.model.transition(), agent.model.reward(), GAMMA, 1e-10)
    np.testing.assert_allclose(copy.state()['q_values'], solved.q_values, atol=1e-6)


SEEDS = range(20)


def in_process_ratio(agent, seed: int) -> float:
    """Learned/optimal start value after BUDGET env steps, as the ROS test trains (64 envs, seed for both)."""
    env = make_env('FrozenLake-v1', 64)
    run_loop(agent, env, steps=BUDGET, seed=seed)
    learned, optimal = exact_value(agent, env, GAMMA)
    return learned / optimal


def test_model_based_frozenlake_beats_q_learning_on_each_of_20_seeds():
    # Measured over seeds 0-19: model_based ends at 0.889-1.000 of optimal and reaches
    # 95% on 10 of the 20 seeds; q_learning ends at 0.108-0.473. Equal methods would put
    # model_based ahead on all 20 seeds with probability 2**-20 (sign test).
    ratios = np.array([(in_process_ratio(ModelBased(16, 4, ModelBasedConfig(epsilon_decay_steps=BUDGET // 2,
                                                                             seed=seed)), seed),
                        in_process_ratio(QLearning(16, 4, QLearningConfig(epsilon_decay_steps=BUDGET // 2,
                                                                          seed=seed)), seed))
                       for seed in SEEDS])
    model_based, q_learning = ratios.T
    print(f'{BUDGET} env steps over {len(SEEDS)} seeds: model_based {np.round(model_based, 3)}, '
          f'q_learning {np.round(q_learning, 3)}')
    assert (model_based > q_learning).all()
    assert (model_based >= 0.85).all() and (q_learning < 0.85).all()
    assert (model_based >= 0.95).sum() >= len(SEEDS) // 2


def greedy_ratio(q_values: np.ndarray) -> float:
    """Start value of the greedy policy of a Q-table over the optimal one, on FrozenLake's true model."""
    model = make_env('FrozenLake-v1').model
    transition, reward = model.transition_matrix(), model.expected_reward()
    learned = start_value(evaluate_policy(transition, reward, greedy(q_values), GAMMA), model.initial)
    optimal = start_value(value_iteration(transition, reward, GAMMA).values, model.initial)
    return learned / optimal


def train(launch, tmp_path, algorithm: str) -> float:
    """Train through real env_sim and learner processes; the learned/optimal start value ratio."""
    run = tmp_path / algorithm
    env_node = launch('env_sim', {'env': 'FrozenLake-v1', 'num_envs': 64, 'seed': 3})
    learner = launch('learner', {
        'algorithm': algorithm, 'policy_path': str(run / 'policy'), 'max_steps': BUDGET, 'gamma': GAMMA,
        'seed': 3, 'epsilon_decay_steps': BUDGET // 2, 'exit_when_done': True,
    })
    learner.wait_for(TRAINED, timeout=60)
    learner.process.wait(timeout=10)
    env_node.interrupt()
    arrays, metadata = load_arrays(run / 'policy')
    assert metadata['algorithm'] == algorithm and metadata['steps'] >= BUDGET
    return arrays


@pytest.mark.slow
def test_model_based_frozenlake_through_ros_is_the_in_process_run(launch, tmp_path):
    arrays = train(launch, tmp_path, 'model_based')
    model_based, q_learning = greedy_ratio(arrays['q_values']), greedy_ratio(
        train(launch, tmp_path, 'q_learning')['q_values'])
    print(f'FrozenLake-v1 4x4 slippery, gamma {GAMMA}, {BUDGET} env steps, seed 3: '
          f'model_based reaches {model_based:.3f} of optimal, q_learning {q_learning:.3f} '
          '(q_learning needs 200k steps in test_closed_loop)')
    assert model_based > q_learning
    # The run through ROS is the seeded in-process run, move for move, so the 20 seeds
    # compared in-process above speak for it (seed 3 is one of them).
    agent = ModelBased(16, 4, ModelBasedConfig(epsilon_decay_steps=BUDGET // 2, seed=3))
    assert model_based == pytest.approx(in_process_ratio(agent, 3))
    np.testing.assert_array_equal(arrays['continuing'], agent.model.continuing)
