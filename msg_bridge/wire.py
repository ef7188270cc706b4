"""Step and action messages of one expected layout as the bytes DDS carries, for the two ends of the lockstep loop.

Why: env_sim and a client (``RosVectorEnv``) send one message of the same layout (N rows, the same
columns) each step and wait for the answer, so every microsecond of a message is on the round trip.
rclpy's ``publish()`` converts a Float64MultiArray to C and serializes it, and a subscription builds
five Python objects per message (the message, its layout, two dimensions, the data array): about
15 us a message at 64 envs, deserializing alone. A ``Wire`` serializes its layout once (with
``rclpy.serialization``, so the bytes are the middleware's own) and sends ``layout bytes + rows``;
a message whose bytes are that layout followed by N rows is read straight from the buffer. Any other
message (another layout, an older peer's, fewer rows, a broken layout) is deserialized and read by
the codec as before. Either way the rows go through the codec's checks (``accept_step_rows``,
``accept_action_rows``), so nothing is checked less; a message that is not even a Float64MultiArray
is an InvalidMessage of kind ``layout``. A learner hears every env node on the step topic (scale-out), so
``Wires`` keeps the wires of each node's layout: a step message finds its wire by its size, an answer by
its rows' shape (its bytes are those of ``encode_action``, so any answer of a known shape takes the wire).
A wire is built from a serialized message of its size, so only nodes of at most ``MAX_WIRE_VALUES`` values a
step message get one: an env description (a hostile one says 2**24 envs) costs the learner no more than that.
"""

from __future__ import annotations

import struct

import numpy as np
from rclpy.publisher import Publisher
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import Float64MultiArray

from msg_bridge.codec import (
    accept_action_rows,
    accept_actions,
    accept_step_rows,
    accept_steps,
    action_message,
    action_rows,
    rows_message,
)
from msg_bridge.contract import (
    ACTION_COLUMNS,
    ACTION_TRAILING,
    METRICS_COLUMNS,
    METRICS_ROW_LABEL,
    ROW_LABEL,
    STEP_COLUMNS,
    ActionBatch,
    EnvInfo,
    EnvRanges,
    RowFaults,
    StepBatch,
    action_columns_label,
    metrics_columns_label,
    step_columns_label,
)
from msg_bridge.errors import InvalidMessage

__all__ = ['Wire', 'Wires', 'step_wire', 'action_wire', 'metrics_wire', 'accept_step_bytes', 'accept_action_bytes',
           'publish_all', 'MAX_WIRE_VALUES']

MAX_WIRE_VALUES = 1 << 18
"""Values in a step message (rows times columns) up to which ``Wires`` builds an env node's wires (2 MB, about a
millisecond to build; 29,000 envs of FrozenLake). A larger node's messages go through the codec, whose time
is then small beside the copying of its data."""


class Wire:
    """The serialized form of the messages of one layout: ``count`` rows under one column label.

    :param sizes: the label's vector sizes, as the codec reads them (``(action_size, obs_size)`` for steps).
    :param row_label: the label of the rows' dimension (``env`` but for the metrics).
    """

    def __init__(self, count: int, columns_label: str, width: int, sizes: tuple[int, ...],
                 row_label: str = ROW_LABEL) -> None:
        self.shape, self.sizes = (count, width), sizes
        template = rows_message(np.zeros(self.shape), columns_label, row_label)
        serialized = serialize_message(template)
        data_at = len(serialized) - 8 * count * width
        self.pieces = _layout_pieces(template)  # the layout's bytes, less the alignment padding CDR leaves unset
        self.head_size = self.pieces[-1][1]  # the bytes up to the data, less the alignment padding before it
        self.head = serialized[:self.head_size]
        self.match = [(start, self.head[start:end]) for start, end in self.pieces]
        if (serialized[data_at:] != bytes(template.data) or not 0 <= data_at - self.head_size < 8
                or self.head[-4:] != struct.pack('<I', count * width)):
            raise RuntimeError(f'the middleware serializes a Float64MultiArray of {columns_label!r} otherwise')
        self.prefix = self.head + bytes(data_at - self.head_size)  # the padding's bytes are whatever: zeros here
        self.size = len(serialized)

    def encode(self, rows: np.ndarray) -> bytes:
        """The message of ``rows``, which must have the wire's shape."""
        if rows.shape != self.shape:
            raise ValueError(f'rows of shape {rows.shape} on a wire of {self.shape}')
        return self.prefix + np.ascontiguousarray(rows, dtype=np.float64).tobytes()

    def encode_each(self, rows: np.ndarray) -> list[bytes]:
        """One message per row of ``rows``, on a wire of one row: the bytes of all rows made once and cut (the
        learner sends a metrics message per finished episode, about 56 a step message at 1,024 envs)."""
        if self.shape[0] != 1 or rows.shape[1:] != self.shape[1:]:
            raise ValueError(f'rows of shape {rows.shape} one by one on a wire of {self.shape}')
        data, size = np.ascontiguousarray(rows, dtype=np.float64).tobytes(), 8 * self.shape[1]
        prefix = self.prefix
        return [prefix + data[at:at + size] for at in range(0, len(data), size)]

    def rows(self, serialized: bytes) -> np.ndarray | None:
        """The rows of a message of this layout (a copy: aligned and writable, as the codec's), or None for any
        other message."""
        if len(serialized) != self.size:
            return None
        if not serialized.startswith(self.prefix) and not all(serialized.startswith(part, at)
                                                              for at, part in self.match):
            return None  # neither a wire's own bytes (zero padding) nor another serializer's of this layout
        return np.frombuffer(serialized, dtype=np.float64, offset=len(self.prefix)).reshape(self.shape).copy()


