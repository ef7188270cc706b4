"""The Gymnasium envs over ROS: env_sim in another process, driven through ``RosVectorEnv`` and ``RosEnv``.

The ground truth is Gymnasium itself: the same CartPole-v1 copies, made with
``gymnasium.make`` in this process and stepped with the same actions under
next-step autoreset, written out here from Gymnasium's documented semantics,
not through our env code. env_sim seeds every episode of copy i from one
``default_rng(seed)`` stream (``integers(2**31)`` per reset row, in row order),
restarted by ``reset(seed=...)``, which the reference draws the same way.
"""

from __future__ import annotations

import re
import signal
import threading
import time

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from msg_bridge.codec import ActionBatch, encode_action
from rl_agent.gym_env import RosEnv, RosVectorEnv
from rl_agent.processes import wait_until

SEED = 5


@pytest.fixture
def ros_domain(ros_env, monkeypatch):
    """This process joins the test's isolated DDS domain, as the gym env's rclpy context reads it."""
    for key in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE', 'RMW_IMPLEMENTATION'):
        monkeypatch.setenv(key, ros_env[key])


class Reference:
    """N raw Gymnasium envs under next-step autoreset, seeded as env_sim seeds its copies."""

    def __init__(self, env_id: str, num_envs: int, seed: int) -> None:
        self.envs = [gym.make(env_id) for _ in range(num_envs)]
        self.rng = np.random.default_rng(seed)
        self.ended = np.zeros(num_envs, dtype=bool)
        self.reset()  # env_sim's start-up batch

    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is not None:
            self.rng = np.random.default_rng(seed)  # env_sim's reset_seed
        seeds = self.rng.integers(2**31, size=len(self.envs))
        self.ended[:] = False
        return np.array([env.reset(seed=int(seed))[0] for env, seed in zip(self.envs, seeds)], dtype=np.float64)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        restarting = np.flatnonzero(self.ended)
        seeds = iter(self.rng.integers(2**31, size=len(restarting)))
        rows = []
        for index, (env, action) in enumerate(zip(self.envs, actions)):
            if index in restarting:
                rows.append((env.reset(seed=int(next(seeds)))[0], 0.0, False, False))
            else:
                space = env.action_space
                step = int(action) if isinstance(space, gym.spaces.Discrete) else np.asarray(
                    action, dtype=space.dtype).reshape(space.shape)
                observation, reward, terminated, truncated, _ = env.step(step)
                rows.append((observation, reward, terminated, truncated))
        observation, reward, terminated, truncated = (np.array(column) for column in zip(*rows))
        self.ended = terminated | truncated
        return observation.astype(np.float64), reward, terminated, truncated


@pytest.mark.slow
def test_gym_vector_env_over_env_sim_steps_cartpole_exactly_as_gymnasium_does(launch, ros_domain):
    launch('env_sim', {'env': 'CartPole-v1', 'num_envs': 4, 'seed': SEED})
    env = RosVectorEnv(timeout=30)
    try:
        assert env.num_envs == 4 and env.single_action_space == gym.spaces.Discrete(2)
        assert env.single_observation_space.shape == (4,)
        reference = Reference('CartPole-v1', 4, SEED)
        observations, _ = env.reset()
        assert np.array_equal(observations, reference.reset())  # env_sim's own stream goes on
        observations, _ = env.reset(seed=11)
        assert np.array_equal(observations, reference.reset(seed=11))
        assert np.array_equal(env.reset(seed=11)[0], observations)  # the same seed, the same episodes
        reference.reset(seed=11)
        actions = np.random.default_rng(1).integers(2, size=(300, 4))
        ended = 0
        for row in actions:
            got = env.step(row)
            expected = reference.step(row)
            for name, mine, theirs in zip(('obs', 'reward', 'terminated', 'truncated'), got[:4], expected):
                assert np.array_equal(mine, theirs), (name, mine, theirs)
            ended += int(got[2].sum() + got[3].sum())
        assert ended >= 20  # episodes of random CartPole last about 20 steps: autoreset was exercised
        for row in actions[:40]:  # a reset without a seed, next to an episode's end: the stream goes on as before
            if (reference.step(row)[2] | env.step(row)[2]).any():
                break
        assert np.array_equal(env.reset()[0], reference.reset())
    finally:
        env.close()


@pytest.mark.parametrize('env_id', ['CartPole-v1', 'FrozenLake-v1', 'Pendulum-v1'])
def test_gym_env_over_env_sim_passes_gymnasiums_env_checker(launch, ros_domain, env_id):
    launch('env_sim', {'env': env_id, 'num_envs': 1})
    env = RosEnv(timeout=30)
    try:
        check_env(env, skip_render_check=True)
        observation, _ = env.reset()
        assert observation in env.observation_space
    finally:
        env.close()


