"""Hostile traffic on every topic each subscribing node takes, over real DDS: no crash, no stall, drops counted.

Each test starts one node (or the whole training loop) once and lets
hypothesis throw bursts of hostile messages (``fuzz_messages``) at it. After a
burst the test sends a valid sentinel and waits, with a deadline, for its
effect (an answer, a step, a recorded message, a command): that proves the
node is alive and did not stall, without sleeping. At the end the node is
stopped with SIGINT and its log must hold no traceback, and its ``dropped:``
summary must count, by topic and kind, exactly what the contract says about
each message sent (the codec, run here in-process on the same messages,
predicts it), with one warning per kind. The training test does all of this
while FrozenLake 4x4 trains, then checks the greedy policy against V*
solved here from Gymnasium's own ``P``.

Bounded in CI (a few examples per test); ``FUZZ_EXAMPLES=200`` runs more.
"""

from __future__ import annotations

import math
import os
import re
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from fuzz_messages import (
    FAR_ENV_INDEX,
    Hostile,
    addressed,
    hostile_actions,
    hostile_env_infos,
    hostile_ground_truth,
    hostile_requests,
    hostile_robot_messages,
    hostile_steps,
    multiarray,
    poisoned_batches,
    request_flood,
)
from geometry_msgs.msg import PointStamped, Twist
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from nav_msgs.msg import Odometry
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import Trigger
from test_planning import gym_arrays

from msg_bridge.bag import Reader
from msg_bridge.codec import (
    ActionBatch,
    BatchRequest,
    StepBatch,
    accept_actions,
    accept_steps,
    decode_action,
    decode_batch_request,
    decode_env_info,
    decode_ground_truth,
    decode_replay_batch,
    decode_step,
    encode_action,
    encode_batch_request,
    encode_env_info,
    encode_step,
)
from msg_bridge.contract import TRANSITION_ROW_LABEL, EnvInfo, EnvRanges, RowFaults, replay_batch_columns_label
from msg_bridge.errors import InvalidMessage
from msg_bridge.topics import (
    ACTION_TOPIC,
    ENV_INFO_TOPIC,
    GROUND_TRUTH_TOPIC,
    REPLAY_BATCH_TOPIC,
    REPLAY_REQUEST_TOPIC,
    STEP_TOPIC,
    latched_qos,
    stream_qos,
)
from rl_agent.policy_file import load_arrays
from rl_agent.replay_node import max_batch_size

EXAMPLES = int(os.environ.get('FUZZ_EXAMPLES', '6'))
BURST = 12
WAIT = 10.0
SPEC = Path(__file__).parent.parent / 'examples' / 'robot_spec.yaml'
GAMMA = 0.99
FROZEN_LAKE = EnvInfo(env='FrozenLake-v1', num_envs=4, observation_size=1, num_actions=4, num_states=16,
                      max_episode_steps=100, seed=0)
REPLAY_EXTRA_KINDS = {'request over the rate', 'request of one client too many', 'another problem',
                      'too many env nodes', 'before env_info'}
"""What a replay node counts beyond the contract: its rate limit, and env descriptions it cannot serve."""
SUMMARY = re.compile(r'(\d+) (.+?) on (/[\w/]+)(?:, |$)')


def fuzz(test: Callable) -> Callable:
    """Hypothesis settings of every burst: bounded, no shrinking (a dead node cannot replay), no database."""
    return settings(max_examples=EXAMPLES, deadline=None, database=None, phases=[Phase.generate],
                    suppress_health_check=list(HealthCheck))(test)


