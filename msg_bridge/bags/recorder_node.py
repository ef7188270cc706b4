"""The recorder node: chosen topics into a rosbag2 bag, through ``msg_bridge.bags.Writer``.

It looks for matching topics every ``discovery_period`` (by name, by regex,
or by default everything under ``rl/`` in its namespace) and subscribes raw, so messages go
into the bag as the CDR bytes they came in, stamped with the node's clock
(with ``use_sim_time``, the sim time of ``/clock`` from env_sim or the player
when the message is taken, so log times, metadata and ``max_bag_duration``
follow the sim). Its discovery and flush timers run on the steady clock, so a
paused or not yet started sim clock neither hides topics nor holds back
flushes (a crash loses at most ``flush_period`` real seconds). The subscription's QoS is
matched to the publishers, as rosbag2 does: reliable only if every publisher
is, transient local only if every publisher is (so ``rl/env_info`` is
received when the recorder starts after env_sim). The publishers' profiles go
into the bag's metadata. ``~/pause``, ``~/resume`` and ``~/split``
(std_srvs/Trigger) control it; chunks are flushed every ``flush_period``, so
a crash loses at most that much, and ``close()`` (SIGINT, SIGTERM) writes the
messages its readers already received, then finishes the bag. Lost step messages are counted from gaps in the step ids.
Each learner's description heard on ``rl/learner_info`` (latched: algorithm, config, seed, code version) is
recorded like any topic and also copied into metadata.yaml's ``custom_data`` (``provenance.CUSTOM_DATA_KEY``:
a JSON list of the distinct descriptions, in the order heard, at most ``provenance.MAX_LEARNERS``: more are counted
as drops), so ``bag info`` shows what collected the data.

Names are resolved as every ROS node resolves them: ``topics`` entries that are
relative (``rl/step``) are taken in the recorder's namespace (and remapped with
``-r``), and the default ``regex`` (``^/rl/``) becomes ``^/robot1/rl/`` under
``-r __ns:=/robot1``, so a recorder in a robot's namespace records that robot
only. The bag holds the full names: ``/rl/step`` at the root, as the shipped
bags and every reader expect, ``/robot1/rl/step`` in ``/robot1``. An explicit
``regex`` matches full names as written (as ``ros2 bag record -e`` does).

The recorder records what was on the wire, bad messages included; only its
gap count trusts the contract: step rows are checked (against the recorded
``rl/env_info`` once heard) and the bad ones counted by kind, not followed.
The output is checked writable at start-up (one line, exit 2). When the disk
refuses a write (full, failing, read-only, over a size limit), the writer
closes the bag with every message that reached the disk and its
metadata.yaml; the recorder logs one error line and exits with status 1,
so a launch file or supervisor sees that recording stopped.
"""

from __future__ import annotations

import json
import re
from functools import partial

from rclpy.clock import Clock, ClockType
from rclpy.exceptions import InvalidTopicNameException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rclpy.validate_topic_name import validate_topic_name
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import Trigger

from msg_bridge.bags import Writer
from msg_bridge.bags.recording import RecorderConfig, TopicFilter
from msg_bridge.codec import accept_steps, decode_env_info
from msg_bridge.contract import EnvInfo, EnvRanges
from msg_bridge.drops import DropCounter
from msg_bridge.errors import BagError, ConfigError, InvalidMessage
from msg_bridge.message_types import message_class
from msg_bridge.node_main import run_node
from msg_bridge.outputs import check_writable
from msg_bridge.params import declare_config
from msg_bridge.provenance import CUSTOM_DATA_KEY, MAX_LEARNERS, parse_learner_info
from msg_bridge.step_gaps import StepGaps
from msg_bridge.topics import ENV_INFO_TOPIC, LEARNER_INFO_TOPIC, STEP_TOPIC

__all__ = ['RecorderNode', 'main', 'qos_dict']


