"""The reader of rosbag2 MCAP bags: files, metadata and messages in log-time order (DESIGN rule 7).

The reader takes any rosbag2 MCAP bag (Humble's metadata version 5 to
Jazzy's 9, or a bare ``.mcap``), in log-time order across split files, with
topic and time filters. A bag cut short by a crash (no footer, no
metadata.yaml) is read to its last complete chunk with a ``BagWarning``; so is
a bag with corrupt chunks or records (``msg_bridge.bags.mcap`` checks every
size and offset before using it, and counts what it skips). No ROS import:
data comes out as CDR bytes; ``msg_bridge.bags.steps`` decodes the step topic
in bulk through ``records`` (``msg_bridge.bags.records``).
"""

from __future__ import annotations

import heapq
import itertools
import re
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.records import Schema

from msg_bridge.bags import metadata as bag_metadata
from msg_bridge.bags.mcap import MESSAGE_HEADER, BagWarning, ChunkRef, McapFile
from msg_bridge.bags.metadata import METADATA_FILE, BagMetadata, FileInfo, TopicInfo
from msg_bridge.bags.records import Records, gather
from msg_bridge.errors import BagError

__all__ = ['BagWarning', 'BagMessage', 'Reader']

_FILE_INDEX = re.compile(r'_(\d+)\.mcap$')


@dataclass(frozen=True)
class BagMessage:
    """One recorded message, still serialized (times in nanoseconds)."""

    topic: str
    type: str
    log_time: int
    publish_time: int
    data: bytes
    sequence: int = 0


def _natural_key(path: Path) -> tuple[int, str]:
    match = _FILE_INDEX.search(path.name)
    return (int(match.group(1)) if match else -1, path.name)


def _warn(text: str) -> None:
    warnings.warn(text, BagWarning, stacklevel=3)