def _layout_pieces(msg: Float64MultiArray) -> list[tuple[int, int]]:
    """The byte ranges of the layout in the CDR of ``msg``, up to the data's length: the 4-byte encapsulation,
    then (offsets from there) the dimension count and each dimension (its label's length, bytes and NUL, then
    padding to 4, its size and stride), the data offset and the data's length. The padding after a label is
    in no range: the serializer may leave it as it found it. More padding follows, before the doubles."""
    pieces, at = [(0, 8)], 4  # the encapsulation and the dimension count
    for dimension in msg.layout.dim:
        label_end = at + 4 + len(dimension.label.encode()) + 1
        pieces.append((4 + at, 4 + label_end))
        at = -(-label_end // 4) * 4
        pieces.append((4 + at, 4 + at + 8))
        at += 8
    pieces.append((4 + at, 4 + at + 8))  # data offset, data length
    return pieces


def step_wire(info: EnvInfo) -> Wire:
    """The step messages of an env node that sends all ``info.num_envs`` envs in each."""
    return Wire(info.num_envs, step_columns_label(info.action_size, info.observation_size),
                len(STEP_COLUMNS) + info.action_size + info.observation_size, (info.action_size, info.observation_size))


def action_wire(info: EnvInfo) -> Wire:
    """The action messages answering every env of such a node at once, in the current layout."""
    return Wire(info.num_envs, action_columns_label(info.action_size),
                len(ACTION_COLUMNS) + info.action_size + len(ACTION_TRAILING), (info.action_size,))


def metrics_wire() -> Wire:
    """The ``rl/metrics`` messages of one row (one finished episode) each, as the learner sends them."""
    return Wire(1, metrics_columns_label(), len(METRICS_COLUMNS), (), METRICS_ROW_LABEL)


class Wires:
    """The step and action wires of the env nodes one learner answers: one pair per layout, shared by the
    nodes of the same ``num_envs`` (the sizes are the problem's, the same for all of them)."""

    def __init__(self) -> None:
        self.steps: dict[int, Wire] = {}  # by the size of a step message
        self.actions: dict[tuple[int, int], Wire] = {}  # by the shape of the rows of an answer

    def add(self, info: EnvInfo) -> None:
        """Take an env node's description (an env of the problem the learner learns)."""
        if info.num_envs * (len(STEP_COLUMNS) + info.action_size + info.observation_size) > MAX_WIRE_VALUES:
            return
        wire = step_wire(info)
        self.steps.setdefault(wire.size, wire)
        wire = action_wire(info)
        self.actions.setdefault(wire.shape, wire)

    def step(self, serialized: bytes) -> Wire | None:
        """The wire a step message may be of (``Wire.rows`` still checks its layout), None for no known size."""
        return self.steps.get(len(serialized))

    def answer(self, batch: ActionBatch) -> bytes | Float64MultiArray:
        """The action message of ``batch``: the wire's bytes when its shape is known, else ``encode_action``'s."""
        rows = action_rows(batch)
        wire = self.actions.get(rows.shape)
        return action_message(rows) if wire is None else wire.encode(rows)


def publish_all(publisher: Publisher, messages: list[bytes]) -> None:
    """Publish serialized messages in order, the publisher's handle held once for them all: ``Publisher.publish``
    takes it and checks the message's type for each, half of its 1.1 us (the learner's metrics messages, one per
    finished episode, are about 56 a step message at 1,024 envs)."""
    handle = publisher.handle
    with handle:
        for message in messages:
            handle.publish_raw(message)


def _message(serialized: bytes, what: str) -> Float64MultiArray:
    try:
        return deserialize_message(serialized, Float64MultiArray)
    except RuntimeError as error:  # rclpy's RMWError: bytes no Float64MultiArray serializes to
        raise InvalidMessage(f'{what}: not a Float64MultiArray ({str(error).split(", at ")[0]})',
                             kind='layout') from None


def accept_step_bytes(serialized: bytes, wire: Wire | None, info: EnvInfo | None = None, envs: EnvRanges | None = None,
                      ) -> tuple[StepBatch, RowFaults]:
    """``accept_steps`` of a serialized step message, read from its bytes when it has ``wire``'s layout (None:
    no wire, the codec reads it)."""
    rows = None if wire is None else wire.rows(serialized)
    if rows is None:
        return accept_steps(_message(serialized, 'step message'), info, envs)
    return accept_step_rows(rows, *wire.sizes, info, envs)


def accept_action_bytes(serialized: bytes, wire: Wire, info: EnvInfo | None = None,
                        ) -> tuple[ActionBatch, RowFaults]:
    """``accept_actions`` of a serialized action message, read from its bytes when it has ``wire``'s layout."""
    rows = wire.rows(serialized)
    if rows is None:
        return accept_actions(_message(serialized, 'action message'), info)
    return accept_action_rows(rows, *wire.sizes, info)