class Traffic:
    """The probe's publishers and subscriptions, and what the contract says about every hostile message sent."""

    def __init__(self, probe, topics: dict[str, type], nodes: list) -> None:
        self.probe = probe
        self.nodes = nodes
        node = probe.node
        self.publishers = {topic: node.create_publisher(kind, topic, deep_latched_qos() if topic == ENV_INFO_TOPIC
                                                        else stream_qos(1000)) for topic, kind in topics.items()}
        self.received: dict[str, list] = {}
        self.subscriptions: dict[str, object] = {}
        self.expected: Counter[tuple[str, str]] = Counter()
        self.sent: Counter[str] = Counter()
        self.log: list[Hostile] = []

    def listen(self, topic: str, kind: type = Float64MultiArray) -> list:
        messages = self.received.setdefault(topic, [])
        qos = latched_qos() if topic == ENV_INFO_TOPIC else stream_qos(1000)
        self.subscriptions[topic] = self.probe.node.create_subscription(kind, topic, messages.append, qos)
        return messages

    def wait_subscribed(self, topics) -> None:
        self.probe.spin_until(lambda: all(self.publishers[t].get_subscription_count() for t in topics), WAIT,
                              f'a subscriber on each of {sorted(topics)}')

    def publish(self, topic: str, msg) -> None:
        self.publishers[topic].publish(msg)
        self.sent[topic] += 1

    def hostile(self, messages: list[Hostile], predict: dict[str, Callable]) -> None:
        """Publish hostile messages; count what ``predict[topic]`` (the contract, in-process) says of each."""
        for item in messages:
            self.log.append(item)
            self.publish(item.topic, item.msg)
            if item.topic in predict:
                self.expected.update({(item.topic, kind): count for kind, count in faults_of(predict[item.topic],
                                                                                             item.msg).items()})

    def wait(self, condition: Callable[[], bool], what: str) -> None:
        recent = self.log[-BURST:]
        try:
            self.probe.spin_until(condition, WAIT, what)
        except TimeoutError as error:
            states = '\n'.join(f'{node.command[0]} (exit {node.process.poll()}):\n{node.output()[-2000:]}'
                               for node in self.nodes)
            raise AssertionError(f'{error}, after the burst {recent}\n{states}') from None


def deep_latched_qos():
    """Transient local as the env description is, but a history of 1000: the sender keeps a whole burst.

    The receiving node keeps only the newest (depth 1), so some of a burst may never reach its callback.
    """
    qos = latched_qos()
    qos.depth = 1000
    return qos


def faults_of(check: Callable, msg) -> Counter[str]:
    """The drop kinds the contract finds in one message: one for a refused message, else per bad row."""
    try:
        result = check(msg)
    except InvalidMessage as error:
        return Counter({error.kind: 1})
    return Counter(result.counts) if isinstance(result, RowFaults) else Counter()


def reported_drops(log: str, prefix: str = 'dropped: ') -> Counter[tuple[str, str]]:
    """The last ``dropped: ...`` summary of a node's log, by (topic, kind)."""
    lines = [line.split(prefix, 1)[1] for line in log.splitlines() if prefix in line]
    assert lines, f"no {prefix!r} summary in the log:\n{log[-3000:]}"
    return Counter({(topic, kind): int(count) for count, kind, topic in SUMMARY.findall(lines[-1])})


def check_stopped_cleanly(node, expected: Counter, extra_kinds: set[str] = frozenset(),
                          lenient_topics: set[str] = frozenset(), prefix: str = 'dropped: ') -> Counter:
    """SIGINT: exit 0, no traceback, and drops reported by kind as the contract predicts, one warning each.

    The env description is latched at depth 1, so a node may never see some of a burst of them: on
    ``ENV_INFO_TOPIC`` each kind is counted at most as often as it was sent.

    :param extra_kinds: kinds the node may count beyond the contract's (stale, duplicate, over the rate).
    :param lenient_topics: topics whose predicted kinds must appear, at any count.
    :param prefix: what starts the node's summary of what it dropped.
    """
    assert node.process.poll() is None, f'{node.command[0]} died:\n{node.output()[-3000:]}'
    node.interrupt(timeout=5.0)
    log = node.output()
    assert node.process.returncode == 0, log[-3000:]
    assert 'Traceback' not in log, log[-5000:]
    reported = reported_drops(log, prefix)
    for key, count in expected.items():
        if key[0] == ENV_INFO_TOPIC:
            assert reported[key] <= count, (key, count, reported)
        elif key[0] in lenient_topics:
            assert reported[key] > 0, (key, reported, log[-3000:])
        else:
            assert reported[key] == count, (key, count, reported, log[-3000:])
    unexplained = {key for key in reported if key not in expected and key[1] not in extra_kinds
                   and key[0] not in lenient_topics}
    assert not unexplained, (unexplained, reported)
    assert log.count('(counting from now on)') == len(reported), log[-5000:]
    return reported


