"""The storage registry of msg_bridge.bags: a bag's storage is looked up by name or suffix, never guessed."""

from __future__ import annotations

import shutil

import pytest
from test_bag import STRING, step_rows, write_bag

from msg_bridge.bags import Reader, Writer, read_steps
from msg_bridge.bags.storage import STORAGES
from msg_bridge.errors import BagError


def test_bag_storage_registry_names_mcap_by_identifier_and_suffix(tmp_path):
    path = write_bag(tmp_path / 'run', step_rows(4))
    assert STORAGES['mcap'].name == 'mcap' and STORAGES['mcap'].suffix == '.mcap'
    with Reader(path) as reader:
        assert reader.metadata().storage_identifier == 'mcap'
        assert reader.paths == [path / 'run_0.mcap']


def test_bag_storage_unknown_in_metadata_is_refused_naming_the_known_ones(tmp_path):
    path = write_bag(tmp_path / 'run', step_rows(4))
    other = tmp_path / 'other'
    shutil.copytree(path, other)
    text = (other / 'metadata.yaml').read_text()
    (other / 'metadata.yaml').write_text(text.replace('storage_identifier: mcap', 'storage_identifier: sqlite3'))
    known = r"metadata\.yaml: storage 'sqlite3' is not known; known storages: mcap \(\.mcap\)"
    with pytest.raises(BagError, match=known):
        Reader(other).open()


def test_bag_storage_bare_file_of_unknown_suffix_is_refused(tmp_path):
    path = write_bag(tmp_path / 'run', step_rows(4))
    bare = tmp_path / 'run.db3'
    shutil.copyfile(path / 'run_0.mcap', bare)
    with pytest.raises(BagError, match=r"run\.db3: no storage reads '\.db3' files; known storages: mcap"):
        read_steps(bare)


def test_bag_storage_writer_refuses_an_unknown_storage(tmp_path):
    with pytest.raises(BagError, match=r"storage 'sqlite3' is not known; known storages: mcap"):
        Writer(tmp_path / 'run', storage='sqlite3')
    with Writer(tmp_path / 'named', storage='mcap') as writer:
        writer.add_topic('/text', STRING)
    assert (tmp_path / 'named' / 'named_0.mcap').is_file()