def _duration(value) -> dict:
    nanoseconds = value.nanoseconds
    return {'sec': nanoseconds // 1_000_000_000, 'nsec': nanoseconds % 1_000_000_000}


def qos_dict(profile: QoSProfile) -> dict:
    """A publisher's QoS as bag metadata (version 9) records it."""
    return {
        'history': profile.history.name.lower(), 'depth': profile.depth,
        'reliability': profile.reliability.name.lower(), 'durability': profile.durability.name.lower(),
        'deadline': _duration(profile.deadline), 'lifespan': _duration(profile.lifespan),
        'liveliness': profile.liveliness.name.lower(),
        'liveliness_lease_duration': _duration(profile.liveliness_lease_duration),
        'avoid_ros_namespace_conventions': profile.avoid_ros_namespace_conventions,
    }


class RecorderNode(Node):
    def __init__(self) -> None:
        super().__init__('recorder')
        self.config = declare_config(self, RecorderConfig)
        config = self.config
        self.step_topic = self.resolve_topic_name(STEP_TOPIC)
        self.env_info_topic = self.resolve_topic_name(ENV_INFO_TOPIC)
        self.learner_info_topic = self.resolve_topic_name(LEARNER_INFO_TOPIC)
        self.learners: list[dict] = []
        names = ','.join(self.resolve_name(name.strip()) for name in config.topics.split(',') if name.strip())
        regex = self.namespace_regex(config.regex)
        self.wanted = TopicFilter(names, regex, config.exclude_regex)
        check_writable(config.bag_path(), 'parameter output', directory=True)
        self.writer = Writer(config.bag_path(), storage=config.storage, compression=config.compression,
                             chunk_size=config.chunk_size, max_file_size=config.max_bag_size,
                             max_duration=config.max_bag_duration)
        try:
            self.writer.open()
        except BagError as error:
            raise ConfigError(f'parameter output: {error}') from None
        self.paused = config.start_paused
        self.recorded = 0
        self.heard: set[str] = set()  # the topics a message came on: the first is logged, as "subscribed" is
        self.gaps = StepGaps()
        self.drops = DropCounter(self.get_logger().warning, self.resolve_topic_name)
        self.info: EnvInfo | None = None
        self.envs = EnvRanges()
        self.finished = False
        self.exit_status = 0
        self.subscriptions_by_topic: dict[str, object] = {}
        self.create_service(Trigger, '~/pause', self.on_pause)
        self.create_service(Trigger, '~/resume', self.on_resume)
        self.create_service(Trigger, '~/split', self.on_split)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(config.discovery_period, self.discover, clock=steady)
        self.create_timer(config.flush_period, self.flush, clock=steady)
        state = 'paused' if self.paused else 'recording'
        self.get_logger().info(f'{state} to {self.writer.path} (topics {names!r}, regex {regex!r})')

    def resolve_name(self, name: str) -> str:
        try:
            validate_topic_name(name)  # resolve_topic_name raises a bare RCLError instead
        except InvalidTopicNameException:
            raise ConfigError(f'parameter topics: {name[:200]!r} is not a valid topic name') from None
        return self.resolve_topic_name(name)

    def namespace_regex(self, regex: str) -> str:
        """The default regex, everything under ``rl/``, in this node's namespace; any other as given."""
        if regex != RecorderConfig.regex:
            return regex
        return f'^{re.escape(self.resolve_topic_name("rl", only_expand=True))}/'

    def discover(self) -> None:
        if self.writer.state != 'open':
            return
        for topic, types in self.get_topic_names_and_types():
            if topic in self.subscriptions_by_topic or not self.wanted(topic):
                continue
            publishers = self.get_publishers_info_by_topic(topic)
            if publishers:
                self.subscribe(topic, types[0], [info.qos_profile for info in publishers])

    def subscribe(self, topic: str, type_name: str, offered: list[QoSProfile]) -> None:
        try:
            cls = message_class(type_name)  # a type name from the graph is input: only interface packages load
        except InvalidMessage as error:
            self.subscriptions_by_topic[topic] = None
            self.get_logger().warning(f'not recording {topic}: {error}')
            return
        reliable = all(p.reliability == ReliabilityPolicy.RELIABLE for p in offered)
        latched = all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered)
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=self.config.qos_depth,
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
            durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
        )
        try:
            self.writer.add_topic(topic, type_name, [qos_dict(p) for p in offered])
        except BagError as error:
            self.subscriptions_by_topic[topic] = None
            if self.writer.state == 'failed':
                self.stop(error)
            else:  # a .msg definition not installed, or a topic seen before with another type
                self.get_logger().warning(f'not recording {topic}: {error}')
            return
        self.subscriptions_by_topic[topic] = self.create_subscription(
            cls, topic, partial(self.on_message, topic), qos, raw=True
        )
        self.get_logger().info(f'subscribed to {topic} ({type_name}, {qos.reliability.name.lower()}, '
                               f'{qos.durability.name.lower()})')

    def on_message(self, topic: str, data: bytes) -> None:
        if self.paused or self.writer.state != 'open':
            return
        if topic == self.step_topic:
            self.count_gaps(data)
        elif topic == self.env_info_topic:
            self.take_env_info(data)
        elif topic == self.learner_info_topic:
            self.take_learner_info(data)
        try:
            self.writer.write(topic, data, self.get_clock().now().nanoseconds)
        except BagError as error:
            self.stop(error)
            return
        self.recorded += 1
        if topic not in self.heard:  # "subscribed" says the reader exists; this, that a publisher reaches it
            self.heard.add(topic)
            self.get_logger().info(f'first message on {topic}')

    def count_gaps(self, data: bytes) -> None:
        """Follow the step ids of the rows the contract accepts; count the others by kind (still recorded)."""
        text = 'recorded, but not counted for gaps'
        try:
            msg = deserialize_message(data, Float64MultiArray)
            batch, faults = accept_steps(msg, self.info, self.envs if self.envs.ranges else None)
        except InvalidMessage as error:
            self.drops.drop(STEP_TOPIC, error.kind, f'{text}: {error}')
            return
        except RuntimeError as error:  # bytes that are not CDR of the type: rclpy's RMWError
            self.drops.drop(STEP_TOPIC, 'not CDR', f'{text}: step message of {len(data)} bytes ({error})')
            return
        self.drops.faults(STEP_TOPIC, faults, text)
        self.gaps.add(batch.rows)

    def take_env_info(self, data: bytes) -> None:
        """Learn the env ranges the step rows must fall in, from the env_info being recorded."""
        text = 'recorded, but not used'
        try:
            info = decode_env_info(deserialize_message(data, String))
            if self.info is not None and not self.info.same_problem(info):
                self.drops.drop(ENV_INFO_TOPIC, 'env_info of another env',
                                f'{text}: env_info of {info.env!r} while recording {self.info.env!r}')
                return
            added = self.envs.add(info)  # refuses past a cap on env nodes
        except InvalidMessage as error:
            self.drops.drop(ENV_INFO_TOPIC, error.kind, f'{text}: {error}')
            return
        except RuntimeError as error:
            self.drops.drop(ENV_INFO_TOPIC, 'not CDR', f'{text}: env_info message ({error})')
            return
        self.info = self.info or info
        if added:
            self.get_logger().info(f'counting gaps of step rows in envs {self.envs} of {info.env!r}')

    def take_learner_info(self, data: bytes) -> None:
        """Keep a learner's description in the bag's custom_data (recorded as a message all the same)."""
        try:
            learner = parse_learner_info(deserialize_message(data, String).data, 'learner_info message')
        except InvalidMessage as error:
            self.drops.drop(LEARNER_INFO_TOPIC, error.kind, f'recorded, but not in custom_data: {error}')
            return
        except RuntimeError as error:
            self.drops.drop(LEARNER_INFO_TOPIC, 'not CDR', f'recorded, but not in custom_data ({error})')
            return
        if learner in self.learners:
            return
        if len(self.learners) == MAX_LEARNERS:
            self.drops.drop(LEARNER_INFO_TOPIC, 'too many learner_infos', 'recorded, but not in custom_data: '
                            f'learner_info message: {MAX_LEARNERS} distinct descriptions kept already')
        else:
            self.learners.append(learner)
            self.writer.set_custom_data(CUSTOM_DATA_KEY, json.dumps(self.learners))
            self.get_logger().info(f'learner {learner["algorithm"]} ({learner["code_version"]}) in custom_data')

    def flush(self) -> None:
        if self.writer.state != 'open':
            return
        try:
            self.writer.flush()
        except BagError as error:
            self.stop(error)

    def stop(self, error: BagError) -> None:
        """The disk refused a write: the writer has closed the bag with what reached it; end the run."""
        self.get_logger().error(f'stopped recording: {error}')
        self.finished = True
        self.exit_status = 1

    def _answer(self, response: Trigger.Response, message: str) -> Trigger.Response:
        response.success = True
        response.message = message
        self.get_logger().info(message)
        return response

    def on_pause(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self.paused = True
        return self._answer(response, f'paused after {self.recorded} messages')

    def on_resume(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self.paused = False
        return self._answer(response, f'recording from {self.recorded} messages')

    def on_split(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        if self.writer.state != 'open':
            response.message = f'not recording: the writer is {self.writer.state}'
            return response
        try:
            self.writer.split()
        except BagError as error:
            self.stop(error)
            response.message = str(error)
            return response
        return self._answer(response, f'split: now writing {self.writer.metadata.files[-1].path}')

    def drain(self) -> None:
        """Write what the readers received but the executor had not handed over yet, in arrival order.

        Those messages were acknowledged to their publishers (a player or env_sim that waits for
        acknowledgements then exits), so a recorder stopped before taking them lost them silently
        (no gap: they were the last). At most ``qos_depth`` a topic, as much as a reader holds.
        """
        held = []
        for topic, subscription in self.subscriptions_by_topic.items():
            for _ in range(self.config.qos_depth if subscription is not None else 0):
                # rclpy's executors take this way; Jazzy has no public take outside an executor
                with subscription.handle:
                    taken = subscription.handle.take_message(subscription.msg_type, subscription.raw)
                if taken is None:
                    break
                held.append((taken[1]['received_timestamp'], topic, taken[0]))
        for _, topic, data in sorted(held, key=lambda item: item[0]):
            self.on_message(topic, data)

    def close(self) -> None:
        self.drain()
        try:
            self.writer.close()
        except BagError as error:
            self.stop(error)
        meta = self.writer.metadata
        self.get_logger().info(
            f'closed {self.writer.path}: {meta.message_count} messages on {len(meta.topics)} topics, '
            f'{"at least " * bool(self.gaps.uncertain)}{self.gaps.missing} dropped step rows; '
            f'not counted for gaps: {self.drops.summary()}'
        )


def main(args: list[str] | None = None) -> int:
    """Run the recorder; 2 for a bad parameter or output, 1 when the disk stopped the recording."""
    return run_node(RecorderNode, args, [RecorderConfig])


if __name__ == '__main__':
    raise SystemExit(main())
