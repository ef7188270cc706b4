"""The learner node: steps in, actions out, learning in between.

It waits for the env's description on ``rl/env_info`` (latched), builds the
algorithm the ``algorithm`` parameter names, then answers every step message
with one action message. In ``train`` mode it rebuilds transitions from
consecutive steps (``msg_bridge.transitions``) and learns from them first; in
``eval`` mode it loads ``policy_path`` and acts greedily. The policy is saved
to ``policy_path`` on shutdown, every ``checkpoint_every`` steps, and when
``max_steps`` is reached (the learner then stops answering, or exits with
``exit_when_done``, once the policy is on disk). The session logic (pairing,
accounting, checkpoints that survive a full disk) is ``LearnerSession``; this
node checks every message against the env description at the boundary and
drops, counts and warns once per kind of bad row. When the env publishes ground truth (the bandits' expected
regret per pull on ``rl/ground_truth``), the learner sums it and logs the
cumulative regret with each progress line. Each episode a step message ends gives one
``rl/metrics`` message of one row (return, length and the learner's counters, ``rl_agent.metrics``), also written as
TensorBoard event files when ``tensorboard_dir`` is set. With ``replay`` and ``replay_wait``, each action
waits (at most that long) until the mini-batches requested with its step are learned (``ReplayPacer``), so
the replayed share of the updates does not depend on the machine's load. Each action row carries the
propensity the behaviour policy gave it (NaN from an agent that does not say), and the learner describes
itself once, latched, on ``rl/learner_info`` (algorithm, config, seed, code version:
``msg_bridge.provenance``), which the recorder keeps in the bag.

Steps arrive and actions leave as bytes (``msg_bridge.wire``), as env_sim sends and reads them: a step message
of an env node's layout is read from its buffer, any other through the codec, with the same checks either way.
"""

from __future__ import annotations

import dataclasses
import json
from collections import OrderedDict
from dataclasses import dataclass

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from std_msgs.msg import Float64MultiArray, String

from msg_bridge.codec import decode_env_info, decode_ground_truth
from msg_bridge.config import option, validate
from msg_bridge.contract import RowFaults
from msg_bridge.drops import DropCounter
from msg_bridge.errors import ConfigError, InvalidMessage, PolicyFileError
from msg_bridge.node_help import ParameterGroup
from msg_bridge.node_main import run_node
from msg_bridge.outputs import check_writable
from msg_bridge.params import declare_config
from msg_bridge.provenance import learner_description
from msg_bridge.topics import (
    ACTION_TOPIC,
    ENV_INFO_HEARD,
    ENV_INFO_TOPIC,
    GROUND_TRUTH_TOPIC,
    LEARNER_INFO_TOPIC,
    METRICS_TOPIC,
    STEP_TOPIC,
    latched_qos,
    stream_qos,
)
from msg_bridge.transitions import Transitions
from msg_bridge.wire import Wires, accept_step_bytes, metrics_wire, publish_all
from rl_agent.algorithms import ALGORITHMS, ReplayLearner, algorithm_entry
from rl_agent.learner_session import LearnerSession, SessionPlan
from rl_agent.metrics import MetricsLog
from rl_agent.policy_file import load_arrays
from rl_agent.replay_client import ReplayClient, ReplayPacer, max_batch_size

__all__ = ['LearnerConfig', 'LearnerNode', 'main']

MAX_HELD = 64
"""Env nodes whose newest step is kept while their description is on its way."""
OUT_OF_RANGE = 'env_index out of range'
EARLY = 'messages before env_info'
RETRY_PERIOD = 1.0  # seconds between looks at a checkpoint a full disk refused


@dataclass
class LearnerConfig:
    algorithm: str = option('q_learning', 'learning algorithm', choices=tuple(sorted(ALGORITHMS)))
    mode: str = option('train', 'train: learn online; eval: act greedily from policy_path',
                       choices=('train', 'eval'))
    policy_path: str = option('', 'policy file (.npz + .json): saved in train, loaded in eval; empty: none')
    max_steps: int = option(0, 'env steps to train for (0: no limit); the policy is saved then', low=0)
    checkpoint_every: int = option(0, 'save the policy every this many env steps (0: only at the end)', low=0)
    resume: bool = option(True, 'train mode: go on from policy_path when it exists (a restart after a crash)')
    exit_when_done: bool = option(False, 'exit the process once max_steps is reached')
    log_every: int = option(200, 'log one line every this many finished episodes', low=1)
    qos_depth: int = option(100, 'history depth of the step and action topics', low=1, high=100_000)
    replay: bool = option(False, 'also learn from mini-batches of the replay_buffer node (train mode)')
    replay_updates: int = option(4, 'K: replayed mini-batches requested per step message', low=0, high=1000)
    replay_batch_size: int = option(32, 'transitions per replayed mini-batch', low=1, high=65_536)
    replay_wait: float = option(0.0, 'seconds an action may wait for the mini-batches requested with it to be '
                                     'learned first (0: never waits, so the replayed share follows the replay '
                                     "node's speed)", low=0.0, high=1.0)
    tensorboard_dir: str = option('', 'write TensorBoard event files of the metrics here; empty: none')

    def __post_init__(self) -> None:
        validate(self)
        if self.mode == 'eval' and not self.policy_path:
            raise ConfigError('parameter policy_path is empty: eval mode needs a saved policy to load')


