"""The learner's side of the replay topics: mini-batch requests out, checked replies in.

It lives apart from the replay_buffer node so the learner (and the tests and
bench that play a learner) import the client without the node. The caps on a
reply, ``MAX_BATCH_SIZE`` rows within ``MAX_BATCH_BYTES``, are here too: the
node refuses past them and the client's user sizes its requests by them.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable

from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from msg_bridge.codec import BatchRequest, EnvInfo, decode_replay_batch, encode_batch_request
from msg_bridge.contract import REPLAY_BATCH_COLUMNS
from msg_bridge.drops import DropCounter
from msg_bridge.topics import REPLAY_BATCH_TOPIC, REPLAY_REQUEST_TOPIC, stream_qos
from msg_bridge.transitions import Transitions

__all__ = ['ReplayClient', 'ReplayPacer', 'MAX_BATCH_SIZE', 'MAX_BATCH_BYTES', 'max_batch_size']

MAX_BATCH_SIZE = 65_536
MAX_BATCH_BYTES = 4 << 20
"""Largest reply: a request for more rows than fit (for the env's widths) is refused. The batch publisher
keeps up to ``qos_depth`` replies for a slow subscriber, so this bounds that history too (400 MB at 100)."""

def max_batch_size(info: EnvInfo) -> int:
    """The most rows a request may ask for with this env's widths: ``MAX_BATCH_SIZE`` within ``MAX_BATCH_BYTES``."""
    row_bytes = 8 * (len(REPLAY_BATCH_COLUMNS) + info.action_size + 2 * info.observation_size)
    return max(1, min(MAX_BATCH_SIZE, MAX_BATCH_BYTES // row_bytes))


class ReplayClient:
    """A learner's requests for mini-batches, and the replies handed to ``on_batch``.

    A request is answered at most once; one not answered within ``timeout``
    seconds (an empty store answers nothing) stops counting, and at most
    ``max_pending`` wait at a time, so a slow replay node is never flooded.
    Every reply is checked against the env (``decode_replay_batch(msg, info)``)
    before ``on_batch`` sees it: a batch with a broken layout, other widths or
    a row outside the env's spaces is dropped and counted, never learned from.
    Until ``info`` is known nothing is handed on: pass it here, or set the
    ``info`` attribute once the env is announced (the learner does).

    :param node: the node that owns the publisher and subscription.
    :param on_batch: called with the transitions of each reply to this client.
    :param info: the env the transitions must fit.
    :param drops: where dropped replies are counted (the learner's own, so its summary has them).
    """

    def __init__(self, node: Node, on_batch: Callable[[Transitions], None], *, batch_size: int,
                 max_pending: int = 16, timeout: float = 1.0, qos_depth: int = 100, info: EnvInfo | None = None,
                 drops: DropCounter | None = None) -> None:
        self.on_batch = on_batch
        self.batch_size = batch_size
        self.max_pending = max_pending
        self.timeout = timeout
        self.info = info
        self.drops = drops if drops is not None else DropCounter(node.get_logger().warning, node.resolve_topic_name)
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

    def request(self, count: int) -> list[int]:
        """Ask for up to ``count`` more mini-batches; returns the numbers of the requests sent."""
        now = time.monotonic()
        self.pending = {key: sent for key, sent in self.pending.items() if now - sent < self.timeout}
        sent = []
        for _ in range(min(count, self.max_pending - len(self.pending))):
            self.count += 1
            self.pending[self.count] = now
            self.publisher.publish(encode_batch_request(BatchRequest(self.client, self.count, self.batch_size)))
            sent.append(self.count)
        return sent

    def on_reply(self, msg: Float64MultiArray) -> None:
        if self.info is None:
            self.drops.drop(REPLAY_BATCH_TOPIC, 'before env_info', 'dropped a replay batch: the env is not known yet')
            return
        batch = self.drops.decode(REPLAY_BATCH_TOPIC, 'dropped a replay batch', decode_replay_batch, msg, self.info)
        if batch is None:
            return
        if batch.client != self.client or self.pending.pop(batch.request, None) is None:
            return
        self.received += 1
        self.on_batch(batch.transitions)


class ReplayPacer:
    """Holds each action message until the mini-batches requested with it are learned, at most ``wait`` s.

    Unpaced, the share of a run's updates that come from replay is set by how fast the replay node
    answers, so the same run learns less on a loaded machine (in CI a FrozenLake run that needs
    replay fell to 0.87 of optimal). Paced, each step's replayed mini-batches are learned before the
    env moves on, as a rate limiter between inserts and samples keeps them; a reply later than
    ``wait`` (an empty store answers nothing, a replay node may die) lets the action go, counted.

    :param publish: sends an action message.
    :param wait: the longest an action is held, in seconds; 0 sends every action at once.
    """

    def __init__(self, client: ReplayClient, publish: Callable[[Float64MultiArray | bytes], None], wait: float) -> None:
        self.client = client
        self.publish = publish
        self.wait = wait
        self.held: list[tuple[Float64MultiArray | bytes, list[int], float]] = []
        self.late = 0

    def send(self, action: Float64MultiArray | bytes, requests: list[int]) -> None:
        """Send ``action`` once ``requests`` are answered (or at once: nothing asked, no wait, no replay node)."""
        if not requests or self.wait <= 0 or not self.client.connected:
            self.publish(action)
            return
        self.held.append((action, requests, time.monotonic() + self.wait))

    def again(self, action: Float64MultiArray | bytes) -> None:
        """Send ``action``, the answer to a step sent again, at once unless it is held.

        Held, it goes when released: a copy now would let the env move on before the step's mini-batches are
        learned, and a new request for it would add to the replay node's queue, so that on a loaded machine
        each resend made the next answer later still (a resend storm).
        """
        if not any(held == action for held, _, _ in self.held):
            self.publish(action)

    def release(self) -> None:
        """Send the held actions whose mini-batches are all learned, and those held ``wait`` seconds."""
        now, held, self.held = time.monotonic(), self.held, []
        for action, requests, deadline in held:
            answered = not any(request in self.client.pending for request in requests)
            if answered or now >= deadline:
                self.late += not answered
                self.publish(action)
            else:
                self.held.append((action, requests, deadline))
