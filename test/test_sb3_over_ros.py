"""Stable-Baselines3 over ROS: SB3 in this process, env_sim in another, through ``RosSb3VecEnv``.

The ground truths are independent of the adapter: the hallway's episodes end at steps known by hand,
as SB3's own ``VecMonitor`` and env_sim's step count must show them; a trained policy is judged greedily
by a fresh env_sim through ``RosVectorEnv`` alone, counting each env's first episode (no adapter, no SB3
episode bookkeeping). SB3 and torch are test dependencies that ``make test`` installs: a missing one fails.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from rl_agent.gym_env import RosEnv, RosVectorEnv

SEED = 0
STEPS = 50_000


@pytest.fixture
def ros_domain(ros_env, monkeypatch):
    """This process joins the test's isolated DDS domain, as the gym env's rclpy context reads it."""
    for key in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE', 'RMW_IMPLEMENTATION'):
        monkeypatch.setenv(key, ros_env[key])


def test_sb3_vec_env_ends_hallway_episodes_where_they_end_in_lockstep(launch, ros_domain):
    from stable_baselines3.common.vec_env import VecMonitor

    from rl_agent.sb3_vec_env import RosSb3VecEnv

    env_sim = launch('env_sim', {'env': 'hallway', 'num_envs': 2, 'resend_period': 600.0})
    env = VecMonitor(RosSb3VecEnv(RosVectorEnv(timeout=30)))
    try:
        assert env.reset().tolist() == [0, 0]
        episodes: list[list[tuple[float, int]]] = [[], []]
        for step in range(1, 34):  # env 0 walks right (10 steps to the goal, 1000), env 1 exits left (1 step, 1)
            observations, rewards, dones, infos = env.step(np.array([1, 0]))
            # env_sim's row after an ended episode starts the next one: SB3 sees the episode end there,
            # with the ended episode's last observation in infos and the new episode's first returned
            assert dones.tolist() == [step % 11 == 0, step % 2 == 0], step
            assert observations.tolist() == [step % 11, 0], step
            assert rewards.tolist() == [1000.0 if step % 11 == 10 else 0.0, float(step % 2)], step
            for index in np.flatnonzero(dones):
                assert infos[index]['terminal_observation'] == [10, 0][index]
                assert infos[index]['TimeLimit.truncated'] is False
                episodes[index].append((infos[index]['episode']['r'], infos[index]['episode']['l']))
        assert episodes == [[(1000.0, 11)] * 3, [(1.0, 2)] * 16]  # each one step longer than the env's
    finally:
        env.close()
    env_sim.interrupt(timeout=10)
    # 33 lockstep steps of 2 envs, no extra step; episodes: 2 at start-up, 2 by reset(), then 3 + 16 restarts
    assert 'stopping: 66 steps, 23 episodes' in env_sim.output() and 'dropped: nothing' in env_sim.output()


def test_sb3_env_checker_passes_the_gym_env_over_env_sim(launch, ros_domain):
    from stable_baselines3.common.env_checker import check_env

    launch('env_sim', {'env': 'CartPole-v1', 'num_envs': 1})
    env = RosEnv(timeout=30)
    try:
        check_env(env, warn=False, skip_render_check=True)
    finally:
        env.close()


def greedy_returns(model, vector: RosVectorEnv) -> np.ndarray:
    """Each env's first episode's return under ``model``'s greedy actions, counted from the env node's rows."""
    observations, _ = vector.reset()
    returns, running = np.zeros(vector.num_envs), np.ones(vector.num_envs, dtype=bool)
    while running.any():
        actions, _ = model.predict(observations, deterministic=True)
        observations, rewards, terminated, truncated, _ = vector.step(actions)
        returns += rewards * running
        running &= ~(terminated | truncated)
    return returns


def train_ppo_and_evaluate(launch, seed: int) -> tuple[np.ndarray, float]:
    """PPO trained for STEPS steps over 8 CartPole envs; its greedy returns on 20 fresh ones, and the training time."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger

    from rl_agent.sb3_vec_env import RosSb3VecEnv

    torch.set_num_threads(1)  # two cores, shared with env_sim
    launch('env_sim', {'env': 'CartPole-v1', 'num_envs': 8, 'seed': seed})
    env = RosSb3VecEnv(RosVectorEnv(timeout=30))
    try:
        # rl-zoo's CartPole-v1 settings, learning rate and clip range linear to 0
        model = PPO('MlpPolicy', env, n_steps=32, batch_size=256, gae_lambda=0.8, gamma=0.98, n_epochs=20,
                    ent_coef=0.0, learning_rate=lambda left: 0.001 * left, clip_range=lambda left: 0.2 * left,
                    seed=seed, device='cpu')
        model.set_logger(Logger(None, []))  # not SB3's own, which makes a log folder in /tmp
        started = time.monotonic()
        model.learn(STEPS)
        trained = time.monotonic() - started
    finally:
        env.close()
    launch('env_sim', {'env': 'CartPole-v1', 'num_envs': 20, 'seed': seed + 1000}, ['--ros-args', '-r', '__ns:=/eval'])
    vector = RosVectorEnv(namespace='/eval', timeout=30)
    try:
        return greedy_returns(model, vector), trained
    finally:
        vector.close()


@pytest.mark.slow
def test_sb3_ppo_trains_cartpole_over_ros_to_a_greedy_mean_return_of_475(launch, ros_domain):
    # Over ROS on 2 shared cores, 50k steps reached a greedy mean of 500 (all 20 episodes at 500) with each of
    # seeds 0-7, training in 40-93 s; 100k steps did too with seeds 0-3, in 100-139 s
    returns, trained = train_ppo_and_evaluate(launch, SEED)
    assert returns.mean() >= 475, f'greedy returns {returns.tolist()} after {trained:.0f} s of training'
