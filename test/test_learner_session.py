"""The learner's session without ROS: pairing that no single row can freeze, checkpoints a full disk cannot kill,
and the exploration rate each of its action rows carries."""

from __future__ import annotations

import numpy as np
import pytest
from disks import fill, tmpfs
from step_rows import step_row

from msg_bridge.contract import MAX_EXACT_ID, EnvInfo, split_step_rows
from msg_bridge.transitions import TransitionBuilder, Transitions
from rl_agent.algorithms import algorithm_entry
from rl_agent.learner_session import LearnerSession, SessionPlan
from rl_agent.policy_file import policy_exists
from rl_env_sim.envs import make_env
from rl_env_sim.session import EnvSession

HALLWAY = EnvInfo(env='hallway', num_envs=4, observation_size=1, num_actions=2, num_states=11)


def row(env: int, episode: float, step: int, observation: float = 0.0) -> np.ndarray:
    action = np.nan if step == 0 else 1.0
    return step_row(env, episode, step, 0.0 if step == 0 else -1.0, action=action, observation=observation)


def test_builder_an_episode_id_near_2_53_does_not_freeze_later_steps():
    builder = TransitionBuilder(1)
    builder.add(np.array([row(0, 5, 0)]))
    assert len(builder.add(np.array([row(0, 5, 1)]))[0]) == 1
    builder.add(np.array([row(0, MAX_EXACT_ID - 1, 0)]))  # one bogus row from far ahead
    made = [len(builder.add(np.array([row(0, 5, step)]))[0]) for step in range(2, 12)]
    assert made == [0] + [1] * 9  # the env's own steps are learned again from the first one after the bogus row
    assert builder.rewound == 1 and builder.repeated == 0


def test_builder_counts_lost_steps_as_gaps_and_repeats_as_repeats():
    builder = TransitionBuilder(1)
    builder.add(np.array([row(0, 1, 0), row(1, 1, 0)]))
    builder.add(np.array([row(0, 1, 3), row(1, 1, 0)]))  # env 0 lost steps 1 and 2; env 1 sent again
    assert (builder.gaps.missing, builder.repeated) == (2, 1)
    transitions, new = builder.add(np.array([row(0, 1, 4), row(1, 1, 1)]))
    assert len(transitions) == 2 and new.all()


def test_builder_several_rows_of_one_env_pair_in_arrival_order():
    builder = TransitionBuilder(1)
    rows = np.array([row(3, 2, 0, 0.0), row(7, 1, 0, 5.0), row(3, 2, 1, 1.0), row(3, 2, 2, 2.0), row(7, 1, 1, 6.0)])
    transitions, new = builder.add(rows)
    assert new.all()
    pairs = sorted(zip(transitions.env_index.tolist(), transitions.observation[:, 0].tolist(),
                       transitions.next_observation[:, 0].tolist()))
    assert pairs == [(3, 0.0, 1.0), (3, 1.0, 2.0), (7, 5.0, 6.0)]


def a_stream(seed: int, messages: int = 300) -> list[np.ndarray]:
    """Step messages of a few envs: mostly each env's next step, with losses, ends, restarts, two rows of one env
    in a message, envs left out, rows in any order and messages sent twice."""
    rng = np.random.default_rng(seed)
    envs = int(rng.integers(1, 6))
    episode, step, ended = 10.0 * np.arange(envs), np.zeros(envs), np.zeros(envs, bool)
    stream = []
    for _ in range(messages):
        rows = []
        for env in rng.permutation(envs):
            for _ in range(1 + (rng.random() < 0.05)):
                event = rng.random()
                if event < 0.03:
                    episode[env], step[env], ended[env] = episode[env] - 3, 0, False  # an env node restarted
                elif ended[env]:
                    episode[env], step[env], ended[env] = episode[env] + 1, 0, False
                else:
                    step[env] += 1
                    ended[env] = rng.random() < 0.15
                if event > 0.92:
                    continue  # lost
                rows.append(step_row(env, episode[env], step[env], 0.0 if step[env] == 0 else rng.normal(),
                                     action=np.nan if step[env] == 0 else rng.integers(2),
                                     observation=rng.integers(11), terminated=ended[env]))
        if rows:
            stream += [np.array(rows)] * (1 + (rng.random() < 0.1))
    return stream


