"""Write a corpus of bad bag files into a directory: what a crash, a flipped bit or a hostile sender leaves.

    python test/make_bad_files.py DIR      # or build(Path(DIR)) from Python

Every case starts from one good bag (a seeded random-policy FrozenLake
session: the latched ``/rl/env_info`` and one step message per batch step,
zstd chunks of a few KB, as the recorder writes it) and breaks it one way:
truncated, bit-flipped, message indexes pointing elsewhere, a chunk header
claiming any size, zstd and lz4 bombs (1 GiB of zeros in a few KB or MB,
declared as such or not), YAML alias bombs and oversized YAML, message type
names that name modules (``os/msg/Path``, ``antigravity/msg/X``, ``../x``,
and a package beside the bag that writes a marker file if it is ever
imported), junk step messages and rows inside a good bag, an env_info that is
not JSON, not an MCAP file at all. ``build`` returns the paths by case name,
and ``GOOD_ROWS``/``ground_truth`` give what the junk-row bag must still
yield, built from the generated rows, not read back.
"""

from __future__ import annotations

import json
import random
import shutil
import struct
import sys
from dataclasses import asdict
from functools import cache
from pathlib import Path

import lz4.frame
import numpy as np
import zstandard

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from msg_bridge.bags import ENV_INFO_TOPIC, STEP_TOPIC, Writer  # noqa: E402
from msg_bridge.bags.mcap import MAGIC, ChunkRef, McapFile  # noqa: E402
from msg_bridge.bags.schema import encode_float64_multiarray, encode_string  # noqa: E402
from msg_bridge.contract import (  # noqa: E402
    ACTION,
    ENV_INDEX,
    REWARD,
    EnvInfo,
    split_step_rows,
    step_columns_label,
)

STEP_TYPE = 'std_msgs/msg/Float64MultiArray'
STRING_TYPE = 'std_msgs/msg/String'
NUM_ENVS = 4
BATCH_STEPS = 150
OBS = ACTION + 1
"""The observation column of these FrozenLake rows (one action column before it)."""
GIB = 1 << 30
MARKER_PACKAGE = 'imported_by_type_name'
"""A package written beside the type-name bags: importing its ``msg`` module writes ``MARKER``."""
MARKER = 'imported.marker'
BAD_TYPES = {'type_os': 'os/msg/Path', 'type_antigravity': 'antigravity/msg/X', 'type_dotdot': '../x',
             'type_marker': f'{MARKER_PACKAGE}/msg/Probe'}


def good_rows(seed: int = 3) -> tuple[np.ndarray, EnvInfo]:
    """Step rows of a random policy on FrozenLake 4x4 (``NUM_ENVS`` envs), and its env description."""
    from rl_agent.rollouts import collect_rows
    from rl_env_sim.envs import make_env

    env = make_env('FrozenLake-v1', NUM_ENVS)
    rng = np.random.default_rng(seed)
    rows = collect_rows(env, lambda obs: rng.integers(env.num_actions, size=len(obs)), BATCH_STEPS, seed)
    info = EnvInfo(env='FrozenLake-v1', num_envs=NUM_ENVS, observation_size=1, num_actions=env.num_actions,
                   num_states=env.num_states, max_episode_steps=env.max_episode_steps, seed=seed)
    return rows, info


def ground_truth(rows: np.ndarray) -> set[tuple]:
    """Every transition the rows hold, found by hand: a row of step k and one of step k + 1 in one episode.

    Keys are (env, episode, step after the move, s, a, r, s', terminated, truncated).
    """
    steps = split_step_rows(rows, 1)
    by_key = {key: row for row, key in enumerate(zip(steps.env_index, steps.episode, steps.step))}
    found = set()
    for (env, episode, step), after in by_key.items():
        before = by_key.get((env, episode, step - 1))
        if before is not None:
            found.add((env, episode, step, steps.observation[before, 0], steps.action[after, 0], steps.reward[after],
                       steps.observation[after, 0], steps.terminated[after], steps.truncated[after]))
    return found


