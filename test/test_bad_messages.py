"""Bad messages on every topic a node subscribes to: one warning per kind, a count, and no crash."""

from __future__ import annotations

import array
import re

import numpy as np
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String

from msg_bridge.codec import ActionBatch, StepBatch, encode_action, encode_step
from msg_bridge.topics import ACTION_TOPIC, ENV_INFO_TOPIC, STEP_TOPIC, latched_qos, stream_qos

REPEATS = 3


def broken_layout() -> Float64MultiArray:
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label='rows', size=1, stride=3)]
    msg.data = array.array('d', [1.0, 2.0, 3.0])
    return msg


def bad_actions() -> dict[str, Float64MultiArray]:
    def action(env: float, value: float, step: float = 0.0) -> Float64MultiArray:
        return encode_action(ActionBatch(np.array([env]), np.array([0.0]), np.array([step]), np.array([[value]])))

    return {
        'layout': broken_layout(),
        'nan action': action(0, np.nan),
        'out-of-range action': action(0, 7.0),
        'negative env index': action(-1, 0.0),
        'stale': action(0, 1.0, step=10**6),
    }


def bad_steps() -> dict[str, Float64MultiArray]:
    def step(**changes) -> Float64MultiArray:
        fields = dict(env_index=np.array([0]), episode=np.array([5]), step=np.array([3]), reward=np.array([0.0]),
                      terminated=np.array([False]), truncated=np.array([False]), action=np.array([[1.0]]),
                      observation=np.array([[2.0]]))
        return encode_step(StepBatch(**{**fields, **changes}))

    return {
        'layout': broken_layout(),
        'nan reward': step(reward=np.array([np.nan])),
        'inf obs': step(observation=np.array([[np.inf]])),
        'env index beyond the env': step(env_index=np.array([99])),
    }


def test_nodes_warn_once_per_kind_count_the_rest_and_keep_training(launch, probe, tmp_path):
    env = launch('env_sim', {'env': 'hallway', 'num_envs': 4})
    learner = launch('learner', {'policy_path': str(tmp_path / 'policy'), 'log_every': 50})
    learner.wait_for(r'episodes=\d+ steps=\d+', timeout=30)
    actions = probe.node.create_publisher(Float64MultiArray, ACTION_TOPIC, stream_qos())
    steps = probe.node.create_publisher(Float64MultiArray, STEP_TOPIC, stream_qos())
    infos = probe.node.create_publisher(String, ENV_INFO_TOPIC, latched_qos())
    probe.spin_until(lambda: actions.get_subscription_count() and steps.get_subscription_count()
                     and infos.get_subscription_count(), 10, 'the nodes to subscribe')
    for _ in range(REPEATS):
        for msg in bad_actions().values():
            actions.publish(msg)
        for msg in bad_steps().values():
            steps.publish(msg)
        infos.publish(String(data='{not json'))
    probe.spin_until(lambda: env.output().count('dropped an action message') >= 4, 10, 'action warnings')
    probe.spin_until(lambda: learner.output().count('dropped a step message') >= 4, 10, 'step warnings')
    probe.spin_until(lambda: 'dropped an env description' in learner.output(), 10, 'env_info warning')
    before = int(learner.wait_for(r'episodes=(\d+)', timeout=5).group(1))
    learner.wait_for(rf'episodes=(?!{before}\b)\d+', timeout=30)  # still training after all that
    for node in (learner, env):
        node.interrupt()
        assert node.process.returncode == 0

    env_log, learner_log = env.output(), learner.output()
    assert env_log.count('dropped an action message') == 4  # layout, nan, range, env index: once each
    for kind in ('layout.dim', 'action not finite', 'action out of range', 'env_index invalid', 'stale'):
        assert f'{REPEATS} {kind} on /rl/action' in env_log, kind
    assert env_log.count('(stale)') == 1
    assert learner_log.count('dropped a step message') == 4
    assert learner_log.count('dropped an env description') == 1
    for kind in ('layout.dim', 'reward not finite', 'obs not finite', 'env_index invalid'):
        assert f'{REPEATS} {kind} on /rl/step' in learner_log, kind
    assert 'Traceback' not in env_log + learner_log


def test_a_second_learner_answering_the_same_steps_is_warned_once_and_ignored(launch, tmp_path):
    env = launch('env_sim', {'env': 'hallway', 'num_envs': 4})
    first = launch('learner', {'policy_path': str(tmp_path / 'first'), 'max_steps': 20_000})
    second = launch('learner', {'policy_path': str(tmp_path / 'second'), 'max_steps': 20_000, 'seed': 9})
    first.wait_for(r'training done after \d+ steps', timeout=60)
    for node in (first, second, env):
        node.interrupt()
    log = env.output()
    assert log.count('a second answer to the same step (a repeat, or a second learner)') == 1
    duplicates = int(re.search(r'(\d+) duplicate on /rl/action', log).group(1))
    assert duplicates > 1000  # every step answered twice: one answer applied, the other counted
