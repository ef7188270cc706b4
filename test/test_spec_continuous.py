"""Continuous actions through the dataset spec: robot_sim's turn rate kept as recorded, bounded by the spec.

spec_bridge announces the spec's ``action.low`` and ``action.high`` as a Box,
rejects or clips (and counts) the rows outside it and sends the rest as they
are; ``fitted_q train --spec --action-bins`` fits a bag of continuous commands,
and the fitted policy, served by the learner node through the bridge, beats the
random continuous commands the bag was recorded under; fitted online over the
same candidates through the bridge, it beats its own random start.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import yaml
from geometry_msgs.msg import PointStamped, Twist
from gymnasium.spaces import Box
from gymnasium.utils.env_checker import check_env
from nav_msgs.msg import Odometry
from root_topics import ACTION_TOPIC, STEP_TOPIC
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

from msg_bridge.codec import decode_step, encode_action
from msg_bridge.contract import ActionBatch
from msg_bridge.spec import load_spec, transitions
from msg_bridge.topics import stream_qos
from rl_agent.fitted_q_cli import main as fitted_q
from rl_agent.gym_env import RosEnv
from rl_agent.processes import wait_until

SPEC = Path(__file__).parent.parent / 'examples' / 'robot_spec_continuous.yaml'
EPISODE = re.compile(r'episode (\d+) return (-?[\d.]+) steps (\d+) (terminated|truncated|reset)')
ROBOT = {'rate': 1000.0, 'lockstep': True}
# random continuous turn rates: a Gaussian policy that never learns, N(0, 2 rad/s) clipped to [-2, 2]
RANDOM = {'algorithm': 'gaussian_policy_search', 'learning_rate': 0.0, 'std': 1.0,
          'observation_low': '0 -3.2', 'observation_high': '3 3.2'}


@pytest.fixture
def ros_domain(ros_env, monkeypatch):
    """This process joins the test's isolated DDS domain, as the gym env's rclpy context reads it."""
    for key in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE', 'RMW_IMPLEMENTATION'):
        monkeypatch.setenv(key, ros_env[key])


def _with_reset(tmp_path: Path) -> Path:
    document = yaml.safe_load(SPEC.read_text())
    document['episodes']['reset'] = '/robot_sim/reset'
    path = tmp_path / 'continuous_reset_spec.yaml'
    path.write_text(yaml.safe_dump(document))
    return path


def test_check_env_passes_on_a_continuous_spec_through_spec_bridge(launch, tmp_path, ros_domain):
    launch('robot_sim', {**ROBOT, 'seed': 3})
    bridge = launch('spec_bridge', {'spec': str(_with_reset(tmp_path))})
    bridge.wait_for(r'connected', timeout=30)
    env = RosEnv(env_node='spec_bridge', timeout=30)
    try:
        check_env(env, skip_render_check=True)
        assert env.action_space == Box(-2.0, 2.0, (1,), np.float64), env.action_space
        env.reset(seed=5)
        turns = np.linspace(-2.0, 2.0, 7)
        for number in range(60):
            _, _, terminated, truncated, _ = env.step(np.array([turns[number % 7]]))
            if terminated or truncated:
                break
        assert terminated or truncated
    finally:
        env.close()
    bridge.interrupt(timeout=10)
    assert re.search(r'stopping: \d+ steps, \d+ commands; dropped: nothing', bridge.output()), bridge.output()


@pytest.mark.parametrize('bounds', ['reject', 'clip'])
def test_spec_bridge_sends_continuous_commands_and_rejects_or_clips_those_outside_the_bounds(
        launch, probe, bounds):
    node = probe.node
    steps, commands = [], []
    node.create_subscription(Float64MultiArray, STEP_TOPIC, lambda msg: steps.append(decode_step(msg)), stream_qos())
    node.create_subscription(Twist, '/cmd_vel', commands.append, stream_qos())
    answers = node.create_publisher(Float64MultiArray, ACTION_TOPIC, stream_qos())
    launch('robot_sim', {'rate': 50.0, 'lockstep': True})
    bridge = launch('spec_bridge', {'spec': str(SPEC), 'action_bounds': bounds})
    bridge.wait_for(r'connected', timeout=30)

    # robot_sim free-runs until its first command, so a step or two may come between the first answer
    # and the lockstep: the checks read values (which commands, which rows), never which step got which.
    answered: dict[tuple[int, int], float] = {}  # a step keeps its first answer while it is sent again

    def answer(value: float, done) -> bool:
        """Answer the newest step with ``value``, or with the answer it already has."""
        if steps:
            newest = steps[-1]
            key = (int(newest.episode[0]), int(newest.step[0]))
            answers.publish(encode_action(ActionBatch(newest.env_index, newest.episode, newest.step,
                                                      np.array([[answered.setdefault(key, value)]]))))
        return done()

    def turns() -> list[float]:
        return [command.angular.z for command in commands]

    def second_turn() -> float | None:
        return next((turn for turn in turns() if turn != 1.5), None)

    probe.spin_until(lambda: answer(1.5, lambda: commands), 20, 'a first command')
    assert (commands[0].angular.z, commands[0].linear.x) == (1.5, 0.5)  # the row's value, the spec's fixed speed
    if bounds == 'reject':
        probe.spin_until(lambda: answer(2.5, lambda: 'dropped action rows' in bridge.output()), 20,
                         'the bridge to drop a row outside the bounds')
        for key in [key for key, value in answered.items() if value == 2.5]:
            del answered[key]  # refused: that step still waits for its answer
        probe.spin_until(lambda: answer(-2.0, lambda: second_turn() is not None), 20, 'a second command')
    else:
        probe.spin_until(lambda: answer(-7.0, lambda: second_turn() is not None), 20, 'a clipped command')
        probe.spin_until(lambda: any(batch.action[0, 0] == -2.0 for batch in steps), 20,
                         'the step the clipped turn led to')  # the row names the clipped turn that drove the robot
    assert second_turn() == -2.0 and set(turns()) <= {1.5, -2.0}, turns()
    bridge.interrupt(timeout=10)
    summary = re.search(r'stopping: .*', bridge.output()).group(0)
    if bounds == 'clip':
        assert re.search(r'\([1-9]\d* clipped into the action bounds\); dropped: nothing$', summary), summary
    else:
        assert re.search(r'\d+ commands; dropped: [1-9]\d* action out of bounds on /rl/action$', summary), summary
        assert 'action in row 0 is [2.5], expected within [[-2.0], [2.0]]' in bridge.output()


def test_spec_bridge_asks_the_start_up_reset_again_while_the_robot_stays_silent(launch, probe, tmp_path):
    """A robot whose start state after the first reset reaches no one (as before it matched the bridge)."""
    node, calls, steps = probe.node, [], []
    goal = node.create_publisher(PointStamped, '/goal', stream_qos())
    odometry = node.create_publisher(Odometry, '/odom', stream_qos())
    node.create_subscription(Twist, '/cmd_vel', lambda msg: None, stream_qos())
    node.create_subscription(Float64MultiArray, STEP_TOPIC, lambda msg: steps.append(decode_step(msg)), stream_qos())

    def reset(request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        calls.append(len(steps))
        if len(calls) > 1:  # silent after the first
            goal.publish(PointStamped())
            odometry.publish(Odometry())
        response.success = True
        return response

    node.create_service(Trigger, '/robot_sim/reset', reset)
    bridge = launch('spec_bridge', {'spec': str(_with_reset(tmp_path))})
    probe.spin_until(lambda: steps, 20, 'a step after the start-up reset asked again')
    assert len(calls) == 2 and steps[0].step[0] == 0, (calls, steps)
    assert 'sent nothing within reset_timeout' not in bridge.output()


def _episodes(output: str) -> list[tuple[float, int]]:
    """The robot's (return, steps) from the bridge's start-up reset on: before it, the robot ran undriven."""
    first = re.search(r'reset: episode (\d+) starts', output)
    if first is None:
        return []
    return [(float(m.group(2)), int(m.group(3))) for m in EPISODE.finditer(output)
            if int(m.group(1)) >= int(first.group(1)) and int(m.group(3))]  # not a start-up reset asked again


def _returns(output: str) -> list[float]:
    return [value for value, _ in _episodes(output)]


def _drive(launch, spec: Path, learner: dict, robot_seed: int, episodes: int, recorder=None) -> list[float]:
    """robot_sim, spec_bridge and a learner for the robot's first ``episodes`` driven episodes; their returns.

    The bridge resets the robot at start-up (the spec's episodes.reset), after which the robot in lockstep
    waits for the learner's first command. A recorder is subscribed to the robot's topics before that
    reset and to /cmd_vel before the learner starts.
    """
    sim = launch('robot_sim', {**ROBOT, 'seed': robot_seed})
    for topic in ('odom', 'goal') if recorder else ():
        recorder.wait_for(rf'subscribed to /{topic} ', timeout=30)
    bridge = launch('spec_bridge', {'spec': str(spec)})
    bridge.wait_for(r'connected: a step per message of /odom, resets by /robot_sim/reset', timeout=30)
    if recorder:
        recorder.wait_for(r'subscribed to /cmd_vel ', timeout=30)
    driver = launch('learner', {'log_every': 10**6, **learner})
    driver.wait_for(r'on spec:', timeout=30)
    wait_until(lambda: len(_returns(sim.output())) >= episodes, timeout=100, what=f'{episodes} episodes')
    for node in (driver, bridge, sim):
        node.interrupt(timeout=10)
    return _returns(sim.output())[:episodes]


@pytest.mark.slow
def test_fitted_q_on_a_bag_of_continuous_commands_beats_the_random_commands(launch, tmp_path, capsys):
    bag = tmp_path / 'robot_bag'
    recorder = launch('recorder', {'output': str(bag), 'regex': '^/(odom|goal|cmd_vel)$', 'compression': 'none'})
    spec = _with_reset(tmp_path)
    behaviour = _drive(launch, spec, {**RANDOM, 'seed': 1}, 1, 30, recorder)
    recorder.interrupt(timeout=10)
    data = transitions(load_spec(spec), bag)
    turns = data.action[:, 0]
    # continuous commands, as recorded: many distinct turn rates, all within the spec's bounds
    assert len(data) > 400 and len(np.unique(turns)) > len(data) // 2
    assert turns.min() >= -2.0 and turns.max() <= 2.0
    out = tmp_path / 'fitted'
    assert fitted_q(['train', str(bag), '--spec', str(spec), '--out', str(out), '--action-bins', '5',
                     '--regressor', 'extra_trees', '--iterations', '30', '--trees', '20', '--gamma', '0.95',
                     '--no-progress']) == 0
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['candidate_actions'] == 5 and summary['transitions'] == len(data)
    capsys.readouterr()
    fitted = _drive(launch, spec, {'algorithm': 'fitted_q', 'mode': 'eval', 'policy_path': f'{out}/policy'}, 2, 20)
    print(f'behaviour mean return {np.mean(behaviour):.3f} over {len(behaviour)} episodes, '
          f'fitted {np.mean(fitted):.3f} over {len(fitted)}; {len(data)} transitions')
    # Measured (behaviour learner and robot seed / evaluation robot seed: behaviour, fitted mean return):
    # 1/2: -1.51, 2.03 and in five more runs -1.55, 2.03; -1.08, 1.64; -1.39, 2.04; -1.21, 2.03; -1.44, 1.99;
    # 2/3: -1.65, 1.97; 3/4: -1.41, 2.03. The smallest margin was 2.7; 40 to 80 s each on a loaded machine.
    assert np.mean(fitted) > np.mean(behaviour) + 1.5, (fitted, behaviour)


@pytest.mark.slow
def test_online_fitted_q_over_continuous_turn_rates_beats_its_random_start(launch, tmp_path):
    """The learner fits online over 5 candidate turn rates through the bridge, then serves the fit."""
    spec, policy = _with_reset(tmp_path), tmp_path / 'policy'
    sim = launch('robot_sim', {**ROBOT, 'seed': 1})
    bridge = launch('spec_bridge', {'spec': str(spec)})
    bridge.wait_for(r'connected', timeout=30)
    driver = launch('learner', {'algorithm': 'fitted_q', 'action_bins': '5', 'regressor': 'extra_trees', 'trees': 20,
                                'iterations': 30, 'gamma': 0.95, 'refit_every': 600, 'epsilon': 0.2, 'seed': 1,
                                'max_steps': 1500, 'policy_path': str(policy), 'log_every': 10**6})
    driver.wait_for(r'training done after', timeout=100)
    for node in (driver, bridge, sim):
        node.interrupt(timeout=10)
    # before the first fit (600 steps) the learner picks among the candidates uniformly at random
    episodes = _episodes(sim.output())
    before = np.cumsum([steps for _, steps in episodes]) <= 600
    start = [value for (value, _), random in zip(episodes, before, strict=True) if random]
    trained = _drive(launch, spec, {'algorithm': 'fitted_q', 'mode': 'eval', 'policy_path': str(policy)}, 2, 20)
    print(f'trained mean return {np.mean(trained):.3f} over 20 episodes, random start {np.mean(start):.3f} over '
          f'{len(start)}')
    # Measured (training robot and learner seed / evaluation robot seed: random start, trained mean return):
    # 1/2: -1.81, 1.70; 2/3: -1.33, 1.06; 3/4: -1.70, 1.61 (15 episodes before the first fit in each).
    # The smallest margin was 2.4; 33 to 45 s each on a loaded machine.
    assert len(start) >= 10 and np.mean(trained) > np.mean(start) + 1.0, (trained, start)