def write_bag(path: Path, rows: np.ndarray, info: EnvInfo | None, *, compression: str = 'zstd',
              extra: list[tuple[bytes, int]] = (), info_text: str | None = None,
              step_type: str = STEP_TYPE) -> Path:
    """One step message per batch step; ``extra`` (data, index before which it goes) adds more step messages."""
    label = step_columns_label(1, 1)
    messages = [encode_float64_multiarray(rows[start:start + NUM_ENVS], label)
                for start in range(0, len(rows), NUM_ENVS)]
    for data, position in sorted(extra, key=lambda item: -item[1]):
        messages.insert(position, data)
    definition = None if step_type == STEP_TYPE else 'float64[] data\n'
    with Writer(path, compression=compression, chunk_size=4_000) as writer:
        if info is not None or info_text is not None:
            writer.add_topic(ENV_INFO_TOPIC, STRING_TYPE)
            writer.write(ENV_INFO_TOPIC, encode_string(info_text or json.dumps(asdict(info))), 1_000)
        writer.add_topic(STEP_TOPIC, step_type, definition=definition)
        for number, data in enumerate(messages):
            writer.write(STEP_TOPIC, data, 2_000 + 1_000_000 * number)
    return path


def _mcap(bag: Path) -> Path:
    return next(bag.glob('*.mcap'))


def _copy(source: Path, target: Path) -> Path:
    shutil.copytree(source, target)
    return target


def _records(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, position, end) of each top-level record of an MCAP file."""
    found, position = [], len(MAGIC)
    while position + 9 <= len(data):
        opcode, length = struct.unpack_from('<BQ', data, position)
        end = position + 9 + length
        found.append((opcode, position, end))
        position = end
    return found


def truncated(good: Path, target: Path, fraction: float, keep_metadata: bool) -> Path:
    _copy(good, target)
    file = _mcap(target)
    data = file.read_bytes()
    file.write_bytes(data[:int(len(data) * fraction)])
    if not keep_metadata:
        (target / 'metadata.yaml').unlink()
    return target


def bit_flipped(good: Path, target: Path, seed: int, flips: int) -> Path:
    _copy(good, target)
    file = _mcap(target)
    data = bytearray(file.read_bytes())
    rng = random.Random(seed)
    for _ in range(flips):
        position = rng.randrange(len(MAGIC), len(data))
        data[position] ^= 1 << rng.randrange(8)
    file.write_bytes(bytes(data))
    return target


def index_corrupt(good: Path, target: Path) -> Path:
    """Every Message Index record's offsets moved: off by one, past the chunk, or onto another record."""
    _copy(good, target)
    file = _mcap(target)
    data = bytearray(file.read_bytes())
    indexes = [position for opcode, position, _ in _records(bytes(data)) if opcode == 0x07]
    for number, position in enumerate(indexes):
        body = position + 9
        (length,) = struct.unpack_from('<I', data, body + 2)
        for entry in range(body + 6, body + 6 + length, 16):
            (offset,) = struct.unpack_from('<Q', data, entry + 8)
            moved = (offset + 1, offset + (1 << 40), 0, 2**64 - 1)[number % 4]
            struct.pack_into('<Q', data, entry + 8, moved)
    file.write_bytes(bytes(data))
    return target


def chunk_of(file: Path, index: int) -> ChunkRef:
    """Where the ``index``-th chunk of an .mcap file is (its reader closed again: no file left to the GC)."""
    mcap = McapFile(file)
    try:
        return mcap.chunks[index]
    finally:
        mcap.close()


def chunk_claims(good: Path, target: Path, size: int) -> Path:
    """The second chunk's header declares ``size`` uncompressed bytes."""
    _copy(good, target)
    file = _mcap(target)
    data = bytearray(file.read_bytes())
    chunk = chunk_of(file, 1)
    struct.pack_into('<Q', data, chunk.offset + 9 + 16, size)
    file.write_bytes(bytes(data))
    return target