def reference_pairs(stream: list[np.ndarray]) -> tuple[list[tuple], int, int]:
    """The builder's rules one row at a time: (transitions, repeated, rewound)."""
    newest, pairs, repeated, rewound = {}, [], 0, 0
    for message in stream:
        for row in message:
            env, episode, step = row[0], row[1], row[2]
            before = newest.get(env)
            if before is not None and (episode, step) == (before[1], before[2]):
                repeated += 1
                continue
            if before is not None:
                rewound += not (episode > before[1] or episode == before[1] and step > before[2])
                if episode == before[1] and step == before[2] + 1:
                    pairs.append((env, episode, before[-1], row[6], row[3], row[-1], row[4]))
            newest[env] = row
    return pairs, repeated, rewound


@pytest.mark.parametrize('seed', range(6))
def test_builder_pairs_as_a_row_at_a_time_reference_on_streams_with_losses_repeats_and_restarts(seed):
    """The batched builder, with its shortcut for messages in order (``StepGaps.in_order``) and without,
    against the rules applied to one row at a time; six seeds, each taking both paths."""
    stream = a_stream(seed)
    builder, pairs, in_order = TransitionBuilder(1), [], []
    for message in stream:
        moves, _ = builder.add(message)
        in_order.append(builder.gaps.in_order)
        pairs += zip(moves.env_index.tolist(), moves.episode.tolist(), moves.observation[:, 0].tolist(),
                     moves.action[:, 0].tolist(), moves.reward.tolist(), moves.next_observation[:, 0].tolist(),
                     moves.terminated.tolist())
    expected, repeated, rewound = reference_pairs(stream)
    assert sorted(pairs) == sorted(expected) and len(pairs) > 100
    assert (builder.repeated, builder.rewound) == (repeated, rewound) and repeated and rewound
    assert 0 < sum(in_order) < len(in_order)


def test_builder_huge_env_indices_allocate_by_envs_seen():
    builder = TransitionBuilder(1)
    big = float(2**52)
    builder.add(np.array([row(big, 1, 0), row(big + 1, 1, 0)]))
    transitions, _ = builder.add(np.array([row(big + 1, 1, 1), row(big, 1, 1)]))
    assert len(transitions) == 2 and builder.last.shape[0] == 2


def session(plan: SessionPlan, clock=lambda: 0.0, log=None) -> LearnerSession:
    entry = algorithm_entry(plan.algorithm)
    lines = log if log is not None else []
    return LearnerSession(plan, entry.config(), lines.append, lines.append, clock)


def closed_loop(learner: LearnerSession, info: EnvInfo, steps: int, seed: int = 0) -> None:
    """Drive the session from a real env session, as the env_sim and learner nodes do over DDS."""
    env = EnvSession(make_env(info.env, info.num_envs), seed, info.first_env_index)
    batch = env.reset()
    for _ in range(steps):
        checked = split_step_rows(batch.to_rows(), info.action_size)
        actions = learner.answer(checked)
        if actions is None:
            return
        batch = env.offer(actions)


def test_session_answers_a_repeated_step_with_the_same_actions():
    learner = session(SessionPlan('q_learning'))
    learner.add_env(HALLWAY)
    env = EnvSession(make_env('hallway', 4), 0)
    batch = split_step_rows(env.reset().to_rows(), 1)
    first = learner.answer(batch)
    assert learner.answer(batch) is first


def test_session_widens_env_ranges_for_a_second_env_node_and_ignores_another_problem():
    lines: list[str] = []
    learner = session(SessionPlan('q_learning'), log=lines)
    learner.add_env(HALLWAY)
    second = EnvInfo(**{**HALLWAY.__dict__, 'first_env_index': 1000})
    learner.add_env(second)
    assert lines[-1] == 'learning from envs [0, 4), [1000, 1004) now'
    other = EnvInfo(env='gridworld', num_envs=4, observation_size=1, num_actions=4, num_states=30)
    learner.add_env(other)
    assert 'another problem' in lines[-1]
    assert learner.envs.contains(np.array([0, 3, 4, 1000, 1003, 1004])).tolist() == [1, 1, 0, 1, 1, 0]


def test_session_stops_at_max_steps_and_saves(tmp_path):
    path = tmp_path / 'policy'
    learner = session(SessionPlan('q_learning', policy_path=str(path), max_steps=400))
    learner.add_env(HALLWAY)
    closed_loop(learner, HALLWAY, 1000)
    assert learner.done and learner.finished and policy_exists(path)
    assert 400 <= learner.stats.steps < 400 + HALLWAY.num_envs


@pytest.fixture
def small_disk(tmp_path):
    """A real 256 KiB tmpfs, so a write meets ENOSPC from the kernel."""
    with tmpfs(tmp_path / 'disk', '256k') as path:
        yield path


