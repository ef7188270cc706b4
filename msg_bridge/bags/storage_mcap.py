"""The ``mcap`` storage: a bag's .mcap files read and written (the ``STORAGES['mcap']`` entry).

``msg_bridge.bags.mcap`` walks one file's records, bounded against corrupt and
hostile bytes; ``McapBag`` turns a bag's files into the storage face the
``Reader`` talks to (``msg_bridge.bags.storage.BagStorage``): messages in
log-time order across files, ``Records`` per chunk for the bulk decoders, the
topics' schemas, the facts rebuilt from the files when there is no
metadata.yaml, and the message count of each file from its index.
``McapFileWriter`` writes one file for the ``Writer`` (``FileWriter``) with the
``mcap`` package: profile ``ros2``, ``ros2msg`` schemas, chunked and indexed,
and a ``rosbag2`` metadata record; after a failed disk it ends the file at the
last byte known to be there.
"""

from __future__ import annotations

import heapq
import itertools
import warnings
from collections.abc import Iterator
from contextlib import suppress
from pathlib import Path

import numpy as np
import yaml
from mcap.data_stream import RecordBuilder
from mcap.records import Channel, DataEnd, Footer, Schema
from mcap.writer import MCAP0_MAGIC, CompressionType
from mcap.writer import Writer as McapWriter

from msg_bridge.bags import metadata as bag_metadata
from msg_bridge.bags.mcap import MESSAGE_HEADER, BagWarning, ChunkRef, McapFile
from msg_bridge.bags.metadata import BagMetadata, FileInfo, TopicInfo
from msg_bridge.bags.records import BagMessage, Records, gather
from msg_bridge.errors import BagError

__all__ = ['COMPRESSIONS', 'McapBag', 'McapFileWriter']