def step_message(info: EnvInfo, episode: np.ndarray, step: int, observation: np.ndarray) -> Float64MultiArray:
    """Valid steps of all of ``info``'s envs: step 0 is a reset, later ones follow action 0 with reward 0."""
    count = info.num_envs
    action = np.full((count, 1), np.nan if step == 0 else 0.0)
    return encode_step(StepBatch(
        np.arange(info.first_env_index, info.env_limit), episode, np.full(count, step), np.zeros(count),
        np.zeros(count, bool), np.zeros(count, bool), action, observation.reshape(count, 1).astype(float),
    ))


def answer_pending(item: Hostile, pending: list[BatchRequest], number: int) -> Hostile:
    """A drawn replay batch made to answer one of the learner's pending requests; other messages as drawn."""
    if item.topic != REPLAY_BATCH_TOPIC or not pending:
        return item
    request = pending[number % len(pending)]
    return addressed(item, request.client, request.request)


def space_poison(info: EnvInfo, number: int) -> Hostile:
    """A replay batch of finite numbers whose action or state lies outside the env's spaces."""
    column, value = [(9, info.num_actions), (9, -1.0), (9, 0.5), (10, info.num_states), (10, -1.0), (10, 2.5),
                     (11, info.num_states)][number % 7]
    row = np.zeros((1, 12))
    row[0, 3], row[0, 5], row[0, column] = 1.0, 7.0, value
    return Hostile(REPLAY_BATCH_TOPIC, multiarray(row, replay_batch_columns_label(1, 1), TRANSITION_ROW_LABEL),
                   f'transition with column {column} = {value}')


def env_checks(info: EnvInfo, envs: EnvRanges) -> dict[str, Callable]:
    """What a learner must find in each message: the contract against the env ranges it accepts."""
    return {
        STEP_TOPIC: lambda msg: accept_steps(msg, info, envs)[1],
        ENV_INFO_TOPIC: decode_env_info,
        GROUND_TRUTH_TOPIC: lambda msg: decode_ground_truth(msg, num_envs=envs.limit),
        REPLAY_BATCH_TOPIC: lambda msg: decode_replay_batch(msg, info),
    }


def far_ranges(info: EnvInfo) -> EnvRanges:
    """The env ranges a learner of ``info`` may end with: its own and the far one hostile descriptions announce."""
    envs = EnvRanges()
    envs.add(info)
    envs.add(EnvInfo(**{**info.__dict__, 'first_env_index': FAR_ENV_INDEX, 'num_envs': 2**24}))
    return envs


def test_env_sim_takes_hostile_actions_and_still_steps(launch, probe):
    env = launch('env_sim', {'env': 'FrozenLake-v1', 'num_envs': 4, 'resend_period': 3600.0})
    traffic = Traffic(probe, {ACTION_TOPIC: Float64MultiArray}, [env])
    steps, infos = traffic.listen(STEP_TOPIC), traffic.listen(ENV_INFO_TOPIC, String)
    traffic.wait_subscribed([ACTION_TOPIC])
    traffic.wait(lambda: steps and infos, 'the first step and the env description')
    info = decode_env_info(infos[-1])
    predict = {ACTION_TOPIC: lambda msg: accept_actions(msg, info)[1]}

    @fuzz
    @given(st.data())
    def burst(data):
        current = decode_step(steps[-1], info)
        ids = np.column_stack([current.episode, current.step])
        traffic.hostile(data.draw(st.lists(hostile_actions(info, ids), max_size=BURST)), predict)
        seen = len(steps)
        traffic.publish(ACTION_TOPIC, encode_action(ActionBatch(current.env_index, current.episode,
                                                                current.step, np.zeros((4, 1)))))
        traffic.wait(lambda: any(not np.array_equal(decode_step(msg).rows[:, 1:3], ids) for msg in steps[seen:]),
                     'the step that answers the sentinel actions')

    burst()
    check_stopped_cleanly(env, traffic.expected, extra_kinds={'stale', 'duplicate'})


