"""Bandits: the envs and their regret, the four strategies on the testbeds, and the closed loop through ROS."""

from __future__ import annotations

import re

import numpy as np
import pytest

from msg_bridge.codec import EnvInfo, GroundTruthBatch, decode_ground_truth, encode_ground_truth
from msg_bridge.errors import ConfigError, InvalidMessage
from msg_bridge.transitions import Transitions
from rl_agent.algorithms import ALGORITHMS, policy_metadata
from rl_agent.algorithms.bandits import LinUcb, LinUcbConfig
from rl_agent.evaluation import play
from rl_agent.policy_file import load_arrays, restore, save_arrays
from rl_env_sim.envs import make_env
from rl_env_sim.session import describe_env

BERNOULLI_MEANS = [0.1, 0.3, 0.5, 0.7, 0.9]


def run(algorithm: str, env_name: str, runs: int, steps: int, seed: int = 1, seed_of_agent: int = 0, **config):
    """Play one registered strategy on ``runs`` independent problems; returns the env and the run."""
    env = make_env(env_name, runs, max_episode_steps=steps)
    entry = ALGORITHMS[algorithm]
    agent = entry.build(describe_env(env), entry.config(seed=seed_of_agent, **config))
    return env, play(env, agent, steps, seed)


def test_bandit_regret_is_the_gap_to_the_best_arm():
    env = make_env('bernoulli_bandit', 3, options={'means': BERNOULLI_MEANS})
    env.reset(seed=0)
    env.step(np.array([4, 0, 2]))
    assert env.last_regret() == pytest.approx([0.0, 0.8, 0.4])


def test_bandit_bernoulli_rewards_follow_the_arm_means():
    env = make_env('bernoulli_bandit', 4000, options={'means': BERNOULLI_MEANS})
    env.reset(seed=2)
    arms = np.arange(4000) % 5
    rewards = np.stack([env.step(arms).reward for _ in range(10)])
    assert set(np.unique(rewards)) <= {0.0, 1.0}
    observed = [rewards[:, arms == arm].mean() for arm in range(5)]
    assert observed == pytest.approx(BERNOULLI_MEANS, abs=0.03)


def test_bandit_problems_are_drawn_per_env_and_reproduced_by_the_seed():
    first, second = make_env('gaussian_bandit', 8), make_env('gaussian_bandit', 8)
    first.reset(seed=5)
    second.reset(seed=5)
    np.testing.assert_array_equal(first.means, second.means)
    assert len(np.unique(first.means.argmax(axis=1))) > 1
    first.reset()  # a reset without a seed restarts the same problems
    np.testing.assert_array_equal(first.means, second.means)


def test_bandit_episodes_are_truncated_runs_of_pulls_with_a_regret_free_restart():
    env = make_env('gaussian_bandit', 2, max_episode_steps=3)
    env.reset(seed=0)
    results = [env.step(np.zeros(2)) for _ in range(4)]
    assert [bool(r.truncated[0]) for r in results] == [False, False, True, False]
    assert not any(r.terminated.any() for r in results)
    assert bool(results[3].started[0]) and np.isnan(env.last_regret()).all()


def test_contextual_bandit_regret_uses_the_context_of_the_pull():
    env = make_env('contextual_bandit', 6, options={'num_arms': 4, 'context_size': 3})
    context = env.reset(seed=1)
    values = env.expected_rewards(context)
    env.step(np.zeros(6))
    assert env.last_regret() == pytest.approx(values.max(axis=1) - values[:, 0])


@pytest.mark.parametrize('name, options, field', [
    ('gaussian_bandit', {'arms': 3}, 'arms'),
    ('bernoulli_bandit', {'means': [0.5, 1.5]}, 'means'),
    ('contextual_bandit', {'context_size': 0}, 'context_size'),
    ('gaussian_bandit', {'num_arms': 2.5}, 'num_arms'),
])
def test_bandit_options_are_checked_with_the_field_named(name, options, field):
    with pytest.raises(ConfigError, match=field):
        make_env(name, 1, options=options)


