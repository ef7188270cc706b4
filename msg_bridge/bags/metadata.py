"""rosbag2's ``metadata.yaml``: the facts of a bag, as Jazzy writes them and Humble wrote them.

Jazzy writes version 9: ``offered_qos_profiles`` is a YAML list of profiles
with policies as lower-case names (``reliable``, ``transient_local``), and
every topic has a ``type_description_hash``; ``custom_data`` and
``ros_distro`` close the file. Humble wrote version 5, where the profiles are
a YAML string holding a list with integer policies and the later keys are
absent. ``load`` reads both (and the versions between); ``dump`` writes 9.
Durations of 'infinite' are rmw's ``{sec: 9223372036, nsec: 854775807}``.

The file is input: ``safe_yaml`` refuses anchors and aliases before building
anything (a 3 KB file of nested aliases, "billion laughs", expands to
gigabytes; rosbag2 never writes one) and files over ``MAX_YAML_BYTES``, and
every field read is checked for its type. No ROS import.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from msg_bridge.errors import BagError

__all__ = [
    'VERSION',
    'MAX_YAML_BYTES',
    'safe_yaml',
    'METADATA_FILE',
    'INFINITE',
    'TopicInfo',
    'FileInfo',
    'BagMetadata',
    'qos_profile',
    'normalize_qos',
    'dump',
    'load',
]

VERSION = 9
METADATA_FILE = 'metadata.yaml'
INFINITE = {'sec': 9223372036, 'nsec': 854775807}
# rmw's enum values, which Humble's metadata (and rclpy's QoSProfile) use as integers.
_POLICIES = {
    'history': ('system_default', 'keep_last', 'keep_all', 'unknown'),
    'reliability': ('system_default', 'reliable', 'best_effort', 'unknown', 'best_available'),
    'durability': ('system_default', 'transient_local', 'volatile', 'unknown', 'best_available'),
    'liveliness': ('system_default', 'automatic', 'manual_by_node', 'manual_by_topic', 'unknown',
                   'best_available'),
}
_DURATIONS = ('deadline', 'lifespan', 'liveliness_lease_duration')
# libyaml's emitter and parser when PyYAML has them: every split file carries the metadata.
_DUMPER = getattr(yaml, 'CSafeDumper', yaml.SafeDumper)
_LOADER = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)
MAX_YAML_BYTES = 8 << 20
"""Largest metadata.yaml read: a topic or a split file takes a few hundred bytes, so thousands of each fit in
1 MiB; 8 MiB keeps a reader's memory bounded (PyYAML builds ~20x the text) whatever the file says."""


def safe_yaml(text: str, what: str):
    """Parse YAML that came from a file or a message: plain data only, no anchors or aliases, bounded in size.

    :raises BagError: naming ``what`` for YAML that is too large, uses an anchor or an alias, or does not parse.
    """
    if len(text) > MAX_YAML_BYTES:
        raise BagError(f'{what}: {len(text)} characters of YAML, more than the {MAX_YAML_BYTES} read')
    try:
        for event in yaml.parse(text, Loader=_LOADER):  # events are linear in the text: nothing expands here
            if isinstance(event, yaml.AliasEvent) or getattr(event, 'anchor', None) is not None:
                mark = event.start_mark
                raise BagError(f'{what}: line {mark.line + 1}: YAML anchors and aliases are refused '
                               '(rosbag2 writes none; nested aliases expand without bound)')
        return yaml.load(text, Loader=_LOADER)
    except (yaml.YAMLError, RecursionError) as error:
        detail = ' '.join(str(error).split())[:300]
        raise BagError(f'{what}: not YAML ({type(error).__name__}: {detail})') from None


@dataclass
class TopicInfo:
    """One topic of a bag and how many messages it has."""

    name: str
    type: str
    serialization_format: str = 'cdr'
    offered_qos_profiles: list[dict] = field(default_factory=list)
    type_description_hash: str = ''
    message_count: int = 0


@dataclass
class FileInfo:
    """One storage file of a bag (relative to the bag directory)."""

    path: str
    starting_time: int = 0
    duration: int = 0
    message_count: int = 0


@dataclass
class BagMetadata:
    """The contents of ``metadata.yaml`` (times in nanoseconds)."""

    version: int = VERSION
    storage_identifier: str = 'mcap'
    duration: int = 0
    starting_time: int = 0
    message_count: int = 0
    topics: list[TopicInfo] = field(default_factory=list)
    compression_format: str = ''
    compression_mode: str = ''
    files: list[FileInfo] = field(default_factory=list)
    custom_data: dict[str, str] = field(default_factory=dict)
    ros_distro: str = 'jazzy'

    @property
    def relative_file_paths(self) -> list[str]:
        return [entry.path for entry in self.files]


def qos_profile(
    *, history: str = 'keep_last', depth: int = 10, reliability: str = 'reliable',
    durability: str = 'volatile', liveliness: str = 'automatic',
) -> dict:
    """A QoS profile as version 9 metadata writes it; durations infinite."""
    return {
        'history': history, 'depth': depth, 'reliability': reliability, 'durability': durability,
        'deadline': dict(INFINITE), 'lifespan': dict(INFINITE), 'liveliness': liveliness,
        'liveliness_lease_duration': dict(INFINITE), 'avoid_ros_namespace_conventions': False,
    }


def _policy(name: str, value: Any) -> str:
    names = _POLICIES[name]
    if isinstance(value, int) and 0 <= value < len(names):
        return names[value]
    if isinstance(value, str) and value.lower() in names:
        return value.lower()
    return 'unknown'


