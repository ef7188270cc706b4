"""The rosbag2 bag writer: a directory with metadata.yaml and split, chunked MCAP files.

Kept apart from the reader (``msg_bridge.bags.reader``) so writing and reading can
change independently; ``msg_bridge.bags`` re-exports ``Writer``.
No ROS import: data goes in as CDR bytes.

A full or failing disk must not cost what was already written. The writer
remembers what has surely reached the file (the offset after the last chunk it
pushed out, and the counts up to there) and keeps a small reserve file in the
bag directory. When a write fails (ENOSPC, EIO, EFBIG, ...) it frees the
reserve, cuts the .mcap file back to that offset, ends it with a footer (so
rosbags and our reader both open it), writes ``metadata.yaml`` for exactly
those messages, and raises one BagError that says so; it takes no more.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

import yaml
from mcap.data_stream import RecordBuilder
from mcap.records import Channel, DataEnd, Footer, Schema
from mcap.writer import MCAP0_MAGIC, CompressionType
from mcap.writer import Writer as McapWriter

from msg_bridge.bags import metadata as bag_metadata
from msg_bridge.bags.metadata import METADATA_FILE, BagMetadata, FileInfo, TopicInfo
from msg_bridge.bags.schema import message_definition, type_hash
from msg_bridge.errors import BagError
from msg_bridge.outputs import describe_write_error

__all__ = ['Writer', 'COMPRESSIONS']

COMPRESSIONS = {'none': CompressionType.NONE, 'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4}
ROS_DISTRO = 'jazzy'
LIBRARY = 'ros2_rl msg_bridge.bags'
RESERVE_FILE = '.ros2_rl-reserve'
RESERVE_BYTES = 256 << 10
"""Room kept for ending a bag on a full disk: a footer and metadata.yaml (a few kB per topic or file)."""


def _copy(metadata: BagMetadata) -> BagMetadata:
    """A snapshot of the counts: topic and file entries copied, their QoS lists shared."""
    return dataclasses.replace(metadata, topics=[dataclasses.replace(t) for t in metadata.topics],
                               files=[dataclasses.replace(f) for f in metadata.files])


def _end_of_file(records: list[Schema | Channel]) -> bytes:
    """The schemas and channels again, DataEnd and a Footer without a summary (readers scan the data section).

    The channels were written inside chunks; repeated at the top level, a reader
    that looks for them there (as it does in a summary) finds them too.
    """
    builder = RecordBuilder()
    for record in records:
        record.write(builder)
    DataEnd(data_section_crc=0).write(builder)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
    return builder.end() + MCAP0_MAGIC


class _Output:
    """The .mcap file as the MCAP writer sees it; bytes counted, so ``tell`` makes no system call."""

    def __init__(self, path: Path) -> None:
        self._file = open(path, 'wb')
        self.position = 0

    def write(self, data: bytes) -> int:
        self._file.write(data)
        self.position += len(data)
        return len(data)

    def tell(self) -> int:
        return self.position

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        self._file.close()


class Writer:
    """Write a rosbag2 bag directory; a context manager, closed (metadata written) on exit.

    States: ``new``, ``open``, ``closed``, and ``failed`` once the disk refused a write:
    the bag is then closed with what had reached the disk (``metadata`` describes
    exactly that), and ``error`` says so.

    :param path: the bag directory; it must not exist or be empty (a bag is never overwritten).
    :param compression: chunk compression, ``zstd``, ``lz4`` or ``none``.
    :param max_file_size: start a new .mcap file once one reaches this many bytes (0: never).
    :param max_duration: start a new .mcap file once one spans this many seconds (0: never).
    """

    def __init__(self, path: str | Path, *, compression: str = 'zstd', chunk_size: int = 1 << 20,
                 max_file_size: int = 0, max_duration: float = 0.0,
                 custom_data: dict[str, str] | None = None) -> None:
        if compression not in COMPRESSIONS:
            raise BagError(f'{path}: compression {compression!r} unknown; use one of {", ".join(COMPRESSIONS)}')
        self.path = Path(path)
        self.compression = compression
        self.chunk_size = chunk_size
        self.max_file_size = max_file_size
        self.max_duration_ns = int(max_duration * 1e9)
        self.metadata = BagMetadata(custom_data=dict(custom_data or {}), ros_distro=ROS_DISTRO)
        self._topics: dict[str, TopicInfo] = {}
        self._definitions: dict[str, str] = {}
        self._channels: dict[str, int] = {}
        self._records: dict[str, tuple[Schema, Channel]] = {}  # per topic, as in the current file
        self._mcap: McapWriter | None = None
        self._stream: _Output | None = None
        self._file: FileInfo | None = None
        self._file_end = 0
        self._committed = _copy(self.metadata)
        self._committed_offset = 0
        self.error: BagError | None = None
        self.state = 'new'

    def __enter__(self) -> Writer:
        self.open()
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def open(self) -> None:
        """:raises BagError: when the directory is taken or cannot be written."""
        if self.state != 'new':
            raise BagError(f'{self.path}: writer already {self.state}')
        if self.path.exists() and (not self.path.is_dir() or any(self.path.iterdir())):
            raise BagError(f'{self.path}: exists and is not an empty directory; a bag is never overwritten')
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            (self.path / RESERVE_FILE).write_bytes(bytes(RESERVE_BYTES))
        except OSError as error:
            self._release_reserve()
            with suppress(OSError):
                self.path.rmdir()  # only if empty: leave nothing behind a bag that never started
            raise BagError(describe_write_error(error, self.path, 'bag') + '; the bag was not started') from None
        self.state = 'open'
        with self._disk():
            self._open_file()

    def _check_open(self) -> None:
        if self.state != 'open':
            raise BagError(f'{self.path}: writer is {self.state}, not open')

    @contextmanager
    def _disk(self) -> Iterator[None]:
        """Turn a failed write into a bag closed with what reached the disk, and one BagError."""
        try:
            yield
        except OSError as error:
            self._fail(error)
            raise self.error from None

    def _open_file(self) -> None:
        name = f'{self.path.name}_{len(self.metadata.files)}.mcap'
        self._file = FileInfo(name)
        self._stream = _Output(self.path / name)
        self._mcap = McapWriter(self._stream, chunk_size=self.chunk_size,
                                compression=COMPRESSIONS[self.compression])
        self._mcap.start(profile='ros2', library=LIBRARY)
        self.metadata.files.append(self._file)
        self._channels = {}
        for topic in self._topics.values():
            self._register(topic)
        self._commit()

    def _commit(self) -> None:
        """Push what the MCAP writer has written to the file, and remember it as safe."""
        self._stream.flush()
        self._committed_offset = self._stream.tell()
        self._committed = _copy(self.metadata)

    def _register(self, topic: TopicInfo) -> None:
        definition = self._definitions[topic.name].encode()
        schema = self._mcap.register_schema(topic.type, 'ros2msg', definition)
        qos = yaml.safe_dump(topic.offered_qos_profiles, sort_keys=False, default_flow_style=False)
        channel_metadata = {'offered_qos_profiles': qos, 'topic_type_hash': topic.type_description_hash}
        channel = self._mcap.register_channel(topic.name, topic.serialization_format, schema, channel_metadata)
        self._channels[topic.name] = channel
        self._records[topic.name] = (Schema(schema, definition, 'ros2msg', topic.type),
                                     Channel(channel, topic.name, topic.serialization_format, channel_metadata,
                                             schema))

    def add_topic(self, name: str, type_name: str, qos_profiles: list[dict] | None = None,
                  definition: str | None = None) -> None:
        """Declare a topic before writing to it; its definition defaults to the installed .msg files.

        :raises BagError: when the topic exists with another type, or the type is not installed.
        """
        self._check_open()
        known = self._topics.get(name)
        if known is not None:
            if known.type != type_name:
                raise BagError(f'{self.path}: topic {name} is {known.type}, cannot add it as {type_name}')
            return
        self._definitions[name] = message_definition(type_name) if definition is None else definition
        topic = TopicInfo(name, type_name, 'cdr', list(qos_profiles or []), type_hash(type_name))
        self._topics[name] = topic
        self.metadata.topics.append(topic)
        with self._disk():
            self._register(topic)

    @property
    def topics(self) -> dict[str, TopicInfo]:
        return dict(self._topics)

    def write(self, topic: str, data: bytes, log_time: int, publish_time: int | None = None,
              sequence: int = 0) -> None:
        """Append one CDR-serialized message received at ``log_time`` (ns since the epoch)."""
        self._check_open()
        if topic not in self._topics:
            raise BagError(f'{self.path}: topic {topic} was not added; call add_topic first')
        if self._file.message_count and self._due_split(log_time):
            self.split()
        position = self._stream.position
        try:  # not `with self._disk()`: this is the per-message path
            self._mcap.add_message(self._channels[topic], log_time, data,
                                   log_time if publish_time is None else publish_time, sequence)
            self._count(topic, log_time)
            if self._stream.position != position:  # a chunk went out, this message in it
                self._commit()
        except OSError as error:
            self._fail(error)
            raise self.error from None

    def _due_split(self, log_time: int) -> bool:
        if self.max_file_size and self._stream.tell() >= self.max_file_size:
            return True
        return bool(self.max_duration_ns) and log_time - self._file.starting_time >= self.max_duration_ns

    def _count(self, topic: str, log_time: int) -> None:
        entry, bag = self._file, self.metadata
        if not entry.message_count:
            entry.starting_time = log_time
            self._file_end = log_time
        entry.starting_time = min(entry.starting_time, log_time)
        self._file_end = max(self._file_end, log_time)
        entry.duration = self._file_end - entry.starting_time
        entry.message_count += 1
        self._topics[topic].message_count += 1
        if not bag.message_count:
            bag.starting_time = log_time
        end = max(bag.starting_time + bag.duration, log_time)
        bag.starting_time = min(bag.starting_time, log_time)
        bag.duration = end - bag.starting_time
        bag.message_count += 1

    def flush(self) -> None:
        """Close the chunk in progress and push it to the file, so a crash after this loses nothing."""
        self._check_open()
        with self._disk():
            self._mcap.flush()
            self._commit()

    def split(self) -> None:
        """Close the current .mcap file and continue in a new one."""
        self._check_open()
        with self._disk():
            self._close_file()
            self._open_file()

    def _close_file(self) -> None:
        self._mcap.flush()
        self._commit()
        self._mcap.add_metadata('rosbag2', {
            'serialized_metadata': bag_metadata.dump(self.metadata), 'ROS_DISTRO': ROS_DISTRO,
        })
        self._mcap.finish()
        self._stream.close()
        self._stream = None
        self._committed = _copy(self.metadata)

    def close(self) -> None:
        """Finish the last file and write ``metadata.yaml``; a second close does nothing.

        :raises BagError: when the disk refused the end of the bag (closed then as on any failed write).
        """
        if self.state != 'open':
            return
        self._release_reserve()
        with self._disk():
            self._close_file()
            self._write_metadata(self.metadata)
        self.state = 'closed'

    def _release_reserve(self) -> None:
        with suppress(FileNotFoundError):
            (self.path / RESERVE_FILE).unlink()

    def _write_metadata(self, metadata: BagMetadata) -> None:
        """Write metadata.yaml whole or not at all: a half-written one would hide the files."""
        target = self.path / METADATA_FILE
        partial = target.with_name(f'.{METADATA_FILE}.partial')
        try:
            partial.write_text(bag_metadata.dump(metadata))
            os.replace(partial, target)
        finally:
            with suppress(FileNotFoundError):
                partial.unlink()

    def _fail(self, error: OSError) -> None:
        """Close the bag with what reached the disk: cut the file back, end it, write metadata.yaml."""
        self.state = 'failed'
        self._release_reserve()
        text = describe_write_error(error, self.path / self._file.path, 'bag')
        try:
            self._end_file()
            self._write_metadata(self._committed)
        except OSError as second:
            text += f'; ending the bag failed too ({describe_write_error(second, self.path, "bag")})'
        else:
            text += f'; {self.path} is closed with the {self._committed.message_count} messages written before'
        self.metadata = self._committed  # what the bag holds
        self.error = BagError(text)

    def _end_file(self) -> None:
        """End the file being written at its last committed offset (or remove it if nothing was)."""
        if self._stream is None:  # it was finished; what failed came after it
            return
        with suppress(OSError):
            self._stream.close()  # flushing its buffer may fail again; the file is cut back below
        self._stream = None
        path = self.path / self._file.path
        if self._file.path not in self._committed.relative_file_paths:  # not even its header got out
            path.unlink(missing_ok=True)
            return
        with open(path, 'r+b') as stream:
            stream.truncate(self._committed_offset)
            stream.seek(self._committed_offset)
            committed = [topic.name for topic in self._committed.topics if topic.name in self._records]
            stream.write(_end_of_file([record for name in committed for record in self._records[name]]))
