"""Q with function approximation: features, the network's gradient, the Bellman target, CartPole."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from math import comb

import numpy as np
import pytest

from msg_bridge.codec import EnvInfo
from msg_bridge.errors import ConfigError
from msg_bridge.transitions import Transitions
from rl_agent.algorithms import ALGORITHMS, policy_metadata
from rl_agent.algorithms.features import OneHot, Polynomial, TileCoding, parse_bounds
from rl_agent.algorithms.function_approx import QApprox, QApproxConfig, bellman_target, build_q_approx
from rl_agent.algorithms.mlp import MLP, SGD, Adam
from rl_agent.evaluation import run_loop
from rl_agent.policy_file import load_arrays, restore, save_arrays
from rl_env_sim.envs import make_env

CARTPOLE = EnvInfo(env='CartPole-v1', num_envs=8, observation_size=4, num_actions=2)
CAP = 500.0  # CartPole-v1's time limit, hence its largest return


def moves(observation, action, reward, next_observation, terminated, truncated) -> Transitions:
    count = len(reward)
    return Transitions(np.asarray(observation, float), np.asarray(action, float).reshape(-1, 1),
                       np.asarray(reward, float), np.asarray(next_observation, float),
                       np.asarray(terminated, bool), np.asarray(truncated, bool),
                       np.arange(count), np.zeros(count, np.int64))


# Features

def test_tile_coding_has_one_active_tile_per_tiling():
    tiles = TileCoding(low=[-1.0, 0.0], high=[1.0, 10.0], tilings=8, tiles=4)
    observation = np.random.default_rng(0).uniform([-1.5, -1.0], [1.5, 11.0], (200, 2))
    features = tiles(observation)
    assert tiles.size == 8 * 5**2 and features.shape == (200, 200)
    blocks = features.reshape(200, 8, 25)
    assert np.array_equal(blocks.sum(axis=2), np.ones((200, 8)))
    assert set(np.unique(features)) == {0.0, 1.0}
    outside = tiles(np.array([[5.0, 20.0], [1.0, 10.0]]))
    assert np.array_equal(outside[0], outside[1])  # clipped onto the box's corner


def test_tile_coding_generalizes_by_shared_tiles():
    tiles = TileCoding(low=[0.0, 0.0], high=[1.0, 1.0], tilings=8, tiles=4)
    width = 0.25

    def shared(shift: float) -> int:
        pair = tiles(np.array([[0.5, 0.5], [0.5 + shift, 0.5]]))
        return int(pair[0] @ pair[1])

    assert shared(0.0) == 8
    assert shared(width / 2) == 4  # half a tile: half the tilings cross a boundary
    assert shared(width) == 0  # a whole tile: every tiling moved on
    assert shared(width / 8) > shared(width / 2) > shared(3 * width / 4)


def test_polynomial_features_are_every_monomial_up_to_the_degree():
    polynomial = Polynomial(low=[-2.0, -2.0], high=[2.0, 2.0], degree=2)
    x, y = 0.5, -0.25  # scaled from (1.0, -0.5)
    values = polynomial(np.array([[1.0, -0.5]]))[0]
    assert sorted(values) == pytest.approx(sorted([1.0, x, y, x * x, x * y, y * y]))
    assert values[0] == 1.0
    assert Polynomial(np.full(4, -1.0), np.full(4, 1.0), 3).size == comb(4 + 3, 3)
    clipped = polynomial(np.array([[100.0, 0.0]]))[0]
    assert clipped.max() == 1.0


def test_one_hot_marks_the_state_index():
    features = OneHot(5)(np.array([[3.0], [0.0]]))
    assert np.array_equal(features, np.eye(5)[[3, 0]])


def test_parse_bounds_takes_the_known_box_or_refuses():
    low, high = parse_bounds('', '', 'CartPole-v1', 4)
    assert np.array_equal(low, -high) and high[0] == 2.4
    low, high = parse_bounds('-1 0', '1, 5', 'other', 2)
    assert list(low) == [-1.0, 0.0] and list(high) == [1.0, 5.0]
    with pytest.raises(ConfigError, match='no known box'):
        parse_bounds('', '', 'Pendulum-v1', 3)
    with pytest.raises(ConfigError, match='observation_low.*needs 3 numbers'):
        parse_bounds('1 2', '3 4 5', 'other', 3)
    with pytest.raises(ConfigError, match='low < high'):
        parse_bounds('0 0', '1 0', 'other', 2)


# The network

def test_mlp_gradient_matches_finite_differences():
    rng = np.random.default_rng(1)
    network = MLP([3, 5, 4, 2], rng)
    inputs = rng.normal(size=(6, 3))
    weights = rng.normal(size=(6, 2))  # loss = sum(weights * output): d loss / d output = weights

    def loss() -> float:
        return float(np.sum(weights * network(inputs)))

    _, cache = network.forward(inputs)
    gradients = network.backward(cache, weights)
    step = 1e-6
    for parameter, gradient in zip(network.parameters, gradients):
        assert gradient.shape == parameter.shape
        numeric = np.zeros_like(parameter)
        for index in np.ndindex(parameter.shape):
            saved = parameter[index]
            parameter[index] = saved + step
            above = loss()
            parameter[index] = saved - step
            below = loss()
            parameter[index] = saved
            numeric[index] = (above - below) / (2 * step)
        np.testing.assert_allclose(gradient, numeric, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize('optimizer', [SGD(0.05), Adam(0.05)], ids=['sgd', 'adam'])
def test_mlp_fits_a_regression_with_either_optimizer(optimizer):
    rng = np.random.default_rng(2)
    network = MLP([2, 16, 1], rng)
    inputs = rng.uniform(-1, 1, (128, 2))
    targets = (inputs[:, :1] * inputs[:, 1:]) + 0.5 * inputs[:, :1]

    def mse() -> float:
        return float(np.mean((network(inputs) - targets) ** 2))

    before = mse()
    for _ in range(500):
        outputs, cache = network.forward(inputs)
        optimizer.step(network.parameters, network.backward(cache, (outputs - targets) / len(inputs)))
    assert mse() < 0.1 * before


# The Bellman target and the learner

def test_bellman_target_bootstraps_after_truncation_but_not_termination():
    next_q = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    terminated = np.array([False, True, False])  # row 2 is truncated: it still bootstraps
    target = bellman_target(np.ones(3), terminated, next_q, gamma=0.9)
    assert target == pytest.approx([1 + 0.9 * 2, 1.0, 1 + 0.9 * 6])
    online = np.array([[9.0, 0.0], [0.0, 9.0], [9.0, 0.0]])  # Double Q: online picks, target values
    assert bellman_target(np.ones(3), terminated, next_q, 0.9, online) == pytest.approx([1.9, 1.0, 5.5])


def linear_one_hot(**overrides) -> QApprox:
    """A linear Q over one-hot states, all Q = 10, replaying only the move just made."""
    settings = dict(features='one_hot', hidden_layers=0, optimizer='sgd', learning_rate=0.5, gamma=0.5,
                    batch_size=1, learning_starts=1, replay_capacity=1, target_every=1000, max_gradient_norm=0.0)
    config = QApproxConfig(**{**settings, **overrides})
    agent = build_q_approx(EnvInfo(env='chain', num_envs=1, observation_size=1, num_actions=2, num_states=3),
                           config)
    agent.load_state({'weight_0': np.full((3, 2), 10.0), 'bias_0': np.zeros(2)})
    return agent


@pytest.mark.parametrize('terminated, truncated, expected', [
    (True, False, 1.0), (False, True, 1.0 + 0.5 * 10.0), (False, False, 1.0 + 0.5 * 10.0),
])
def test_gradient_step_moves_q_to_the_target_of_the_flags(terminated, truncated, expected):
    # A linear model over one-hot features (a weight and the action's bias move alike) with SGD
    # at rate 1/2 and a batch of one is a Q-table update with alpha = 1: Q(s, a) lands on the target.
    agent = linear_one_hot()
    agent.update(moves([[0]], [1], [1.0], [[2]], [terminated], [truncated]))
    assert agent.updates == 1
    assert agent.q_values(np.array([[0.0]]))[0] == pytest.approx([10.0, expected])


def test_target_network_is_refreshed_every_target_every_steps():
    agent = linear_one_hot(target_every=3)
    for update in range(1, 7):
        agent.update(moves([[0]], [0], [float(update)], [[1]], [True], [False]))  # a new target each time
        assert np.array_equal(agent.target.weights[0], agent.network.weights[0]) == (update % 3 == 0)


def test_replay_is_a_sliding_window_of_1000_paced_by_transitions_per_update():
    agent = build_q_approx(CARTPOLE, QApproxConfig(learning_starts=100, transitions_per_update=4, batch_size=8))
    assert agent.store.capacity == 1000
    rng = np.random.default_rng(0)
    for _ in range(30):
        agent.update(moves(rng.normal(size=(50, 4)), rng.integers(2, size=50), np.ones(50),
                           rng.normal(size=(50, 4)), np.zeros(50), np.zeros(50)))
    assert len(agent.store) == 1000 and agent.steps == 1500
    # Nothing until 100 are stored; from the batch that reaches 100 on, one step per 4 new moves.
    assert agent.updates == (1500 - 50) // 4


def test_q_approx_policy_file_round_trip(tmp_path):
    agent = build_q_approx(CARTPOLE, QApproxConfig(features='tiles', hidden_layers=1, hidden_units=16, seed=4))
    save_arrays(tmp_path / 'q', agent.state(), policy_metadata('q_approx', agent))
    arrays, _ = load_arrays(tmp_path / 'q')
    assert arrays['weight_0'].shape == (8 * 9**4, 16)
    other = build_q_approx(CARTPOLE, QApproxConfig(features='tiles', hidden_layers=1, hidden_units=16, seed=5))
    restore(other, tmp_path / 'q', 'q_approx')
    observation = np.random.default_rng(0).normal(size=(5, 4))
    assert np.array_equal(other.q_values(observation), agent.q_values(observation))
    assert np.array_equal(other.act(observation, explore=False), agent.act(observation, explore=False))


def test_q_approx_config_refuses_bad_values():
    with pytest.raises(ConfigError, match='hidden_units'):
        QApproxConfig(hidden_units=0)
    with pytest.raises(ConfigError, match='learning_rate'):
        QApproxConfig(learning_rate=-1.0)
    with pytest.raises(ConfigError, match='learning_starts = 500.*replay_capacity = 100'):
        QApproxConfig(replay_capacity=100)
    with pytest.raises(ConfigError, match='one_hot'):
        build_q_approx(CARTPOLE, QApproxConfig(features='one_hot'))
    assert ALGORITHMS['q_approx'].config is QApproxConfig


# Continuous-observation envs, in-process with the agent the learner node builds

def greedy_returns(agent: QApprox, env_name: str, episodes: int, seed: int) -> np.ndarray:
    """Undiscounted return of one greedy episode in each of ``episodes`` copies of the env."""
    env = make_env(env_name, episodes)
    observation = env.reset(seed=seed)
    returns, ended = np.zeros(episodes), np.zeros(episodes, dtype=bool)
    while not ended.all():
        result = env.step(agent.act(observation, explore=False))
        returns += np.where(ended, 0.0, result.reward)
        ended |= result.terminated | result.truncated
        observation = result.observation
    return returns


def train(agent: QApprox, env_name: str, num_envs: int, max_steps: int,
          solved: Callable[[], bool] | None = None, check_every: int = 2_000) -> int:
    """Train through the in-process loop the nodes' path runs (``run_loop``); returns the env steps used.

    :param solved: asked every ``check_every`` env steps; training stops once it says yes.
    """
    next_check = check_every

    def stop(stats) -> bool:
        nonlocal next_check
        if solved is None or agent.steps < next_check:
            return False
        next_check += check_every
        return solved()

    run_loop(agent, make_env(env_name, num_envs), steps=max_steps, seed=agent.config.seed, until=stop)
    return agent.steps


@pytest.mark.slow
def test_q_approx_learns_cartpole_to_the_cap():
    agent = build_q_approx(CARTPOLE, QApproxConfig(seed=1))
    untrained = greedy_returns(agent, 'CartPole-v1', 20, seed=7).mean()
    start = time.monotonic()
    # Until 10 greedy episodes (on seeds apart from the evaluation's) all reach the cap.
    steps = train(agent, 'CartPole-v1', 8, 80_000,
                  solved=lambda: greedy_returns(agent, 'CartPole-v1', 10, seed=100).min() >= CAP)
    elapsed = time.monotonic() - start
    returns = greedy_returns(agent, 'CartPole-v1', 20, seed=7)
    print(f'CartPole-v1 q_approx (scaled features, 64x64 MLP, Adam, replay 1000): {steps} env steps, '
          f'{agent.updates} gradient steps, {elapsed:.1f} s; greedy mean return over 20 episodes '
          f'{returns.mean():.1f} (min {returns.min():.0f}), untrained {untrained:.1f}')
    assert untrained < 100.0
    assert returns.mean() >= 0.95 * CAP


@pytest.mark.slow
def test_q_approx_linear_tile_coding_climbs_mountain_car_on_three_seeds():
    # Sutton and Barto's example: linear Q over tile coding, SGD, greedy from an
    # optimistic start (Q near 0, rewards -1), undiscounted. -200 is never reaching the goal.
    # Measured over seeds 0-9 (greedy mean over 20 episodes): -118.7 to -168.7, so "> -160"
    # holds on the mean over seeds, not on each seed (seed 2: -168.7).
    config = QApproxConfig(features='tiles', hidden_layers=0, optimizer='sgd', learning_rate=0.05, gamma=1.0,
                           epsilon_start=0.0, epsilon_end=0.0, batch_size=32, learning_starts=64, target_every=50)
    means = []
    for seed in range(3):
        agent = build_q_approx(EnvInfo(env='MountainCar-v0', num_envs=8, observation_size=2, num_actions=3),
                               replace(config, seed=seed))
        untrained = greedy_returns(agent, 'MountainCar-v0', 20, seed=7)
        start = time.monotonic()
        train(agent, 'MountainCar-v0', 8, 30_000)
        elapsed = time.monotonic() - start
        returns = greedy_returns(agent, 'MountainCar-v0', 20, seed=7)
        print(f'MountainCar-v0 q_approx (8x9x9 tiles, linear, SGD), seed {seed}: 30000 env steps, {elapsed:.1f} s; '
              f'greedy mean return over 20 episodes {returns.mean():.1f} (best {returns.max():.0f}), '
              f'untrained {untrained.mean():.1f}')
        assert untrained.max() == -200.0
        assert returns.mean() > -175.0
        means.append(returns.mean())
    assert np.mean(means) > -160.0


def test_q_approx_trains_on_cartpole_through_ros(launch, tmp_path):
    launch('env_sim', {'env': 'CartPole-v1', 'num_envs': 8, 'seed': 2})
    learner = launch('learner', {
        'algorithm': 'q_approx', 'policy_path': str(tmp_path / 'q'), 'max_steps': 3000, 'learning_starts': 500,
        'exit_when_done': True, 'log_every': 20, 'seed': 2,
    })
    learner.wait_for(r'training done after \d+ steps', timeout=60)
    learner.process.wait(timeout=10)
    assert learner.process.returncode == 0
    assert 'Traceback' not in learner.output() and 'train: q_approx on CartPole-v1 x8' in learner.output()
    arrays, metadata = load_arrays(tmp_path / 'q')
    assert arrays['weight_0'].shape == (4, 64) and arrays['weight_2'].shape == (64, 2)
    assert metadata['algorithm'] == 'q_approx' and metadata['steps'] >= 3000
    assert metadata['updates'] >= metadata['steps'] - 500 - 8  # one gradient step per move once warm