@cache
def _zstd_zeros(size: int, announce: bool) -> bytes:
    compressor = zstandard.ZstdCompressor(level=1, write_content_size=announce)
    stream = compressor.compressobj(size=size if announce else -1)
    block = bytes(1 << 20)
    parts = [stream.compress(block) for _ in range(size // len(block))]
    return b''.join(parts) + stream.flush()


@cache
def _lz4_zeros(size: int, announce: bool) -> bytes:
    compressor = lz4.frame.LZ4FrameCompressor(content_checksum=False)
    block = bytes(1 << 20)
    parts = [compressor.begin(source_size=size if announce else 0)]
    parts += [compressor.compress(block) for _ in range(size // len(block))]
    return b''.join(parts) + compressor.flush()


def bomb(good: Path, target: Path, compression: str, declared: int, announce: bool) -> Path:
    """The good bag with its second chunk replaced by ``GIB`` zeros compressed, declaring ``declared`` bytes."""
    _copy(good, target)
    file = _mcap(target)
    data = file.read_bytes()
    chunk = chunk_of(file, 1)
    payload = (_zstd_zeros if compression == 'zstd' else _lz4_zeros)(GIB, announce)
    name = compression.encode()
    body = (struct.pack('<QQQI', chunk.start_time, chunk.end_time, declared, 0) + struct.pack('<I', len(name))
            + name + struct.pack('<Q', len(payload)) + payload)
    (length,) = struct.unpack_from('<Q', data, chunk.offset + 1)
    record = struct.pack('<BQ', 0x06, len(body)) + body
    file.write_bytes(data[:chunk.offset] + record + data[chunk.offset + 9 + length:])
    return target


def yaml_bomb(good: Path, target: Path, depth: int = 9) -> Path:
    """metadata.yaml of nested aliases: 9 levels of 9 expand to 9**9 strings (3 KB of text)."""
    _copy(good, target)
    lines = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    lines += [f'a{i}: &a{i} [' + ', '.join([f'*a{i - 1}'] * 9) + ']' for i in range(1, depth)]
    lines.append(f'rosbag2_bagfile_information: {{version: 9, storage_identifier: mcap, files: *a{depth - 1}}}')
    (target / 'metadata.yaml').write_text('\n'.join(lines) + '\n')
    return target


def qos_bomb(good: Path, target: Path) -> Path:
    """Humble-style metadata whose offered_qos_profiles string is itself an alias bomb."""
    _copy(good, target)
    inner = '\n'.join(['- &a0 {depth: 1}'] + [f'- &a{i} [' + ', '.join([f'*a{i - 1}'] * 9) + ']'
                                               for i in range(1, 9)])
    text = (target / 'metadata.yaml').read_text()
    text = text.replace('offered_qos_profiles:', f'offered_qos_profiles: {json.dumps(inner)}\n      unused:', 1)
    (target / 'metadata.yaml').write_text(text)
    return target


def yaml_huge(good: Path, target: Path) -> Path:
    _copy(good, target)
    path = target / 'metadata.yaml'
    path.write_text(path.read_text() + '#' + 'x' * (9 << 20) + '\n')
    return target


def path_outside(good: Path, target: Path) -> Path:
    """metadata.yaml that lists a file outside the bag directory."""
    _copy(good, target)
    path = target / 'metadata.yaml'
    path.write_text(path.read_text().replace('good_0.mcap', '../good/good_0.mcap'))
    return target


def type_name_bag(target: Path, rows: np.ndarray, info: EnvInfo, type_name: str) -> Path:
    """A good bag whose step topic names ``type_name`` (metadata and schema), beside the marker package."""
    write_bag(target, rows, info, step_type=type_name)
    package = target.parent / MARKER_PACKAGE / 'msg'
    package.mkdir(parents=True, exist_ok=True)
    (package.parent / '__init__.py').write_text('')
    marker = target.parent / MARKER
    (package / '__init__.py').write_text(f'open({str(marker)!r}, "w").write("imported")\nclass Probe: pass\n')
    return target


def junk_messages(rows: np.ndarray) -> list[tuple[bytes, int]]:
    """Step messages a careless or hostile publisher adds to a good session (data, message position)."""
    label = step_columns_label(1, 1)
    junk_row = rows[5:6].copy()
    junk_row[0, REWARD] = np.nan                              # reward NaN
    wild_env = rows[9:10].copy()
    wild_env[0, ENV_INDEX] = 2.0**52                          # env index far outside the announced range
    outside = rows[13:14].copy()
    outside[0, OBS] = 99.0                                    # a state past num_states
    wide = np.hstack([rows[17:18], [[0.5]]])                  # obs[2]: other columns than env_info's
    garbage = b'\x00\x01\x00\x00' + struct.pack('<I', 2) + b'\xff' * 40
    return [(encode_float64_multiarray(junk_row, label), 3), (encode_float64_multiarray(wild_env, label), 10),
            (encode_float64_multiarray(outside, label), 20),
            (encode_float64_multiarray(wide, step_columns_label(1, 2)), 30), (garbage, 40), (b'\x07', 50)]


def not_mcap(target: Path, data: bytes) -> Path:
    target.mkdir()
    (target / 'broken_0.mcap').write_bytes(data)
    return target


def build(directory: Path) -> dict[str, Path]:
    """Write every case into ``directory``; returns the bag path of each case by name."""
    directory.mkdir(parents=True, exist_ok=True)
    rows, info = good_rows()
    good = write_bag(directory / 'good', rows, info)
    good_lz4 = write_bag(directory / 'good_lz4', rows, info, compression='lz4')
    cases = {'good': good, 'good_lz4': good_lz4}
    cases['truncated'] = truncated(good, directory / 'truncated', 0.6, keep_metadata=False)
    cases['truncated_with_metadata'] = truncated(good, directory / 'truncated_with_metadata', 0.4, keep_metadata=True)
    cases['truncated_in_header'] = truncated(good, directory / 'truncated_in_header', 0.002, keep_metadata=False)
    for seed in range(2):
        cases[f'bitflip_{seed}'] = bit_flipped(good, directory / f'bitflip_{seed}', seed, flips=4)
        cases[f'bitflip_lz4_{seed}'] = bit_flipped(good_lz4, directory / f'bitflip_lz4_{seed}', seed, flips=4)
    cases['index_corrupt'] = index_corrupt(good, directory / 'index_corrupt')
    cases['chunk_claims_2_62'] = chunk_claims(good, directory / 'chunk_claims_2_62', 1 << 62)
    cases['chunk_claims_1_gib'] = chunk_claims(good, directory / 'chunk_claims_1_gib', GIB)
    cases['zstd_bomb'] = bomb(good, directory / 'zstd_bomb', 'zstd', GIB, announce=True)
    cases['zstd_bomb_small_claim'] = bomb(good, directory / 'zstd_bomb_small_claim', 'zstd', 100_000, announce=True)
    cases['zstd_bomb_unannounced'] = bomb(good, directory / 'zstd_bomb_unannounced', 'zstd', 100_000, announce=False)
    cases['lz4_bomb'] = bomb(good, directory / 'lz4_bomb', 'lz4', GIB, announce=True)
    cases['lz4_bomb_small_claim'] = bomb(good, directory / 'lz4_bomb_small_claim', 'lz4', 100_000, announce=True)
    cases['lz4_bomb_unannounced'] = bomb(good, directory / 'lz4_bomb_unannounced', 'lz4', 100_000, announce=False)
    cases['yaml_bomb'] = yaml_bomb(good, directory / 'yaml_bomb')
    cases['yaml_qos_bomb'] = qos_bomb(good, directory / 'yaml_qos_bomb')
    cases['yaml_huge'] = yaml_huge(good, directory / 'yaml_huge')
    cases['path_outside'] = path_outside(good, directory / 'path_outside')
    types = directory / 'types'
    types.mkdir()
    for name, type_name in BAD_TYPES.items():
        cases[name] = type_name_bag(types / name, rows, info, type_name)
    cases['junk_rows'] = write_bag(directory / 'junk_rows', rows, info, extra=junk_messages(rows))
    cases['env_info_not_json'] = write_bag(directory / 'env_info_not_json', rows, None, info_text='{"env": [1')
    cases['not_mcap'] = not_mcap(directory / 'not_mcap', b'PK\x03\x04' + bytes(100))
    cases['empty_mcap'] = not_mcap(directory / 'empty_mcap', b'')
    cases['magic_only'] = not_mcap(directory / 'magic_only', MAGIC)
    return cases


if __name__ == '__main__':
    for case, path in build(Path(sys.argv[1])).items():
        print(f'{case}: {path}')
