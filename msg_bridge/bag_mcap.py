"""A read-only walk over the records of one MCAP file, chunk by chunk, in numpy.

The ``mcap`` package reads a whole file through its summary, and builds a
Python object per message. ``msg_bridge.bag`` needs two things it does not
give: a file cut short by a crash (no summary, no footer) read up to its last
complete chunk, and the messages of one channel as arrays of offsets into a
decompressed chunk, so the step topic decodes without a Python object per
message. So this module walks the top-level records itself (few: chunks and
their message indexes), keeps each chunk's message index as numpy arrays, and
decompresses a chunk only when asked. Schema and Channel records are parsed
with the ``mcap`` package's record classes. The file is memory-mapped
read-only: nothing here can write into a bag.
"""

from __future__ import annotations

import io
import mmap
import struct
import warnings
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Metadata, Schema

from msg_bridge.errors import BagError

__all__ = ['BagWarning', 'MAGIC', 'ChunkRef', 'McapFile', 'gather', 'MESSAGE_HEADER']

MAGIC = b'\x89MCAP0\r\n'
RECORD = struct.Struct('<BQ')
CHUNK_HEADER = struct.Struct('<QQQI')
MESSAGE_HEADER = 1 + 8 + 2 + 4 + 8 + 8
"""Bytes of a Message record before its data: opcode, length, channel, sequence, log and publish time."""
COMPRESSIONS = ('', 'zstd', 'lz4')


class BagWarning(UserWarning):
    """A bag was read, but not all of it: cut short, a corrupt chunk, or metadata that disagrees."""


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


@dataclass
class ChunkRef:
    """One chunk of a file: its place, its time range and its message index (if written)."""

    file: McapFile
    offset: int
    start_time: int
    end_time: int
    compression: str
    uncompressed_size: int
    crc: int
    data_start: int
    data_length: int
    index: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    """channel id -> (log times, record offsets in the decompressed chunk)."""

    def load(self) -> np.ndarray | None:
        """The decompressed records as uint8, or None (with a BagWarning) when the chunk is corrupt."""
        return self.file.decompress(self)


