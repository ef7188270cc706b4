"""The spec_policy node: drive a robot on its own topics with a policy fitted from a dataset spec.

The learner node speaks the step and action topics; a robot does not. This
node closes the loop on the robot's topics with the same spec the policy was
fitted from (``fitted_q train --spec``): it subscribes to every topic the
spec's observation reads (types found in the graph), and answers each
message of the trigger topic (the first observation topic by default) with
one command message on the spec's action topic: the spec's observation of
the latest messages, the greedy action of the saved fitted-Q policy
(``rl_agent.fitted_q.load_policy``), that bin's value in the action field
and the spec's ``fixed`` values in the others. Without a ``policy_path`` it
is the behaviour policy that records the bag: a uniformly random bin per
command. ``epsilon`` mixes random bins into a fitted policy.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import numpy as np
from rclpy.node import Node

from msg_bridge.config import option, validate
from msg_bridge.dataset_spec import fill_command, live_observation, load_spec
from msg_bridge.errors import ConfigError, PolicyFileError
from msg_bridge.node_main import run_node
from msg_bridge.params import declare_config
from msg_bridge.recorder_node import message_class
from msg_bridge.topics import stream_qos
from rl_agent.fitted_q import load_policy

__all__ = ['SpecPolicyConfig', 'SpecPolicyNode', 'main']


@dataclass
class SpecPolicyConfig:
    spec: str = option('', 'dataset spec YAML: observation fields, the command field and its bins')
    policy_path: str = option('', 'fitted_q policy (a `fitted_q train --out` directory); empty: random bins')
    epsilon: float = option(0.0, 'chance of a random bin instead of the policy\'s action', low=0.0, high=1.0)
    seed: int = option(0, 'seed of the random bins', low=0)
    trigger: str = option('', 'topic whose every message gets one command; empty: the first observation topic')
    discovery_period: float = option(0.1, 'seconds between looks for the spec\'s topics', low=0.01, high=60.0)

    def __post_init__(self) -> None:
        validate(self)
        if not self.spec:
            raise ConfigError('parameter spec is empty: name the dataset spec YAML the policy was fitted with')


class SpecPolicyNode(Node):
    def __init__(self) -> None:
        super().__init__('spec_policy')
        self.config = declare_config(self, SpecPolicyConfig)
        self.spec = load_spec(self.config.spec)
        if self.spec.bins is None:
            raise ConfigError(f'{self.config.spec}: action has no bins; spec_policy serves discrete policies')
        if not all(isinstance(step, str) for step in self.spec.action.steps):
            raise ConfigError(f'{self.config.spec}: action.field {self.spec.action} indexes an array; '
                              'spec_policy sets plain command fields such as /cmd_vel.angular.z')
        self.agent = None
        if self.config.policy_path:
            self.agent, _ = load_policy(self.config.policy_path)
            if self.agent.num_actions != self.spec.num_actions:
                raise PolicyFileError(f'{self.config.policy_path}: {self.agent.num_actions} actions, the spec '
                                      f'{self.config.spec} has {self.spec.num_actions} bins')
        self.rng = np.random.default_rng(self.config.seed)
        observed = [self.spec.paths[name].topic for name in self.spec.observed_names()]
        self.trigger = self.config.trigger or observed[0]
        self.needed = set(observed) | {self.trigger}
        self.latest: dict[str, object] = {}
        self.subscribed: set[str] = set()
        self.command_class = None
        self.publisher = None
        self.commands = 0
        self.discovery = self.create_timer(self.config.discovery_period, self.discover)
        mode = f'policy {self.config.policy_path}' if self.agent else 'random bins (behaviour policy)'
        self.get_logger().info(f'{mode}: {sorted(self.needed)} -> {self.spec.action}')

    def discover(self) -> None:
        for topic, types in self.get_topic_names_and_types():
            if topic in self.needed and topic not in self.subscribed:
                self.subscribe(topic, types[0])
            elif topic == self.spec.action.topic and self.publisher is None:
                self.command_class = message_class(types[0])
                self.publisher = self.create_publisher(self.command_class, topic, stream_qos())
        if self.publisher is not None and self.subscribed == self.needed:
            self.discovery.cancel()
            self.get_logger().info('connected: answering every message of ' + self.trigger)

    def subscribe(self, topic: str, type_name: str) -> None:
        cls = message_class(type_name)
        if cls is None:
            raise ConfigError(f'topic {topic}: type {type_name} is not installed')
        self.create_subscription(cls, topic, partial(self.on_message, topic), stream_qos())
        self.subscribed.add(topic)

    def on_message(self, topic: str, msg) -> None:
        self.latest[topic] = msg
        if topic == self.trigger and self.publisher is not None and len(self.latest) == len(self.needed):
            self.publisher.publish(fill_command(self.spec, self.command_class(), self.spec.bins[self.choose()]))
            self.commands += 1

    def choose(self) -> int:
        if self.agent is None or self.rng.random() < self.config.epsilon:
            return int(self.rng.integers(self.spec.num_actions))
        return int(self.agent.act(live_observation(self.spec, self.latest), explore=False)[0])

    def close(self) -> None:
        self.get_logger().info(f'published {self.commands} commands')


def main(args: list[str] | None = None) -> int:
    return run_node(SpecPolicyNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
