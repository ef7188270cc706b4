"""The learner node fed by a probe node: one answer per step, the same answer to a repeat, bad input refused."""

from __future__ import annotations

import time

import numpy as np
from rclpy.duration import Duration
from rclpy.serialization import deserialize_message, serialize_message
from root_topics import ACTION_TOPIC, ENV_INFO_TOPIC, STEP_TOPIC
from std_msgs.msg import Float64MultiArray, String

from msg_bridge.codec import EnvInfo, StepBatch, accept_actions, decode_action, encode_env_info, encode_step
from msg_bridge.topics import latched_qos, stream_qos
from msg_bridge.wire import action_wire
from rl_agent.policy_file import save_arrays


def first_steps(count: int, episode: int) -> Float64MultiArray:
    return encode_step(StepBatch(
        np.arange(count), np.full(count, episode), np.zeros(count, np.int64), np.zeros(count),
        np.zeros(count, bool), np.zeros(count, bool), np.full((count, 1), np.nan), np.zeros((count, 1)),
    ))


def test_learner_answers_a_repeated_step_with_the_answer_it_already_gave(launch, probe):
    learner = launch('learner', {'epsilon_start': 1.0, 'epsilon_end': 1.0})  # every action a random draw
    info = probe.node.create_publisher(String, ENV_INFO_TOPIC, latched_qos())
    steps = probe.node.create_publisher(Float64MultiArray, STEP_TOPIC, stream_qos())
    answers = []
    probe.node.create_subscription(Float64MultiArray, ACTION_TOPIC, lambda m: answers.append(decode_action(m)),
                                   stream_qos())
    info.publish(encode_env_info(EnvInfo(env='hallway', num_envs=64, observation_size=1, num_actions=2,
                                         num_states=11)))
    learner.wait_for('train: q_learning on hallway x64', timeout=30)
    probe.spin_until(lambda: steps.get_subscription_count() > 0, 20, 'the learner to subscribe')
    # The first step until one answer comes back: the learner's action writer may match this probe after
    # the probe matched it, and an answer sent before then is lost. Every answer to it is to the same step.
    sent_at = [-1.0]

    def answered_or_sent_again() -> bool:
        if not answers and time.monotonic() - sent_at[0] > 1.0:
            steps.publish(first_steps(64, 7))
            sent_at[0] = time.monotonic()
        return bool(answers)

    probe.spin_until(answered_or_sent_again, 30, 'the answer to a new step')
    steps.publish(first_steps(64, 7))
    probe.spin_until(lambda: len(answers) >= 2, 10, 'the answer to the same step again')
    steps.publish(first_steps(64, 8))
    probe.spin_until(lambda: answers[-1].episode[0] == 8, 10, 'the answer to a new episode in the same state')
    first, fresh = answers[0].action[:, 0], answers[-1].action[:, 0]
    for repeat in answers[1:-1]:
        np.testing.assert_array_equal(repeat.action[:, 0], first)  # no new random draw for a repeat
    assert not np.array_equal(fresh, first)  # 64 fair coin flips: equal by chance with p = 2**-64
    assert answers[-1].episode.tolist() == [8] * 64


def publish_hallway(probe, num_envs: int = 1):
    info = probe.node.create_publisher(String, ENV_INFO_TOPIC, latched_qos())
    info.publish(encode_env_info(EnvInfo(env='hallway', num_envs=num_envs, observation_size=1, num_actions=2,
                                         num_states=11)))
    return info


def test_learner_eval_with_a_non_finite_policy_exits_2_in_one_line(launch, probe, tmp_path):
    agent_state = {'q_values': np.full((11, 2), np.nan)}
    save_arrays(tmp_path / 'nan', agent_state, {'algorithm': 'q_learning', 'config': {}})
    learner = launch('learner', {'mode': 'eval', 'policy_path': str(tmp_path / 'nan')})
    publish_hallway(probe)
    probe.spin_until(lambda: learner.process.poll() is not None, 20, 'the learner to exit')
    output = learner.output()
    assert learner.process.returncode == 2
    assert 'non-finite' in output and 'q_values' in output
    assert 'Traceback' not in output and 'Error occurred' not in output and 'FATAL' not in output


def test_learner_drops_steps_of_another_env_and_answers_its_own(launch, probe):
    """Rows wider than env_info, env indices outside it and states past num_states are refused, by kind."""
    learner = launch('learner')
    publish_hallway(probe, num_envs=2)
    steps = probe.node.create_publisher(Float64MultiArray, STEP_TOPIC, stream_qos())
    answers = []
    probe.node.create_subscription(Float64MultiArray, ACTION_TOPIC, lambda m: answers.append(decode_action(m)),
                                   stream_qos())
    probe.spin_until(lambda: steps.get_subscription_count() > 0, 20, 'the learner to subscribe')
    learner.wait_for('on hallway x2', timeout=20)  # else the first message waits for env_info, the second replaces it
    wide = StepBatch(np.arange(2), np.zeros(2, np.int64), np.zeros(2, np.int64), np.zeros(2), np.zeros(2, bool),
                     np.zeros(2, bool), np.full((2, 1), np.nan), np.zeros((2, 4)))
    steps.publish(encode_step(wide))  # obs[4] against obs[1]
    mixed = StepBatch(np.array([0, 1, 5]), np.zeros(3, np.int64), np.zeros(3, np.int64), np.zeros(3),
                      np.zeros(3, bool), np.zeros(3, bool), np.full((3, 1), np.nan), np.array([[3.0], [11.0], [0.0]]))
    steps.publish(encode_step(mixed))  # env 1 is past num_states, env 5 is not announced
    probe.spin_until(lambda: len(answers) >= 1, 10, 'the answer to the one good row')
    assert answers[0].env_index.tolist() == [0] and len(answers) == 1
    learner.interrupt(timeout=5)
    summary = learner.output()
    assert '1 layout differs from env_info on /rl/step' in summary
    assert '1 obs outside the space on /rl/step' in summary and '1 env_index out of range on /rl/step' in summary
    assert 'Traceback' not in summary


