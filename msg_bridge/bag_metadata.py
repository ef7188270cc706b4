"""rosbag2's ``metadata.yaml``: the facts of a bag, as Jazzy writes them and Humble wrote them.

Jazzy writes version 9: ``offered_qos_profiles`` is a YAML list of profiles
with policies as lower-case names (``reliable``, ``transient_local``), and
every topic has a ``type_description_hash``; ``custom_data`` and
``ros_distro`` close the file. Humble wrote version 5, where the profiles are
a YAML string holding a list with integer policies and the later keys are
absent. ``load`` reads both (and the versions between); ``dump`` writes 9.
Durations of 'infinite' are rmw's ``{sec: 9223372036, nsec: 854775807}``.
No ROS import.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from msg_bridge.errors import BagError

__all__ = [
    'VERSION',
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


def normalize_qos(profiles: Any) -> list[dict]:
    """QoS profiles of any metadata version (a list, or Humble's YAML string) in version 9 form."""
    if isinstance(profiles, str):
        profiles = yaml.safe_load(profiles) if profiles.strip() else []
    result = []
    for profile in profiles or []:
        normal = qos_profile(depth=int(profile.get('depth', 0)))
        for name in _POLICIES:
            normal[name] = _policy(name, profile.get(name, 'system_default'))
        for name in _DURATIONS:
            value = profile.get(name) or INFINITE
            normal[name] = {'sec': int(value.get('sec', 0)), 'nsec': int(value.get('nsec', 0))}
        normal['avoid_ros_namespace_conventions'] = bool(profile.get('avoid_ros_namespace_conventions', False))
        result.append(normal)
    return result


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


def _parse(info: dict) -> BagMetadata:
    topics = []
    for entry in info.get('topics_with_message_count') or []:
        meta = entry['topic_metadata']
        topics.append(TopicInfo(
            name=meta['name'], type=meta['type'],
            serialization_format=meta.get('serialization_format', 'cdr'),
            offered_qos_profiles=normalize_qos(meta.get('offered_qos_profiles')),
            type_description_hash=meta.get('type_description_hash', '') or '',
            message_count=int(entry.get('message_count', 0)),
        ))
    files = [
        FileInfo(entry['path'], _nanoseconds(entry.get('starting_time'), 'nanoseconds_since_epoch'),
                 _nanoseconds(entry.get('duration'), 'nanoseconds'), int(entry.get('message_count', 0)))
        for entry in info.get('files') or []
    ]
    if not files:  # version < 5 lists only the paths
        files = [FileInfo(name) for name in info.get('relative_file_paths') or []]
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

    :raises BagError: naming the file when it is not rosbag2 metadata.
    """
    try:
        document = yaml.load(path.read_text(), Loader=_LOADER)
        info = document['rosbag2_bagfile_information']
        return _parse(info)
    except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError, AttributeError) as error:
        raise BagError(f'{path}: not rosbag2 metadata ({type(error).__name__}: {error})') from None
