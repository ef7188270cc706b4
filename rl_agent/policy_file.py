"""Saved tables and weights: ``NAME.npz`` for the arrays, ``NAME.json`` beside it.

No pickle is ever written or loaded. Writes are atomic (a temporary file in
the same directory, then a rename), so a crash mid-write leaves the previous
file whole. A policy file is an input like any message (DESIGN rule 9), so
loading is bounded and checked before anything is served:

- the JSON is at most ``MAX_METADATA_BYTES``, an object with the format
  version, an ``algorithm`` name, an ``env`` and a ``config`` mapping and
  counters that are non-negative integers;
- the ``.npz`` is read member by member with ``zipfile`` and numpy's ``.npy``
  header parser, not ``np.load``: every header is checked first (plain
  numeric, boolean or short text dtypes only, so no pickled object can be in
  it; a declared size that the member really holds; at most
  ``MAX_POLICY_BYTES`` in all), so a hostile file cannot make the loader
  allocate more than it allows;
- ``restore`` then holds the arrays against the agent's own ``state()``: every
  array it has is there, with its dtype and shape (per-env arrays have one row
  per entry of ``env_index``, distinct integral env indices), and every
  floating-point array is finite. That covers the Q tables (q_learning,
  model_based), the weights and biases (q_approx), theta and the baseline
  (policy_search), the bandits' counts, sums and regressions; an agent's
  ``load_state`` checks what only it knows (counts not negative, a fitted-Q
  regressor's structure). Any failure is a ``PolicyFileError`` naming the
  file, the array and the problem.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from msg_bridge.contract import MAX_EXACT_ID
from msg_bridge.errors import PolicyFileError

__all__ = [
    'FORMAT_VERSION', 'MAX_POLICY_BYTES', 'MAX_METADATA_BYTES', 'save_arrays', 'load_arrays', 'atomic_write',
    'restore', 'policy_exists', 'check_nonnegative',
]

FORMAT_VERSION = 1
MAX_POLICY_BYTES = 1 << 30
"""Most bytes of array data a policy file may declare (the largest fitted-Q forests are a few hundred MB)."""
MAX_METADATA_BYTES = 1 << 20
MAX_ARRAYS = 4096
MAX_TEXT_CHARACTERS = 256
"""Longest text array (a fitted-Q regressor name) a policy file may hold."""
_COUNTERS = ('steps', 'env_steps', 'episodes', 'updates', 'plans', 'fits')
_MAPPINGS = ('env', 'config', 'shapes')
_HEADER_READERS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}


def _paths(path: str | os.PathLike) -> tuple[Path, Path]:
    base = Path(path)
    if base.suffix in ('.npz', '.json'):
        base = base.with_suffix('')
    return base.with_suffix('.npz'), base.with_suffix('.json')


def atomic_write(target: Path, write) -> None:
    """Call ``write(file)`` on a temporary file next to ``target``, then rename it over ``target``."""
    target.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=target.parent, prefix=f'.{target.name}.', suffix='.tmp')
    try:
        with os.fdopen(handle, 'wb') as stream:
            write(stream)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(temporary, target)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def policy_exists(path: str | os.PathLike) -> bool:
    """Whether a policy was saved at ``path`` (both of its files are there)."""
    return all(part.exists() for part in _paths(path))


def save_arrays(path: str | os.PathLike, arrays: dict[str, np.ndarray], metadata: dict) -> Path:
    """Write the arrays and their metadata; returns the ``.npz`` path."""
    arrays_path, metadata_path = _paths(path)
    shapes = {name: list(np.shape(value)) for name, value in arrays.items()}
    document = {'format_version': FORMAT_VERSION, 'shapes': shapes, **metadata}
    atomic_write(arrays_path, lambda stream: np.savez(stream, **arrays))
    text = json.dumps(document, indent=2, sort_keys=True).encode()
    atomic_write(metadata_path, lambda stream: stream.write(text))
    return arrays_path


def _read_metadata(metadata_path: Path) -> dict:
    try:
        with open(metadata_path, 'rb') as stream:
            text = stream.read(MAX_METADATA_BYTES + 1)
    except FileNotFoundError:
        raise PolicyFileError(f'{metadata_path}: no such file') from None
    except OSError as error:
        raise PolicyFileError(f'{metadata_path}: cannot be read ({error.strerror or error})') from None
    if len(text) > MAX_METADATA_BYTES:
        raise PolicyFileError(f'{metadata_path}: larger than {MAX_METADATA_BYTES} bytes, not a policy\'s metadata')
    try:
        metadata = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as error:
        raise PolicyFileError(f'{metadata_path}: not valid JSON ({error})') from None
    _check_metadata(metadata_path, metadata)
    return metadata


def _check_metadata(metadata_path: Path, metadata: object) -> None:
    if not isinstance(metadata, dict):
        raise PolicyFileError(f'{metadata_path}: expected a JSON object, got {type(metadata).__name__}')
    version = metadata.get('format_version')
    if version != FORMAT_VERSION:
        raise PolicyFileError(f'{metadata_path}: format_version is {version!r}, this build reads {FORMAT_VERSION}')
    if not isinstance(metadata.get('algorithm'), str):
        raise PolicyFileError(f'{metadata_path}: algorithm is {metadata.get("algorithm")!r}, expected a name')
    for key in _MAPPINGS:
        if not isinstance(metadata.get(key, {}), dict):
            raise PolicyFileError(f'{metadata_path}: {key} is {metadata[key]!r:.100}, expected a mapping')
    for key in _COUNTERS:
        value = metadata.get(key, 0)
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < MAX_EXACT_ID:
            raise PolicyFileError(f'{metadata_path}: {key} is {value!r:.100}, expected an integer in [0, 2**53)')
    for name, shape in metadata.get('shapes', {}).items():
        if not isinstance(shape, list) or not all(isinstance(size, int) and size >= 0 for size in shape):
            raise PolicyFileError(f'{metadata_path}: shapes[{name!r}] is {shape!r:.100}, expected a list of sizes')


def _header(archive: zipfile.ZipFile, member: zipfile.ZipInfo, where: str) -> tuple[tuple[int, ...], np.dtype]:
    """The declared shape and dtype of one ``.npy`` member, checked against what the member holds.

    :raises PolicyFileError: not an array, an object (pickle) or other unsupported dtype, a declared
        size the member does not hold.
    """
    try:
        with archive.open(member) as stream:
            version = np.lib.format.read_magic(stream)
            if version not in _HEADER_READERS:
                raise ValueError(f'.npy format version {version} (this build reads 1.0 and 2.0)')
            shape, _, dtype = _HEADER_READERS[version](stream)
            header_size = stream.tell()
    except (ValueError, SyntaxError, TypeError, OSError, EOFError, zipfile.BadZipFile) as error:
        raise PolicyFileError(f'{where}: not a .npy array ({str(error)[:200]})') from None
    if dtype.hasobject or dtype.fields is not None or dtype.subdtype is not None or dtype.kind not in 'biufU':
        raise PolicyFileError(f'{where}: dtype {dtype.str!r} refused (numbers, booleans and short text only: '
                              'no pickled objects)')
    if dtype.kind == 'U' and dtype.itemsize > 4 * MAX_TEXT_CHARACTERS:
        raise PolicyFileError(f'{where}: text of {dtype.itemsize // 4} characters, at most {MAX_TEXT_CHARACTERS}')
    size = math.prod(shape) * dtype.itemsize
    if size > MAX_POLICY_BYTES:
        raise PolicyFileError(f'{where}: declares shape {list(shape)} ({size} bytes), '
                              f'more than a policy may hold ({MAX_POLICY_BYTES})')
    if header_size + size != member.file_size:
        raise PolicyFileError(f'{where}: declares shape {list(shape)} of {dtype.str} ({size} bytes), '
                              f'the member holds {member.file_size - header_size}')
    return shape, dtype


def _read_arrays(arrays_path: Path) -> dict[str, np.ndarray]:
    """Every array of the ``.npz``, each header checked before its data is read."""
    arrays: dict[str, np.ndarray] = {}
    total = 0
    with zipfile.ZipFile(arrays_path) as archive:
        members = archive.infolist()
        if len(members) > MAX_ARRAYS:
            raise PolicyFileError(f'{arrays_path}: {len(members)} members, a policy holds at most {MAX_ARRAYS}')
        for member in members:
            name = member.filename.removesuffix('.npy')
            where = f'{arrays_path}: array {name!r}'
            if not member.filename.endswith('.npy') or name in arrays:
                raise PolicyFileError(f'{arrays_path}: member {member.filename!r:.200} is not one more .npy array')
            _header(archive, member, where)
            total += member.file_size
            if total > MAX_POLICY_BYTES:
                raise PolicyFileError(f'{arrays_path}: more than {MAX_POLICY_BYTES} bytes of arrays')
            with archive.open(member) as stream:
                arrays[name] = np.lib.format.read_array(stream, allow_pickle=False)
    return arrays


def load_arrays(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict]:
    """Read arrays and metadata written by ``save_arrays``, bounded and checked as the module says.

    :raises PolicyFileError: a missing, truncated, oversized or foreign file, another format
        version, malformed metadata, or arrays whose shapes differ from the metadata.
    """
    arrays_path, metadata_path = _paths(path)
    metadata = _read_metadata(metadata_path)
    try:
        arrays = _read_arrays(arrays_path)
    except FileNotFoundError:
        raise PolicyFileError(f'{arrays_path}: no such file') from None
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as error:
        raise PolicyFileError(f'{arrays_path}: unreadable or truncated ({str(error)[:200]})') from None
    for name, shape in metadata.get('shapes', {}).items():
        if name not in arrays:
            raise PolicyFileError(f'{arrays_path}: array {name!r} is missing')
        if list(arrays[name].shape) != shape:
            raise PolicyFileError(
                f'{arrays_path}: array {name!r} has shape {list(arrays[name].shape)}, metadata says {shape}'
            )
    return arrays, metadata


def check_nonnegative(arrays: dict[str, np.ndarray], *names: str) -> None:
    """For an agent's ``load_state``: counts cannot be negative.

    :raises PolicyFileError: naming the first array with a negative entry.
    """
    for name in names:
        if (arrays[name] < 0).any():
            raise PolicyFileError(f'array {name!r} has negative entries ({float(arrays[name].min())!r}), '
                                  'expected counts')


def _check_env_index(env_index: np.ndarray, where: str) -> None:
    if env_index.ndim != 1:
        raise PolicyFileError(f'{where} has shape {list(env_index.shape)}, expected one env index per row')
    if ((env_index < 0) | (env_index >= MAX_EXACT_ID)).any() or len(np.unique(env_index)) != len(env_index):
        raise PolicyFileError(f'{where}: env indices must be distinct integers in [0, 2**53)')


def _check_against(path: str | os.PathLike, arrays: dict[str, np.ndarray], agent) -> None:
    """Hold the file's arrays against a freshly built agent's ``state()``."""
    expected_arrays = agent.state()
    per_env = set(agent.per_env_arrays)
    if 'env_index' in expected_arrays:
        per_env.add('env_index')
        if 'env_index' not in arrays:
            raise PolicyFileError(f'{path}: array \'env_index\' is missing')
        _check_env_index(arrays['env_index'], f'{path}: array \'env_index\'')
    for name, expected in expected_arrays.items():
        expected = np.asarray(expected)
        if name not in arrays:
            raise PolicyFileError(f'{path}: array {name!r} is missing')
        array = arrays[name]
        shape = list(expected.shape)
        if name in per_env:
            shape[0] = len(arrays['env_index'])
        if list(array.shape) != shape:
            raise PolicyFileError(f'{path}: array {name!r} has shape {list(array.shape)}, this env needs {shape}')
        if array.dtype != expected.dtype and not (array.dtype.kind == expected.dtype.kind == 'U'):
            raise PolicyFileError(f'{path}: array {name!r} has dtype {array.dtype.str}, expected {expected.dtype.str}')


def _check_finite(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> None:
    for name, array in arrays.items():
        if array.dtype.kind == 'f' and not np.isfinite(array).all():
            bad = array[~np.isfinite(array)].flat[0]
            count = int(np.count_nonzero(~np.isfinite(array)))
            raise PolicyFileError(f'{path}: array {name!r} holds {count} non-finite entries ({float(bad)!r}), '
                                  'expected finite numbers')


def restore(agent, path: str | os.PathLike, algorithm: str) -> dict:
    """Load a saved policy into an agent built for the same env; returns the metadata.

    :raises PolicyFileError: another algorithm, a missing array, another shape or dtype than the
        agent's, a non-finite entry, or what the agent's own ``load_state`` refuses.
    """
    arrays, metadata = load_arrays(path)
    saved = metadata.get('algorithm')
    if saved != algorithm:
        raise PolicyFileError(f'{path}: holds a {saved!r} policy, the learner runs {algorithm!r}')
    _check_against(path, arrays, agent)
    _check_finite(path, arrays)
    try:
        agent.load_state(arrays)
    except PolicyFileError as error:
        raise PolicyFileError(f'{path}: {error}') from None
    return metadata
