"""The learner node on its own, fed by a probe node: one answer per step, the same answer to a repeat."""

from __future__ import annotations

import numpy as np
from std_msgs.msg import Float64MultiArray, String

from msg_bridge.codec import EnvInfo, StepBatch, decode_action, encode_env_info, encode_step
from msg_bridge.topics import ACTION_TOPIC, ENV_INFO_TOPIC, STEP_TOPIC, latched_qos, stream_qos


def first_steps(count: int, episode: int) -> Float64MultiArray:
    return encode_step(StepBatch(
        np.arange(count), np.full(count, episode), np.zeros(count, np.int64), np.zeros(count),
        np.zeros(count, bool), np.zeros(count, bool), np.full((count, 1), np.nan), np.zeros((count, 1)),
    ))


def test_learner_answers_a_repeated_step_with_the_answer_it_already_gave(launch, probe):
    launch('learner', {'epsilon_start': 1.0, 'epsilon_end': 1.0})  # every action a random draw
    info = probe.node.create_publisher(String, ENV_INFO_TOPIC, latched_qos())
    steps = probe.node.create_publisher(Float64MultiArray, STEP_TOPIC, stream_qos())
    answers = []
    probe.node.create_subscription(Float64MultiArray, ACTION_TOPIC, lambda m: answers.append(decode_action(m)),
                                   stream_qos())
    info.publish(encode_env_info(EnvInfo(env='hallway', num_envs=64, observation_size=1, num_actions=2,
                                         num_states=11)))
    probe.spin_until(lambda: steps.get_subscription_count() > 0, 20, 'the learner to subscribe')
    for expected, (episode, what) in enumerate([(7, 'a new step'), (7, 'the same step again'),
                                                (8, 'a new episode in the same state')], start=1):
        steps.publish(first_steps(64, episode))
        probe.spin_until(lambda count=expected: len(answers) >= count, 10, f"the answer to {what}")
    first, repeat, fresh = (answer.action[:, 0] for answer in answers)
    np.testing.assert_array_equal(repeat, first)  # no new random draw for a repeat
    assert not np.array_equal(fresh, first)  # 64 fair coin flips: equal by chance with p = 2**-64
    assert answers[2].episode.tolist() == [8] * 64
