"""Bad messages on every topic a node subscribes to: one warning per kind, a count, and no crash."""

from __future__ import annotations

import array
import re

import numpy as np
from root_topics import ACTION_TOPIC, ENV_INFO_TOPIC, STEP_TOPIC
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String

from msg_bridge.codec import ActionBatch, StepBatch, encode_action, encode_step
from msg_bridge.topics import latched_qos, stream_qos
from rl_agent.processes import wait_until

REPEATS = 3


def broken_layout() -> Float64MultiArray:
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label='rows', size=1, stride=3)]
    msg.data = array.array('d', [1.0, 2.0, 3.0])
    return msg


def bad_actions() -> dict[str, Float64MultiArray]:
    def action(env: float, value: float, step: float = 0.0, propensity: float | None = None,
               exploration: float | None = None) -> Float64MultiArray:
        return encode_action(ActionBatch(np.array([env]), np.array([0.0]), np.array([step]), np.array([[value]]),
                                         propensity, exploration))

    return {
        'layout': broken_layout(),
        'nan action': action(0, np.nan),
        'out-of-range action': action(0, 7.0),
        'negative env index': action(-1, 0.0),
        'stale': action(0, 1.0, step=10**6),
        'negative propensity': action(0, 0.0, propensity=-0.5),
        'huge exploration': action(0, 0.0, exploration=1e300),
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
    # A broken layout drops the message; a bad row drops that row: either way one warning per kind.
    env_warnings = [
        'dropped an action message: action message: layout.dim has 1 dimensions',
        'dropped action rows: action message: action in row 0 is nan',
        'dropped action rows: action message: action in row 0 is [7.0], expected an integer in [0, 2)',
        'dropped action rows: action message: env_index is -1.0 in row 0',
        'ignored action rows answering a step that is not current (stale)',
        'dropped action rows: action message: propensity is -0.5 in row 0',
        'dropped action rows: action message: exploration is 1e+300 in row 0',
    ]
    learner_warnings = [
        'dropped a step message: step message: layout.dim has 1 dimensions',
        'dropped step rows: step message: reward in row 0 is nan',
        'dropped step rows: step message: obs in row 0 is inf',
        'dropped an env description: env_info message: not JSON',
    ]
    # A step of env indices no env node announced is held until its env_info arrives; at the end it is dropped.
    held_warning = 'dropped step rows: step message: env_index is 99.0 in row 0, outside the announced [0, 4)'
    wait_for_lines(probe, env, env_warnings)
    wait_for_lines(probe, learner, learner_warnings)
    before = int(learner.wait_for(r'episodes=(\d+)', timeout=5).group(1))
    learner.wait_for(rf'episodes=(?!{before}\b)\d+', timeout=30)  # still training after all that
    for node in (learner, env):
        node.interrupt()
        assert node.process.returncode == 0

    env_log, learner_log = env.output(), learner.output()
    for line in env_warnings:
        assert env_log.count(line) == 1, line
    for line in learner_warnings + [held_warning]:
        assert learner_log.count(line) == 1, line
    # A resent step answered again is a duplicate, which real traffic may cause; nothing else was dropped.
    assert dropped(env_log) - {'duplicate'} == {
        f'{REPEATS} {kind} on /rl/action'
        for kind in ('layout.dim', 'action not finite', 'action out of range', 'env_index invalid', 'stale',
                     'propensity invalid', 'exploration invalid')
    }
    # The env description is latched with depth 1: a reader may keep only the last of a quick burst. The
    # learner holds only the newest step of an env it has not heard of, so repeats of it may count once.
    learner_dropped = dropped(learner_log)
    bursts = [entry for entry in learner_dropped if entry.endswith((' on /rl/env_info', ' out of range on /rl/step'))]
    assert sorted(re.sub(rf'^[1-{REPEATS}] ', '', entry) for entry in bursts) == [
        'env_index out of range on /rl/step', 'env_info invalid on /rl/env_info'], bursts
    assert learner_dropped - set(bursts) == {
        f'{REPEATS} {kind} on /rl/step' for kind in ('layout.dim', 'reward not finite', 'obs not finite')
    }
    assert 'Traceback' not in env_log + learner_log


def wait_for_lines(probe, node, lines: list[str], timeout: float = 10.0) -> None:
    """Spin until every line is in the node's log; else fail naming the missing ones and the log's end."""
    try:
        probe.spin_until(lambda: all(line in node.output() for line in lines), timeout, 'the warnings')
    except TimeoutError:
        missing = [line for line in lines if line not in node.output()]
        raise AssertionError(f'missing {missing} in:\n{node.output()[-3000:]}') from None


def dropped(log: str) -> set[str]:
    """The ``<count> <kind> on <topic>`` entries of the summary a node logs when it stops, duplicates as one."""
    summary = re.search(r'dropped: (.*)$', log, re.MULTILINE).group(1).split(', ')
    return {'duplicate' if ' duplicate on ' in entry else entry for entry in summary}


def test_a_second_learner_answering_the_same_steps_is_warned_once_and_ignored(launch, tmp_path):
    env = launch('env_sim', {'env': 'hallway', 'num_envs': 4})
    first = launch('learner', {'policy_path': str(tmp_path / 'first'), 'log_every': 10})
    second = launch('learner', {'policy_path': str(tmp_path / 'second'), 'seed': 9, 'log_every': 10})
    # Counted from when both answer (the second may start after the first has made thousands of steps).
    for node in (first, second):
        node.wait_for(r'train: q_learning on hallway', timeout=60)
    heard = progress_steps(second)
    wait_until(lambda: progress_steps(second) >= heard + 4000, 120, '4,000 steps answered by both learners')
    for node in (first, second, env):
        node.interrupt()
    log = env.output()
    assert log.count('a second answer to the same step (a repeat, or a second learner)') == 1
    duplicates = int(re.search(r'(\d+) duplicate on /rl/action', log).group(1))
    assert duplicates > 1000  # every step answered twice: one answer applied, the other counted


def progress_steps(learner) -> int:
    """The env steps of the learner's newest progress line (0 before the first)."""
    found = re.findall(r' steps=(\d+) ', learner.output())
    return int(found[-1]) if found else 0