class Reader:
    """Read a rosbag2 MCAP bag (directory) or a bare .mcap file; a context manager.

    :raises BagError: for a missing path, a non-MCAP storage, or a listed file that is absent.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.files: list[McapFile] = []
        self.yaml: BagMetadata | None = None
        self.state = 'new'

    def __enter__(self) -> Reader:
        self.open()
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def _file_paths(self) -> list[Path]:
        path = self.path
        if path.is_file():
            return [path]
        if not path.is_dir():
            raise BagError(f'{path}: no such bag (neither a bag directory nor an .mcap file)')
        present = sorted(path.glob('*.mcap'), key=_natural_key)
        if not (path / METADATA_FILE).is_file():
            if not present:
                raise BagError(f'{path}: not a bag (no {METADATA_FILE} and no .mcap files)')
            _warn(f'{path}: no {METADATA_FILE} (recording cut short?); reading {len(present)} .mcap files')
            return present
        self.yaml = bag_metadata.load(path / METADATA_FILE)
        return self._listed_paths(present)

    def _listed_paths(self, present: list[Path]) -> list[Path]:
        meta, metadata_path = self.yaml, self.path / METADATA_FILE
        if meta.storage_identifier != 'mcap':
            raise BagError(f'{metadata_path}: storage {meta.storage_identifier!r}; only mcap bags are read')
        if meta.compression_mode.lower() == 'file':
            raise BagError(f'{metadata_path}: file compression ({meta.compression_format}) is not supported; '
                           'decompress the files or record with chunk compression')
        for outside in (name for name in meta.relative_file_paths if Path(name).name != name or name in ('.', '..')):
            raise BagError(f'{metadata_path}: lists {outside[:200]!r}, not a file name in the bag directory')
        listed = [self.path / name for name in meta.relative_file_paths]
        for missing in (p for p in listed if not p.is_file()):
            raise BagError(f'{metadata_path}: lists {missing.name}, which is not in {self.path}')
        for extra in sorted(set(present) - set(listed)):
            _warn(f'{metadata_path}: does not list {extra.name}; it is not read')
        return listed

    def open(self) -> None:
        if self.state != 'new':
            raise BagError(f'{self.path}: reader already {self.state}')
        self.files = [McapFile(p) for p in self._file_paths()]
        self.state = 'open'
        if self.yaml is not None:
            self._check_counts()

    def close(self) -> None:
        for file in self.files:
            file.close()
        self.state = 'closed'

    @property
    def skipped(self) -> int:
        """Chunks and records left out so far because they were corrupt (each warned about)."""
        return sum(len(file.skipped) for file in self.files)

    def _check_open(self) -> None:
        if self.state != 'open':
            raise BagError(f'{self.path}: reader is {self.state}, not open')

    def _check_counts(self) -> None:
        for entry, file in zip(self.yaml.files, self.files):
            counted = _message_count(file)
            if entry.message_count and counted is not None and counted != entry.message_count:
                _warn(f'{self.path / METADATA_FILE}: says {entry.message_count} messages in {entry.path}, '
                      f'the file holds {counted}')

    @property
    def topics(self) -> dict[str, TopicInfo]:
        """Every topic, from metadata.yaml when there is one, else from the files' channels."""
        return {topic.name: topic for topic in self.metadata().topics}

    def metadata(self) -> BagMetadata:
        """The bag's facts: metadata.yaml if present, else rebuilt from the files."""
        self._check_open()
        if self.yaml is not None:
            return self.yaml
        return _rebuild_metadata(self.files)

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

    def records(self, topics: Iterable[str] | None = None, start: int | None = None,
                end: int | None = None) -> Iterator[Records]:
        """The messages on ``topics`` (all if None) in [start, end) ns, as arrays over each decompressed chunk.

        The public face of the bulk path (``read_steps``, the dataset spec): one ``Records`` per chunk that
        holds a wanted message, in chunk start-time order, then one per file for messages outside chunks.
        Within one, messages are in record order; sort by ``log_time`` (stably) for log-time order. A corrupt
        chunk is left out with a ``BagWarning`` and counted in ``skipped``.
        """
        self._check_open()
        wanted = set(topics) if topics is not None else None
        for chunk in self._chunks(wanted, start, end):
            records = chunk.load()
            if records is not None:
                found = _records(chunk.file, records, _chunk_offsets(chunk, records, _channel_ids(chunk.file, wanted)),
                                 wanted, start, end)
                if len(found):
                    yield found
        for file in self.files:
            found = _records(file, file.buffer, np.array(file.loose, dtype=np.int64), wanted, start, end)
            if len(found):
                yield found

    def schema(self, topic: str) -> Schema | None:
        """The schema a topic's messages were recorded with (the first file's), or None when it has none."""
        self._check_open()
        for file in self.files:
            for channel in file.channels.values():
                if channel.topic == topic:
                    return file.schemas.get(channel.schema_id)
        return None

    def messages(self, topics: Iterable[str] | None = None, start: int | None = None,
                 end: int | None = None) -> Iterator[BagMessage]:
        """Messages in log-time order across files, on ``topics`` (all if None), in [start, end) ns."""
        self._check_open()
        wanted = set(topics) if topics is not None else None
        heap: list[tuple[int, int, BagMessage]] = []
        order = itertools.count()
        for file in self.files:
            for message in _loose_messages(file, wanted, start, end):
                heapq.heappush(heap, (message.log_time, next(order), message))
        chunks = self._chunks(wanted, start, end)
        position = 0
        while position < len(chunks) or heap:
            while position < len(chunks) and (not heap or chunks[position].start_time <= heap[0][0]):
                for message in _chunk_messages(chunks[position], wanted, start, end):
                    heapq.heappush(heap, (message.log_time, next(order), message))
                position += 1
            if heap:
                yield heapq.heappop(heap)[2]

    def decoded(self, topics: Iterable[str] | None = None, start: int | None = None,
                end: int | None = None) -> Iterator[tuple[BagMessage, object]]:
        """Messages with their decoded value, for any type, by ``mcap_ros2`` from the embedded schemas."""
        from mcap_ros2.decoder import DecoderFactory

        factory = DecoderFactory()
        decoders = {}
        for message in self.messages(topics, start, end):
            decoder = decoders.get(message.topic)
            if decoder is None:
                decoder = decoders[message.topic] = _decoder(factory, self.schema(message.topic), message.topic,
                                                             self.path)
            try:
                value = decoder(message.data)
            except Exception as error:  # noqa: BLE001 -- mcap_ros2 raises anything on bytes of another layout
                raise BagError(f'{self.path}: {message.topic} message at {message.log_time} does not decode as '
                               f'{message.type} ({type(error).__name__}: {error})') from None
            yield message, value


def _decoder(factory, schema, topic: str, path: Path):
    """The mcap_ros2 decoder of a topic's embedded schema.

    :raises BagError: when the topic has none, or its text does not parse.
    """
    try:
        decoder = factory.decoder_for('cdr', schema) if schema is not None else None
    except Exception as error:  # noqa: BLE001 -- the schema text is input, its parser raises anything on it
        raise BagError(f'{path}: topic {topic}: its ros2msg schema does not parse ({error})') from None
    if decoder is None:
        raise BagError(f'{path}: topic {topic} has no ros2msg schema to decode it')
    return decoder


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
        _warn(f'{error}; the topic is read with default QoS')
        return []
