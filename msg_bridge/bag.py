"""rosbag2 bags in MCAP: the one writer and reader of ros2_rl (DESIGN rules 2 and 7).

A bag is a directory holding ``metadata.yaml`` (version 9, as Jazzy's
rosbag2 writes it) and ``<name>_<i>.mcap`` files with profile ``ros2``,
``ros2msg`` schemas (the full .msg text with dependencies), ``cdr`` channels,
chunked and indexed by the ``mcap`` package, optionally zstd or lz4
compressed, and a ``rosbag2`` metadata record; so ``ros2 bag info``,
``ros2 bag play``, rosbags and Foxglove open it.

The reader takes any rosbag2 MCAP bag (Humble's metadata version 5 to
Jazzy's 9, or a bare ``.mcap``), in log-time order across split files, with
topic and time filters. A bag cut short by a crash (no footer, no
metadata.yaml) is read to its last complete chunk with a ``BagWarning``.
For the step topic, ``read_steps`` decodes every message into one array of
rows with numpy alone (hand-written: no library decodes CDR in bulk), and
``transitions`` turns a bag into the offline data set fitted-Q and the
replay buffer use. No ROS import: data goes in and out as CDR bytes.
"""

from __future__ import annotations

import heapq
import itertools
import json
import re
import struct
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from msg_bridge import bag_metadata
from msg_bridge.bag_mcap import MESSAGE_HEADER, BagWarning, ChunkRef, McapFile, gather
from msg_bridge.bag_metadata import METADATA_FILE, BagMetadata, FileInfo, TopicInfo
from msg_bridge.bag_writer import COMPRESSIONS, Writer
from msg_bridge.errors import BagError
from msg_bridge.transitions import Transitions, pair_rows

__all__ = [
    'BagWarning',
    'BagMessage',
    'Writer',
    'Reader',
    'StepArrays',
    'read_steps',
    'transitions',
    'env_info',
    'step_rows',
    'STEP_TOPIC',
    'ENV_INFO_TOPIC',
    'COMPRESSIONS',
]

STEP_TOPIC = '/rl/step'  # the same names as msg_bridge.topics, which imports rclpy
ENV_INFO_TOPIC = '/rl/env_info'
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
        schemas = {}
        for file in self.files:
            for channel in file.channels.values():
                schemas.setdefault(channel.topic, file.schemas.get(channel.schema_id))
        for message in self.messages(topics, start, end):
            decoder = decoders.get(message.topic)
            if decoder is None:
                schema = schemas.get(message.topic)
                decoder = factory.decoder_for('cdr', schema) if schema is not None else None
                if decoder is None:
                    raise BagError(f'{self.path}: topic {message.topic} has no ros2msg schema to decode it')
                decoders[message.topic] = decoder
            yield message, decoder(message.data)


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


def _chunk_offsets(chunk: ChunkRef, records: np.ndarray, wanted: set[int] | None) -> np.ndarray:
    """Message record offsets of the wanted channels, in record order."""
    if chunk.index:
        parts = [offsets for cid, (_, offsets) in chunk.index.items() if wanted is None or cid in wanted]
        offsets = np.concatenate(parts) if parts else np.empty(0, np.int64)
        return np.sort(offsets)
    offsets, _ = chunk.file.scan_chunk(records)
    return offsets


def _select(file: McapFile, records: np.ndarray, offsets: np.ndarray, topics: set[str] | None,
            start: int | None, end: int | None) -> Iterator[BagMessage]:
    if not len(offsets):
        return
    channel, sequence, log_time, publish_time, data_start, length = _message_fields(records, offsets)
    keep = np.ones(len(offsets), dtype=bool)
    if start is not None:
        keep &= log_time >= start
    if end is not None:
        keep &= log_time < end
    raw = records.tobytes() if len(offsets) > 8 else None
    for row in np.flatnonzero(keep)[np.argsort(log_time[keep], kind='stable')]:
        topic, type_name = _type_of(file, int(channel[row]))
        if topics is not None and topic not in topics:
            continue
        begin, size = int(data_start[row]), int(length[row])
        data = raw[begin:begin + size] if raw is not None else records[begin:begin + size].tobytes()
        yield BagMessage(topic, type_name, int(log_time[row]), int(publish_time[row]), data, int(sequence[row]))


def _chunk_messages(chunk: ChunkRef, topics: set[str] | None, start: int | None,
                    end: int | None) -> list[BagMessage]:
    records = chunk.load()
    if records is None:
        return []
    wanted = _channel_ids(chunk.file, topics)
    return list(_select(chunk.file, records, _chunk_offsets(chunk, records, wanted), topics, start, end))


def _loose_messages(file: McapFile, topics: set[str] | None, start: int | None, end: int | None):
    offsets = np.array(file.loose, dtype=np.int64)
    return list(_select(file, file.buffer, offsets, topics, start, end))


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
                topic_name, type_name, channel.message_encoding,
                bag_metadata.normalize_qos(channel.metadata.get('offered_qos_profiles', '')),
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


