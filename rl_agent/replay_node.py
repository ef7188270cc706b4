"""The replay_buffer node: every transition of the step topic, kept, sampled and saved.

It subscribes to ``/rl/step`` beside the learner, rebuilds transitions with
``msg_bridge.transitions.TransitionBuilder`` (so no transition spans a reset,
DESIGN rule 3) and appends them to a ``ReplayStore``. A learner asks for a
mini-batch with a one-row message on ``/rl/replay/request`` and gets it on
``/rl/replay/batch`` (layouts in ``msg_bridge.codec`` and the README): plain
topics of a standard type, because a service would need an interface of our
own and one ament_python package cannot generate one (DESIGN rule 4).

With ``persist_path`` the store is written atomically to that ``.npz`` every
``persist_every`` transitions and on shutdown, and reloaded on start, so a
SIGKILL loses only what came since the last write. ``~/stats``
(std_srvs/Trigger) answers the counters as JSON.

``ReplayClient`` is the learner's side of the same two topics.
"""

from __future__ import annotations

import json
import random
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from rclpy.node import Node
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

from msg_bridge.codec import (
    BatchRequest,
    ReplayBatch,
    StepBatch,
    decode_batch_request,
    decode_replay_batch,
    decode_step,
    encode_batch_request,
    encode_replay_batch,
)
from msg_bridge.config import option, validate
from msg_bridge.errors import InvalidMessage
from msg_bridge.node_main import run_node
from msg_bridge.params import declare_config
from msg_bridge.topics import REPLAY_BATCH_TOPIC, REPLAY_REQUEST_TOPIC, STEP_TOPIC, stream_qos
from msg_bridge.transitions import TransitionBuilder, Transitions
from rl_agent.replay_store import ReplayStore, stored_sizes

__all__ = ['ReplayConfig', 'ReplayNode', 'ReplayClient', 'main']

MAX_BATCH_SIZE = 65_536


@dataclass
class ReplayConfig:
    """Parameters of the replay_buffer node (the store's own settings have the same names)."""

    capacity: int = option(1000, 'transitions kept; the oldest fall out', low=1, high=100_000_000)
    batch_size: int = option(32, 'mini-batch size for a request that asks for 0', low=1, high=MAX_BATCH_SIZE)
    seed: int = option(0, 'seed of the sampling generator', low=0)
    persist_path: str = option('', 'replay file (.npz): loaded on start, written on shutdown; empty: none')
    persist_every: int = option(0, 'also write the file every this many added transitions (0: on shutdown)',
                                low=0)
    qos_depth: int = option(100, 'history depth of the step, request and batch topics', low=1, high=100_000)

    def __post_init__(self) -> None:
        validate(self)