class McapFile:
    """The records of one .mcap file, found by a single pass over its top level."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            self._handle = open(path, 'rb')
            size = path.stat().st_size
            self._map = mmap.mmap(self._handle.fileno(), 0, access=mmap.ACCESS_READ) if size else b''
        except OSError as error:
            raise BagError(f'{path}: cannot open ({error.strerror})') from None
        self.size = size
        if bytes(self._map[:8]) != MAGIC:
            self.close()
            raise BagError(f'{path}: not an MCAP file (bad magic)')
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.chunks: list[ChunkRef] = []
        self.loose: list[int] = []  # offsets of Message records outside chunks
        self.metadata: dict[str, dict[str, str]] = {}
        self.complete = False
        self._scan()
        if not self.complete:
            self._channels_from_chunks()

    def close(self) -> None:
        if isinstance(self._map, mmap.mmap):
            self._map.close()
        self._handle.close()

    @property
    def buffer(self) -> np.ndarray:
        return np.frombuffer(self._map, dtype=np.uint8) if self.size else np.empty(0, np.uint8)

    def _warn(self, text: str) -> None:
        warnings.warn(f'{self.path}: {text}', BagWarning, stacklevel=4)

    def _scan(self) -> None:
        position, size, data = 8, self.size, self._map
        while position + RECORD.size <= size:
            opcode, length = RECORD.unpack_from(data, position)
            body, end = position + RECORD.size, position + RECORD.size + length
            if end > size:
                break
            if opcode == Opcode.FOOTER:
                self.complete = True
                return
            self._record(opcode, body, end, position)
            position = end
        chunks = len(self.chunks)
        self._warn(f'ends without a footer at byte {position} of {size} (recording cut short?); '
                   f'read {chunks} complete chunk{"s" * (chunks != 1)}')

    def _stream(self, body: int, end: int) -> ReadDataStream:
        return ReadDataStream(io.BytesIO(self._map[body:end]))

    def _record(self, opcode: int, body: int, end: int, position: int) -> None:
        if opcode == Opcode.CHUNK:
            self.chunks.append(self._chunk(body, end, position))
        elif opcode == Opcode.MESSAGE_INDEX and self.chunks:
            self._message_index(self.chunks[-1], body, end)
        elif opcode == Opcode.SCHEMA:
            self._add_schema(Schema.read(self._stream(body, end)))
        elif opcode == Opcode.CHANNEL:
            self._add_channel(Channel.read(self._stream(body, end)))
        elif opcode == Opcode.MESSAGE:
            self.loose.append(position)
        elif opcode == Opcode.METADATA:
            record = Metadata.read(self._stream(body, end))
            self.metadata[record.name] = record.metadata

    def _add_schema(self, schema: Schema) -> None:
        self.schemas.setdefault(schema.id, schema)

    def _add_channel(self, channel: Channel) -> None:
        self.channels.setdefault(channel.id, channel)

    def _chunk(self, body: int, end: int, position: int) -> ChunkRef:
        start_time, end_time, uncompressed_size, crc = CHUNK_HEADER.unpack_from(self._map, body)
        cursor = body + CHUNK_HEADER.size
        (name_length,) = struct.unpack_from('<I', self._map, cursor)
        compression = bytes(self._map[cursor + 4:cursor + 4 + name_length]).decode(errors='replace')
        cursor += 4 + name_length
        (data_length,) = struct.unpack_from('<Q', self._map, cursor)
        data_start = cursor + 8
        if data_start + data_length > end:
            raise BagError(f'{self.path}: chunk at byte {position} claims {data_length} bytes past its record')
        return ChunkRef(self, position, start_time, end_time, compression, uncompressed_size, crc,
                        data_start, data_length)

    def _message_index(self, chunk: ChunkRef, body: int, end: int) -> None:
        channel, length = struct.unpack_from('<HI', self._map, body)
        count = min(length, end - body - 6) // 16
        entries = np.frombuffer(self._map, dtype='<u8', count=2 * count, offset=body + 6).reshape(count, 2)
        chunk.index[channel] = (entries[:, 0].astype(np.int64), entries[:, 1].astype(np.int64))

    def decompress(self, chunk: ChunkRef) -> np.ndarray | None:
        if chunk.compression not in COMPRESSIONS:
            raise BagError(f'{self.path}: chunk at byte {chunk.offset} uses compression '
                           f'{chunk.compression!r}; supported: zstd, lz4 and none')
        raw = self._map[chunk.data_start:chunk.data_start + chunk.data_length]
        try:
            if chunk.compression == 'zstd':
                raw = zstandard.ZstdDecompressor().decompress(raw, max_output_size=chunk.uncompressed_size)
            elif chunk.compression == 'lz4':
                raw = lz4.frame.decompress(raw)
        except (zstandard.ZstdError, RuntimeError, ValueError) as error:
            self._warn(f'chunk at byte {chunk.offset} is corrupt ({chunk.compression}: {error}); skipped')
            return None
        if len(raw) != chunk.uncompressed_size or (chunk.crc and zlib.crc32(raw) != chunk.crc):
            self._warn(f'chunk at byte {chunk.offset} is corrupt (size or CRC mismatch); skipped')
            return None
        return np.frombuffer(raw, dtype=np.uint8)

    def scan_chunk(self, records: np.ndarray) -> tuple[np.ndarray, list[tuple[int, int, int]]]:
        """Offsets of the Message records in a decompressed chunk, and the other records.

        Used when a chunk has no message index (the writer skipped it) and to find
        the Schema and Channel records inside chunks; a Python loop over records.
        """
        data = records.tobytes()
        messages, others = [], []
        position = 0
        while position + RECORD.size <= len(data):
            opcode, length = RECORD.unpack_from(data, position)
            end = position + RECORD.size + length
            if end > len(data):
                break
            if opcode == Opcode.MESSAGE:
                messages.append(position)
            else:
                others.append((opcode, position + RECORD.size, end))
            position = end
        for opcode, body, end in others:
            stream = ReadDataStream(io.BytesIO(data[body:end]))
            if opcode == Opcode.SCHEMA:
                self._add_schema(Schema.read(stream))
            elif opcode == Opcode.CHANNEL:
                self._add_channel(Channel.read(stream))
        return np.array(messages, dtype=np.int64), others

    def _channels_from_chunks(self) -> None:
        """Without a summary, channels are only defined inside the chunks: read them all once."""
        for chunk in self.chunks:
            records = chunk.load()
            if records is not None:
                self.scan_chunk(records)