def test_learner_takes_hostile_steps_env_infos_ground_truth_and_replay_batches(launch, probe):
    learner = launch('learner', {'log_every': 10**6, 'replay': True, 'replay_updates': 2})
    topics = {STEP_TOPIC: Float64MultiArray, ENV_INFO_TOPIC: String, GROUND_TRUTH_TOPIC: Float64MultiArray,
              REPLAY_BATCH_TOPIC: Float64MultiArray}
    traffic = Traffic(probe, topics, [learner])
    actions, requests = traffic.listen(ACTION_TOPIC), traffic.listen(REPLAY_REQUEST_TOPIC)
    traffic.wait_subscribed(topics)
    traffic.wait(lambda: traffic.subscriptions[REPLAY_REQUEST_TOPIC].get_publisher_count(), 'the replay client')
    info = FROZEN_LAKE
    traffic.publish(ENV_INFO_TOPIC, encode_env_info(info))
    learner.wait_for(r'train: q_learning on FrozenLake-v1 x4', timeout=WAIT)
    predict = env_checks(info, far_ranges(info))
    rng = np.random.default_rng(0)
    episode = 1000 + np.arange(info.num_envs)
    step = [0]

    def sentinel() -> None:
        traffic.publish(STEP_TOPIC, step_message(info, episode, step[0], rng.integers(0, 16, info.num_envs)))
        wanted = step[0]
        traffic.wait(lambda: any(decode_action(msg).step[0] == wanted and decode_action(msg).episode[0] == 1000
                                 for msg in actions), f'the answer to step {wanted}')
        step[0] += 1

    sentinel()

    @fuzz
    @given(st.data())
    def burst(data):
        pending = [decode_batch_request(msg) for msg in requests[-4:]]
        hostile = st.one_of(hostile_steps(info), hostile_env_infos(info), hostile_ground_truth(),
                            poisoned_batches(info))
        messages = data.draw(st.lists(hostile, max_size=BURST))
        sent = [answer_pending(item, pending, number) for number, item in enumerate(messages)]
        if pending:  # and always one poison only the env description can catch, for a request in flight
            sent.append(addressed(space_poison(info, step[0]), pending[-1].client, pending[-1].request))
        traffic.hostile(sent, predict)
        sentinel()

    burst()
    check_stopped_cleanly(learner, traffic.expected, lenient_topics={REPLAY_BATCH_TOPIC})


