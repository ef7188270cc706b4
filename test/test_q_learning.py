"""Tabular Q-learning, transitions pairing, planning and the policy file format."""

from __future__ import annotations

import json

import numpy as np
import pytest
from step_rows import step_row

from msg_bridge.config import option, validate
from msg_bridge.errors import ConfigError, PolicyFileError
from msg_bridge.transitions import TransitionBuilder, Transitions, pair_rows
from rl_agent.algorithms import policy_metadata
from rl_agent.algorithms.planning import evaluate_policy, greedy, start_value, value_iteration
from rl_agent.algorithms.q_learning import QLearning, QLearningConfig, epsilon_greedy
from rl_agent.evaluation import run_loop
from rl_agent.policy_file import load_arrays, restore, save_arrays
from rl_env_sim.envs import make_env


def one_move(state, action, reward, next_state, terminated=False, truncated=False) -> Transitions:
    return Transitions(
        np.array([[float(state)]]), np.array([[float(action)]]), np.array([reward]), np.array([[float(next_state)]]),
        np.array([terminated]), np.array([truncated]), np.zeros(1, np.int64), np.zeros(1, np.int64),
    )


def test_q_update_bootstraps_after_truncated_but_not_after_terminated():
    agent = QLearning(3, 2, QLearningConfig(alpha=1.0, gamma=0.5))
    agent.q_values[1] = [4.0, 2.0]
    agent.update(one_move(0, 1, 1.0, 1, truncated=True))
    assert agent.q_values[0, 1] == 1.0 + 0.5 * 4.0
    agent.update(one_move(0, 0, 1.0, 1, terminated=True))
    assert agent.q_values[0, 0] == 1.0


def test_q_update_averages_repeats_of_one_pair_in_a_batch():
    agent = QLearning(2, 1, QLearningConfig(alpha=0.5, gamma=0.0))
    batch = Transitions.concatenate([one_move(0, 0, 2.0, 1), one_move(0, 0, 4.0, 1)])
    agent.update(batch)
    assert agent.q_values[0, 0] == pytest.approx(0.5 * 3.0)


def test_epsilon_decays_linearly_and_ties_break_at_random():
    config = QLearningConfig(epsilon_start=1.0, epsilon_end=0.1, epsilon_decay_steps=100)
    agent = QLearning(1, 4, config)
    agent.steps = 50
    assert agent.epsilon == pytest.approx(0.55)
    agent.steps = 500
    assert agent.epsilon == pytest.approx(0.1)
    actions = epsilon_greedy(np.zeros((4000, 4)), 0.0, np.random.default_rng(0))
    assert np.bincount(actions, minlength=4) / 4000 == pytest.approx([0.25] * 4, abs=0.03)
    assert (epsilon_greedy(np.array([[0.0, 1.0, 0.0]] * 50), 0.0, np.random.default_rng(0)) == 1).all()


def test_q_learning_in_process_solves_frozenlake():
    env = make_env('FrozenLake-v1', 64)
    model = env.model
    agent = QLearning(16, 4, QLearningConfig(epsilon_decay_steps=50_000, seed=1))
    run_loop(agent, env, steps=200_000, seed=1)
    transition, reward = model.transition_matrix(), model.expected_reward()
    optimal = start_value(value_iteration(transition, reward, 0.99).values, model.initial)
    learned = start_value(evaluate_policy(transition, reward, greedy(agent.q_values), 0.99), model.initial)
    assert learned >= 0.95 * optimal


def rows_of(env, episode, step, reward, action, obs, terminated=0, truncated=0):
    return step_row(env, episode, step, reward, action=action, observation=obs, terminated=terminated,
                    truncated=truncated)


def test_pairing_links_consecutive_steps_only_within_an_episode():
    rows = np.array([
        rows_of(0, 0, 0, 0, np.nan, 5), rows_of(0, 0, 1, 1, 1, 6), rows_of(0, 0, 2, 2, 0, 7, terminated=1),
        rows_of(0, 1, 0, 0, np.nan, 5), rows_of(1, 0, 0, 0, np.nan, 9), rows_of(1, 0, 2, 3, 1, 8),
        rows_of(0, 0, 1, 1, 1, 6),  # a republished duplicate
    ], dtype=float)
    transitions = pair_rows(rows[np.random.default_rng(0).permutation(len(rows))], 1)
    assert transitions.observation[:, 0].tolist() == [5, 6]
    assert transitions.next_observation[:, 0].tolist() == [6, 7]
    assert transitions.terminated.tolist() == [False, True]


def test_builder_pairs_across_batches_and_ignores_repeats():
    builder = TransitionBuilder()
    first = np.array([rows_of(0, 0, 0, 0, np.nan, 1), rows_of(1, 0, 0, 0, np.nan, 2)], dtype=float)
    second = np.array([rows_of(0, 0, 1, 1, 0, 3), rows_of(1, 1, 0, 0, np.nan, 4)], dtype=float)
    assert len(builder.add(first)[0]) == 0
    transitions, new = builder.add(second)
    assert transitions.observation[:, 0].tolist() == [1] and new.all()
    again, new = builder.add(second)
    assert len(again) == 0 and not new.any() and builder.repeated == 2


