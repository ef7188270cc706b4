"""The env_sim node: N simulated envs behind the step and action topics.

It publishes the first step of every env on start, then one step message per
batch step once a learner has answered every env (lockstep, DESIGN rule 5).
A learner that joins late, or an answer lost on the way, is covered by
publishing the current step again when a new subscriber appears and after
``resend_period`` seconds without progress; the repeat is byte-identical, so
learners and bag readers drop it. Continuous (Box) actions are announced with
their bounds in ``rl/env_info``; a row outside them is dropped and counted, or
clipped and counted with ``action_bounds:=clip``. ``~/reset`` (std_srvs/Trigger) starts new
episodes in all envs, seeded with ``reset_seed`` when that was set (the one
writable parameter; a Gymnasium client sets it for ``reset(seed=...)``). An
env that knows what each pull cost (the bandits' ``last_regret()``) also gets
``rl/ground_truth``, one row per pull, sent just before the step message those
pulls led to.

With ``clock_dt`` set, env_sim is the sim's clock: it publishes
rosgraph_msgs/Clock on ``/clock`` (absolute, where every node's time source
listens) before each batch step, ``clock_start`` at the first and exactly
``clock_dt`` more at each new batch step (a step or a ``~/reset``; a resend
repeats the time of the step it repeats). Nodes started with
``use_sim_time:=true`` then stamp with it: the recorder's bags, robot_sim's
messages, the player's ``--clock``. What stays off the sim clock, on purpose:
the resend watchdog runs on the steady clock (a stalled sim is exactly when
sim time stops, and the watchdog must still fire), and episode ids start at
the wall clock (sim time restarts at ``clock_start`` each run, so it could
not keep (env, episode, step) keys unique across restarts).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace

import numpy as np
import yaml
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.time import Time
from rosgraph_msgs.msg import Clock as ClockMessage
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import Trigger

from msg_bridge.codec import GroundTruthBatch, encode_env_info, encode_ground_truth
from msg_bridge.config import option, validate
from msg_bridge.drops import DropCounter
from msg_bridge.errors import ConfigError
from msg_bridge.node_main import run_node
from msg_bridge.params import declare_config
from msg_bridge.topics import (
    ACTION_TOPIC,
    CLOCK_TOPIC,
    ENV_INFO_TOPIC,
    GROUND_TRUTH_TOPIC,
    STEP_TOPIC,
    latched_qos,
    stream_qos,
)
from msg_bridge.wire import accept_action_bytes, action_wire, step_wire
from rl_env_sim.envs import make_env
from rl_env_sim.session import EnvSession, describe_env
from rl_env_sim.sim_clock import SimClock

__all__ = ['EnvSimConfig', 'EnvSimNode', 'main']

WATCH_PERIOD = 0.1
ACK_TIMEOUT = 1.0  # seconds reliable subscribers get to confirm the last steps at shutdown


@dataclass
class EnvSimConfig:
    env: str = option('hallway', 'env name: hallway, gridworld or a Gymnasium id such as FrozenLake-v1')
    num_envs: int = option(1, 'copies of the env stepped together in one message', low=1, high=1_000_000)
    seed: int = option(0, 'seed of the env generator', low=0)
    reset_seed: int = option(-1, 'seed of the next ~/reset only, then set back to -1 (-1: none); settable while '
                                 "running, as Gymnasium's reset(seed=...) does it", low=-1, high=2**63 - 1,
                             writable=True)
    first_env_index: int = option(0, 'env index of the first env here; env nodes sharing a step topic '
                                     'host disjoint ranges', low=0, high=2**40)
    max_episode_steps: int = option(0, 'time limit per episode (truncation); 0 takes the env default', low=0)
    env_options: str = option('{}', 'env options as a YAML mapping, e.g. "{map_name: 8x8, is_slippery: true}"')
    resend_period: float = option(1.0, 'seconds without progress before the current step is sent again',
                                  low=0.01, high=3600.0)
    qos_depth: int = option(100, 'history depth of the step and action topics', low=1, high=100_000)
    action_bounds: str = option('reject', "continuous actions outside the env's box: reject the row (counted) or "
                                          'clip it into the box (counted)', choices=('reject', 'clip'))
    clock_dt: float = option(0.0, 'seconds of sim time per batch step, published on /clock before the step '
                                  '(for nodes with use_sim_time); 0: no /clock', low=0.0, high=3600.0)
    clock_start: float = option(0.0, 'sim time of the first step on /clock, in seconds', low=0.0, high=1e9)

    def __post_init__(self) -> None:
        validate(self)
        self.sim_clock()  # a dt under a nanosecond is refused now, not at the first step

    def sim_clock(self) -> SimClock | None:
        """The clock to publish on /clock, or None when clock_dt is 0."""
        return SimClock(self.clock_dt, self.clock_start) if self.clock_dt else None

    def options(self) -> dict:
        try:
            options = yaml.safe_load(self.env_options)
        except yaml.YAMLError as error:
            raise ConfigError(f'parameter env_options = {self.env_options!r}: not YAML ({error})') from None
        if not isinstance(options, dict):
            raise ConfigError(f'parameter env_options = {self.env_options!r}: expected a mapping')
        return options


class EnvSimNode(Node):
    def __init__(self) -> None:
        super().__init__('env_sim')
        self.config = declare_config(self, EnvSimConfig)
        config = self.config
        env = make_env(config.env, config.num_envs, config.max_episode_steps or None, config.options())
        first_episode = time.time_ns() // 1000  # unique (env, episode) keys across restarts
        clip = config.action_bounds == 'clip'
        self.session = EnvSession(env, config.seed, config.first_env_index, first_episode, clip_actions=clip)
        self.info = describe_env(env, first_env_index=config.first_env_index, seed=config.seed,
                                 options=config.options())
        # clipping: rows outside the box are taken (and clipped by the session), so they are not checked against it
        self.action_info = replace(self.info, action_low=None, action_high=None) if clip else self.info
        self.drops = DropCounter(self.get_logger().warning, self.resolve_topic_name)
        self.step_publisher = self.create_publisher(Float64MultiArray, STEP_TOPIC, stream_qos(config.qos_depth))
        self.info_publisher = self.create_publisher(String, ENV_INFO_TOPIC, latched_qos())
        self.ground_truth_publisher = None
        if env.has_regret:  # the env knows what each pull cost (the bandits)
            self.ground_truth_publisher = self.create_publisher(
                Float64MultiArray, GROUND_TRUTH_TOPIC, stream_qos(config.qos_depth)
            )
        # Steps and actions go as bytes (msg_bridge.wire): the messages of the lockstep loop, all of one layout.
        self.step_wire, self.action_wire = step_wire(self.info), action_wire(self.info)
        self.create_subscription(Float64MultiArray, ACTION_TOPIC, self.on_action, stream_qos(config.qos_depth),
                                 raw=True)
        self.create_service(Trigger, '~/reset', self.on_reset)
        self.info_publisher.publish(encode_env_info(self.info))
        self.clock = config.sim_clock()
        self.clock_publisher = None
        if self.clock is not None:
            self.clock_publisher = self.create_publisher(ClockMessage, CLOCK_TOPIC, stream_qos(config.qos_depth))
        self.failure: Exception | None = None
        self.subscribers = 0
        self.repeats = 0
        """Current steps sent again (to a subscriber that joined, or after a silence)."""
        self.publish_clock()
        self.publish(self.session.reset())
        self.create_timer(WATCH_PERIOD, self.watch, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(f'serving {json.dumps(self.info.__dict__)}')

    def publish_clock(self) -> None:
        if self.clock_publisher is not None:
            self.clock_publisher.publish(ClockMessage(clock=Time(nanoseconds=self.clock.now_ns).to_msg()))

    def advance_clock(self) -> bool:
        """A new batch step: the sim clock moves on by dt and is published first, so it stamps the step.

        :return: False when the clock cannot go on (the node then exits with that one line).
        """
        if self.clock is None:
            return True
        try:
            self.clock.advance()
        except ConfigError as error:
            self.failure = error
            return False
        self.publish_clock()
        return True

    def publish(self, batch) -> None:
        self.last_message = self.step_wire.encode(batch.to_rows())
        self.last_progress = time.monotonic()
        self.step_publisher.publish(self.last_message)

    def on_action(self, serialized: bytes) -> None:
        actions = self.drops.accept(ACTION_TOPIC, 'dropped an action message', 'dropped action rows',
                                    accept_action_bytes, serialized, self.action_wire, self.action_info)
        if actions is None:
            return
        stats = self.session.stats
        before = (stats.stale_actions, stats.duplicate_actions)
        batch = self.session.offer(actions)
        self.count_ignored_rows(stats.stale_actions - before[0], stats.duplicate_actions - before[1])
        if batch is not None and self.advance_clock():
            self.publish_ground_truth(batch)
            self.publish(batch)
            self.session.env.start_ended_episodes()  # while the agent works out its next actions

    def count_ignored_rows(self, stale: int, duplicate: int) -> None:
        self.drops.drop(ACTION_TOPIC, 'stale', 'ignored action rows answering a step that is not current (stale)',
                        stale)
        self.drops.drop(ACTION_TOPIC, 'duplicate',
                        'ignored a second answer to the same step (a repeat, or a second learner)', duplicate)

    def publish_ground_truth(self, batch) -> None:
        """The expected regret of the pulls that led to ``batch``, sent just before it."""
        if self.ground_truth_publisher is None:
            return
        regret = self.session.env.last_regret()
        pulled = np.isfinite(regret)  # NaN: the env restarted instead of pulling
        self.ground_truth_publisher.publish(encode_ground_truth(GroundTruthBatch(
            batch.env_index[pulled], batch.episode[pulled], batch.step[pulled], regret[pulled],
        )))

    def watch(self) -> None:
        """Send the current time and step again to a newly joined subscriber or after a silence."""
        subscribers = self.step_publisher.get_subscription_count()
        if self.clock_publisher is not None:
            subscribers += self.clock_publisher.get_subscription_count()
        joined = subscribers > self.subscribers
        self.subscribers = subscribers
        if joined or time.monotonic() - self.last_progress > self.config.resend_period:
            self.last_progress = time.monotonic()
            self.publish_clock()
            self.step_publisher.publish(self.last_message)
            self.repeats += 1

    def on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        seed = self.get_parameter('reset_seed').value  # taken by this reset, whatever its outcome
        if seed >= 0:
            self.set_parameters([Parameter('reset_seed', value=-1)])
        if not self.advance_clock():
            response.message = str(self.failure)
            return response
        self.publish(self.session.reset(seed=seed if seed >= 0 else None))
        response.success = True
        response.message = f'new episodes in {self.info.num_envs} envs'
        return response

    def close(self) -> None:
        # The last steps reach every reliable subscriber (a recorder) before the process goes.
        self.step_publisher.wait_for_all_acked(Duration(seconds=ACK_TIMEOUT))
        stats = self.session.stats
        self.get_logger().info(
            f'stopping: {stats.steps} steps, {stats.episodes} episodes, {stats.foreign_actions} action rows '
            f'for other env nodes, {stats.clipped_actions} action rows clipped, {self.repeats} steps sent again; '
            f'dropped: {self.drops.summary()}'
        )


def main(args: list[str] | None = None) -> int:
    return run_node(EnvSimNode, args, [EnvSimConfig])


if __name__ == '__main__':
    raise SystemExit(main())