COMPRESSIONS = {'none': CompressionType.NONE, 'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4}
LIBRARY = 'ros2_rl msg_bridge.bags'


class McapBag:
    """The .mcap files of one bag, opened for reading (``BagStorage`` for ``mcap``)."""

    def __init__(self, paths: list[Path]) -> None:
        self.files: list[McapFile] = []
        try:
            for path in paths:
                self.files.append(McapFile(path))
        except BagError:  # a file that does not open: the ones opened before it are closed, not left to the GC
            self.close()
            raise

    @property
    def paths(self) -> list[Path]:
        return [file.path for file in self.files]

    def close(self) -> None:
        for file in self.files:
            file.close()

    @property
    def skipped(self) -> list[str]:
        """``<file>: <why>`` for every chunk or record left out so far (each warned about)."""
        return [f'{file.path}: {text}' for file in self.files for text in file.skipped.values()]

    def message_counts(self) -> list[int | None]:
        """Each file's message count from its indexes (None where a chunk has no index)."""
        return [_message_count(file) for file in self.files]

    def metadata(self) -> BagMetadata:
        return _rebuild_metadata(self.files)

    def schema(self, topic: str) -> Schema | None:
        for file in self.files:
            for channel in file.channels.values():
                if channel.topic == topic:
                    return file.schemas.get(channel.schema_id)
        return None

    def _chunks(self, topics: set[str] | None, start: int | None, end: int | None) -> list[ChunkRef]:
        chosen = []
        for file in self.files:
            wanted = _channel_ids(file, topics)
            for chunk in file.chunks:
                if (start is not None and chunk.end_time < start) or (end is not None and chunk.start_time >= end):
                    continue
                if chunk.index and wanted is not None and not wanted & chunk.index.keys():
                    continue
                chosen.append(chunk)
        return sorted(chosen, key=lambda c: c.start_time)

    def records(self, topics: set[str] | None, start: int | None, end: int | None) -> Iterator[Records]:
        """One ``Records`` per chunk holding a wanted message (start-time order), then one per file outside."""
        for chunk in self._chunks(topics, start, end):
            records = chunk.load()
            if records is not None:
                found = _records(chunk.file, records, _chunk_offsets(chunk, records, _channel_ids(chunk.file, topics)),
                                 topics, start, end)
                if len(found):
                    yield found
        for file in self.files:
            found = _records(file, file.buffer, np.array(file.loose, dtype=np.int64), topics, start, end)
            if len(found):
                yield found

    def messages(self, topics: set[str] | None, start: int | None, end: int | None) -> Iterator[BagMessage]:
        """Messages in log-time order across files: chunks merged by start time, one decompressed at a time."""
        heap: list[tuple[int, int, BagMessage]] = []
        order = itertools.count()
        for file in self.files:
            for message in _loose_messages(file, topics, start, end):
                heapq.heappush(heap, (message.log_time, next(order), message))
        chunks = self._chunks(topics, start, end)
        position = 0
        while position < len(chunks) or heap:
            while position < len(chunks) and (not heap or chunks[position].start_time <= heap[0][0]):
                for message in _chunk_messages(chunks[position], topics, start, end):
                    heapq.heappush(heap, (message.log_time, next(order), message))
                position += 1
            if heap:
                yield heapq.heappop(heap)[2]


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


class McapFileWriter:
    """One .mcap file being written (``FileWriter`` for ``mcap``); a failed write raises OSError."""

    def __init__(self, path: Path, compression: str, chunk_size: int) -> None:
        self.path = path
        self._stream = _Output(path)
        try:
            self._mcap = McapWriter(self._stream, chunk_size=chunk_size, compression=COMPRESSIONS[compression])
            self._mcap.start(profile='ros2', library=LIBRARY)
        except OSError:
            self.abort()
            path.unlink(missing_ok=True)
            raise
        self._channels: dict[str, int] = {}
        self._records: dict[str, tuple[Schema, Channel]] = {}  # per topic, to end the file after a failure

    @property
    def position(self) -> int:
        """Bytes handed to the file so far; it moves when a chunk goes out."""
        return self._stream.position

    def add_topic(self, topic: TopicInfo, definition: str) -> None:
        encoded = definition.encode()
        schema = self._mcap.register_schema(topic.type, 'ros2msg', encoded)
        qos = yaml.safe_dump(topic.offered_qos_profiles, sort_keys=False, default_flow_style=False)
        channel_metadata = {'offered_qos_profiles': qos, 'topic_type_hash': topic.type_description_hash}
        channel = self._mcap.register_channel(topic.name, topic.serialization_format, schema, channel_metadata)
        self._channels[topic.name] = channel
        self._records[topic.name] = (Schema(schema, encoded, 'ros2msg', topic.type),
                                     Channel(channel, topic.name, topic.serialization_format, channel_metadata,
                                             schema))

    def write(self, topic: str, data: bytes, log_time: int, publish_time: int, sequence: int) -> None:
        self._mcap.add_message(self._channels[topic], log_time, data, publish_time, sequence)

    def flush(self) -> None:
        """Close the chunk in progress."""
        self._mcap.flush()

    def commit(self) -> int:
        """Push what was written to the file; the offset up to which it is there."""
        self._stream.flush()
        return self._stream.tell()

    def finish(self, metadata: BagMetadata) -> None:
        """End the file: the bag's facts as rosbag2's metadata record, the summary and the footer."""
        self._mcap.add_metadata('rosbag2', {
            'serialized_metadata': bag_metadata.dump(metadata), 'ROS_DISTRO': metadata.ros_distro,
        })
        self._mcap.finish()
        self._stream.close()

    def abort(self) -> None:
        """Let the file go after a failed write (flushing its buffer may fail again)."""
        with suppress(OSError):
            self._stream.close()

    def end_at(self, offset: int, topics: list[str]) -> None:
        """Cut the aborted file back to ``offset`` and end it there, with the schemas and channels of ``topics``."""
        with open(self.path, 'r+b') as stream:
            stream.truncate(offset)
            stream.seek(offset)
            kept = [name for name in topics if name in self._records]
            stream.write(_end_of_file([record for name in kept for record in self._records[name]]))


def _channel_ids(file: McapFile, topics: set[str] | None) -> set[int] | None:
    if topics is None:
        return None
    return {cid for cid, channel in file.channels.items() if channel.topic in topics}


def _message_count(file: McapFile) -> int | None:
    if any(not chunk.index for chunk in file.chunks):
        return None
    return len(file.loose) + sum(len(times) for chunk in file.chunks for times, _ in chunk.index.values())


def _type_of(file: McapFile, channel_id: int) -> tuple[str, str]:
    channel = file.channels.get(channel_id)
    if channel is None:
        return '', ''
    schema = file.schemas.get(channel.schema_id)
    return channel.topic, schema.name if schema is not None else ''


def _message_fields(records: np.ndarray, offsets: np.ndarray):
    """Channel ids, sequences, log times, publish times, data starts and lengths of Message records."""
    head = gather(records, offsets, MESSAGE_HEADER)
    length = head[:, 1:9].copy().view('<u8').ravel().astype(np.int64)
    channel = head[:, 9:11].copy().view('<u2').ravel()
    sequence = head[:, 11:15].copy().view('<u4').ravel()
    log_time = head[:, 15:23].copy().view('<u8').ravel().astype(np.int64)
    publish_time = head[:, 23:31].copy().view('<u8').ravel().astype(np.int64)
    return channel, sequence, log_time, publish_time, offsets + MESSAGE_HEADER, length - (MESSAGE_HEADER - 9)


def _records(file: McapFile, buffer: np.ndarray, offsets: np.ndarray, topics: set[str] | None,
             start: int | None, end: int | None) -> Records:
    """The Message records at ``offsets`` (checked ones) of ``buffer``, on ``topics``, in [start, end)."""
    found = Records(file.path, buffer, {cid: entry.topic for cid, entry in file.channels.items()},
                    *_message_fields(buffer, offsets))
    keep = np.ones(len(found), dtype=bool)
    if topics is not None:
        keep &= np.isin(found.channel, [cid for cid, name in found.topics.items() if name in topics])
    if start is not None:
        keep &= found.log_time >= start
    if end is not None:
        keep &= found.log_time < end
    return found if keep.all() else found.where(keep)


def _chunk_offsets(chunk: ChunkRef, records: np.ndarray, wanted: set[int] | None) -> np.ndarray:
    """Message record offsets of the wanted channels (all if None), in record order, checked."""
    return chunk.file.message_offsets(chunk, records, wanted)


def _messages(file: McapFile, found: Records) -> list[BagMessage]:
    """One BagMessage per record, in log-time order."""
    raw = found.buffer.tobytes() if len(found) > 8 else None
    messages = []
    for row in np.argsort(found.log_time, kind='stable'):
        topic, type_name = _type_of(file, int(found.channel[row]))
        begin, size = int(found.start[row]), int(found.size[row])
        data = raw[begin:begin + size] if raw is not None else found.buffer[begin:begin + size].tobytes()
        messages.append(BagMessage(topic, type_name, int(found.log_time[row]), int(found.publish_time[row]), data,
                                   int(found.sequence[row])))
    return messages


def _chunk_messages(chunk: ChunkRef, topics: set[str] | None, start: int | None,
                    end: int | None) -> list[BagMessage]:
    records = chunk.load()
    if records is None:
        return []
    offsets = _chunk_offsets(chunk, records, _channel_ids(chunk.file, topics))
    return _messages(chunk.file, _records(chunk.file, records, offsets, topics, start, end))


def _loose_messages(file: McapFile, topics: set[str] | None, start: int | None, end: int | None):
    offsets = np.array(file.loose, dtype=np.int64)
    return _messages(file, _records(file, file.buffer, offsets, topics, start, end))


def _rebuild_metadata(files: list[McapFile]) -> BagMetadata:
    """Bag facts from the files alone (no metadata.yaml): counts from the message indexes."""
    meta = BagMetadata(ros_distro='')
    topics: dict[str, TopicInfo] = {}
    for file in files:
        stored = file.metadata.get('rosbag2', {})
        meta.ros_distro = meta.ros_distro or stored.get('ROS_DISTRO', '')
        counts: dict[int, int] = {}
        for chunk in file.chunks:
            for cid, (times, _) in chunk.index.items():
                counts[cid] = counts.get(cid, 0) + len(times)
        for cid, channel in file.channels.items():
            topic_name, type_name = _type_of(file, cid)
            topic = topics.setdefault(topic_name, TopicInfo(
                topic_name, type_name, channel.message_encoding, _offered_qos(file, channel),
                channel.metadata.get('topic_type_hash', ''),
            ))
            topic.message_count += counts.get(cid, 0)
        start = min((c.start_time for c in file.chunks), default=0)
        stop = max((c.end_time for c in file.chunks), default=0)
        meta.files.append(FileInfo(file.path.name, start, stop - start, sum(counts.values())))
    meta.topics = list(topics.values())
    meta.message_count = sum(entry.message_count for entry in meta.files)
    used = [entry for entry in meta.files if entry.message_count]
    if used:
        meta.starting_time = min(entry.starting_time for entry in used)
        meta.duration = max(entry.starting_time + entry.duration for entry in used) - meta.starting_time
    return meta


def _offered_qos(file: McapFile, channel) -> list[dict]:
    """A channel's recorded QoS profiles; none (with a warning) when they do not parse."""
    try:
        return bag_metadata.normalize_qos(channel.metadata.get('offered_qos_profiles', ''),
                                          f'{file.path}: channel {channel.topic}')
    except BagError as error:
        warnings.warn(f'{error}; the topic is read with default QoS', BagWarning, stacklevel=3)
        return []
