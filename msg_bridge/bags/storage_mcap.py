"""The ``mcap`` storage: what ``Reader`` needs of a bag's .mcap files (the ``STORAGES['mcap']`` entry).

``msg_bridge.bags.mcap`` walks one file's records, bounded against corrupt and
hostile bytes; this module turns a bag's files into the storage face the
``Reader`` talks to (``msg_bridge.bags.storage.BagStorage``): messages in
log-time order across files, ``Records`` per chunk for the bulk decoders, the
topics' schemas, the facts rebuilt from the files when there is no
metadata.yaml, and the message count of each file from its index.
"""

from __future__ import annotations

import heapq
import itertools
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from mcap.records import Schema

from msg_bridge.bags import metadata as bag_metadata
from msg_bridge.bags.mcap import MESSAGE_HEADER, BagWarning, ChunkRef, McapFile
from msg_bridge.bags.metadata import BagMetadata, FileInfo, TopicInfo
from msg_bridge.bags.records import BagMessage, Records, gather
from msg_bridge.errors import BagError

__all__ = ['McapBag']


class McapBag:
    """The .mcap files of one bag, opened for reading (``BagStorage`` for ``mcap``)."""

    def __init__(self, paths: list[Path]) -> None:
        self.files = [McapFile(path) for path in paths]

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