def test_replay_buffer_takes_hostile_steps_and_requests_and_serves_only_clean_transitions(launch, probe):
    replay = launch('replay_buffer', {'capacity': 1000})
    topics = {STEP_TOPIC: Float64MultiArray, REPLAY_REQUEST_TOPIC: Float64MultiArray, ENV_INFO_TOPIC: String}
    traffic = Traffic(probe, topics, [replay])
    batches = traffic.listen(REPLAY_BATCH_TOPIC)
    traffic.wait_subscribed([STEP_TOPIC, REPLAY_REQUEST_TOPIC])
    info = FROZEN_LAKE
    traffic.publish(ENV_INFO_TOPIC, encode_env_info(info))
    predict = {STEP_TOPIC: lambda msg: accept_steps(msg, info)[1],
               REPLAY_REQUEST_TOPIC: lambda msg: decode_batch_request(msg, max_batch_size=max_batch_size(info))}
    replay.wait_for(r'storing transitions .* of .FrozenLake-v1', timeout=WAIT)  # steps count from env_info on
    predict[ENV_INFO_TOPIC] = decode_env_info
    rng = np.random.default_rng(1)
    episode = 2000 + np.arange(info.num_envs)
    traffic.publish(STEP_TOPIC, step_message(info, episode, 0, rng.integers(0, 16, info.num_envs)))
    rounds = [0]

    @fuzz
    @given(st.data())
    def burst(data):
        hostile = st.one_of(hostile_steps(info), hostile_requests(), hostile_env_infos(info))
        messages = data.draw(st.lists(hostile, max_size=BURST))
        if data.draw(st.booleans()):
            messages += request_flood(client=3, count=30, batch_size=4096)
        traffic.hostile(messages, predict)
        rounds[0] += 1
        traffic.publish(STEP_TOPIC, step_message(info, episode, rounds[0], rng.integers(0, 16, info.num_envs)))
        client = 10**6 + rounds[0]  # a fresh client, whatever the flood did to client 3's share
        traffic.publish(REPLAY_REQUEST_TOPIC, encode_batch_request(BatchRequest(client, 1, 16)))
        traffic.wait(lambda: any(decode_batch_request_of(msg) == client for msg in batches),
                     f'the batch answering client {client}')
        answer = next(msg for msg in batches if decode_batch_request_of(msg) == client)
        decode_replay_batch(answer, info)  # strict: no stored transition breaks the env's spaces

    burst()
    check_stopped_cleanly(replay, traffic.expected, extra_kinds=REPLAY_EXTRA_KINDS,
                          )


def decode_batch_request_of(msg: Float64MultiArray) -> int | None:
    """The client a replay batch answers (its first row's first column), None for an empty one."""
    return int(msg.data[0]) if len(msg.data) else None


def test_recorder_records_every_hostile_message_and_closes_a_readable_bag(launch, probe, tmp_path):
    bag = tmp_path / 'bag'
    recorder = launch('recorder', {'output': str(bag), 'flush_period': 0.1})
    topics = {STEP_TOPIC: Float64MultiArray, ACTION_TOPIC: Float64MultiArray, ENV_INFO_TOPIC: String,
              GROUND_TRUTH_TOPIC: Float64MultiArray, REPLAY_REQUEST_TOPIC: Float64MultiArray,
              REPLAY_BATCH_TOPIC: Float64MultiArray}
    traffic = Traffic(probe, topics, [recorder])
    traffic.wait_subscribed(topics)
    for topic in topics:
        recorder.wait_for(f'subscribed to {topic} ', timeout=WAIT)
    info = FROZEN_LAKE
    traffic.publish(ENV_INFO_TOPIC, encode_env_info(info))
    predict = {STEP_TOPIC: lambda msg: accept_steps(msg, info)[1], ENV_INFO_TOPIC: decode_env_info}
    rng = np.random.default_rng(2)
    episode = 3000 + np.arange(info.num_envs)
    rounds = [0]

    counter = probe.node.create_client(Trigger, '/recorder/resume')  # resume while recording: a count
    probe.spin_until(counter.service_is_ready, WAIT, 'the recorder\'s ~/resume')

    def recorded() -> int:
        future = counter.call_async(Trigger.Request())
        probe.spin_until(future.done, WAIT, 'an answer of ~/resume')
        return int(re.search(r'recording from (\d+) messages', future.result().message).group(1))

    @fuzz
    @given(st.data())
    def burst(data):
        hostile = st.one_of(hostile_steps(info), hostile_actions(info), hostile_env_infos(info),
                            hostile_ground_truth(), hostile_requests(), poisoned_batches(info, 1, 1))
        traffic.hostile(data.draw(st.lists(hostile, max_size=BURST)), predict)
        traffic.publish(STEP_TOPIC, step_message(info, episode, rounds[0], rng.integers(0, 16, info.num_envs)))
        rounds[0] += 1
        total = sum(traffic.sent.values())
        traffic.wait(lambda: recorded() >= total, f'{total} recorded messages')

    burst()
    check_stopped_cleanly(recorder, traffic.expected, prefix='not counted for gaps: ')
    with Reader(bag) as reader:
        counts = Counter(message.topic for message in reader.messages())
    assert counts == traffic.sent