@dataclass(frozen=True)
class StepArrays:
    """Every row of a bag's step topic, as columns (row i came in the message at ``log_time[i]``)."""

    rows: np.ndarray
    """(M, 6 + K + D) float64, laid out as ``codec.step_array``."""
    log_time: np.ndarray
    action_size: int
    message_count: int
    columns: str = field(default='')

    def __len__(self) -> int:
        return len(self.rows)

    @property
    def env_index(self) -> np.ndarray:
        return self.rows[:, 0].astype(np.int64)

    @property
    def episode(self) -> np.ndarray:
        return self.rows[:, 1].astype(np.int64)

    @property
    def step(self) -> np.ndarray:
        return self.rows[:, 2].astype(np.int64)

    @property
    def reward(self) -> np.ndarray:
        return self.rows[:, 3]

    @property
    def terminated(self) -> np.ndarray:
        return self.rows[:, 4] == 1.0

    @property
    def truncated(self) -> np.ndarray:
        return self.rows[:, 5] == 1.0

    @property
    def action(self) -> np.ndarray:
        return self.rows[:, 6:6 + self.action_size]

    @property
    def observation(self) -> np.ndarray:
        return self.rows[:, 6 + self.action_size:]


@dataclass(frozen=True)
class _Layout:
    """The CDR header of one Float64MultiArray step message, parsed once per message size."""

    header: int
    """bytes before the float64 data (encapsulation included)"""
    count: int
    width: int
    columns: str
    significant: np.ndarray
    """mask of header bytes that are not alignment padding (which Fast CDR leaves unset)"""


_STEP_LABEL = re.compile(
    r'^env_index,episode,step,reward,terminated,truncated,action\[(\d+)\],obs\[(\d+)\]$'
)


def _parse_layout(data: bytes, what: str) -> _Layout:
    """Parse the layout part of a Float64MultiArray CDR message, checking it is a step message."""
    if len(data) < 8 or data[:2] != b'\x00\x01':
        raise BagError(f'{what}: not little-endian CDR')
    significant = np.zeros(len(data), dtype=bool)
    significant[:4] = True
    position = 4

    def read_u32() -> int:
        nonlocal position
        position += (-(position - 4)) % 4
        if position + 4 > len(data):
            raise BagError(f'{what}: Float64MultiArray layout runs past the message')
        significant[position:position + 4] = True
        (value,) = struct.unpack_from('<I', data, position)
        position += 4
        return value

    dims = []
    for _ in range(read_u32()):
        size = read_u32()
        label = data[position:position + size - 1].decode(errors='replace')
        significant[position:position + size] = True
        position += size
        dims.append((label, read_u32(), read_u32()))
    if read_u32() != 0:
        raise BagError(f'{what}: layout.data_offset is not 0')
    values = read_u32()
    position += (-(position - 4)) % 8
    if len(dims) != 2 or dims[0][0] != 'env' or _STEP_LABEL.match(dims[1][0]) is None:
        raise BagError(f'{what}: not a step message (layout {[d[0] for d in dims]!r})')
    count, width = dims[0][1], dims[1][1]
    if values != count * width or position + 8 * values != len(data):
        raise BagError(f'{what}: {values} values for a {count} x {width} layout in {len(data)} bytes')
    return _Layout(position, count, width, dims[1][0], significant[:position])


def _step_rows(records: np.ndarray, starts: np.ndarray, size: int, what: str) -> tuple[np.ndarray, list[str]]:
    """Rows of step messages of one size: the header parsed once, the data gathered in one go."""
    layout = _parse_layout(records[starts[0]:starts[0] + size].tobytes(), what)
    same = _same_header(gather(records, starts, layout.header), layout.significant)
    if not same.all():  # rows and columns differ at the same byte size: parse those one by one
        rows, labels = _step_rows(records, starts[same], size, what)
        parts, found = [rows], set(labels)
        for start in starts[~same]:
            more, more_labels = _step_rows(records, np.array([start]), size, what)
            parts.append(more)
            found.update(more_labels)
        return np.vstack(parts), sorted(found)
    payload = gather(records, starts + layout.header, 8 * layout.count * layout.width)
    # Records start anywhere, so the doubles are unaligned: copy bytes first, then view them aligned.
    return np.ascontiguousarray(payload).view('<f8').reshape(-1, layout.width), [layout.columns]


def _same_header(heads: np.ndarray, significant: np.ndarray) -> np.ndarray:
    """Which headers equal the first one in every byte that is not padding.

    Compared eight bytes at a time (uint64 words under a byte mask), the rest byte by byte.
    """
    words = heads.shape[1] // 8 * 8
    mask = np.where(significant[:words], 0xFF, 0).astype(np.uint8).view('<u8')
    packed = heads[:, :words].view('<u8') & mask
    same = (packed == packed[0]).all(axis=1)
    tail = heads[:, words:][:, significant[words:]]
    return same & (tail == tail[0]).all(axis=1)