def normalize_qos(profiles: Any, what: str = 'offered_qos_profiles') -> list[dict]:
    """QoS profiles of any metadata version (a list, or Humble's YAML string) in version 9 form.

    :raises BagError: naming ``what`` when they are not a list of profiles.
    """
    if isinstance(profiles, str):
        profiles = safe_yaml(profiles, what) if profiles.strip() else []
    if not isinstance(profiles, list | None) or not all(isinstance(p, dict) for p in profiles or []):
        raise BagError(f'{what}: offered_qos_profiles is {str(profiles)[:200]!r}, expected a list of profiles')
    try:
        return [_profile(profile) for profile in profiles or []]
    except (TypeError, ValueError, AttributeError) as error:
        raise BagError(f'{what}: a QoS profile does not parse ({error})') from None


def _profile(profile: dict) -> dict:
    normal = qos_profile(depth=int(profile.get('depth', 0)))
    for name in _POLICIES:
        normal[name] = _policy(name, profile.get(name, 'system_default'))
    for name in _DURATIONS:
        value = profile.get(name) or INFINITE
        normal[name] = {'sec': int(value.get('sec', 0)), 'nsec': int(value.get('nsec', 0))}
    normal['avoid_ros_namespace_conventions'] = bool(profile.get('avoid_ros_namespace_conventions', False))
    return normal


def _as_dict(metadata: BagMetadata) -> dict:
    return {'rosbag2_bagfile_information': {
        'version': metadata.version,
        'storage_identifier': metadata.storage_identifier,
        'duration': {'nanoseconds': metadata.duration},
        'starting_time': {'nanoseconds_since_epoch': metadata.starting_time},
        'message_count': metadata.message_count,
        'topics_with_message_count': [
            {
                'topic_metadata': {
                    'name': topic.name, 'type': topic.type,
                    'serialization_format': topic.serialization_format,
                    'offered_qos_profiles': topic.offered_qos_profiles,
                    'type_description_hash': topic.type_description_hash,
                },
                'message_count': topic.message_count,
            }
            for topic in metadata.topics
        ],
        'compression_format': metadata.compression_format,
        'compression_mode': metadata.compression_mode,
        'relative_file_paths': metadata.relative_file_paths,
        'files': [
            {
                'path': entry.path,
                'starting_time': {'nanoseconds_since_epoch': entry.starting_time},
                'duration': {'nanoseconds': entry.duration},
                'message_count': entry.message_count,
            }
            for entry in metadata.files
        ],
        'custom_data': metadata.custom_data or None,
        'ros_distro': metadata.ros_distro,
    }}


def dump(metadata: BagMetadata) -> str:
    """The YAML text of ``metadata.yaml`` (version 9 layout)."""
    return yaml.dump(_as_dict(metadata), Dumper=_DUMPER, sort_keys=False, default_flow_style=False)


def _nanoseconds(section: Any, key: str) -> int:
    return int((section or {}).get(key, 0) or 0)


def _text(value: Any, name: str) -> str:
    if not isinstance(value, str):
        raise TypeError(f'{name} is {str(value)[:100]!r}, expected a string')
    return value


def _parse(info: dict, what: str) -> BagMetadata:
    topics = []
    for entry in info.get('topics_with_message_count') or []:
        meta = entry['topic_metadata']
        name = _text(meta['name'], 'topic name')
        topics.append(TopicInfo(
            name=name, type=_text(meta['type'], f'type of {name}'),
            serialization_format=_text(meta.get('serialization_format', 'cdr'), f'serialization_format of {name}'),
            offered_qos_profiles=normalize_qos(meta.get('offered_qos_profiles'), f'{what}: topic {name}'),
            type_description_hash=meta.get('type_description_hash', '') or '',
            message_count=int(entry.get('message_count', 0)),
        ))
    files = [
        FileInfo(_text(entry['path'], 'file path'), _nanoseconds(entry.get('starting_time'), 'nanoseconds_since_epoch'),
                 _nanoseconds(entry.get('duration'), 'nanoseconds'), int(entry.get('message_count', 0)))
        for entry in info.get('files') or []
    ]
    if not files:  # version < 5 lists only the paths
        files = [FileInfo(_text(name, 'file path')) for name in info.get('relative_file_paths') or []]
    return BagMetadata(
        version=int(info.get('version', 0)),
        storage_identifier=info.get('storage_identifier', ''),
        duration=_nanoseconds(info.get('duration'), 'nanoseconds'),
        starting_time=_nanoseconds(info.get('starting_time'), 'nanoseconds_since_epoch'),
        message_count=int(info.get('message_count', 0)),
        topics=topics,
        compression_format=info.get('compression_format', '') or '',
        compression_mode=info.get('compression_mode', '') or '',
        files=files,
        custom_data=dict(info.get('custom_data') or {}),
        ros_distro=info.get('ros_distro', '') or '',
    )


def load(path: Path) -> BagMetadata:
    """Parse a ``metadata.yaml``.

    :raises BagError: naming the file when it is not rosbag2 metadata, is too large, or uses YAML aliases.
    """
    try:
        size = path.stat().st_size
        if size > MAX_YAML_BYTES:
            raise BagError(f'{path}: {size} bytes, more than the {MAX_YAML_BYTES} a metadata.yaml may have')
        document = safe_yaml(path.read_text(errors='replace'), str(path))
        info = document['rosbag2_bagfile_information']
        return _parse(info, str(path))
    except (OSError, KeyError, TypeError, ValueError, AttributeError) as error:
        detail = ' '.join(str(error).split())[:300]
        raise BagError(f'{path}: not rosbag2 metadata ({type(error).__name__}: {detail})') from None