def test_ground_truth_round_trips_and_rejects_a_bad_regret():
    batch = GroundTruthBatch(np.array([0, 2]), np.array([3, 1]), np.array([7, 1]), np.array([0.25, 0.0]))
    decoded = decode_ground_truth(encode_ground_truth(batch), num_envs=3)
    for name in ('env_index', 'episode', 'step', 'regret'):
        np.testing.assert_array_equal(getattr(decoded, name), getattr(batch, name))
    bad = GroundTruthBatch(np.array([0]), np.array([0]), np.array([1]), np.array([np.nan]))
    with pytest.raises(InvalidMessage, match='regret'):
        decode_ground_truth(encode_ground_truth(bad))


def test_linucb_sherman_morrison_matches_a_direct_ridge_solve():
    rng = np.random.default_rng(0)
    agent = LinUcb(3, 4, LinUcbConfig(ridge=0.5))
    count = 40
    observation = rng.standard_normal((count, 4))
    env, arm = rng.integers(2, size=count), rng.integers(3, size=count)
    reward = rng.standard_normal(count)
    zeros = np.zeros(count, dtype=bool)
    agent.update(Transitions(observation, arm[:, None].astype(float), reward, observation, zeros, zeros,
                             env, np.zeros(count, dtype=np.int64)))
    features = agent.features(observation)
    for e in range(2):
        for a in range(3):
            rows = (env == e) & (arm == a)
            design = 0.5 * np.eye(5) + features[rows].T @ features[rows]
            np.testing.assert_allclose(agent.a_inverse[e, a], np.linalg.inv(design), atol=1e-10)
            np.testing.assert_allclose(agent.b[e, a], features[rows].T @ reward[rows], atol=1e-12)


def saved_and_restored(tmp_path, algorithm: str, env, pulls: int, seed: int) -> tuple:
    """An agent after ``pulls`` batch steps, and a fresh one restored from its policy file."""
    entry = ALGORITHMS[algorithm]
    agent = entry.build(describe_env(env), entry.config())
    play(env, agent, pulls, seed=seed)
    save_arrays(tmp_path / algorithm, agent.state(), policy_metadata(algorithm, agent))
    fresh = entry.build(describe_env(env), entry.config())
    restore(fresh, tmp_path / algorithm, algorithm)
    return agent, fresh


def test_bandit_agent_state_round_trips_through_a_policy_file(tmp_path):
    env = make_env('bernoulli_bandit', 4, options={'means': BERNOULLI_MEANS})
    agent, fresh = saved_and_restored(tmp_path, 'ucb1', env, 50, seed=3)
    np.testing.assert_array_equal(fresh.means(fresh.rows(None, 4)), agent.means(agent.rows(None, 4)))
    assert fresh.counts.sum() == 4 * 50


def test_thompson_samples_are_independent_of_an_env_with_the_same_seed():
    # env_sim and the learner both default to seed 0: a shared stream would hand the sampler the true means.
    env, result = run('thompson', 'gaussian_bandit', 2000, 1, seed=0, seed_of_agent=0)
    assert (result.regret[0] == 0).mean() < 0.2


def test_linucb_restored_from_a_policy_file_acts_like_the_saved_one(tmp_path):
    env = make_env('contextual_bandit', 8)
    agent, fresh = saved_and_restored(tmp_path, 'linucb', env, 60, seed=2)
    np.testing.assert_allclose(fresh.theta, agent.theta, atol=1e-12)
    context = env.reset()
    np.testing.assert_array_equal(fresh.act(context, explore=False), agent.act(context, explore=False))


@pytest.mark.slow
def test_bandit_testbed_ucb1_and_thompson_beat_epsilon_greedy():
    """Sutton and Barto's 10-armed testbed: 2000 runs x 1000 pulls, arm means ~ N(0, 1), unit noise."""
    last = {}
    regret = {}
    for algorithm in ('epsilon_greedy', 'ucb1', 'thompson'):
        env, result = run(algorithm, 'gaussian_bandit', 2000, 1000)
        last[algorithm] = result.reward[-100:].mean()
        regret[algorithm] = result.regret.sum(axis=0).mean()
    print(f'testbed, mean reward of the last 100 pulls: {last}; cumulative regret per run: {regret}')
    assert 1.35 <= last['epsilon_greedy'] <= 1.45
    assert last['ucb1'] > last['epsilon_greedy'] + 0.05
    assert last['thompson'] > last['epsilon_greedy'] + 0.05
    assert regret['thompson'] < regret['ucb1'] < regret['epsilon_greedy']


