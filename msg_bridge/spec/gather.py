"""The numpy fast path of a dataset spec: fields picked from the CDR bytes of many messages at once.

Decoding each message into Python objects (``mcap_ros2``) costs tens of
microseconds; a robot bag holds millions. But messages of one type whose
string and sequence lengths agree put every field at the same offset. So one
message of each layout is walked in Python along its type (``_Walker``, which
notes where every primitive lies and stops at the message's end whatever its
counts claim), and the others of that layout are read at the same offsets with
one numpy gather per path. What this path does not take (big-endian or XCDR2
encodings, wide strings, self-containing types) raises ``Unsupported`` and is
decoded by ``mcap_ros2``. Hand-written: no library gathers CDR in bulk.
No ROS import.
"""

from __future__ import annotations

import numpy as np

from msg_bridge.bags import gather
from msg_bridge.errors import BagError
from msg_bridge.spec.paths import FieldPath
from msg_bridge.spec.types import STRINGS, FieldType
from msg_bridge.spec.types import short_name as _short

__all__ = ['SHARED_LAYOUTS', 'Unsupported', 'cdr_columns']

_SIZES = {'bool': 1, 'byte': 1, 'char': 1, 'int8': 1, 'uint8': 1, 'int16': 2, 'uint16': 2, 'int32': 4,
          'uint32': 4, 'float32': 4, 'int64': 8, 'uint64': 8, 'float64': 8}
_DTYPES = {'bool': '?', 'byte': 'u1', 'char': 'u1', 'int8': 'i1', 'uint8': 'u1', 'int16': '<i2', 'uint16': '<u2',
           'int32': '<i4', 'uint32': '<u4', 'float32': '<f4', 'int64': '<i8', 'uint64': '<u8', 'float64': '<f8'}
_CDR_LE = b'\x00\x01'
SHARED_LAYOUTS = 64
"""Layouts looked for among all of a chunk's messages of a topic; past these, each message is walked alone."""


class Unsupported(Exception):
    """A message the fast path does not parse; the caller decodes the topic with mcap_ros2."""


class _Walker:
    """Walks one little-endian CDR message along its type, noting where each primitive lies.

    ``leaves`` maps a field key (names and message-array indexes) to (offset,
    type, count; None for a scalar); ``lengths`` holds the offset of every
    string or sequence length read, the only bytes that move later fields.
    """

    def __init__(self, data: bytes, definitions: dict[str, dict[str, FieldType]]) -> None:
        self.data, self.definitions = data, definitions
        self.leaves: dict[tuple, tuple[int, str, int | None]] = {}
        self.lengths: list[int] = []

    @staticmethod
    def align(position: int, size: int) -> int:
        return position + (-(position - 4)) % size  # CDR aligns from the end of the 4-byte header

    def length(self, position: int) -> tuple[int, int]:
        position = self.align(position, 4)
        if position + 4 > len(self.data):
            raise Unsupported
        self.lengths.append(position)
        return int.from_bytes(self.data[position:position + 4], 'little'), position + 4

    def within(self, end: int) -> int:
        """``end``, if the message holds that many bytes: a count or size read from it can claim any number."""
        if end > len(self.data):
            raise Unsupported
        return end

    def message(self, type_name: str, position: int, key: tuple) -> int:
        fields = self.definitions[type_name]
        if not fields:
            return self.within(position + 1)  # the uint8 ROS 2 gives an empty message
        for name, kind in fields.items():
            position = self.field(kind, position, (*key, name))
        return position

    def field(self, kind: FieldType, position: int, key: tuple) -> int:
        if not kind.array:
            return self.value(kind.base, position, key)
        count, position = (kind.size, position) if kind.array == 'fixed' else self.length(position)
        self.within(count)  # every element takes a byte at least
        if kind.base in _SIZES:
            size = _SIZES[kind.base]
            position = self.align(position, size) if count else position
            self.leaves[key] = (position, kind.base, count)
            return self.within(position + size * count)
        for index in range(count):
            position = self.value(kind.base, position, (*key, index))
        return position

    def value(self, base: str, position: int, key: tuple) -> int:
        if base in _SIZES:
            position = self.align(position, _SIZES[base])
            self.leaves[key] = (position, base, None)
            return self.within(position + _SIZES[base])
        if base == 'string':
            size, position = self.length(position)
            return self.within(position + size)
        if base in STRINGS:
            raise Unsupported
        return self.message(base, position, key)


def _leaf(walker: _Walker, path: FieldPath, width: int, log_time: int) -> tuple[int, str, int]:
    """Byte offset, type and count of the numbers a path picks in the walked message."""
    steps = path.steps
    tail = steps[-1] if not isinstance(steps[-1], str) else None
    key = tuple(steps[:-1]) if tail is not None else tuple(steps)
    found = walker.leaves.get(key)
    if found is None:
        raise BagError(f'{path}: the message at log time {log_time} ns is too short for the index')
    offset, base, count = found
    first = tail if isinstance(tail, int) else tail[0] if tail is not None else 0
    if count is not None and first + width > count:
        raise BagError(f'{path}: the message at log time {log_time} ns has {max(count - first, 0)} values '
                       f'there, the path needs {width}')
    return offset + first * _SIZES[base], base, width


def cdr_columns(records: np.ndarray, starts: np.ndarray, sizes: np.ndarray, log_times: np.ndarray,
                 topic_types: tuple[str, dict], paths: dict[str, tuple[FieldPath, int]]) -> dict[str, np.ndarray]:
    """Every path's numbers for the messages at ``starts`` in ``records``, gathered with numpy.

    Messages of one byte size whose string and sequence lengths agree share
    one layout: the first of them is walked in Python, the rest are read at
    the same offsets in one gather per path.
    """
    type_name, definitions = topic_types
    columns = {name: np.empty((len(starts), width)) for name, (_, width) in paths.items()}
    pending, layouts = np.arange(len(starts)), 0
    while len(pending):
        first = int(pending[0])
        begin = int(starts[first])
        data = records[begin:begin + int(sizes[first])].tobytes()
        if data[:2] != _CDR_LE:
            raise Unsupported
        walker = _Walker(data, definitions)
        try:
            walker.message(_short(type_name), 4, ())
        except RecursionError:  # a schema whose type contains itself
            raise Unsupported from None
        leaves = {name: _leaf(walker, path, width, int(log_times[first])) for name, (path, width) in paths.items()}
        if layouts < SHARED_LAYOUTS:
            match = sizes[pending] == sizes[first]
            match[match] = _same_layout(records, starts[pending[match]], begin, walker.lengths)
            same, pending = pending[match], pending[~match]
        else:  # a layout per message (a counter in a string, say): no more searching for matches
            same, pending = pending[:1], pending[1:]
        layouts += 1
        for name, (offset, base, width) in leaves.items():
            picked = gather(records, starts[same] + offset, _SIZES[base] * width)
            columns[name][same] = np.ascontiguousarray(picked).view(_DTYPES[base]).reshape(len(same), width)
    return columns


def _same_layout(buffer: np.ndarray, starts: np.ndarray, reference: int, lengths: list[int]) -> np.ndarray:
    """Mask of the messages whose encapsulation header and every length field equal the reference's."""
    checked = [0, 1, *(position + i for position in lengths for i in range(4))]
    offsets = np.array(checked, dtype=np.int64)
    return (buffer[starts[:, None] + offsets] == buffer[reference + offsets]).all(axis=1)