class LearnerNode(Node):
    def __init__(self) -> None:
        super().__init__('learner')
        self.config = declare_config(self, LearnerConfig)
        config = self.config
        if config.mode == 'train' and config.policy_path:
            check_writable(config.policy_path, 'parameter policy_path')
        if config.mode == 'eval':
            load_arrays(config.policy_path)  # a missing or broken file is one line now, not after env_info
        entry = algorithm_entry(config.algorithm)
        if config.replay and config.mode == 'train' and not entry.offers(ReplayLearner):
            replayers = ' and '.join(name for name, other in ALGORITHMS.items() if other.offers(ReplayLearner))
            raise ConfigError(f'parameter replay = true: algorithm {config.algorithm!r} does not learn from '
                              f'replayed mini-batches ({replayers} do)')
        algorithm_config = declare_config(self, entry.config)
        logger = self.get_logger()
        plan = SessionPlan(config.algorithm, config.mode == 'train', config.policy_path, config.max_steps,
                           config.checkpoint_every, config.resume, config.log_every)
        self.session = LearnerSession(plan, algorithm_config, logger.info, logger.error)
        self.early_step: bytes | None = None
        self.failure: Exception | None = None
        self.held: OrderedDict[float, tuple[bytes, RowFaults]] = OrderedDict()  # by first env index
        self.wires = Wires()
        self.metrics_wire = metrics_wire()
        self.finished = False
        """Read by run_node before every callback: training is done, saved, and the node was asked to exit then."""
        self.drops = DropCounter(logger.warning, self.resolve_topic_name)
        depth = config.qos_depth
        self.action_publisher = self.create_publisher(Float64MultiArray, ACTION_TOPIC, stream_qos(depth))
        self.create_subscription(String, ENV_INFO_TOPIC, self.on_env_info, latched_qos(ENV_INFO_HEARD))
        self.create_subscription(Float64MultiArray, STEP_TOPIC, self.on_step, stream_qos(depth), raw=True)
        self.create_subscription(Float64MultiArray, GROUND_TRUTH_TOPIC, self.on_ground_truth, stream_qos(depth))
        # steady, like the session's own clock: with use_sim_time a stalled sim must not hold back a retry
        self.create_timer(RETRY_PERIOD, self.tick, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.metrics = MetricsLog(config.tensorboard_dir)
        self.metrics_publisher = self.create_publisher(Float64MultiArray, METRICS_TOPIC, stream_qos(depth))
        self.info_publisher = self.create_publisher(String, LEARNER_INFO_TOPIC, latched_qos())
        description = learner_description(config.algorithm, dataclasses.asdict(algorithm_config),
                                          dataclasses.asdict(config),
                                          entry.gives_propensities(config.mode == 'train'))
        self.info_publisher.publish(String(data=json.dumps(description)))
        self.replay = None
        self.pacer = None
        if config.replay and config.mode == 'train':
            self.replay = ReplayClient(self, self.learn_replayed, batch_size=config.replay_batch_size,
                                       max_pending=max(1, 4 * config.replay_updates), qos_depth=depth,
                                       drops=self.drops)
            self.pacer = ReplayPacer(self.replay, self.action_publisher.publish, config.replay_wait)
            if config.replay_wait:
                self.create_timer(min(0.01, config.replay_wait), self.pacer.release,
                                  clock=Clock(clock_type=ClockType.STEADY_TIME))
        logger.info(f'{config.mode}: {config.algorithm}, waiting for {self.resolve_topic_name(ENV_INFO_TOPIC)}')

    def tick(self) -> None:
        self.session.tick()
        self.note_finished()

    def note_finished(self) -> None:
        """``finished`` as the session stands: done, its policy on disk (only a step or a retry changes that)."""
        self.finished = self.config.exit_when_done and self.session.finished

    def on_env_info(self, msg: String) -> None:
        info = self.drops.decode(ENV_INFO_TOPIC, 'dropped an env description', decode_env_info, msg)
        if info is None:
            return
        first = self.session.info is None
        known_ranges = len(self.session.envs.ranges)
        try:
            self.session.add_env(info)
            if info.same_problem(self.session.info):
                self.wires.add(info)
        except InvalidMessage as error:  # one env node too many
            self.drops.drop(ENV_INFO_TOPIC, error.kind, f'dropped an env description: {error}')
            return
        except (ConfigError, PolicyFileError) as error:
            self.failure = error  # run_node ends the run with this one line, exit status 2
            return
        if first and self.replay is not None:
            if self.config.replay_batch_size > max_batch_size(info):
                self.failure = ConfigError(f'parameter replay_batch_size = {self.config.replay_batch_size}: '
                                           f'the replay node answers at most {max_batch_size(info)} rows of '
                                           f'{info.env!r}')
                return
            self.replay.info = info
        if first and self.early_step is not None:
            self.on_step(self.early_step)
        if len(self.session.envs.ranges) > known_ranges:
            self.answer_held()

    def on_step(self, serialized: bytes) -> None:
        session = self.session
        if session.info is None:
            if self.early_step is not None:  # only the newest is kept: the one before it is a loss, counted
                self.drops.drop(STEP_TOPIC, EARLY, 'dropped a step message heard before env_info (the newest is kept)')
            self.early_step = serialized  # answered as soon as the env description arrives
            return
        if self.replay is not None and not self.replay.connected and session.first_step is None:
            # env_sim sends the step again; learning starts with the replay node in place, and
            # goes on (from real steps only) if that node dies later.
            return
        parsed = self.drops.decode(STEP_TOPIC, 'dropped a step message', accept_step_bytes, serialized,
                                   self.wires.step(serialized), session.info, session.envs)
        if parsed is None:
            return
        batch, faults = parsed
        if not len(batch) and set(faults.counts) == {OUT_OF_RANGE}:
            self.hold(serialized, faults)
            return
        self.drops.faults(STEP_TOPIC, faults, 'dropped step rows')
        try:
            actions, transitions = session.respond(batch)
        except (ConfigError, PolicyFileError) as error:  # a setting the agent could only judge on data
            self.failure = error
            return
        if actions is None:
            return
        if self.pacer is None:
            self.action_publisher.publish(self.wires.answer(actions))
            self.account(transitions)  # counts, checkpoint, max_steps: while the env steps on the answer
        else:
            self.account(transitions)  # first: the step that reaches max_steps asks for no mini-batch
            answer = self.wires.answer(actions)
            if transitions is None:  # a step sent again: no new mini-batch, and a held answer still goes once
                self.pacer.again(answer)
            else:
                requests = self.replay.request(self.config.replay_updates) if session.training else []
                self.pacer.send(answer, requests)
        if len(session.stats.finished):  # one episode a message: a plot of data[2] shows each
            rows = self.metrics.rows(session, self.drops.total())
            publish_all(self.metrics_publisher, self.metrics_wire.encode_each(rows))

    def account(self, transitions: Transitions | None) -> None:
        """The session's count of the new transitions of a step answered (None: a step sent again, none)."""
        if transitions is not None:
            self.session.account(transitions)
            self.note_finished()

    def learn_replayed(self, transitions: Transitions) -> None:
        self.session.learn_replayed(transitions)
        self.pacer.release()

    def hold(self, serialized: bytes, faults: RowFaults) -> None:
        """Keep the newest step of an env node not heard of yet: its description may be a heartbeat behind.

        It is answered as soon as that description arrives, instead of a resend period later; what is
        still held when more env nodes than ``MAX_HELD`` wait, or at the end, counts as out of range.
        """
        first_env = float(deserialize_message(serialized, Float64MultiArray).data[0])  # rows there were, all refused
        replaced = self.held.pop(first_env, None)
        if replaced is None and not self.held:
            self.get_logger().info(f'holding the newest step of env {first_env:.0f} (outside {self.session.envs}) '
                                   'until its env_info arrives')
        self.held[first_env] = (serialized, faults)
        if replaced is not None or len(self.held) > MAX_HELD:
            _, dropped = replaced or self.held.popitem(last=False)[1]
            self.drops.faults(STEP_TOPIC, dropped, 'dropped step rows')

    def answer_held(self) -> None:
        held, self.held = self.held, OrderedDict()
        for serialized, _ in held.values():
            self.on_step(serialized)

    def on_ground_truth(self, msg: Float64MultiArray) -> None:
        if self.session.info is None:
            return
        truth = self.drops.decode(GROUND_TRUTH_TOPIC, 'dropped a ground truth message', decode_ground_truth, msg,
                                  num_envs=self.session.envs.limit)
        if truth is None:
            return
        self.session.add_ground_truth(truth)

    def close(self) -> None:
        for _, faults in self.held.values():
            self.drops.faults(STEP_TOPIC, faults, 'dropped step rows')
        session = self.session
        if not session.done or session.saves.owed:
            session.save()
        session.log_progress()
        self.metrics.close()
        self.get_logger().info(f'stopping: {session.pairing_summary()}; dropped: {self.drops.summary()}')
        if self.replay is not None:
            late = f', {self.pacer.late} actions sent after waiting {self.config.replay_wait} s' \
                if self.config.replay_wait else ''
            self.get_logger().info(f'replay: learned from {self.replay.received} of {self.replay.count} '
                                   f'requested mini-batches of {self.config.replay_batch_size}{late}')


def main(args: list[str] | None = None) -> int:
    algorithms = [ParameterGroup(entry.config, f'with algorithm:={name}') for name, entry in ALGORITHMS.items()]
    return run_node(LearnerNode, args, [LearnerConfig, *algorithms])


if __name__ == '__main__':
    raise SystemExit(main())
