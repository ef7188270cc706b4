"""Saved tables and weights: ``NAME.npz`` for the arrays, ``NAME.json`` beside it.

No pickle is ever written or loaded. Writes are atomic (a temporary file in
the same directory, then a rename), so a crash mid-write leaves the previous
file whole. Loading checks the format version and the array shapes the
metadata promises, and raises PolicyFileError naming the file otherwise.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from msg_bridge.errors import PolicyFileError

__all__ = ['FORMAT_VERSION', 'save_arrays', 'load_arrays', 'atomic_write', 'restore', 'policy_exists']

FORMAT_VERSION = 1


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


def load_arrays(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict]:
    """Read arrays and metadata written by ``save_arrays``.

    :raises PolicyFileError: a missing, truncated or foreign file, another
        format version, or arrays whose shapes differ from the metadata.
    """
    arrays_path, metadata_path = _paths(path)
    try:
        metadata = json.loads(metadata_path.read_text())
    except FileNotFoundError:
        raise PolicyFileError(f'{metadata_path}: no such file') from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise PolicyFileError(f'{metadata_path}: not valid JSON ({error})') from None
    version = metadata.get('format_version') if isinstance(metadata, dict) else None
    if version != FORMAT_VERSION:
        raise PolicyFileError(f'{metadata_path}: format_version is {version!r}, this build reads {FORMAT_VERSION}')
    try:
        with np.load(arrays_path, allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files}
    except FileNotFoundError:
        raise PolicyFileError(f'{arrays_path}: no such file') from None
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as error:
        raise PolicyFileError(f'{arrays_path}: unreadable or truncated ({error})') from None
    for name, shape in metadata.get('shapes', {}).items():
        if name not in arrays:
            raise PolicyFileError(f'{arrays_path}: array {name!r} is missing')
        if list(arrays[name].shape) != shape:
            raise PolicyFileError(
                f'{arrays_path}: array {name!r} has shape {list(arrays[name].shape)}, metadata says {shape}'
            )
    return arrays, metadata


def restore(agent, path: str | os.PathLike, algorithm: str) -> dict:
    """Load a saved policy into an agent built for the same env; returns the metadata.

    :raises PolicyFileError: another algorithm, or arrays of other shapes than the agent's.
    """
    arrays, metadata = load_arrays(path)
    saved = metadata.get('algorithm')
    if saved != algorithm:
        raise PolicyFileError(f'{path}: holds a {saved!r} policy, the learner runs {algorithm!r}')
    expected_arrays = agent.state()
    envs = len(arrays['env_index']) if 'env_index' in expected_arrays and 'env_index' in arrays else 0
    for name, expected in expected_arrays.items():
        if name not in arrays:
            raise PolicyFileError(f'{path}: array {name!r} is missing')
        shape = list(np.shape(expected))
        if name in agent.per_env_arrays or name == 'env_index':
            shape[0] = envs
        if list(arrays[name].shape) != shape:
            raise PolicyFileError(f'{path}: array {name!r} has shape {list(arrays[name].shape)}, '
                                  f'this env needs {shape}')
    agent.load_state(arrays)
    return metadata
