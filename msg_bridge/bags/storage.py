"""The storage registry: which container holds a bag's messages, as rosbags' ``STORAGE_PLUGINS`` (DESIGN rule 7).

rosbag2 names a bag's container in metadata.yaml (``storage_identifier``) and
keeps the messages in files of that storage. ``Reader`` and ``Writer`` own what
every bag has (metadata.yaml, the file listing, states, counts, splitting, a
failed disk) and talk to the container only through the Protocols here, so a
second storage is one module and one entry in ``STORAGES``; nothing else
branches on the kind. A storage that cannot write has no ``writer``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from mcap.records import Schema

from msg_bridge.bags.metadata import BagMetadata, TopicInfo
from msg_bridge.bags.records import BagMessage, Records
from msg_bridge.bags.storage_mcap import COMPRESSIONS, McapBag, McapFileWriter
from msg_bridge.errors import BagError

__all__ = ['BagStorage', 'FileWriter', 'Storage', 'STORAGES', 'storage_named', 'storage_of_file']


class BagStorage(Protocol):
    """The files of one bag, opened for reading: what ``Reader`` needs of a storage.

    Topics, start and end are already checked by the ``Reader``: a set of names (None: all) and
    [start, end) in nanoseconds (None: open). Corrupt parts are left out with a ``BagWarning``.
    """

    @property
    def paths(self) -> list[Path]:
        """The files read, in bag order."""

    @property
    def skipped(self) -> list[str]:
        """``<file>: <why>`` for each corrupt part left out so far."""

    def records(self, topics: set[str] | None, start: int | None, end: int | None) -> Iterator[Records]:
        """The wanted messages as arrays, one ``Records`` per buffer."""

    def messages(self, topics: set[str] | None, start: int | None, end: int | None) -> Iterator[BagMessage]:
        """The wanted messages in log-time order across files."""

    def schema(self, topic: str) -> Schema | None:
        """The schema a topic was recorded with (``ros2msg`` text), or None."""

    def metadata(self) -> BagMetadata:
        """The bag's facts rebuilt from the files, for a bag without metadata.yaml."""

    def message_counts(self) -> list[int | None]:
        """Each file's message count as the file itself tells (None: it cannot tell cheaply)."""

    def close(self) -> None:
        """Release the files."""


class FileWriter(Protocol):
    """One storage file being written: what ``Writer`` needs of a storage (it splits by opening another).

    Built as ``writer(path, compression, chunk_size)``. A failed write raises ``OSError``; the ``Writer``
    then calls ``abort`` and, if part of the file is known to be on disk, ``end_at`` that part.
    """

    @property
    def position(self) -> int:
        """Bytes handed to the file so far: when it moves, buffered messages went out."""

    def add_topic(self, topic: TopicInfo, definition: str) -> None:
        """Declare a topic (its ``ros2msg`` definition) before its first message in this file."""

    def write(self, topic: str, data: bytes, log_time: int, publish_time: int, sequence: int) -> None:
        """Append one serialized message."""

    def flush(self) -> None:
        """Write out the messages still buffered (the chunk in progress)."""

    def commit(self) -> int:
        """Push what was written to the file; return the offset up to which it surely is."""

    def finish(self, metadata: BagMetadata) -> None:
        """End the file cleanly, given the bag's facts so far, and close it."""

    def abort(self) -> None:
        """Close the file after a failed write, whatever state it is in."""

    def end_at(self, offset: int, topics: list[str]) -> None:
        """Make the aborted file readable up to ``offset``, holding messages of ``topics``."""


@dataclass(frozen=True)
class Storage:
    """One registered storage: its name in metadata.yaml, its files' suffix and how to open them."""

    name: str
    suffix: str
    """of its files (``.mcap``); picks the storage of a bag without metadata.yaml"""
    reader: Callable[[list[Path]], BagStorage]
    writer: Callable[[Path, str, int], FileWriter] | None = None
    """None: bags of this storage are read, not written"""
    compressions: tuple[str, ...] = ()
    """what the writer takes as ``compression``"""


STORAGES: dict[str, Storage] = {
    'mcap': Storage('mcap', '.mcap', McapBag, McapFileWriter, tuple(COMPRESSIONS)),
}
"""Every storage a bag may name, by its ``storage_identifier``."""


def _known() -> str:
    return ', '.join(f'{name} ({storage.suffix})' for name, storage in STORAGES.items())


def storage_named(name: str, where: Path | str) -> Storage:
    """The storage a bag's metadata names.

    :raises BagError: naming the storage and the known ones, when none is registered under ``name``.
    """
    storage = STORAGES.get(name)
    if storage is None:
        raise BagError(f'{where}: storage {name!r} is not known; known storages: {_known()}')
    return storage


def storage_of_file(path: Path) -> Storage:
    """The storage whose files end like ``path``.

    :raises BagError: naming the suffix and the known storages, when none does.
    """
    for storage in STORAGES.values():
        if path.name.endswith(storage.suffix):
            return storage
    raise BagError(f'{path}: no storage reads {path.suffix or "suffix-less"!r} files; known storages: {_known()}')
