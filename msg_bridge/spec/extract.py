"""A dataset spec's field series from a bag: every path's numbers with the log time of its message.

Each topic the spec names is read as raw records in one pass over the bag
(``_topic_records``, the one place that knows the bag reader's API), its paths
are checked against the bag's own schemas (``types.message_types``) before a
message is read, and its fields are picked by the numpy fast path
(``gather``) or, for what that cannot take, decoded one by one with
``mcap_ros2`` from the bag's schema. No ROS import.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from msg_bridge.errors import BagError
from msg_bridge.spec import limits
from msg_bridge.spec.gather import Unsupported, cdr_columns
from msg_bridge.spec.paths import FieldPath, getter, numbers, resolve
from msg_bridge.spec.spec import Spec
from msg_bridge.spec.types import message_types

__all__ = ['Series', 'extract']


@dataclass(frozen=True)
class Series:
    """Every message of one field path: log times (ns) and the (M, W) numbers picked from them."""

    time: np.ndarray
    values: np.ndarray


def extract(spec: Spec, reader) -> tuple[dict[str, Series], dict[str, np.ndarray]]:
    """Series of every field path of the spec, and the message times of every topic it names.

    Each topic's messages are read as bytes in one pass; their fields are
    picked by the numpy fast path (``cdr_columns``) and, for what it cannot
    take (big-endian or XCDR2 encodings, wide strings), decoded one by one
    with ``mcap_ros2`` from the bag's schema.

    :raises BagError: for paths the bag's types do not have, and sequences shorter than a slice.
    :raises ConfigError: when the paths read more than ``limits.MAX_WIDTH`` numbers per sample.
    """
    types = message_types(reader)
    widths = {name: resolve(path, types, f'{spec.source}: {spec.where(name)}') for name, path in spec.paths.items()}
    limits.check_width(sum(widths.values()), spec.source)
    if spec.episode_topic is not None and spec.episode_topic not in types:
        listing = ', '.join(sorted(types)) or 'none'
        raise BagError(f'{spec.source}: episodes.topic: the bag has no topic {spec.episode_topic} (topics: {listing})')
    topics = spec.topics | {spec.episode_topic} - {None}
    parts = _topic_records(reader, topics)
    series, stamps = {}, {}
    for topic in sorted(topics):
        names = [name for name, path in spec.paths.items() if path.topic == topic]
        paths = {name: (spec.paths[name], widths[name]) for name in names}
        found = [(part[3], _columns(reader, topic, types[topic], paths, part)) for part in parts[topic]]
        log_time = np.concatenate([time for time, _ in found]) if found else np.empty(0, np.int64)
        order = np.argsort(log_time, kind='stable')
        stamps[topic] = log_time[order]
        for name, (_, width) in paths.items():
            values = np.vstack([columns[name] for _, columns in found]) if found else np.empty((0, width))
            series[name] = Series(stamps[topic], values[order])
    return series, stamps


def _topic_records(reader, topics: set[str]) -> dict[str, list[tuple]]:
    """(records, data starts, sizes, log times) of each topic's messages, chunk by chunk, without a copy.

    The chunk walk is ``msg_bridge.bags``'s own (the one ``read_steps`` uses).
    """
    from msg_bridge.bags.reader import _channel_ids, _chunk_offsets

    parts: dict[str, list[tuple]] = {topic: [] for topic in topics}
    for chunk in reader._chunks(topics, None, None):
        records = chunk.load()
        if records is not None:
            _add_parts(parts, chunk.file, records, _chunk_offsets(chunk, records, _channel_ids(chunk.file, topics)))
    for file in reader.files:
        if file.loose:
            _add_parts(parts, file, file.buffer, np.array(file.loose, dtype=np.int64))
    return parts


def _add_parts(parts: dict[str, list[tuple]], file, records: np.ndarray, offsets: np.ndarray) -> None:
    from msg_bridge.bags.reader import _message_fields

    if not len(offsets):
        return
    channel, _, log_time, _, start, size = _message_fields(records, offsets)
    for topic, found in parts.items():
        mask = np.isin(channel, [cid for cid, entry in file.channels.items() if entry.topic == topic])
        if mask.any():
            found.append((records, start[mask], size[mask], log_time[mask]))


def _columns(reader, topic: str, topic_types: tuple[str, dict], paths: dict[str, tuple[FieldPath, int]],
             part: tuple) -> dict[str, np.ndarray]:
    try:
        return cdr_columns(*part, topic_types, paths)
    except Unsupported:
        return _decoded_columns(*part, reader, topic, paths)


def _decoded_columns(records: np.ndarray, starts: np.ndarray, sizes: np.ndarray, log_times: np.ndarray, reader,
                     topic: str,
                     paths: dict[str, tuple[FieldPath, int]]) -> dict[str, np.ndarray]:
    """The slow path: decode each message with ``mcap_ros2`` and pick the fields in Python."""
    from mcap_ros2.decoder import DecoderFactory

    schema = next(file.schemas[channel.schema_id] for file in reader.files for channel in file.channels.values()
                  if channel.topic == topic)
    decode = DecoderFactory().decoder_for('cdr', schema)
    getters = {name: getter(path) for name, (path, _) in paths.items()}
    values: dict[str, list] = {name: [] for name in paths}
    for start, size, log_time in zip(starts.tolist(), sizes.tolist(), log_times.tolist()):
        try:
            decoded = decode(records[start:start + size].tobytes())
        except (struct.error, ValueError, IndexError, RecursionError) as error:
            raise BagError(f'{reader.path}: {topic}: the message at log time {log_time} ns does not decode '
                           f'as its schema says ({str(error)[:200]})') from None
        for name, (path, width) in paths.items():
            values[name].append(numbers(getters[name], decoded, width, path, log_time))
    return {name: np.array(values[name], dtype=np.float64).reshape(-1, paths[name][1]) for name in paths}