NOTHING_BAD_DROPPED = r'dropped: (nothing|\d+ duplicate on /rl/action)\n'
"""env_sim's closing count: no action row refused. A duplicate is the protocol at work, not a bad action: under
load env_sim sends its step again to a subscriber that matched late, and the client, seeing it repeated,
sends its action again."""

def test_gym_env_refuses_an_env_node_of_several_envs_naming_num_envs(launch, ros_domain):
    launch('env_sim', {'env': 'hallway', 'num_envs': 3})
    with pytest.raises(ValueError, match=r"'env_sim' hosts num_envs=3 \(use RosVectorEnv"):
        RosEnv(timeout=30)


def test_gym_env_without_an_env_node_is_a_timeout_naming_the_topic(ros_domain):
    with pytest.raises(TimeoutError, match=r'timed out after 1 s waiting for the env description on '
                                           r'/rl/env_info \(is the env node running\?\)'):
        RosVectorEnv(timeout=1.0)


def test_gym_env_an_action_seed_or_option_it_cannot_honour_is_a_value_error_and_nothing_is_sent(launch, ros_domain):
    env_sim = launch('env_sim', {'env': 'hallway', 'num_envs': 2, 'resend_period': 600.0})  # no resends to count
    env = RosVectorEnv(timeout=30)
    try:
        env.reset()
        for bad, shown in (([0, 2], r'action 2 of env 1'), ([0.5, 1], r'action 0.5 of env 0'),
                           ([np.nan, 0], r'action nan of env 0')):
            with pytest.raises(ValueError, match=shown + r' is not in Discrete\(2\)'):
                env.step(np.array(bad))
        with pytest.raises(ValueError, match=r'actions of shape \(3,\)'):
            env.step(np.array([0, 1, 0]))
        with pytest.raises(ValueError, match=r'reset\(seed=18446744073709551616\): env_sim takes seeds up to '
                                             r'2\*\*63 - 1'):
            env.reset(seed=2**64)  # Gymnasium takes any seed >= 0; a ROS integer parameter is an int64
        with pytest.raises(ValueError, match=r"reset\(options=\{'low': -0.1\}\): an env node resets through a "
                                             r'Trigger service, which takes no options'):
            env.reset(options={'low': -0.1})
        env.reset()
        observations, rewards, *_ = env.step(np.array([1, 1]))  # still in step with the env node
        assert observations.tolist() == [1, 1]
    finally:
        env.close()
    env_sim.interrupt(timeout=10)
    assert re.search(NOTHING_BAD_DROPPED, env_sim.output()), env_sim.output()[-1500:]


def test_gym_env_an_env_node_that_dies_is_a_timeout_naming_the_step_topic(launch, ros_domain):
    env_sim = launch('env_sim', {'env': 'hallway', 'num_envs': 1})
    env = RosEnv(timeout=30)
    try:
        env.reset()
        env.step(1)
        env.vector.timeout = 2.0  # each wait's limit, read at each wait
        env_sim.process.kill()
        env_sim.process.wait(timeout=10)
        with pytest.raises(TimeoutError, match=r'waiting for the step answering the action on /rl/step'):
            env.step(1)
    finally:
        env.close()


def test_gym_env_in_a_namespace_drives_only_that_robots_env_node(launch, ros_domain):
    launch('env_sim', {'env': 'hallway', 'num_envs': 1}, ['--ros-args', '-r', '__ns:=/robot1'])
    env = RosEnv(namespace='/robot1', timeout=30)
    try:
        env.reset()
        assert env.step(1)[0] == 1
    finally:
        env.close()
    with pytest.raises(TimeoutError, match='/rl/env_info'):
        RosVectorEnv(timeout=1.0)  # nothing at the root


def test_gym_env_a_reset_asked_twice_of_a_stalled_env_node_keeps_the_newest_episodes(launch, ros_domain):
    env_sim = launch('env_sim', {'env': 'hallway', 'num_envs': 1, 'resend_period': 600.0})
    env = RosEnv(timeout=30)
    try:
        env.reset()
        # Stalled until the client asked again (after ASK_AGAIN_AFTER s), env_sim, resumed, serves both resets.
        env_sim.process.send_signal(signal.SIGSTOP)
        result = []
        worker = threading.Thread(target=lambda: result.append(env.reset()))
        worker.start()
        try:
            wait_until(lambda: env.vector.reset_requests >= 3, 30, 'the client to ask for the reset again')
        finally:
            env_sim.process.send_signal(signal.SIGCONT)
        worker.join(timeout=60)
        observation, _ = result[0]
        assert observation == 0 and env.step(1)[0] == 1  # the step answers the newest episode, not a stale one
    finally:
        env.close()
    env_sim.interrupt(timeout=10)
    output = env_sim.output()
    assert re.search(r'stopping: 1 steps, 4 episodes', output), output[-1500:]  # start-up, then 1 + 2 resets
    assert re.search(NOTHING_BAD_DROPPED, output), output[-1500:]


