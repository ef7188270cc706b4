"""The dataset-spec worked example: record a robot through ROS, fit offline, serve the policy back.

And what the spec bridge does with a robot's bad messages: a topic of the wrong
type, a sequence too short for the spec, NaN odometry; dropped, counted, survived.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import yaml
from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from root_topics import STEP_TOPIC
from std_msgs.msg import Float64MultiArray, String

from msg_bridge.codec import decode_step
from msg_bridge.spec import load_spec, transitions
from msg_bridge.topics import stream_qos
from rl_agent.fitted_q_cli import main as fitted_q
from rl_agent.processes import wait_until
from rl_env_sim.envs.diff_drive import DiffDrive, DiffDriveConfig, heuristic_turn

# the topics as the nodes here, all at the root, name them (/rl/step)

SPEC = Path(__file__).parent.parent / 'examples' / 'robot_spec.yaml'
EPISODE = re.compile(r'episode (\d+) return (-?[\d.]+) steps (\d+) (terminated|truncated)')


def _returns(output: str, after: int = -1) -> list[float]:
    return [float(m.group(2)) for m in EPISODE.finditer(output) if int(m.group(1)) > after]


def _mean_return(config: DiffDriveConfig, turn, episodes: int) -> float:
    robot, total = DiffDrive(config), []
    for _ in range(episodes):
        robot.reset()
        value, ended = 0.0, False
        while not ended:
            step = robot.step(0.5, turn(robot))
            value, ended = value + step.reward, step.terminated or step.truncated
        total.append(value)
    return float(np.mean(total))


def test_diff_drive_heuristic_reaches_goals_random_turns_do_not():
    config = DiffDriveConfig(seed=3)
    rng = np.random.default_rng(0)
    heuristic = _mean_return(config, heuristic_turn, 50)
    random = _mean_return(config, lambda robot: float(rng.choice([-2.0, 0.0, 2.0])), 50)
    assert heuristic > 1.5 and random < 0.8, (heuristic, random)


def _drive(launch, parameters: dict, episodes: int, extra_nodes=()) -> list[float]:
    """Run robot_sim, spec_bridge and a learner until ``episodes`` more episodes finish; their returns.

    Without ``policy_path`` the learner acts uniformly at random (fitted-Q that never refits):
    the behaviour policy. With it, the learner serves the fitted policy in eval mode.
    The robot runs in lockstep with its driver, so each /cmd_vel sits between the step it
    answers and the next however loaded the machine is: a terminated step is never lost
    between two commands.
    """
    sim = launch('robot_sim', {'rate': 1000.0, 'lockstep': True, **parameters.pop('sim', {})})
    bridge = launch('spec_bridge', {'spec': str(SPEC)})
    policy = parameters.pop('policy_path', None)
    learner_mode = {'mode': 'eval', 'policy_path': f'{policy}/policy'} if policy else {'refit_every': 10**9}
    driver = launch('learner', {'algorithm': 'fitted_q', 'log_every': 10**6, **learner_mode, **parameters})
    bridge.wait_for(r'connected', timeout=20)
    driver.wait_for(r'on spec:', timeout=20)
    for node, pattern in extra_nodes:
        node.wait_for(pattern, timeout=20)
    sim.wait_for(EPISODE.pattern, timeout=20)
    first = max(int(m.group(1)) for m in EPISODE.finditer(sim.output()))
    wait_until(lambda: len(_returns(sim.output(), first)) >= episodes, timeout=120, what=f'{episodes} episodes')
    returns = _returns(sim.output(), first)
    for node in (driver, bridge, sim):
        node.interrupt(timeout=5)
    return returns


@pytest.mark.slow
def test_robot_example_fitted_policy_beats_behaviour(launch, tmp_path, capsys):
    bag = tmp_path / 'robot_bag'
    recorder = launch('recorder', {'output': str(bag), 'regex': '^/(odom|goal|robot/status|cmd_vel)$',
                                   'compression': 'none'})
    behaviour = _drive(launch, {'seed': 1, 'sim': {'seed': 1}}, 40,
                       [(recorder, rf'subscribed to /{topic} ') for topic in ('cmd_vel', 'goal', 'robot/status')]
                       + [(recorder, r'first message on /odom')])  # heard: the robot's writers know the recorder
    recorder.interrupt(timeout=10)
    data = transitions(load_spec(SPEC), bag)
    assert len(data) > 500 and data.terminated.any()
    out = tmp_path / 'fitted'
    assert fitted_q(['train', str(bag), '--spec', str(SPEC), '--out', str(out), '--regressor', 'extra_trees',
                     '--iterations', '30', '--trees', '20', '--gamma', '0.95', '--no-progress']) == 0
    capsys.readouterr()  # the train table
    assert fitted_q(['evaluate', str(out), str(bag), '--spec', str(SPEC)]) == 0
    fqe = json.loads(capsys.readouterr().out)
    fitted = _drive(launch, {'policy_path': str(out), 'sim': {'seed': 2}}, 20)
    print(f'FQE on the behaviour bag, read through the spec: {fqe}')
    # FQE over the episodes the spec reads in the bag, not over an empty step topic
    assert fqe['fqe/episodes'] == len(np.unique(data.episode)) and np.isfinite(fqe['fqe/start_value'])
    print(f'behaviour mean return {np.mean(behaviour):.3f} over {len(behaviour)} episodes, '
          f'fitted {np.mean(fitted):.3f} over {len(fitted)}; {len(data)} transitions')
    assert np.mean(fitted) > np.mean(behaviour) + 0.5


def _odometry(x: float) -> Odometry:
    msg = Odometry()
    msg.pose.pose.position.x = x
    return msg


def test_spec_bridge_drops_bad_robot_messages_and_keeps_bridging(launch, probe, tmp_path):
    spec = tmp_path / 'spec.yaml'
    spec.write_text(yaml.safe_dump({
        'observation': ['/odom.pose.pose.position.x', '/arr.data[0:2]'],
        'action': {'field': '/cmd_vel.angular.z', 'bins': [-1.0, 1.0]},
        'reward': {'expression': '0'}, 'sampling': {'per_action': True},
    }))
    node = probe.node
    wrong = node.create_publisher(String, '/arr', stream_qos())  # advertised first: a type the spec cannot read
    odometry = node.create_publisher(Odometry, '/odom', stream_qos())
    node.create_subscription(Twist, '/cmd_vel', lambda msg: None, stream_qos())  # makes the command topic known
    steps = []
    node.create_subscription(Float64MultiArray, STEP_TOPIC, lambda msg: steps.append(decode_step(msg)), stream_qos())
    bridge = launch('spec_bridge', {'spec': str(spec)})
    bridge.wait_for(r'not bridging /arr as std_msgs/msg/String: .*/arr.data\[0:2\]: string is not an array', 20)
    node.destroy_publisher(wrong)  # one participant may not hold one topic with two types
    arrays = node.create_publisher(Float64MultiArray, '/arr', stream_qos())
    bridge.wait_for(r'connected', timeout=20)
    probe.spin_until(lambda: arrays.get_subscription_count() and odometry.get_subscription_count(), 20,
                     'the bridge subscribed')
    arrays.publish(Float64MultiArray(data=[1.0]))  # too short for data[0:2]
    arrays.publish(Float64MultiArray(data=[1.0, 2.0]))
    arrays.publish(Float64MultiArray(data=[np.nan, 2.0]))  # dropped: the held array stays [1, 2]
    bridge.wait_for(r'dropped a message on /arr: /arr.data\[0:2\]: .* has 1 values there, the path needs 2', 20)
    bridge.wait_for(r'dropped a message on /arr: /arr.data\[0:2\] is \[\[nan, 2.0\]\], expected finite', 20)

    def offered(x: float):
        odometry.publish(_odometry(x))
        return any(batch.observation[0, 0] == x for batch in steps)

    probe.spin_until(lambda: offered(1.0), 20, 'a step of x = 1')
    odometry.publish(_odometry(np.nan))
    bridge.wait_for(r'dropped a message on /odom: /odom.pose.pose.position.x is \[nan\], expected finite', 20)
    probe.spin_until(lambda: offered(5.0), 20, 'a step of x = 5 after the NaN')
    observations = np.vstack([batch.observation for batch in steps])
    assert np.isfinite(observations).all()
    np.testing.assert_array_equal(observations[-1], [5.0, 1.0, 2.0])
    bridge.interrupt(timeout=10)
    summary = re.search(r'dropped: (.*)', bridge.output()).group(1)
    assert summary == '1 not finite on /arr, 1 shape on /arr, 1 type on /arr, 1 not finite on /odom', summary
