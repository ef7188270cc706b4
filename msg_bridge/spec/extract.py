"""A dataset spec's field series from a bag: every path's numbers with the log time of its message.

Each topic the spec names is read as raw records in one pass over the bag
(``Reader.records``, the bag's public bulk API), its paths
are checked against the bag's own schemas (``types.message_types``) before a
message is read, and its fields are picked by the numpy fast path
(``gather``) or, for what that cannot take, decoded one by one with
``mcap_ros2`` from the bag's schema. No ROS import.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from msg_bridge.bags import Records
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
    for topic in sorted(spec.topics):
        _check_defined(reader, topic, types[topic])
    parts = _topic_records(reader, topics)
    series, stamps = {}, {}
    for topic in sorted(topics):
        names = [name for name, path in spec.paths.items() if path.topic == topic]
        paths = {name: (spec.paths[name], widths[name]) for name in names}
        found = [(part.log_time, _columns(reader, topic, types[topic], paths, part)) for part in parts[topic]]
        log_time = np.concatenate([time for time, _ in found]) if found else np.empty(0, np.int64)
        order = np.argsort(log_time, kind='stable')
        stamps[topic] = log_time[order]
        for name, (_, width) in paths.items():
            values = np.vstack([columns[name] for _, columns in found]) if found else np.empty((0, width))
            series[name] = Series(stamps[topic], values[order])
    return series, stamps


def _check_defined(reader, topic: str, topic_types: tuple[str, dict]) -> None:
    """Every message type the topic's schema uses must be defined in it, or no message can be walked or decoded.

    :raises BagError: naming the bag, the topic and the first type the schema uses but does not define.
    """
    type_name, definitions = topic_types
    for fields in definitions.values():
        for kind in fields.values():
            if '/' in kind.base and kind.base not in definitions:
                raise BagError(f'{reader.path}: {topic}: schema {type_name} uses {kind.base}, which it does not define')


def _topic_records(reader, topics: set[str]) -> dict[str, list[Records]]:
    """Each topic's messages, buffer by buffer (a chunk, or a file's messages outside chunks), without a copy."""
    parts: dict[str, list[Records]] = {topic: [] for topic in topics}
    for records in reader.records(topics):
        for topic, found in parts.items():
            mask = records.on(topic)
            if mask.any():
                found.append(records.where(mask))
    return parts


def _columns(reader, topic: str, topic_types: tuple[str, dict], paths: dict[str, tuple[FieldPath, int]],
             part: Records) -> dict[str, np.ndarray]:
    try:
        return cdr_columns(part.buffer, part.start, part.size, part.log_time, topic_types, paths)
    except Unsupported:
        return _decoded_columns(part, reader, topic, paths)


def _decoded_columns(part: Records, reader, topic: str,
                     paths: dict[str, tuple[FieldPath, int]]) -> dict[str, np.ndarray]:
    """The slow path: decode each message with ``mcap_ros2`` and pick the fields in Python."""
    from mcap_ros2.decoder import DecoderFactory

    decode = DecoderFactory().decoder_for('cdr', reader.schema(topic))
    getters = {name: getter(path) for name, (path, _) in paths.items()}
    values: dict[str, list] = {name: [] for name in paths}
    for index, log_time in enumerate(part.log_time.tolist()):
        try:
            decoded = decode(part.payload(index))
        except (struct.error, ValueError, IndexError, RecursionError, NotImplementedError) as error:
            raise BagError(f'{reader.path}: {topic}: the message at log time {log_time} ns does not decode '
                           f'as its schema says ({str(error)[:200]})') from None
        for name, (path, width) in paths.items():
            values[name].append(numbers(getters[name], decoded, width, path, log_time))
    return {name: np.array(values[name], dtype=np.float64).reshape(-1, paths[name][1]) for name in paths}