def step_rows(data: bytes, what: str = 'step message') -> np.ndarray:
    """The (N, 6 + K + D) rows of one CDR step message (``Float64MultiArray``), without rclpy.

    :raises BagError: when the bytes are not a step message.
    """
    layout = _parse_layout(bytes(data), what)
    return np.frombuffer(data, dtype='<f8', offset=layout.header).reshape(layout.count, layout.width)


def _chunk_steps(chunk: ChunkRef, channels: set[int], start: int | None, end: int | None):
    records = chunk.load()
    if records is None:
        return None
    offsets = _chunk_offsets(chunk, records, channels)
    if not chunk.index:
        offsets = offsets[np.isin(_message_fields(records, offsets)[0], list(channels))]
    if not len(offsets):
        return None
    _, _, log_time, _, data_start, length = _message_fields(records, offsets)
    keep = np.ones(len(offsets), dtype=bool)
    if start is not None:
        keep &= log_time >= start
    if end is not None:
        keep &= log_time < end
    return log_time[keep], data_start[keep], length[keep], records


def read_steps(bag: str | Path | Reader, topic: str = STEP_TOPIC, start: int | None = None,
               end: int | None = None, validate: bool = True) -> StepArrays:
    """Decode every step message of a bag into one array of rows, with numpy only.

    Messages of one byte size within a chunk share their layout header, so it is
    parsed once and the float64 data of all of them is gathered at once; rows
    come in log-time order (a stable sort, so rows of one message keep theirs).

    :param validate: check ids, flags and values as ``codec.step_from_array`` does.
    :raises BagError: when the topic is absent, not a step topic, or its columns change.
    """
    if not isinstance(bag, Reader):
        with Reader(bag) as reader:
            return read_steps(reader, topic, start, end, validate)
    times, parts, labels, messages = [], [], set(), 0
    for chunk in bag._chunks({topic}, start, end):
        found = _chunk_steps(chunk, _channel_ids(chunk.file, {topic}), start, end)
        if found is None:
            continue
        log_time, data_start, length, records = found
        for size in np.unique(length):
            group = length == size
            what = f'{chunk.file.path}: {topic} message of {int(size)} bytes'
            rows, columns = _step_rows(records, data_start[group], int(size), what)
            labels.update(columns)
            parts.append(rows)
            times.append(np.repeat(log_time[group], len(rows) // max(int(group.sum()), 1)))
            messages += int(group.sum())
    return _assemble(bag, topic, parts, times, labels, messages, validate)


def _assemble(bag: Reader, topic: str, parts, times, labels: set[str], messages: int, validate: bool) -> StepArrays:
    if not messages:
        if topic not in bag.topics:
            raise BagError(f'{bag.path}: no topic {topic} (topics: {", ".join(sorted(bag.topics)) or "none"})')
        return StepArrays(np.empty((0, 0)), np.empty(0, np.int64), 0, 0)
    if len(labels) != 1:
        raise BagError(f'{bag.path}: {topic} changes its columns: {sorted(labels)}')
    (columns,) = labels
    action_size = int(_STEP_LABEL.match(columns).group(1))
    rows, log_time = np.vstack(parts), np.concatenate(times)
    if len(log_time) > 1 and (np.diff(log_time) < 0).any():  # chunks overlap in time: merge them
        order = np.argsort(log_time, kind='stable')
        rows, log_time = rows[order], log_time[order]
    if validate:
        _validate(rows, action_size, f'{bag.path}: {topic}')
    return StepArrays(rows, log_time, action_size, messages, columns)


def _validate(rows: np.ndarray, action_size: int, what: str) -> None:
    from msg_bridge.contract import step_faults
    from msg_bridge.errors import InvalidMessage

    try:
        step_faults(rows, action_size, what=what).raise_first()
    except InvalidMessage as error:
        raise BagError(str(error)) from None


def transitions(bag: str | Path | Reader, topic: str = STEP_TOPIC) -> Transitions:
    """The offline data set of a bag: every (s, a, r, s', terminated, truncated) its step topic holds."""
    steps = read_steps(bag, topic)
    if not len(steps):
        return Transitions.empty(0)
    return pair_rows(steps.rows, steps.action_size)


def env_info(bag: str | Path | Reader, topic: str = ENV_INFO_TOPIC):
    """The env description (``codec.EnvInfo``) recorded in a bag, or None if it has none."""
    from msg_bridge.bag_schema import decode_string
    from msg_bridge.codec import EnvInfo

    if not isinstance(bag, Reader):
        with Reader(bag) as reader:
            return env_info(reader, topic)
    last = None
    for message in bag.messages([topic]):
        last = message
    if last is None:
        return None
    text = decode_string(last.data, f'{bag.path}: {topic}')
    try:
        return EnvInfo(**json.loads(text))
    except (json.JSONDecodeError, TypeError) as error:
        raise BagError(f'{bag.path}: {topic} is not an EnvInfo ({error}): {text[:200]!r}') from None