def test_linucb_beats_context_free_strategies_on_the_contextual_bandit():
    last, regret = {}, {}
    for algorithm in ('linucb', 'ucb1', 'thompson'):
        env, result = run(algorithm, 'contextual_bandit', 300, 400)
        last[algorithm] = result.reward[-100:].mean()
        regret[algorithm] = result.regret.sum(axis=0).mean()
    print(f'contextual bandit, mean reward of the last 100 pulls: {last}; cumulative regret per run: {regret}')
    assert last['linucb'] > max(last['ucb1'], last['thompson']) + 0.3
    assert regret['linucb'] < 0.6 * min(regret['ucb1'], regret['thompson'])


GROUND_TRUTH = re.compile(r'ground truth: pulls=\d+ cumulative_regret=\S+ pulls_per_env=(\S+) regret_per_env=(\S+)')


@pytest.mark.slow
def test_closed_loop_thompson_regret_grows_sublinearly_and_the_best_arm_dominates(launch, tmp_path):
    num_envs, pulls = 16, 300
    launch('env_sim', {'env': 'bernoulli_bandit', 'num_envs': num_envs, 'seed': 4, 'max_episode_steps': 25,
                       'env_options': f"'{{means: {BERNOULLI_MEANS}}}'"})
    learner = launch('learner', {'algorithm': 'thompson', 'policy_path': str(tmp_path / 'thompson'),
                                 'max_steps': num_envs * pulls, 'log_every': num_envs, 'seed': 5})
    learner.wait_for(r'training done after \d+ steps', timeout=60)
    assert learner.interrupt(timeout=3.0) < 3.0
    curve = np.array([[float(x) for x in match] for match in GROUND_TRUTH.findall(learner.output())])
    pulls_seen, regret = curve[:, 0], curve[:, 1]
    half = np.searchsorted(pulls_seen, pulls_seen[-1] / 2)
    first_half, second_half = regret[half], regret[-1] - regret[half]
    uniform = 0.4 * pulls_seen[-1]  # mean gap of a uniformly random arm
    print(f'regret per env at {pulls_seen.tolist()} pulls: {regret.round(2).tolist()}')
    assert pulls_seen[-1] >= pulls - 25
    assert second_half < 0.5 * first_half
    assert regret[-1] < 0.15 * uniform
    arrays, metadata = load_arrays(tmp_path / 'thompson')
    share = arrays['counts'][:, 4] / arrays['counts'].sum(axis=1)
    print(f'share of pulls on the best arm: min {share.min():.3f}, mean {share.mean():.3f}')
    assert metadata['posterior'] == 'beta'
    assert (share > 0.6).all(), share


OFFSET = 2**40
"""A second env node's first env index: far past anything that could be allocated by index."""


def pulls(rounds: int, num_envs: int, num_arms: int, context_size: int, seed: int) -> list[tuple]:
    """Per round: the envs that pull (a changing subset), their contexts, arms and rewards, in env order.

    The first ``num_arms`` rounds give every env every arm, so no arm is left at a tie afterwards.
    """
    rng = np.random.default_rng(seed)
    rounds_data = []
    for number in range(rounds):
        envs = np.arange(num_envs) if number >= 2 else np.flatnonzero(rng.random(num_envs) < 0.5)
        arms = (number + envs) % num_arms if number < num_arms + 2 else rng.integers(num_arms, size=len(envs))
        rounds_data.append((envs, rng.standard_normal((len(envs), context_size)), arms,
                            rng.standard_normal(len(envs))))
    return rounds_data


def moves_of(envs, context, arms, reward, env_index) -> Transitions:
    count = len(envs)
    flags = np.zeros(count, dtype=bool)
    return Transitions(context, arms[:, None].astype(np.float64), reward, context, flags, flags, env_index,
                       np.zeros(count, dtype=np.int64))


def feed(agent, rounds_data, offset: int, rng: np.random.Generator | None) -> None:
    """Update ``agent`` round by round with env indices ``offset + env``, rows shuffled when ``rng`` is given."""
    for envs, context, arms, reward in rounds_data:
        order = rng.permutation(len(envs)) if rng is not None else np.arange(len(envs))
        agent.update(moves_of(envs[order], context[order], arms[order], reward[order], offset + envs[order]))