def test_value_iteration_matches_a_direct_solve_on_the_hallway():
    model = make_env('hallway', 1).model
    transition, reward = model.transition_matrix(), model.expected_reward()
    result = value_iteration(transition, reward, 0.9, tolerance=1e-12)
    assert result.converged
    policy = greedy(result.q_values)
    np.testing.assert_allclose(evaluate_policy(transition, reward, policy, 0.9), result.values, atol=1e-9)
    assert result.values[0] == pytest.approx(1000 * 0.9**9)


def test_policy_file_round_trip_and_refusals(tmp_path):
    agent = QLearning(4, 2, QLearningConfig())
    agent.q_values[:] = np.arange(8).reshape(4, 2)
    save_arrays(tmp_path / 'q', agent.state(), policy_metadata('q_learning', agent))
    other = QLearning(4, 2, QLearningConfig())
    restore(other, tmp_path / 'q', 'q_learning')
    np.testing.assert_array_equal(other.q_values, agent.q_values)
    with pytest.raises(PolicyFileError, match=r"shape \[4, 2\], this env needs \[5, 2\]"):
        restore(QLearning(5, 2, QLearningConfig()), tmp_path / 'q', 'q_learning')
    with pytest.raises(PolicyFileError, match="holds a 'q_learning' policy"):
        restore(other, tmp_path / 'q', 'model_based')
    (tmp_path / 'q.npz').write_bytes((tmp_path / 'q.npz').read_bytes()[:40])
    with pytest.raises(PolicyFileError, match='q.npz: unreadable or truncated'):
        load_arrays(tmp_path / 'q')
    metadata = json.loads((tmp_path / 'q.json').read_text())
    (tmp_path / 'q.json').write_text(json.dumps({**metadata, 'format_version': 99}))
    with pytest.raises(PolicyFileError, match='format_version is 99'):
        load_arrays(tmp_path / 'q')
    with pytest.raises(PolicyFileError, match='no such file'):
        load_arrays(tmp_path / 'missing')


def test_config_validation_names_the_field():
    with pytest.raises(ConfigError, match=r'QLearningConfig.gamma = 1.5: must be in \[0.0, 1.0\]'):
        QLearningConfig(gamma=1.5)
    with pytest.raises(ConfigError, match=r'QLearningConfig.epsilon_decay_steps = 0.5: expected type int'):
        QLearningConfig(epsilon_decay_steps=0.5)
    assert QLearningConfig(alpha=1).alpha == 1.0

    from dataclasses import dataclass

    @dataclass
    class Choice:
        mode: str = option('a', 'a mode', choices=('a', 'b'))

        def __post_init__(self):
            validate(self)

    with pytest.raises(ConfigError, match="Choice.mode = 'c': must be one of a, b"):
        Choice(mode='c')


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_one_states_epsilon_greedy_is_the_rows_one_draw_for_draw(seed):
    """The one-env path (Python floats) against the batched numpy one, the ground truth: the same actions,
    propensities and generator state after each call, over ties, NaN, infinities and epsilons 0 to 1."""
    from rl_agent.algorithms.q_learning import _one_state_propensity, _rows_propensity

    rng = np.random.default_rng(seed)
    mine, theirs = np.random.default_rng(seed + 10), np.random.default_rng(seed + 10)
    pool = np.array([0.0, -0.0, 1.0, 0.5, np.nan, np.inf, -np.inf, 1e-300])
    for _ in range(3000):
        values = rng.choice(pool, size=int(rng.integers(1, 6)))
        epsilon = float(rng.choice([0.0, 1.0, rng.random()]))
        got = _one_state_propensity(values.tolist(), epsilon, mine)
        expected = _rows_propensity(values[:, None].copy(), epsilon, theirs)
        assert got[0].tolist() == expected[0].tolist() and got[0].dtype == expected[0].dtype
        assert got[1].tobytes() == expected[1].tobytes()
        assert mine.bit_generator.state == theirs.bit_generator.state


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_one_moves_update_is_the_batched_one_bit_for_bit(seed):
    """The one-env update (Python floats) against the batched numpy one, the ground truth: the same table bytes
    and loss after each of 2,000 moves, terminal or not, over a table with ties, zeros of both signs and NaN."""
    rng = np.random.default_rng(seed)
    mine, theirs = (QLearning(6, 3, QLearningConfig(alpha=0.3, gamma=0.9)) for _ in range(2))
    start = rng.choice([0.0, -0.0, 0.5, 1.0, -2.0], size=(6, 3))
    start[5, 1] = np.nan  # a NaN next state: its max is NaN, numpy's and the one-move path's alike
    mine.q_values, theirs.q_values = start.copy(), start.copy()
    for _ in range(2000):
        state, following = float(rng.integers(5)), float(rng.integers(6))
        move = Transitions(np.array([[state]]), np.array([[float(rng.integers(3))]]),
                           np.array([rng.choice([0.0, 1.0, -0.5])]), np.array([[following]]),
                           np.array([rng.random() < 0.2]), np.array([False]), np.array([0]), np.array([0]))
        loss = mine._one_move(move)
        expected = theirs._rows_update(move)
        assert np.float64(loss).tobytes() == np.float64(expected).tobytes()
        assert mine.q_values.tobytes() == theirs.q_values.tobytes()