def test_spec_bridge_takes_hostile_robot_messages_and_actions(launch, probe):
    bridge = launch('spec_bridge', {'spec': str(SPEC)})
    traffic = Traffic(probe, {ACTION_TOPIC: Float64MultiArray, '/odom': Odometry, '/goal': PointStamped}, [bridge])
    steps, infos, commands = (traffic.listen(STEP_TOPIC), traffic.listen(ENV_INFO_TOPIC, String),
                              traffic.listen('/cmd_vel', Twist))
    bridge.wait_for('connected', timeout=WAIT)
    traffic.wait_subscribed([ACTION_TOPIC, '/odom', '/goal'])
    rounds = [0]

    def observe() -> None:
        """A valid goal and pose, sent until a step carries the distance between them."""
        rounds[0] += 1
        goal = PointStamped()
        goal.point.x, goal.point.y = 1.0 + rounds[0], 0.0
        pose = Odometry()
        pose.pose.pose.orientation.w = 1.0
        traffic.publish('/goal', goal)

        def arrived() -> bool:
            traffic.publish('/odom', pose)  # the goal may be taken after this pose: the next pose sees it
            return any(math.isclose(row[0], goal.point.x) for batch in map(good_steps, steps) if batch is not None
                       for row in batch.observation)
        traffic.wait(arrived, f'a step at distance {goal.point.x}')

    observe()
    traffic.wait(lambda: infos, 'the env description of the bridge')
    info = decode_env_info(infos[-1])
    predict = {ACTION_TOPIC: lambda msg: accept_actions(msg, info)[1]}

    @fuzz
    @given(st.data())
    def burst(data):
        newest = next(batch for batch in map(good_steps, reversed(steps)) if batch is not None)
        current = np.array([[newest.episode[0], newest.step[0]]])
        hostile = st.one_of(hostile_actions(info, current), hostile_robot_messages())
        traffic.hostile(data.draw(st.lists(hostile, max_size=BURST)), predict)
        observe()
        newest = next(batch for batch in map(good_steps, reversed(steps)) if batch is not None)
        action = rounds[0] % 3
        seen = len(commands)
        traffic.publish(ACTION_TOPIC, encode_action(ActionBatch(newest.env_index, newest.episode, newest.step,
                                                                np.array([[float(action)]]))))
        turn = [-2.0, 0.0, 2.0][action]
        traffic.wait(lambda: any(command.angular.z == turn for command in commands[seen:]),
                     f'the command of action {action}')

    burst()
    for msg in steps:
        decode_step(msg, info)  # strict: whatever the robot sent, the bridge never offers a broken step
    check_stopped_cleanly(bridge, traffic.expected, extra_kinds={'stale'}, lenient_topics={'/odom', '/goal'})


def good_steps(msg: Float64MultiArray) -> StepBatch | None:
    """The rows of a step message that keep the contract; None when there are none."""
    try:
        batch = accept_steps(msg)[0]
    except InvalidMessage:
        return None
    return batch if len(batch) else None


def frozen_lake_values(q_values: np.ndarray) -> tuple[float, float]:
    """(greedy policy's start value, V*(start)), solved from Gymnasium's own P, independent of our planners."""
    transition, reward = gym_arrays('FrozenLake-v1')
    optimal = np.zeros(len(reward))
    for _ in range(100_000):
        updated = (reward + GAMMA * transition @ optimal).max(axis=1)
        if np.abs(updated - optimal).max() < 1e-13:
            break
        optimal = updated
    states = np.arange(len(reward))
    policy = q_values.argmax(axis=1)
    learned = np.linalg.solve(np.eye(len(reward)) - GAMMA * transition[states, policy], reward[states, policy])
    return float(learned[0]), float(optimal[0])