@pytest.mark.parametrize('algorithm', ['ucb1', 'epsilon_greedy', 'thompson', 'linucb'])
def test_bandit_statistics_are_keyed_by_env_index_not_row_order(algorithm):
    num_envs, num_arms, context_size = 6, 4, 3 if algorithm == 'linucb' else 1
    info = EnvInfo('contextual_bandit', num_envs, context_size, num_actions=num_arms)
    entry = ALGORITHMS[algorithm]
    in_order, shuffled = (entry.build(info, entry.config()) for _ in range(2))
    rounds_data = pulls(12, num_envs, num_arms, context_size, seed=3)
    feed(in_order, rounds_data, 0, None)
    feed(shuffled, rounds_data, OFFSET, np.random.default_rng(4))
    # Ground truth, independent of the agents: pulls and reward sums of each (env, arm), by env.
    counts, sums = np.zeros((num_envs, num_arms)), np.zeros((num_envs, num_arms))
    for envs, _, arms, reward in rounds_data:
        np.add.at(counts, (envs, arms), 1.0)
        np.add.at(sums, (envs, arms), reward)
    envs = np.arange(num_envs)
    for agent, offset in ((in_order, 0), (shuffled, OFFSET)):
        rows = agent.rows(offset + envs, num_envs)
        np.testing.assert_array_equal(agent.counts[rows], counts)
        assert len(agent.counts) == num_envs  # one row per env seen, whatever the index
        if algorithm != 'linucb':
            np.testing.assert_allclose(agent.sums[rows], sums, rtol=1e-12)
    # No ties are left, so exploring or not, each env's arm depends on its own statistics only.
    context = np.random.default_rng(5).standard_normal((num_envs, context_size))
    order = np.random.default_rng(6).permutation(num_envs)
    explore = algorithm in ('ucb1', 'linucb')
    expected = in_order.act(context, explore=explore)
    np.testing.assert_array_equal(shuffled.act(context[order], explore=explore, env_index=OFFSET + order),
                                  expected[order])


def test_linucb_keyed_by_env_index_matches_a_direct_ridge_solve_per_env():
    agent = LinUcb(3, 4, LinUcbConfig(ridge=0.5))
    rounds_data = pulls(10, 5, 3, 4, seed=7)
    feed(agent, rounds_data, OFFSET, np.random.default_rng(8))
    for env in range(5):
        row = agent.rows(np.array([OFFSET + env]), 1)[0]
        for arm in range(3):
            x = np.vstack([agent.features(c[(e == env) & (a == arm)]) for e, c, a, _ in rounds_data])
            r = np.concatenate([reward[(e == env) & (a == arm)] for e, _, a, reward in rounds_data])
            np.testing.assert_allclose(agent.a_inverse[row, arm], np.linalg.inv(0.5 * np.eye(5) + x.T @ x),
                                       atol=1e-10)
            np.testing.assert_allclose(agent.b[row, arm], x.T @ r, atol=1e-12)


def test_bandit_state_of_two_env_nodes_round_trips_in_any_arrival_order(tmp_path):
    info = EnvInfo('bernoulli_bandit', 4, 1, num_actions=3)
    entry = ALGORITHMS['ucb1']
    agent = entry.build(info, entry.config())
    second, first = OFFSET + np.arange(4), np.arange(4)
    for envs in (second, first, second[::-1]):  # the second node is heard first
        agent.update(moves_of(envs, np.zeros((4, 1)), envs % 3, np.ones(4), envs))
    assert agent.slots.env_index.tolist() == second.tolist() + first.tolist()
    save_arrays(tmp_path / 'ucb', agent.state(), policy_metadata('ucb1', agent))
    other = entry.build(info, entry.config())
    restore(other, tmp_path / 'ucb', 'ucb1')
    everyone = np.concatenate([first, second])
    np.testing.assert_array_equal(other.counts[other.rows(everyone, 8)], agent.counts[agent.rows(everyone, 8)])
    assert other.counts[other.rows(second, 4)].sum() == 8 and other.counts[other.rows(first, 4)].sum() == 4