@pytest.mark.parametrize('bounds', ['reject', 'clip'])
def test_gym_env_pendulum_steps_as_gymnasium_and_env_sim_rejects_or_clips_actions_outside_the_box(
        launch, ros_domain, bounds):
    env_sim = launch('env_sim', {'env': 'Pendulum-v1', 'num_envs': 2, 'seed': SEED, 'action_bounds': bounds,
                                 'resend_period': 600.0})
    env = RosVectorEnv(timeout=30)
    try:
        assert env.single_action_space == gym.spaces.Box(-2.0, 2.0, (1,), np.float64)
        reference = Reference('Pendulum-v1', 2, SEED)
        assert np.array_equal(env.reset(seed=4)[0], reference.reset(seed=4))
        actions = np.random.default_rng(3).uniform(-2.0, 2.0, size=(40, 2, 1))
        for row in actions:
            got, expected = env.step(row), reference.step(row[:, 0])
            assert all(np.array_equal(mine, theirs) for mine, theirs in zip(got[:4], expected))
        with pytest.raises(ValueError, match=r'action \[2.5\] of env 1 is not in Box'):
            env.step(np.array([[0.0], [2.5]]))
        # A client that ignores the bounds: env_sim's own check is what holds.
        env.single_action_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float64)
        if bounds == 'clip':
            got, expected = env.step(np.array([[0.5], [7.0]])), reference.step(np.array([0.5, 2.0]))
            assert all(np.array_equal(mine, theirs) for mine, theirs in zip(got[:4], expected))
        else:
            env.link.actions.publish(encode_action(ActionBatch(
                env.current.env_index, env.current.episode, env.current.step, np.array([[0.5], [7.0]]))))
            env_sim.wait_for(r'dropped action rows: action message: action in row 1 is \[7.0\], expected within '
                             r'\[\[-2.0\], \[2.0\]\]', timeout=20)
            got, expected = env.step(np.array([[0.5], [-2.0]])), reference.step(np.array([0.5, -2.0]))
            assert all(np.array_equal(mine, theirs) for mine, theirs in zip(got[:4], expected))  # not moved before
    finally:
        env.close()
    env_sim.interrupt(timeout=10)
    clipped = 1 if bounds == 'clip' else 0
    assert f'{clipped} action rows clipped' in env_sim.output()
    assert ('dropped: 1 action out of bounds on /rl/action' if bounds == 'reject' else 'dropped: nothing') \
        in env_sim.output()


def test_gym_env_a_tabular_learner_refuses_a_continuous_action_env_in_one_line_the_gaussian_one_learns(launch):
    launch('env_sim', {'env': 'Pendulum-v1'})
    learner = launch('learner', {})
    learner.process.wait(timeout=60)
    assert learner.process.returncode == 2
    assert "algorithm 'q_learning' needs a discrete state index and discrete actions, env 'Pendulum-v1' has " \
        'num_states=None, num_actions=None' in learner.output() and 'Traceback' not in learner.output()
    gaussian = launch('learner', {'algorithm': 'gaussian_policy_search', 'observation_low': '-1 -1 -8',
                                  'observation_high': '1 1 8', 'log_every': 1})
    gaussian.wait_for('train: gaussian_policy_search on Pendulum-v1 x1', timeout=60)
    gaussian.wait_for(r'episodes=1 steps=200 mean_return=-\d', timeout=60)  # 200 Box actions answered


def test_gym_env_beside_two_env_nodes_refuses_to_guess_and_drives_the_one_named(launch, ros_domain):
    launch('env_sim', {'env': 'hallway', 'num_envs': 2}).wait_for('serving', timeout=30)
    launch('env_sim', {'env': 'hallway', 'num_envs': 3, 'first_env_index': 1000},
           ['--ros-args', '-r', '__node:=env_b']).wait_for('serving', timeout=30)
    guessing = None
    try:
        with pytest.raises(ValueError, match=r'2 env nodes describe their envs on /rl/env_info \(hallway envs '
                                             r'\[0, 2\), hallway envs \[1000, 1003\)\): pass first_env_index'):
            guessing = RosVectorEnv(timeout=30)  # refuses at once if it heard both descriptions, else a step does
            guessing.reset()
            heard_by = time.monotonic() + 60  # discovery matches the second node within seconds, even under load
            while time.monotonic() < heard_by:
                guessing.step(np.ones(guessing.num_envs, dtype=np.int64))
    finally:
        if guessing is not None:
            guessing.close()
    env = RosVectorEnv(env_node='env_b', first_env_index=1000, timeout=30)
    try:
        assert env.num_envs == 3 and env.info.first_env_index == 1000  # env_b's, not env_sim's 2 envs
        assert env.reset()[0].tolist() == [0, 0, 0]
        for position in (1, 2):
            assert env.step(np.ones(3, dtype=np.int64))[0].tolist() == [position] * 3
    finally:
        env.close()
