"""Replay files as hostile input: a corpus of corrupt and poisoned files, each refused in one sentence or loaded
without its bad rows, and a reader that stays bounded whatever a header claims. In-process, no ROS."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
from bounded import run_python
from test_replay_store import numbered

from msg_bridge.contract import EnvInfo
from msg_bridge.errors import PolicyFileError
from msg_bridge.transitions import Transitions
from rl_agent.replay_file import COLUMNS, read_replay
from rl_agent.replay_store import ReplayStore

FROZEN_LAKE = EnvInfo('FrozenLake-v1', num_envs=64, observation_size=1, num_actions=4, num_states=16)
ROWS = 6


def lake(count: int) -> Transitions:
    """Transitions that fit FrozenLake 4x4: state serial % 16, action serial % 4, reward the serial number."""
    serial = np.arange(count, dtype=np.float64)
    state = (serial % 16)[:, None]
    return Transitions(state, (serial % 4)[:, None], serial, (state + 1) % 16, serial % 5 == 0, np.zeros(count, bool),
                       serial.astype(np.int64) % 64, serial.astype(np.int64) // 10)


def members(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    """The arrays and metadata of a replay file, read with numpy itself (no pickle)."""
    with np.load(path, allow_pickle=False) as archive:
        arrays = {name: archive[name] for name in archive.files}
    return arrays, json.loads(arrays.pop('replay_metadata').tobytes())


def rewrite(path: Path, arrays: dict[str, np.ndarray], metadata: dict, *, compress: bool = False,
            allow_pickle: bool = False) -> Path:
    """Write a replay file by hand with numpy, as a careless tool or an attacker would."""
    meta = np.frombuffer(json.dumps(metadata).encode(), dtype=np.uint8)
    with open(path, 'wb') as stream:
        (np.savez_compressed if compress else np.savez)(stream, **arrays, replay_metadata=meta,
                                                        allow_pickle=allow_pickle)
    return path


def npy_header_only(shape: tuple[int, ...], data: bytes = b'\0' * 64) -> bytes:
    """An npy member whose header claims ``shape`` but holds only ``data``."""
    stream = io.BytesIO()
    np.lib.format.write_array_header_1_0(stream, {'descr': '<f8', 'fortran_order': False, 'shape': shape})
    return stream.getvalue() + data


@pytest.fixture
def good(tmp_path) -> Path:
    store = ReplayStore(ROWS, 4, prioritized=True)
    store.add(numbered(0, ROWS))
    return store.save(tmp_path / 'replay.npz')


def corrupt(path: Path, name: str) -> str:
    """Turn the good file at ``path`` into the corpus entry ``name``; return what the refusal must say."""
    arrays, metadata = members(path)
    if name == 'truncated':
        path.write_bytes(path.read_bytes()[:len(path.read_bytes()) // 2])
        return 'unreadable or truncated'
    changes = {
        'nan reward': ({'reward': np.where(np.arange(ROWS) == 3, np.nan, arrays['reward'])}, {},
                       r'reward in 1 of 6 rows is not finite \(first in row 3: nan\)'),
        'float32 observations': ({'observation': arrays['observation'].astype(np.float32)}, {},
                                 'observation is float32 of shape .6, 4., expected float64'),
        'object column': ({'action': np.array([[None]] * ROWS, dtype=object)}, {}, 'action is object'),
        'wider action': ({'action': np.zeros((ROWS, 2))}, {}, r'action is float64 of shape \(6, 2\)'),
        'short column': ({'episode': arrays['episode'][:4]}, {}, r'episode is int64 of shape \(4,\)'),
        'negative env index': ({'env_index': -arrays['env_index'] - 1}, {}, 'env_index in 6 of 6 rows'),
        'flag byte 2': ({'terminated': np.full(ROWS, 2, np.uint8).view(bool)}, {}, r'terminated .* \(0 or 1\)'),
        'zero priority': ({'priority': np.zeros(ROWS)}, {}, 'priority in 6 of 6 rows is not positive'),
        'extra member': ({'payload': np.zeros(3)}, {}, r"unknown \['payload.npy'\]"),
        'size past capacity': ({}, {'capacity': 4}, 'inconsistent bookkeeping'),
        'adds not size plus drops': ({}, {'adds': 99}, 'inconsistent bookkeeping'),
        'size not the rows': ({}, {'size': 5, 'adds': 5}, r'observation is float64 of shape \(6, 4\), expected'),
        'future version': ({}, {'format_version': 9}, 'format_version is 9'),
        'rng garbage': ({}, {'rng': {'bit_generator': 'PCG64', 'state': 'x'}}, 'rng is not a PCG64 state'),
        'env_info garbage': ({}, {'env_info': {'env': 'x'}}, 'missing keys'),
        'negative width': ({}, {'observation_size': -1}, 'observation_size is -1'),
        'infinite priority': ({}, {'max_priority': 'inf'}, 'max_priority is'),
    }
    columns, meta, message = changes[name]
    arrays = {key: value for key, value in {**arrays, **columns}.items()}
    rewrite(path, arrays, {**metadata, **meta}, allow_pickle=name == 'object column')
    return message


CORPUS = ['truncated', 'nan reward', 'float32 observations', 'object column', 'wider action', 'short column',
          'negative env index', 'flag byte 2', 'zero priority', 'extra member', 'size past capacity',
          'adds not size plus drops', 'size not the rows', 'future version', 'rng garbage', 'env_info garbage',
          'negative width', 'infinite priority']


@pytest.mark.parametrize('name', CORPUS)
def test_replay_file_corpus_each_refused_in_one_sentence_naming_the_file(good, name):
    message = corrupt(good, name)
    with pytest.raises(PolicyFileError, match=message) as caught:
        ReplayStore(ROWS, 4, prioritized=True).load(good)
    assert str(caught.value).startswith(str(good)) and '\n' not in str(caught.value)


def test_replay_file_compressed_members_are_refused_before_inflating(good):
    arrays, metadata = members(good)
    rewrite(good, arrays, metadata, compress=True)
    with pytest.raises(PolicyFileError, match='is compressed'):
        read_replay(good, ROWS)


def test_replay_file_every_flipped_byte_is_refused_or_changes_nothing(good):
    """CRC-32, headers and value checks together: no flip gives another exception or silently other data."""
    original, data = ReplayStore(ROWS, 4, prioritized=True), good.read_bytes()
    original.load(good)
    outcomes = {'refused': 0, 'same data': 0}
    for offset in range(0, len(data), 3):  # every third byte: each field of each member is hit
        flipped = bytearray(data)
        flipped[offset] ^= 0x10
        good.write_bytes(bytes(flipped))
        store = ReplayStore(ROWS, 4, prioritized=True)
        try:
            store.load(good)
        except PolicyFileError:
            outcomes['refused'] += 1
            continue
        for name in COLUMNS:  # a flip in a field zipfile does not read (a time stamp) is harmless
            np.testing.assert_array_equal(getattr(store.contents(), name), getattr(original.contents(), name))
        assert store.stats() == original.stats()
        outcomes['same data'] += 1
    print(f'{sum(outcomes.values())} single-byte flips of a {len(data)}-byte file: {outcomes}')
    assert outcomes['refused'] > len(data) // 6


@pytest.mark.parametrize('rows', [10**12, 2**52])
def test_replay_file_header_claiming_terabytes_is_refused_in_bounded_memory_and_time(tmp_path, rows):
    """A 2 KB file whose metadata and npy headers claim ``rows`` rows: refused before any allocation."""
    path = tmp_path / 'bomb.npz'
    metadata = {'format_version': 1, 'capacity': rows, 'observation_size': 1, 'action_size': 1, 'size': rows,
                'adds': rows, 'drops': 0, 'samples': 0, 'prioritized': False, 'max_priority': 1.0, 'rng': {}}
    with zipfile.ZipFile(path, 'w') as archive:
        archive.writestr('replay_metadata.npy', _uint8_member(json.dumps(metadata).encode()))
        for name in COLUMNS:
            archive.writestr(f'{name}.npy', npy_header_only((rows, 1) if 'observation' in name or name == 'action'
                                                             else (rows,)))
    snippet = (f'from rl_agent.replay_store import ReplayStore\n'
               f'ReplayStore(1000, 1).load({str(path)!r})\n')
    result = run_python(snippet, timeout=10.0)
    print(f'claimed {rows} rows: exit {result.returncode}, {result.peak_mb:.0f} MB, {result.seconds:.2f} s')
    assert result.returncode == 1 and 'PolicyFileError' in result.stderr
    assert f'holds 64 bytes of data, its header announces {rows * 8}' in result.stderr
    assert result.peak_mb < 300 and result.seconds < 10


def _uint8_member(raw: bytes) -> bytes:
    stream = io.BytesIO()
    np.save(stream, np.frombuffer(raw, dtype=np.uint8))
    return stream.getvalue()


def test_replay_file_rows_outside_the_env_are_left_out_on_load_and_counted(tmp_path):
    moves = lake(20)
    bad_action, bad_state = np.isin(np.arange(20), [2, 5, 11]), np.isin(np.arange(20), [7, 13])
    moves.action[bad_action] = 7.0
    moves.next_observation[bad_state] = 16.0  # one past the last state
    moves.observation[19] = 2.5
    poisoned = ReplayStore(50, 1)
    poisoned.add(moves)  # the store trusts its caller; the env check is at the boundary
    path = poisoned.save(tmp_path / 'replay.npz')
    store = ReplayStore(50, 1)
    faults = store.load(path, FROZEN_LAKE)
    assert faults.counts == {'action out of range': 3, 'next_obs outside the space': 2, 'obs outside the space': 1}
    assert 'action in row 2 is [7.0], expected an integer in [0, 4)' in faults.first['action out of range']
    kept = ~(bad_action | bad_state | (np.arange(20) == 19))
    assert store.contents().reward.tolist() == moves.reward[kept].tolist()
    assert store.stats() == {'size': 14, 'adds': 20, 'drops': 6, 'samples': 0}  # adds = size + drops still
    store.save(path, FROZEN_LAKE)
    again = ReplayStore(50, 1)
    assert not again.load(path, FROZEN_LAKE).counts and len(again) == 14
    other = EnvInfo('FrozenLake-v1', num_envs=64, observation_size=1, num_actions=4, num_states=64,
                    options={'map_name': '8x8'})
    with pytest.raises(PolicyFileError, match="holds transitions of 'FrozenLake-v1' {}, the env is 'Froz"):
        ReplayStore(50, 1).load(path, other)


def test_replay_file_load_keeps_the_newest_rows_of_a_larger_window(tmp_path):
    store = ReplayStore(1000, 1)
    store.add(lake(1000))
    path = store.save(tmp_path / 'replay.npz', FROZEN_LAKE)
    small = ReplayStore(10, 1)
    assert not small.load(path, FROZEN_LAKE)
    assert small.contents().reward.tolist() == list(range(990, 1000))
    assert small.stats() == {'size': 10, 'adds': 1000, 'drops': 990, 'samples': 0}
