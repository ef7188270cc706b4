"""The rosbag2 bag writer: a directory with metadata.yaml and split, chunked MCAP files.

Kept apart from the reader (``msg_bridge.bag``) so writing and reading can change
independently; ``msg_bridge.bag`` re-exports ``Writer`` for existing callers.
No ROS import: data goes in as CDR bytes.
"""

from __future__ import annotations

from pathlib import Path

import yaml
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from msg_bridge import bag_metadata
from msg_bridge.bag_metadata import METADATA_FILE, BagMetadata, FileInfo, TopicInfo
from msg_bridge.bag_schema import message_definition, type_hash
from msg_bridge.errors import BagError

__all__ = ['Writer', 'COMPRESSIONS']

COMPRESSIONS = {'none': CompressionType.NONE, 'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4}
ROS_DISTRO = 'jazzy'
LIBRARY = 'ros2_rl msg_bridge.bag'


class Writer:
    """Write a rosbag2 bag directory; a context manager, closed (metadata written) on exit.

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
        self._mcap: McapWriter | None = None
        self._stream = None
        self._file: FileInfo | None = None
        self._file_end = 0
        self.state = 'new'

    def __enter__(self) -> Writer:
        self.open()
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def open(self) -> None:
        if self.state != 'new':
            raise BagError(f'{self.path}: writer already {self.state}')
        if self.path.exists() and (not self.path.is_dir() or any(self.path.iterdir())):
            raise BagError(f'{self.path}: exists and is not an empty directory; a bag is never overwritten')
        self.path.mkdir(parents=True, exist_ok=True)
        self.state = 'open'
        self._open_file()

    def _check_open(self) -> None:
        if self.state != 'open':
            raise BagError(f'{self.path}: writer is {self.state}, not open')

    def _open_file(self) -> None:
        name = f'{self.path.name}_{len(self.metadata.files)}.mcap'
        self._stream = open(self.path / name, 'wb')
        self._mcap = McapWriter(self._stream, chunk_size=self.chunk_size,
                                compression=COMPRESSIONS[self.compression])
        self._mcap.start(profile='ros2', library=LIBRARY)
        self._file = FileInfo(name)
        self.metadata.files.append(self._file)
        self._channels = {}
        for topic in self._topics.values():
            self._register(topic)

    def _register(self, topic: TopicInfo) -> None:
        schema = self._mcap.register_schema(topic.type, 'ros2msg', self._definitions[topic.name].encode())
        qos = yaml.safe_dump(topic.offered_qos_profiles, sort_keys=False, default_flow_style=False)
        channel_metadata = {'offered_qos_profiles': qos, 'topic_type_hash': topic.type_description_hash}
        self._channels[topic.name] = self._mcap.register_channel(
            topic.name, topic.serialization_format, schema, channel_metadata
        )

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
        self._mcap.add_message(self._channels[topic], log_time, data,
                               log_time if publish_time is None else publish_time, sequence)
        self._count(topic, log_time)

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
        self._mcap.flush()

    def split(self) -> None:
        """Close the current .mcap file and continue in a new one."""
        self._check_open()
        self._close_file()
        self._open_file()

    def _close_file(self) -> None:
        self._mcap.add_metadata('rosbag2', {
            'serialized_metadata': bag_metadata.dump(self.metadata), 'ROS_DISTRO': ROS_DISTRO,
        })
        self._mcap.finish()
        self._stream.close()

    def close(self) -> None:
        """Finish the last file and write ``metadata.yaml``; a second close does nothing."""
        if self.state != 'open':
            return
        self._close_file()
        (self.path / METADATA_FILE).write_text(bag_metadata.dump(self.metadata))
        self.state = 'closed'
