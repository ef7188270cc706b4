"""Messages as arrays: the public records API that bulk decoders read a bag through.

``Reader.messages`` builds one Python object per message (``BagMessage``, what
every storage yields there); the step decode and the dataset spec take
thousands of messages of one chunk in a few numpy operations instead. So a
reader also yields ``Records``: one read-only buffer
(a decompressed chunk, or a file's messages outside chunks) and, for each
wanted message in it, its channel, topic, times and the place of its payload
(the serialized CDR bytes) in the buffer. ``gather`` picks the same bytes of
every payload at once. Nothing here knows the storage format: a storage
builds ``Records`` from its own container (``msg_bridge.bags.storage_mcap`` for MCAP).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ['BagMessage', 'Records', 'gather']


def gather(buffer: np.ndarray, starts: np.ndarray, width: int) -> np.ndarray:
    """The ``width`` bytes at each start offset, as an (N, width) uint8 array (read-only).

    Records of one size written back to back (the usual chunk of step messages)
    are evenly spaced: then this is a strided view, no copy.
    """
    count = len(starts)
    if width == 0 or not count:
        return np.empty((count, width), dtype=np.uint8)
    if count > 1:
        spacing = int(starts[1] - starts[0])
        even = spacing > 0 and int(starts[-1] - starts[0]) == spacing * (count - 1)
        if even and bool(np.all(np.diff(starts) == spacing)) and int(starts[-1]) + width <= len(buffer):
            return np.lib.stride_tricks.as_strided(
                buffer[int(starts[0]):], shape=(count, width), strides=(spacing, 1), writeable=False
            )
    return buffer[starts[:, None] + np.arange(width)]


@dataclass(frozen=True)
class BagMessage:
    """One recorded message, still serialized (times in nanoseconds)."""

    topic: str
    type: str
    log_time: int
    publish_time: int
    data: bytes
    sequence: int = 0


@dataclass(frozen=True)
class Records:
    """The wanted messages of one buffer, in the order they were written (not sorted by log time).

    Every array has one entry per message; times are in nanoseconds. Message ``i``'s payload is
    ``buffer[start[i]:start[i] + size[i]]``, checked by the storage to lie inside ``buffer``.
    """

    path: Path
    """the file the buffer comes from, for error messages"""
    buffer: np.ndarray
    """uint8, read-only: decompressed records of one chunk, or a whole file"""
    topics: Mapping[int, str]
    """channel id -> topic name, for every channel of the file"""
    channel: np.ndarray
    sequence: np.ndarray
    log_time: np.ndarray
    publish_time: np.ndarray
    start: np.ndarray
    size: np.ndarray

    def __len__(self) -> int:
        return len(self.start)

    def on(self, topic: str) -> np.ndarray:
        """A boolean mask of the messages recorded on ``topic``."""
        return np.isin(self.channel, [cid for cid, name in self.topics.items() if name == topic])

    def where(self, mask: np.ndarray) -> Records:
        """The messages where ``mask`` holds, over the same buffer (no copy of it)."""
        return Records(self.path, self.buffer, self.topics, self.channel[mask], self.sequence[mask],
                       self.log_time[mask], self.publish_time[mask], self.start[mask], self.size[mask])

    def payload(self, index: int) -> bytes:
        """The serialized bytes of message ``index`` (a copy)."""
        begin = int(self.start[index])
        return self.buffer[begin:begin + int(self.size[index])].tobytes()