def test_session_checkpoint_on_a_full_disk_keeps_training_and_retries(small_disk):
    now = [0.0]
    lines: list[str] = []
    path = small_disk / 'policy'
    plan = SessionPlan('q_learning', policy_path=str(path), checkpoint_every=100, max_steps=2000, retry_seconds=5.0)
    learner = session(plan, clock=lambda: now[0], log=lines)
    learner.add_env(HALLWAY)
    fill(small_disk)
    closed_loop(learner, HALLWAY, 200)
    assert learner.saves.owed and not policy_exists(path)
    assert sum('No space left' in line for line in lines) == 1  # one clear line, not one per attempt
    steps = learner.stats.steps
    closed_loop(learner, HALLWAY, 100)
    assert learner.stats.steps > steps  # training went on
    (small_disk / 'filler').unlink()
    learner.tick()
    assert learner.saves.owed  # not before retry_seconds
    now[0] = 5.0
    learner.tick()
    assert not learner.saves.owed and policy_exists(path)
    assert any('after a failed save' in line for line in lines)


def test_episode_stats_takes_several_moves_of_one_env_in_one_batch_in_order():
    from rl_agent.episode_stats import EpisodeStats

    # env 7 ends an episode (rewards 1 + 2) and starts another (reward 4) within one batch; env 3 ends one (5)
    rewards = np.array([1.0, 5.0, 2.0, 4.0])
    ended = np.array([False, True, True, False])
    moves = Transitions(np.zeros((4, 1)), np.zeros((4, 1)), rewards, np.zeros((4, 1)), ended, np.zeros(4, bool),
                        np.array([7.0, 3.0, 7.0, 7.0]), np.array([1.0, 9.0, 1.0, 2.0]))
    stats = EpisodeStats()
    assert stats.add(moves) == 2
    assert stats.take_finished().tolist() == [[3.0, 9.0, 5.0, 1.0], [7.0, 1.0, 3.0, 2.0]]
    assert stats.take_finished().shape == (0, 4)
    assert stats.running[stats.slots.lookup(np.array([7.0]))].tolist() == [4.0]


def answered_rates(learner: LearnerSession, info: EnvInfo, steps: int) -> list[tuple[int, np.ndarray]]:
    """(moves the session had been given, exploration of each action row) for each answer of a closed loop."""
    env = EnvSession(make_env(info.env, info.num_envs), 0, info.first_env_index)
    batch, moves, rates = env.reset(), 0, []
    for _ in range(steps):
        moves += int(np.count_nonzero(batch.step > 0))  # every row past a reset closes one move
        actions = learner.answer(split_step_rows(batch.to_rows(), info.action_size))
        if actions is None:
            break
        rates.append((moves, actions.explorations()))
        batch = env.offer(actions)
    return rates


def test_session_sends_the_epsilon_it_acted_with_in_train_mode_and_0_in_eval_mode(tmp_path):
    config = algorithm_entry('q_learning').config(epsilon_start=0.9, epsilon_end=0.2, epsilon_decay_steps=100)
    path = tmp_path / 'policy'
    lines: list[str] = []
    learner = LearnerSession(SessionPlan('q_learning', policy_path=str(path), max_steps=200), config,
                             lines.append, lines.append)
    learner.add_env(HALLWAY)
    rates = answered_rates(learner, HALLWAY, 100)
    assert len(rates) < 100 and 200 <= rates[-1][0] < 200 + HALLWAY.num_envs  # stopped at max_steps
    for moves, rate in rates:  # the linear schedule, written out here
        assert len(rate) == HALLWAY.num_envs
        np.testing.assert_allclose(rate, 0.9 + min(1.0, moves / 100) * (0.2 - 0.9), rtol=0, atol=1e-12)
    served = LearnerSession(SessionPlan('q_learning', train=False, policy_path=str(path)), config, lines.append,
                            lines.append)
    served.add_env(HALLWAY)
    assert all((rate == 0.0).all() for _, rate in answered_rates(served, HALLWAY, 20))  # greedy: explores never


@pytest.mark.parametrize('algorithm, rate', [('epsilon_greedy', 0.1), ('ucb1', np.nan), ('thompson', np.nan),
                                             ('policy_search', np.nan)])
def test_session_sends_an_agents_constant_rate_or_nan_without_one(algorithm, rate):
    info = HALLWAY if algorithm == 'policy_search' else EnvInfo('bernoulli_bandit', 2, 1, num_actions=4)
    learner = session(SessionPlan(algorithm))
    learner.add_env(info)
    rates = answered_rates(learner, info, 5)
    assert len(rates) == 5
    np.testing.assert_array_equal(np.concatenate([found for _, found in rates]), rate)