class ReplayNode(Node):
    """Steps in, transitions stored, mini-batches out on request; the store saved to persist_path."""

    def __init__(self) -> None:
        super().__init__('replay_buffer')
        self.config = declare_config(self, ReplayConfig)
        self.store: ReplayStore | None = None
        self.builder: TransitionBuilder | None = None
        self.refused = False  # steps of other widths than the loaded file's
        self.invalid_messages = 0
        self.requests = 0
        self.saved_adds = 0
        self.path = Path(self.config.persist_path) if self.config.persist_path else None
        if self.path is not None and self.path.exists():
            self.load()
        depth = self.config.qos_depth
        self.batch_publisher = self.create_publisher(Float64MultiArray, REPLAY_BATCH_TOPIC, stream_qos(depth))
        self.create_subscription(Float64MultiArray, STEP_TOPIC, self.on_step, stream_qos(depth))
        self.create_subscription(Float64MultiArray, REPLAY_REQUEST_TOPIC, self.on_request, stream_qos(depth))
        self.create_service(Trigger, '~/stats', self.on_stats)
        self.get_logger().info(f'ready: {self.describe()}')

    def describe(self) -> str:
        if self.store is None:
            return f'capacity {self.config.capacity}, waiting for {STEP_TOPIC}'
        stats = ' '.join(f'{name}={value}' for name, value in self.store.stats().items())
        return f'capacity {self.config.capacity}, {stats}'

    def new_store(self, observation_size: int, action_size: int) -> ReplayStore:
        config = self.config
        return ReplayStore(config.capacity, observation_size, action_size, config.seed)

    def load(self) -> None:
        """Rebuild the store from the replay file (its widths come from the file)."""
        self.store = self.new_store(*stored_sizes(self.path))
        self.store.load(self.path)
        self.saved_adds = self.store.adds
        self.get_logger().info(f'loaded {len(self.store)} transitions from {self.path}')

    def start(self, batch: StepBatch) -> bool:
        """Set up for the widths of the first step message; False for widths the loaded file cannot hold.

        The widths come from the step layout itself rather than from the latched
        env description, so storing starts with the first step that arrives.
        """
        observation_size, action_size = batch.observation.shape[1], batch.action.shape[1]
        if self.store is None:
            self.store = self.new_store(observation_size, action_size)
        elif (self.store.observation_size, self.store.action_size) != (observation_size, action_size):
            self.get_logger().error(
                f'{self.path} holds obs[{self.store.observation_size}] action[{self.store.action_size}], '
                f'{STEP_TOPIC} has obs[{observation_size}] action[{action_size}]: steps ignored'
            )
            self.refused = True
            return False
        self.builder = TransitionBuilder(action_size)
        self.get_logger().info(f'storing transitions with obs[{observation_size}] action[{action_size}]')
        return True

    def on_step(self, msg: Float64MultiArray) -> None:
        if self.refused:
            return
        try:
            batch = decode_step(msg)
        except InvalidMessage as error:
            self.warn_invalid(error)
            return
        if self.builder is None and not self.start(batch):
            return
        transitions, _ = self.builder.add(batch.rows)
        self.store.add(transitions)
        every = self.config.persist_every
        if every and self.store.adds - self.saved_adds >= every:
            self.save()

    def on_request(self, msg: Float64MultiArray) -> None:
        try:
            request = decode_batch_request(msg, max_batch_size=MAX_BATCH_SIZE)
        except InvalidMessage as error:
            self.warn_invalid(error)
            return
        self.requests += 1
        if self.store is None or not len(self.store):
            return  # nothing to sample yet; the client gives up on the request after its timeout
        sampled = self.store.sample_batch(request.batch_size or self.config.batch_size)
        self.batch_publisher.publish(encode_replay_batch(ReplayBatch(
            request.client, request.request, sampled.transitions, sampled.indices, sampled.weights
        )))

    def warn_invalid(self, error: InvalidMessage) -> None:
        self.invalid_messages += 1
        self.get_logger().warning(f'dropped message ({self.invalid_messages} so far): {error}',
                                  throttle_duration_sec=5.0)

    def on_stats(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        stats = self.store.stats() if self.store is not None else {}
        response.success = self.store is not None
        response.message = json.dumps({**stats, 'requests': self.requests, 'invalid': self.invalid_messages})
        return response

    def save(self) -> None:
        if self.path is None or self.store is None:
            return
        self.store.save(self.path)
        self.saved_adds = self.store.adds
        self.get_logger().info(f'persisted {len(self.store)} transitions (adds={self.store.adds}) to {self.path}')

    def close(self) -> None:
        self.save()
        self.get_logger().info(f'stopping: {self.describe()}, requests={self.requests}, '
                               f'invalid={self.invalid_messages}')


class ReplayClient:
    """A learner's requests for mini-batches, and the replies handed to ``on_batch``.

    A request is answered at most once; one not answered within ``timeout``
    seconds (an empty store answers nothing) stops counting, and at most
    ``max_pending`` wait at a time, so a slow replay node is never flooded.

    :param node: the node that owns the publisher and subscription.
    :param on_batch: called with the transitions of each reply to this client.
    """

    def __init__(self, node: Node, on_batch: Callable[[Transitions], None], *, batch_size: int,
                 max_pending: int = 16, timeout: float = 1.0, qos_depth: int = 100) -> None:
        self.on_batch = on_batch
        self.batch_size = batch_size
        self.max_pending = max_pending
        self.timeout = timeout
        self.client = random.SystemRandom().randrange(2**52)  # tells our replies from other learners'
        self.count = 0
        self.received = 0
        self.pending: dict[int, float] = {}
        self.publisher = node.create_publisher(Float64MultiArray, REPLAY_REQUEST_TOPIC, stream_qos(qos_depth))
        self.subscription = node.create_subscription(
            Float64MultiArray, REPLAY_BATCH_TOPIC, self.on_reply, stream_qos(qos_depth)
        )

    @property
    def connected(self) -> bool:
        """Whether a replay node listens to the requests and answers on the batch topic."""
        return self.publisher.get_subscription_count() > 0 and self.subscription.get_publisher_count() > 0

    def request(self, count: int) -> None:
        """Ask for up to ``count`` more mini-batches."""
        now = time.monotonic()
        self.pending = {key: sent for key, sent in self.pending.items() if now - sent < self.timeout}
        for _ in range(min(count, self.max_pending - len(self.pending))):
            self.count += 1
            self.pending[self.count] = now
            self.publisher.publish(encode_batch_request(BatchRequest(self.client, self.count, self.batch_size)))

    def on_reply(self, msg: Float64MultiArray) -> None:
        try:
            batch = decode_replay_batch(msg)
        except InvalidMessage:
            return  # the replay node logs what it sends; a broken reply is simply not used
        if batch.client != self.client or self.pending.pop(batch.request, None) is None:
            return
        self.received += 1
        self.on_batch(batch.transitions)


def main(args: list[str] | None = None) -> int:
    return run_node(ReplayNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
