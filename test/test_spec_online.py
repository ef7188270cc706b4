"""Online RL on a robot's own topics through the dataset spec: spec_bridge's rewards, ends and resets.

robot_sim, spec_bridge and the learner node run as separate processes over
real DDS, the robot in lockstep with its driver. The bridge's step rows are
checked against an independent path (the same spec read from a bag of the
robot's own topics), the learner trains online on them, and the Gymnasium env
drives the robot through the bridge.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import yaml
from gymnasium.utils.env_checker import check_env

from msg_bridge.bags import transitions as step_transitions
from msg_bridge.spec import load_spec, transitions
from rl_agent.gym_env import RosEnv
from rl_agent.processes import wait_until

EXAMPLE = Path(__file__).parent.parent / 'examples' / 'robot_spec.yaml'
EPISODE = re.compile(r'episode (\d+) return (-?[\d.]+) steps (\d+) (terminated|truncated|reset)')
ROBOT = {'rate': 1000.0, 'lockstep': True}


@pytest.fixture
def spec(tmp_path) -> Path:
    """The example spec with its reset: spec_bridge calls /robot_sim/reset when an episode ends."""
    document = yaml.safe_load(EXAMPLE.read_text())
    document['episodes']['reset'] = '/robot_sim/reset'
    path = tmp_path / 'robot_reset_spec.yaml'
    path.write_text(yaml.safe_dump(document))
    return path


@pytest.fixture
def ros_domain(ros_env, monkeypatch):
    """This process joins the test's isolated DDS domain, as the gym env's rclpy context reads it."""
    for key in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE', 'RMW_IMPLEMENTATION'):
        monkeypatch.setenv(key, ros_env[key])


def _returns(output: str) -> list[float]:
    """The robot's returns of the episodes from the bridge's start-up reset on (before it, it ran on its own)."""
    first = re.search(r'reset: episode (\d+) starts', output)
    if first is None:
        return []
    return [float(m.group(2)) for m in EPISODE.finditer(output) if int(m.group(1)) >= int(first.group(1))]


def _loop(launch, spec: Path, seed: int, learner: dict, recorder=None, robot: dict | None = None):
    """robot_sim (episodes seeded by ``seed``), spec_bridge and a learner, connected; returns the three.

    A recorder is subscribed to the robot's topics before the bridge resets the robot at start-up, and
    to the bridge's before the learner answers its first step (which the bridge sends until answered).
    """
    sim = launch('robot_sim', {**ROBOT, 'seed': seed, **(robot or {})})
    for topic in ('odom', 'goal') if recorder else ():
        recorder.wait_for(rf'subscribed to /{topic} ', timeout=30)
    if recorder:  # the robot publishes until its first command: heard, its writers know the recorder
        recorder.wait_for(r'first message on /odom', timeout=30)
    bridge = launch('spec_bridge', {'spec': str(spec)})
    bridge.wait_for(r'connected: a step per message of /odom, resets by /robot_sim/reset', timeout=30)
    for topic in ('cmd_vel', 'rl/step') if recorder else ():
        recorder.wait_for(rf'subscribed to /{topic} ', timeout=30)
    driver = launch('learner', {'algorithm': 'fitted_q', 'log_every': 10**6, **learner})
    driver.wait_for(r'on spec:', timeout=30)
    return sim, bridge, driver


def _episodes(launch, spec: Path, seed: int, learner: dict, count: int) -> list[float]:
    """The robot's own returns of its first ``count`` episodes under a learner."""
    sim, bridge, driver = _loop(launch, spec, seed, learner)
    wait_until(lambda: len(_returns(sim.output())) >= count, timeout=100, what=f'{count} episodes')
    for node in (driver, bridge, sim):
        node.interrupt(timeout=10)
    return _returns(sim.output())[:count]


def _by_episode(data) -> list:
    """The transitions of each episode, in the order the episodes came."""
    _, first = np.unique(data.episode, return_index=True)
    return [data.select(data.episode == data.episode[index]) for index in np.sort(first)]


