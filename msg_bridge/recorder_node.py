"""The recorder node: chosen topics into a rosbag2 bag, through ``msg_bridge.bag.Writer``.

It looks for matching topics every ``discovery_period`` (by name, by regex,
or by default everything under ``/rl``) and subscribes raw, so messages go
into the bag as the CDR bytes they came in, stamped with the node's clock
(``use_sim_time`` gives the player's ``/clock``). The subscription's QoS is
matched to the publishers, as rosbag2 does: reliable only if every publisher
is, transient local only if every publisher is (so ``/rl/env_info`` is
received when the recorder starts after env_sim). The publishers' profiles go
into the bag's metadata. ``~/pause``, ``~/resume`` and ``~/split``
(std_srvs/Trigger) control it; chunks are flushed every ``flush_period``, so
a crash loses at most that much, and ``close()`` (SIGINT, SIGTERM) finishes
the bag. Lost step messages are counted from gaps in the step ids.
"""

from __future__ import annotations

import importlib
from functools import partial

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_srvs.srv import Trigger

from msg_bridge.bag import STEP_TOPIC, Writer, step_rows
from msg_bridge.bag_record import RecorderConfig, StepGaps, TopicFilter
from msg_bridge.errors import BagError, ConfigError
from msg_bridge.node_main import run_node
from msg_bridge.params import declare_config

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


def message_class(type_name: str):
    """The Python class of ``pkg/msg/Type``, or None when that interface package is not installed."""
    package, _, name = type_name.partition('/msg/')
    try:
        return getattr(importlib.import_module(f'{package}.msg'), name)
    except (ImportError, AttributeError):
        return None


class RecorderNode(Node):
    def __init__(self) -> None:
        super().__init__('recorder')
        self.config = declare_config(self, RecorderConfig)
        config = self.config
        self.wanted = TopicFilter(config.topics, config.regex)
        self.writer = Writer(config.bag_path(), compression=config.compression, chunk_size=config.chunk_size,
                             max_file_size=config.max_bag_size, max_duration=config.max_bag_duration)
        try:
            self.writer.open()
        except BagError as error:
            raise ConfigError(f'parameter output: {error}') from None
        self.paused = config.start_paused
        self.recorded = 0
        self.gaps = StepGaps()
        self.subscriptions_by_topic: dict[str, object] = {}
        self.create_service(Trigger, '~/pause', self.on_pause)
        self.create_service(Trigger, '~/resume', self.on_resume)
        self.create_service(Trigger, '~/split', self.on_split)
        self.create_timer(config.discovery_period, self.discover)
        self.create_timer(config.flush_period, self.writer.flush)
        state = 'paused' if self.paused else 'recording'
        self.get_logger().info(f'{state} to {self.writer.path} (topics {config.topics!r}, regex {config.regex!r})')

    def discover(self) -> None:
        for topic, types in self.get_topic_names_and_types():
            if topic in self.subscriptions_by_topic or not self.wanted(topic):
                continue
            publishers = self.get_publishers_info_by_topic(topic)
            if publishers:
                self.subscribe(topic, types[0], [info.qos_profile for info in publishers])

    def subscribe(self, topic: str, type_name: str, offered: list[QoSProfile]) -> None:
        cls = message_class(type_name)
        if cls is None:
            self.subscriptions_by_topic[topic] = None
            self.get_logger().warning(f'not recording {topic}: type {type_name} is not installed')
            return
        reliable = all(p.reliability == ReliabilityPolicy.RELIABLE for p in offered)
        latched = all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered)
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=self.config.qos_depth,
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
            durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
        )
        self.writer.add_topic(topic, type_name, [qos_dict(p) for p in offered])
        self.subscriptions_by_topic[topic] = self.create_subscription(
            cls, topic, partial(self.on_message, topic), qos, raw=True
        )
        self.get_logger().info(f'subscribed to {topic} ({type_name}, {qos.reliability.name.lower()}, '
                               f'{qos.durability.name.lower()})')

    def on_message(self, topic: str, data: bytes) -> None:
        if self.paused:
            return
        if topic == STEP_TOPIC:
            try:
                self.gaps.add(step_rows(data))
            except BagError as error:
                self.get_logger().warning(f'{topic}: {error}', throttle_duration_sec=5.0)
        self.writer.write(topic, data, self.get_clock().now().nanoseconds)
        self.recorded += 1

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
        self.writer.split()
        return self._answer(response, f'split: now writing {self.writer.metadata.files[-1].path}')

    def close(self) -> None:
        self.writer.close()
        topics = len(self.writer.topics)
        self.get_logger().info(
            f'closed {self.writer.path}: {self.recorded} messages on {topics} topics, '
            f'{self.gaps.dropped} dropped step rows'
        )


def main(args: list[str] | None = None) -> int:
    return run_node(RecorderNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