def test_learner_counts_the_steps_it_drops_before_env_info(launch, probe):
    """Only the newest step waits for env_info; those it replaced are a kind of drop in the stopping line."""
    learner = launch('learner')
    steps = probe.node.create_publisher(Float64MultiArray, STEP_TOPIC, stream_qos())
    answers = []
    probe.node.create_subscription(Float64MultiArray, ACTION_TOPIC, lambda m: answers.append(decode_action(m)),
                                   stream_qos())
    probe.spin_until(lambda: steps.get_subscription_count() > 0, 20, 'the learner to subscribe')
    for step in range(3):
        steps.publish(encode_step(StepBatch(
            np.arange(2), np.ones(2, np.int64), np.full(2, step), np.zeros(2), np.zeros(2, bool), np.zeros(2, bool),
            np.full((2, 1), np.nan if step == 0 else 1.0), np.zeros((2, 1)))))
    assert steps.wait_for_all_acked(timeout=Duration(seconds=10))  # all three reached the learner first
    learner.wait_for('waiting for /rl/env_info', timeout=20)
    publish_hallway(probe, num_envs=2)
    probe.spin_until(lambda: len(answers) >= 1, 10, 'the answer to the newest step')
    assert answers[0].step.tolist() == [2, 2]
    learner.interrupt(timeout=5)
    summary = learner.output()
    assert '2 messages before env_info on /rl/step' in summary
    assert ' 0 steps missing' in summary and 'missing_steps=0' in summary  # the first rows seen set the start
    assert len(answers) == 1


def test_learner_answers_over_the_wire_and_reads_other_layouts_and_broken_bytes_by_the_codec(launch, probe):
    """The answer to an env node's whole batch is in the action wire's layout; a step of fewer rows goes
    through the codec and is answered in the codec's; bytes that are no step message are dropped and
    counted by kind, warned once. Ground truth: ``rclpy.serialization`` of the codec's messages."""
    learner = launch('learner')
    info = EnvInfo(env='hallway', num_envs=2, observation_size=1, num_actions=2, num_states=11)
    latched = probe.node.create_publisher(String, ENV_INFO_TOPIC, latched_qos())
    latched.publish(encode_env_info(info))
    steps = probe.node.create_publisher(Float64MultiArray, STEP_TOPIC, stream_qos())
    answers: list[bytes] = []
    probe.node.create_subscription(Float64MultiArray, ACTION_TOPIC, answers.append, stream_qos(), raw=True)
    probe.spin_until(lambda: steps.get_subscription_count() > 0, 20, 'the learner to subscribe')
    learner.wait_for('on hallway x2', timeout=20)
    whole = serialize_message(first_steps(2, 7))
    sent_at = [-1.0]

    def answered_or_sent_again() -> bool:  # the learner's action writer may match this probe late
        if not answers and time.monotonic() - sent_at[0] > 1.0:
            steps.publish(whole)
            sent_at[0] = time.monotonic()
        return bool(answers)

    probe.spin_until(answered_or_sent_again, 30, 'the answer to the whole batch')
    fast = action_wire(info).rows(answers[0])
    assert fast is not None, answers[0]
    expected = accept_actions(deserialize_message(answers[0], Float64MultiArray), info)[0]
    assert np.array_equal(fast[:, 0], [0, 1]) and expected.episode.tolist() == [7, 7]
    one_row = first_steps(2, 8)
    one_row.data = one_row.data[len(one_row.data) // 2:]  # env 1 only
    one_row.layout.dim[0].size, one_row.layout.dim[0].stride = 1, len(one_row.data)
    count = len(answers)
    truncated, relabelled = whole[:-8], whole.replace(b'obs[1]', b'obz[1]')  # the second of the wire's size
    for message in (truncated, relabelled, serialize_message(one_row)):  # in order, on a reliable writer
        steps.publish(message)
    probe.spin_until(lambda: any(action_wire(info).rows(raw) is None for raw in answers[count:]), 10,
                     'the answer to one row')
    other = next(raw for raw in answers[count:] if action_wire(info).rows(raw) is None)
    answer = accept_actions(deserialize_message(other, Float64MultiArray), info)[0]
    assert answer.env_index.tolist() == [1] and answer.episode.tolist() == [8]
    learner.interrupt(timeout=5)
    log = learner.output()
    assert log.count('dropped a step message: step message: not a Float64MultiArray') == 1, log
    assert log.count('(counting from now on)') == 1 and '2 layout on /rl/step' in log, log
    assert 'Traceback' not in log