@pytest.mark.slow
def test_training_under_hostile_traffic_on_every_topic_still_reaches_95_percent(launch, probe, tmp_path):
    env = launch('env_sim', {'env': 'FrozenLake-v1', 'num_envs': 64, 'resend_period': 0.2})
    replay = launch('replay_buffer', {})
    learner = launch('learner', {
        'policy_path': str(tmp_path / 'policy'), 'max_steps': 200_000, 'epsilon_decay_steps': 50_000,
        'gamma': GAMMA, 'alpha': 0.05, 'replay': True, 'replay_updates': 1, 'log_every': 100,
    })
    topics = {STEP_TOPIC: Float64MultiArray, ACTION_TOPIC: Float64MultiArray, ENV_INFO_TOPIC: String,
              GROUND_TRUTH_TOPIC: Float64MultiArray, REPLAY_REQUEST_TOPIC: Float64MultiArray,
              REPLAY_BATCH_TOPIC: Float64MultiArray}
    traffic = Traffic(probe, topics, [env, replay, learner])
    steps, infos, requests = (traffic.listen(STEP_TOPIC), traffic.listen(ENV_INFO_TOPIC, String),
                              traffic.listen(REPLAY_REQUEST_TOPIC))
    learner.wait_for(r'episodes=\d+ steps=\d+', timeout=60)
    traffic.wait_subscribed(topics)
    info = decode_env_info(infos[0])
    learner_checks = env_checks(info, far_ranges(info))
    predict = {
        **learner_checks, ACTION_TOPIC: lambda msg: accept_actions(msg, info)[1],
        REPLAY_REQUEST_TOPIC: lambda msg: decode_batch_request(msg, max_batch_size=max_batch_size(info)),
    }

    def real_steps() -> list:
        """The env's own step messages (all 64 envs, valid), not the hostile ones the probe hears itself."""
        return [msg for msg in steps[-50:] if len(msg.data) == 64 * 8 and not faults_of(
            lambda m: accept_steps(m, info)[1], msg)]

    @fuzz
    @given(st.data())
    def burst(data):
        current = decode_step(real_steps()[-1], info)
        ids = np.column_stack([current.episode, current.step])
        pending = [decode_batch_request(msg) for msg in requests[-2:]]
        hostile = st.one_of(hostile_steps(info), hostile_actions(info, ids), hostile_env_infos(info),
                            hostile_ground_truth(), hostile_requests(), poisoned_batches(info))
        messages = data.draw(st.lists(hostile, max_size=BURST))
        traffic.hostile([answer_pending(item, pending, number) for number, item in enumerate(messages)], predict)
        before = current.step.sum() + current.episode.sum()
        traffic.wait(lambda: any(decode_step(msg).step.sum() + decode_step(msg).episode.sum() != before
                                 for msg in real_steps()[-3:]), 'the env and the learner to take a step on')
        steps[:-50] = []

    burst()
    learner.wait_for(r'training done after (\d+) steps', timeout=240)
    check_stopped_cleanly(learner, Counter({key: count for key, count in traffic.expected.items()
                                            if key[0] in learner_checks}),
                          lenient_topics={REPLAY_BATCH_TOPIC})
    check_stopped_cleanly(env, Counter({key: count for key, count in traffic.expected.items()
                                        if key[0] == ACTION_TOPIC}), extra_kinds={'stale', 'duplicate'})
    check_stopped_cleanly(replay, Counter({key: count for key, count in traffic.expected.items()
                                           if key[0] in (STEP_TOPIC, REPLAY_REQUEST_TOPIC)}),
                          extra_kinds=REPLAY_EXTRA_KINDS, lenient_topics={STEP_TOPIC})
    arrays, _ = load_arrays(tmp_path / 'policy')
    learned, optimal = frozen_lake_values(arrays['q_values'])
    assert learned >= 0.95 * optimal, (learned, optimal)