@pytest.mark.slow
def test_spec_bridge_rows_are_what_the_spec_reads_from_a_bag_of_the_robot_topics(launch, spec, tmp_path):
    bag = tmp_path / 'bag'
    recorder = launch('recorder', {'output': str(bag), 'regex': '^/(odom|goal|cmd_vel|rl/step)$',
                                   'compression': 'none'})
    # goals nearer than the example's, so that random turns reach some of them (terminated episodes)
    sim, bridge, driver = _loop(launch, spec, 4, {'refit_every': 10**9, 'seed': 4}, recorder,
                                {'goal_min': 0.3, 'goal_max': 0.6})
    wait_until(lambda: len(_returns(sim.output())) >= 30, timeout=100, what='30 episodes')
    for node in (driver, bridge, sim, recorder):
        node.interrupt(timeout=10)
    live = _by_episode(step_transitions(bag))
    offline = _by_episode(transitions(load_spec(spec), bag))
    # every episode the bridge ended (the last one it had not is left out), from the start-up reset on
    ended = [episode for episode in live if (episode.terminated | episode.truncated)[-1]]
    assert len(ended) >= 29
    assert sum(episode.terminated.any() for episode in ended) >= 1
    assert sum(episode.truncated.any() for episode in ended) >= 1
    first = next(i for i, episode in enumerate(offline)
                 if np.array_equal(episode.observation[0], ended[0].observation[0]))
    for number, (row, bagged) in enumerate(zip(ended, offline[first:], strict=False)):
        where = f'episode {number + 1}'
        assert len(row) == len(bagged), where
        np.testing.assert_array_equal(row.observation, bagged.observation, err_msg=where)
        np.testing.assert_array_equal(row.next_observation, bagged.next_observation, err_msg=where)
        np.testing.assert_array_equal(row.action, bagged.action, err_msg=where)
        np.testing.assert_allclose(row.reward, bagged.reward, rtol=0, atol=1e-12, err_msg=where)
        np.testing.assert_array_equal(row.terminated, bagged.terminated, err_msg=where)
        np.testing.assert_array_equal(row.truncated, bagged.truncated, err_msg=where)
    # the spec's reward is robot_sim's own (progress, +1 at the goal): the robot's log is ground truth
    robot = _returns(sim.output())
    spec_returns = [float(episode.reward.sum()) for episode in ended]
    assert any(np.allclose(spec_returns[:5], robot[i:i + 5], atol=1e-3) for i in range(len(robot) - 4)), (
        spec_returns[:5], robot)


@pytest.mark.slow
def test_online_fitted_q_through_the_spec_beats_the_behaviour_policy(launch, spec, tmp_path):
    """Train online on the bridge's rows, then run the trained and the random policy over the same episodes."""
    policy = tmp_path / 'policy'
    sim, bridge, driver = _loop(launch, spec, 1, {
        'regressor': 'extra_trees', 'trees': 20, 'iterations': 30, 'gamma': 0.95, 'refit_every': 600,
        'epsilon': 0.2, 'seed': 1, 'max_steps': 1500, 'policy_path': str(policy)})
    driver.wait_for(r'training done after', timeout=100)
    for node in (driver, bridge, sim):
        node.interrupt(timeout=10)
    trained = _episodes(launch, spec, 7, {'mode': 'eval', 'policy_path': str(policy)}, 20)
    behaviour = _episodes(launch, spec, 7, {'refit_every': 10**9, 'seed': 7}, 20)
    print(f'trained mean return {np.mean(trained):.3f}, behaviour {np.mean(behaviour):.3f} over 20 episodes')
    # Measured (training seed / evaluation robot seed: trained, behaviour): 1/7: 1.32, -0.92 and, in a second
    # run, 1.12, -1.77; 2/8: 1.42, -1.41; 3/9: 2.00, -1.18. The smallest margin was 2.2; 50 to 65 s each.
    assert np.mean(trained) > np.mean(behaviour) + 1.0, (trained, behaviour)


def test_check_env_passes_on_the_robot_through_spec_bridge(launch, spec, ros_domain):
    launch('robot_sim', {**ROBOT, 'seed': 3})
    bridge = launch('spec_bridge', {'spec': str(spec)})
    bridge.wait_for(r'connected', timeout=30)
    env = RosEnv(env_node='spec_bridge', timeout=30)
    try:
        check_env(env, skip_render_check=True)
        first, _ = env.reset(seed=5)  # the bridge passes the seed on to robot_sim's reset_seed
        env.reset()
        again, _ = env.reset(seed=5)
        np.testing.assert_array_equal(first, again)
        observation, _ = env.reset()
        assert observation in env.observation_space and not np.array_equal(observation, first)
        for _ in range(50):
            observation, reward, terminated, truncated, _ = env.step(1)  # straight on (bin 1: no turn)
            if terminated or truncated:
                break
        assert truncated or terminated
    finally:
        env.close()
