"""The learner node: steps in, actions out, learning in between.

It waits for the env's description on ``/rl/env_info`` (latched), builds the
algorithm the ``algorithm`` parameter names, then answers every step message
with one action message. In ``train`` mode it rebuilds transitions from
consecutive steps (``msg_bridge.transitions``) and learns from them first; in
``eval`` mode it loads ``policy_path`` and acts greedily. The policy is saved
to ``policy_path`` on shutdown, every ``checkpoint_every`` steps, and when
``max_steps`` is reached (the learner then stops answering, or exits with
``exit_when_done``). When the env publishes ground truth (the bandits' expected
regret per pull on ``/rl/ground_truth``), the learner sums it and logs the
cumulative regret with each progress line.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, String

from msg_bridge.codec import ActionBatch, EnvInfo, decode_env_info, decode_ground_truth, decode_step, encode_action
from msg_bridge.config import option, validate
from msg_bridge.drops import DropCounter
from msg_bridge.errors import ConfigError, InvalidMessage
from msg_bridge.node_main import run_node
from msg_bridge.params import declare_config
from msg_bridge.topics import ACTION_TOPIC, ENV_INFO_TOPIC, GROUND_TRUTH_TOPIC, STEP_TOPIC, latched_qos, stream_qos
from msg_bridge.transitions import TransitionBuilder, Transitions
from rl_agent.algorithms import ALGORITHMS, algorithm_entry
from rl_agent.episode_stats import EpisodeStats
from rl_agent.policy_file import policy_exists, restore, save_arrays
from rl_agent.replay_node import ReplayClient

__all__ = ['LearnerConfig', 'LearnerNode', 'main']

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

    def __post_init__(self) -> None:
        validate(self)
        if self.mode == 'eval' and not self.policy_path:
            raise ConfigError('parameter policy_path is empty: eval mode needs a saved policy to load')


class LearnerNode(Node):
    def __init__(self) -> None:
        super().__init__('learner')
        self.config = declare_config(self, LearnerConfig)
        entry = algorithm_entry(self.config.algorithm)
        self.algorithm_config = declare_config(self, entry.config)
        self.build_agent = entry.build
        self.agent = None
        self.info: EnvInfo | None = None
        self.env_limit = 0  # one past the highest env index of the env nodes heard of
        self.early_step: Float64MultiArray | None = None
        self.answers: dict[int, tuple[bytes, Float64MultiArray]] = {}  # last answer per env node (first env)
        self.builder: TransitionBuilder | None = None
        self.stats = EpisodeStats()
        self.done = False
        self.finished = False  # read by run_node: set once done with exit_when_done
        self.drops = DropCounter(self.get_logger().warning)
        self.saved_at = 0
        self.started = time.monotonic()
        self.first_step: float | None = None
        depth = self.config.qos_depth
        self.action_publisher = self.create_publisher(Float64MultiArray, ACTION_TOPIC, stream_qos(depth))
        self.create_subscription(String, ENV_INFO_TOPIC, self.on_env_info, latched_qos())
        self.create_subscription(Float64MultiArray, STEP_TOPIC, self.on_step, stream_qos(depth))
        self.regret_sum = 0.0  # expected regret of the pulls so far, when the env publishes it (bandits)
        self.regret_pulls = 0
        self.create_subscription(Float64MultiArray, GROUND_TRUTH_TOPIC, self.on_ground_truth, stream_qos(depth))
        self.replay = None
        if self.config.replay and self.config.mode == 'train':
            self.replay = ReplayClient(self, self.on_replay_batch, batch_size=self.config.replay_batch_size,
                                       max_pending=max(1, 4 * self.config.replay_updates), qos_depth=depth)
        self.get_logger().info(f'{self.config.mode}: {self.config.algorithm}, waiting for {ENV_INFO_TOPIC}')

    @property
    def training(self) -> bool:
        return self.config.mode == 'train' and not self.done

    def on_env_info(self, msg: String) -> None:
        try:
            info = decode_env_info(msg)
        except InvalidMessage as error:
            self.drops.drop(ENV_INFO_TOPIC, error.kind, f'dropped an env description: {error}')
            return
        if self.info is not None:
            if not info.same_problem(self.info):
                self.get_logger().warning(f'ignored an env node serving another problem: {info}')
            elif info.env_limit > self.env_limit:
                self.env_limit = info.env_limit
                self.get_logger().info(f'learning from envs below {self.env_limit} too')
            return
        self.env_limit = info.env_limit
        self.agent = self.build_agent(info, self.algorithm_config)
        if self.replay is not None and not hasattr(self.agent, 'gradient_step'):
            raise ConfigError(f'parameter replay = true: algorithm {self.config.algorithm!r} does not learn from '
                              'replayed mini-batches (q_learning and q_approx do)')
        if self.config.mode == 'eval':
            restore(self.agent, self.config.policy_path, self.config.algorithm)
            self.get_logger().info(f'loaded {self.config.policy_path}')
        elif self.config.resume and self.config.policy_path and policy_exists(self.config.policy_path):
            self.resume()
        self.info = info
        self.builder = TransitionBuilder(info.action_size)
        self.get_logger().info(f'{self.config.mode}: {self.config.algorithm} on {info.env} x{info.num_envs}')
        if self.early_step is not None:
            self.on_step(self.early_step)

    def on_step(self, msg: Float64MultiArray) -> None:
        if self.info is None:
            self.early_step = msg  # answered as soon as the env description arrives
            return
        if self.done and self.config.mode == 'train':
            return
        if self.replay is not None and not self.replay.connected and self.first_step is None:
            # env_sim sends the step again; learning starts with the replay node in place, and
            # goes on (from real steps only) if that node dies later.
            return
        try:
            batch = decode_step(msg, self.info)
        except InvalidMessage as error:
            self.drops.drop(STEP_TOPIC, error.kind, f'dropped a step message: {error}')
            return
        if self.first_step is None:
            self.first_step = time.monotonic()
        transitions, new = self.builder.add(batch.rows)
        if not new.any() and self.answer_again(batch):
            return
        if self.training:
            self.agent.update(transitions)
        actions = self.agent.act(batch.observation, explore=self.training)
        answer = encode_action(ActionBatch(batch.env_index, batch.episode, batch.step, actions))
        self.answers[int(batch.env_index[0]) if len(batch) else -1] = (batch.rows[:, :3].tobytes(), answer)
        self.action_publisher.publish(answer)
        if self.replay is not None and self.training:
            self.replay.request(self.config.replay_updates)
        self.account(transitions)

    def answer_again(self, batch) -> bool:
        """A step env_sim sent again gets the answer already given, so no random draw depends on timing."""
        known = self.answers.get(int(batch.env_index[0]) if len(batch) else -1)
        if known is None or known[0] != batch.rows[:, :3].tobytes():
            return False
        self.action_publisher.publish(known[1])
        return True

    def on_replay_batch(self, transitions: Transitions) -> None:
        """Learn from a replayed mini-batch: one ``gradient_step``, which counts no env step."""
        if self.training:
            self.agent.gradient_step(transitions)

    def on_ground_truth(self, msg: Float64MultiArray) -> None:
        if self.info is None:
            return
        try:
            truth = decode_ground_truth(msg, num_envs=self.env_limit)
        except InvalidMessage as error:
            self.drops.drop(GROUND_TRUTH_TOPIC, error.kind, f'dropped a ground truth message: {error}')
            return
        self.regret_sum += float(truth.regret.sum())
        self.regret_pulls += len(truth)

    def account(self, transitions: Transitions) -> None:
        """Count the moves, log every ``log_every`` episodes, checkpoint, and stop at ``max_steps``."""
        finished = self.stats.add(transitions)
        every_log = self.config.log_every
        if finished and self.stats.episodes // every_log != (self.stats.episodes - finished) // every_log:
            self.log_progress()
        steps = self.stats.steps
        if self.config.mode != 'train':
            return
        every = self.config.checkpoint_every
        if every and steps - self.saved_at >= every:
            self.save()
        if self.config.max_steps and steps >= self.config.max_steps and not self.done:
            self.done = True
            self.save()
            self.get_logger().info(f'training done after {steps} steps')
            self.finished = self.config.exit_when_done

    def resume(self) -> None:
        """Go on from the last checkpoint: the table, the exploration schedule and the step count."""
        metadata = restore(self.agent, self.config.policy_path, self.config.algorithm)
        if hasattr(self.agent, 'steps'):
            self.agent.steps = int(metadata.get('steps', 0))
        self.stats.steps = self.saved_at = int(metadata.get('env_steps', 0))
        self.stats.episodes = int(metadata.get('episodes', 0))
        self.get_logger().info(f'resumed from {self.config.policy_path} at {self.stats.steps} steps')

    def seconds_since_first_step(self) -> float:
        return time.monotonic() - (self.first_step or self.started)

    def log_progress(self) -> None:
        elapsed = max(self.seconds_since_first_step(), 1e-9)
        metrics = self.agent.metadata() if self.agent else {}
        self.get_logger().info(
            f'episodes={self.stats.episodes} steps={self.stats.steps} '
            f'mean_return={self.stats.recent_mean():.4g} sps={self.stats.steps / elapsed:.0f} '
            f'epsilon={getattr(self.agent, "epsilon", 0.0):.3f} updates={metrics.get("steps", 0)}'
        )
        if self.regret_pulls:
            num_envs = self.info.num_envs
            self.get_logger().info(
                f'ground truth: pulls={self.regret_pulls} cumulative_regret={self.regret_sum:.6g} '
                f'pulls_per_env={self.regret_pulls / num_envs:.6g} regret_per_env={self.regret_sum / num_envs:.6g}'
            )

    def save(self) -> None:
        if self.agent is None or not self.config.policy_path or self.config.mode != 'train':
            return
        metadata = {
            **self.agent.metadata(), 'env': self.info.__dict__, 'episodes': self.stats.episodes,
            'env_steps': self.stats.steps, 'wall_seconds': time.monotonic() - self.started,
            'train_seconds': self.seconds_since_first_step(),
            'recent_mean_return': self.stats.recent_mean(),
        }
        path = save_arrays(self.config.policy_path, self.agent.state(), metadata)
        self.saved_at = self.stats.steps
        self.get_logger().info(f'saved policy to {path} at {self.stats.steps} steps')

    def close(self) -> None:
        if not self.done:
            self.save()
        self.log_progress()
        repeated = self.builder.repeated if self.builder else 0
        self.get_logger().info(f'stopping: {repeated} repeated steps ignored; dropped: {self.drops.summary()}')
        if self.replay is not None:
            self.get_logger().info(f'replay: learned from {self.replay.received} of {self.replay.count} '
                                   f'requested mini-batches of {self.config.replay_batch_size}')


def main(args: list[str] | None = None) -> int:
    return run_node(LearnerNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
