"""The reader of rosbag2 bags: files, metadata and messages in log-time order (DESIGN rule 7).

The reader takes any rosbag2 MCAP bag (Humble's metadata version 5 to
Jazzy's 9, or a bare ``.mcap``), in log-time order across split files, with
topic and time filters. It owns what every bag has (metadata.yaml, the file
listing, states, decoding) and reaches the files through the storage the bag
names (``msg_bridge.bags.storage``; MCAP in ``storage_mcap``). A bag cut short
by a crash (no footer, no metadata.yaml) is read to its last complete chunk
with a ``BagWarning``; so is a bag with corrupt chunks or records
(``msg_bridge.bags.mcap`` checks every size and offset before using it, and
counts what it skips). No ROS import: data comes out as CDR bytes;
``msg_bridge.bags.steps`` decodes the step topic in bulk through ``records``
(``msg_bridge.bags.records``).
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path

from mcap.records import Schema

from msg_bridge.bags import metadata as bag_metadata
from msg_bridge.bags.mcap import BagWarning
from msg_bridge.bags.metadata import METADATA_FILE, BagMetadata, TopicInfo
from msg_bridge.bags.records import BagMessage, Records
from msg_bridge.bags.storage import STORAGES, BagStorage, Storage, storage_named, storage_of_file
from msg_bridge.errors import BagError

__all__ = ['BagWarning', 'BagMessage', 'Reader']

_FILE_INDEX = re.compile(r'_(\d+)\.[^.]+$')


def _natural_key(path: Path) -> tuple[int, str]:
    match = _FILE_INDEX.search(path.name)
    return (int(match.group(1)) if match else -1, path.name)


def _warn(text: str) -> None:
    warnings.warn(text, BagWarning, stacklevel=3)


def _window(topics: Iterable[str] | None) -> set[str] | None:
    return set(topics) if topics is not None else None


class Reader:
    """Read a rosbag2 bag (directory) or one bare storage file (``.mcap``); a context manager.

    The storage comes from metadata.yaml's ``storage_identifier``, else from the files' suffix
    (``msg_bridge.bags.storage.STORAGES``); this class owns what every bag has: metadata.yaml, the file
    listing, the state, the count check and the decoding.

    :raises BagError: for a missing path, an unknown storage, or a listed file that is absent.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.yaml: BagMetadata | None = None
        self.state = 'new'
        self._storage: BagStorage | None = None

    def __enter__(self) -> Reader:
        self.open()
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def _locate(self) -> tuple[Storage, list[Path]]:
        path = self.path
        if path.is_file():
            return storage_of_file(path), [path]
        if not path.is_dir():
            raise BagError(f'{path}: no such bag (neither a bag directory nor an .mcap file)')
        if (path / METADATA_FILE).is_file():
            self.yaml = bag_metadata.load(path / METADATA_FILE)
            storage = storage_named(self.yaml.storage_identifier, path / METADATA_FILE)
            return storage, self._listed_paths(_present(path, storage))
        for storage in STORAGES.values():
            present = _present(path, storage)
            if present:
                _warn(f'{path}: no {METADATA_FILE} (recording cut short?); reading {len(present)} '
                      f'{storage.suffix} files')
                return storage, present
        suffixes = ' or '.join(storage.suffix for storage in STORAGES.values())
        raise BagError(f'{path}: not a bag (no {METADATA_FILE} and no {suffixes} files)')

    def _listed_paths(self, present: list[Path]) -> list[Path]:
        meta, metadata_path = self.yaml, self.path / METADATA_FILE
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
        storage, paths = self._locate()
        self._storage = storage.reader(paths)
        self.state = 'open'
        if self.yaml is not None:
            self._check_counts()

    def close(self) -> None:
        if self._storage is not None:
            self._storage.close()
        self.state = 'closed'

    @property
    def paths(self) -> list[Path]:
        """The storage files read, in bag order (none before ``open``)."""
        return self._storage.paths if self._storage is not None else []

    @property
    def skip_reasons(self) -> list[str]:
        """``<file>: <why>`` for each chunk or record left out so far because it was corrupt."""
        return self._storage.skipped if self._storage is not None else []

    @property
    def skipped(self) -> int:
        """Chunks and records left out so far because they were corrupt (each warned about)."""
        return len(self.skip_reasons)

    def _check_open(self) -> None:
        if self.state != 'open':
            raise BagError(f'{self.path}: reader is {self.state}, not open')

    def _check_counts(self) -> None:
        for entry, counted in zip(self.yaml.files, self._storage.message_counts()):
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
        return self._storage.metadata()

    def records(self, topics: Iterable[str] | None = None, start: int | None = None,
                end: int | None = None) -> Iterator[Records]:
        """The messages on ``topics`` (all if None) in [start, end) ns, as arrays over each buffer of the storage.

        The public face of the bulk path (``read_steps``, the dataset spec). For MCAP: one ``Records`` per
        chunk that holds a wanted message, in chunk start-time order, then one per file for messages outside
        chunks. Within one, messages are in record order; sort by ``log_time`` (stably) for log-time order. A
        corrupt chunk is left out with a ``BagWarning`` and counted in ``skipped``.
        """
        self._check_open()
        yield from self._storage.records(_window(topics), start, end)

    def schema(self, topic: str) -> Schema | None:
        """The schema a topic's messages were recorded with (the first file's), or None when it has none."""
        self._check_open()
        return self._storage.schema(topic)

    def messages(self, topics: Iterable[str] | None = None, start: int | None = None,
                 end: int | None = None) -> Iterator[BagMessage]:
        """Messages in log-time order across files, on ``topics`` (all if None), in [start, end) ns."""
        self._check_open()
        yield from self._storage.messages(_window(topics), start, end)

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


def _present(path: Path, storage: Storage) -> list[Path]:
    """The files of ``storage`` in a bag directory, in split order."""
    return sorted(path.glob(f'*{storage.suffix}'), key=_natural_key)
