"""The replay store: a fixed window of the most recent transitions, sampled at random.

Learning from a random mini-batch of past moves, instead of only the move just
made, breaks the correlation between consecutive updates and reuses each real
step many times. The store is a ring buffer preallocated at its capacity,
with a write position that wraps, so adding a batch costs at most two slice
copies per column whatever the capacity, and the oldest transitions fall out
once the window is full. Each ``Transitions`` column is a writable numpy view
(``store.columns``) of one packed record array: the bytes are exactly those of
the columns, and a random mini-batch reads one record per row rather than
eight scattered arrays, which measured 1.7x faster sampling at capacity
1,000,000 than separate column arrays (bench/replay.py).

Sampling is uniform by default, from a seeded ``numpy.random.Generator``
(DESIGN rule 8). With ``prioritized=True`` it draws in proportion to
``(|td_error| + epsilon) ** alpha`` through a sum-tree, and
``sample_batch`` returns the importance weights that correct for it
(Schaul et al., 2016, "Prioritized Experience Replay").

The whole window can be written to and read back from a ``.npz`` file
(atomically, no pickle), so a replay node survives restarts. No ROS import.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from msg_bridge.errors import PolicyFileError
from msg_bridge.transitions import Transitions
from rl_agent.policy_file import atomic_write
from rl_agent.sum_tree import SumTree

__all__ = ['ReplayStore', 'SampledBatch', 'REPLAY_FORMAT_VERSION', 'stored_sizes']

REPLAY_FORMAT_VERSION = 1
COLUMNS = tuple(Transitions.__dataclass_fields__)
_META_KEY = 'replay_metadata'


@dataclass(frozen=True)
class SampledBatch:
    """A sampled mini-batch with where it came from and how much each row counts.

    ``weights`` are the importance weights (all ones in uniform mode), scaled
    so the largest is 1; ``indices`` name the slots to pass back to
    ``update_priorities`` with the batch's new TD errors.
    """

    transitions: Transitions
    indices: np.ndarray
    weights: np.ndarray


class ReplayStore:
    """A ring buffer of transitions with uniform or prioritized sampling.

    :param capacity: how many transitions the window holds; the oldest fall out.
    :param observation_size: D, the width of an observation.
    :param action_size: K, the width of an action.
    :param seed: seed of the sampling generator.
    :param prioritized: sample by TD error instead of uniformly.
    :param alpha: how strongly priorities skew sampling (0 is uniform).
    :param beta: importance-weight exponent (1 corrects the skew fully).
    :param epsilon: added to |TD error| so no transition is never drawn again.
    """

    def __init__(
        self,
        capacity: int = 1000,
        observation_size: int = 1,
        action_size: int = 1,
        seed: int = 0,
        *,
        prioritized: bool = False,
        alpha: float = 0.6,
        beta: float = 0.4,
        epsilon: float = 1e-3,
    ) -> None:
        self.capacity = int(capacity)
        self.observation_size = int(observation_size)
        self.action_size = int(action_size)
        self.seed = seed
        self.prioritized = prioritized
        self.alpha, self.beta, self.epsilon = alpha, beta, epsilon
        self.rng = np.random.default_rng(seed)
        self._allocate()
        self.position = 0
        self.size = 0
        self.adds = 0
        self.drops = 0
        self.samples = 0
        self.tree = SumTree(self.capacity) if prioritized else None
        self.max_priority = 1.0

    def _allocate(self) -> None:
        """One packed record per slot, and a writable view of each field as a column.

        A random mini-batch then touches one 98-byte record per row (for 4-float
        observations) instead of eight separate arrays, which is what bounds
        sampling speed once the window no longer fits in the cache.
        """
        obs, act = (self.observation_size,), (self.action_size,)
        layout = np.dtype([
            ('observation', np.float64, obs), ('action', np.float64, act), ('reward', np.float64),
            ('next_observation', np.float64, obs), ('terminated', np.bool_), ('truncated', np.bool_),
            ('env_index', np.int64), ('episode', np.int64),
        ])
        self.records = np.zeros(self.capacity, dtype=layout)
        self.columns = {name: self.records[name] for name in COLUMNS}

    def __len__(self) -> int:
        return self.size

    @property
    def nbytes(self) -> int:
        """Bytes held by the columns (and the sum-tree, when prioritized)."""
        tree = self.tree.nbytes if self.tree is not None else 0
        return self.records.nbytes + tree

    def stats(self) -> dict[str, int]:
        """Counters: transitions held, added in total, pushed out, and handed out by sampling."""
        return {'size': self.size, 'adds': self.adds, 'drops': self.drops, 'samples': self.samples}

    def add(self, transitions: Transitions) -> None:
        """Append a batch; when the window is full the oldest transitions are overwritten."""
        count = len(transitions)
        if count == 0:
            return
        start = max(0, count - self.capacity)  # a batch longer than the window keeps its tail
        kept = count - start
        first = min(kept, self.capacity - self.position)
        for name, column in self.columns.items():
            values = getattr(transitions, name)
            column[self.position:self.position + first] = values[start:start + first]
            column[:kept - first] = values[start + first:]
        if self.tree is not None:
            self.tree.fill(self.position, self.position + first, self.max_priority)
            self.tree.fill(0, kept - first, self.max_priority)
        self.adds += count
        self.drops += max(0, self.size + count - self.capacity)
        self.size = min(self.capacity, self.size + count)
        self.position = (self.position + kept) % self.capacity

    def gather(self, indices: np.ndarray) -> Transitions:
        """The transitions in the given slots (copies, safe to keep)."""
        rows = np.take(self.records, indices)
        return Transitions(*(np.ascontiguousarray(rows[name]) for name in COLUMNS))

    def sample(self, batch_size: int) -> Transitions:
        """A mini-batch drawn with replacement (uniformly, or by priority in prioritized mode).

        :raises ValueError: when the store is empty.
        """
        return self.sample_batch(batch_size).transitions

    def sample_batch(self, batch_size: int) -> SampledBatch:
        """A mini-batch with its slot indices and importance weights.

        :raises ValueError: when the store is empty.
        """
        if self.size == 0:
            raise ValueError('replay store is empty: nothing to sample')
        if self.tree is None:
            indices = self.rng.integers(0, self.size, size=batch_size)
            weights = np.ones(batch_size)
        else:
            indices, weights = self._prioritized(batch_size)
        self.samples += batch_size
        return SampledBatch(self.gather(indices), indices, weights)

    def _prioritized(self, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        """Stratified draws from the sum-tree and their normalized importance weights."""
        total = self.tree.total
        bounds = (np.arange(batch_size) + self.rng.random(batch_size)) * (total / max(batch_size, 1))
        indices = np.minimum(self.tree.find(bounds), self.size - 1)
        probability = self.tree.leaves(indices) / total
        weights = (self.size * probability) ** -self.beta
        return indices, weights / weights.max(initial=np.finfo(float).tiny)

    def update_priorities(self, indices: np.ndarray, td_errors: np.ndarray) -> None:
        """Set the priority of sampled slots from their new TD errors (prioritized mode only).

        A slot overwritten since it was sampled takes the priority meant for its
        old transition; with windows much larger than a batch that is rare and harmless.
        """
        if self.tree is None:
            return
        priority = (np.abs(td_errors) + self.epsilon) ** self.alpha
        self.tree.update(np.asarray(indices), priority)
        self.max_priority = max(self.max_priority, float(priority.max(initial=0.0)))

    def _oldest_first(self, array: np.ndarray) -> np.ndarray:
        """The filled part of a per-slot array, from the oldest slot on (two slice copies)."""
        if self.size < self.capacity:
            return array[:self.size]
        return np.concatenate([array[self.position:], array[:self.position]])

    def contents(self) -> Transitions:
        """Every stored transition, oldest first."""
        records = self._oldest_first(self.records)
        return Transitions(*(np.ascontiguousarray(records[name]) for name in COLUMNS))

    def save(self, path: str | os.PathLike) -> Path:
        """Write the window, counters and sampler state to one ``.npz``, atomically."""
        target = Path(path)
        metadata = {
            'format_version': REPLAY_FORMAT_VERSION, 'capacity': self.capacity,
            'observation_size': self.observation_size, 'action_size': self.action_size,
            **self.stats(), 'prioritized': self.prioritized, 'max_priority': self.max_priority,
            'rng': self.rng.bit_generator.state,
        }
        contents = self.contents()
        arrays = {name: getattr(contents, name) for name in COLUMNS}
        if self.tree is not None:
            arrays['priority'] = self._oldest_first(self.tree.leaves(np.arange(self.capacity)))
        arrays[_META_KEY] = np.frombuffer(json.dumps(metadata).encode(), dtype=np.uint8)
        atomic_write(target, lambda stream: np.savez(stream, **arrays))
        return target

    def load(self, path: str | os.PathLike) -> None:
        """Replace the contents with a file written by ``save`` (its newest ``capacity`` rows).

        :raises PolicyFileError: a missing, truncated or foreign file, or other widths.
        """
        arrays, metadata = _read(Path(path))
        for name, width in (('observation_size', self.observation_size), ('action_size', self.action_size)):
            if metadata.get(name) != width:
                raise PolicyFileError(f'{path}: {name} is {metadata.get(name)!r}, this store has {width}')
        for name, width in (('observation', self.observation_size), ('next_observation', self.observation_size),
                            ('action', self.action_size)):
            if arrays[name].ndim != 2 or arrays[name].shape[1] != width:
                raise PolicyFileError(f'{path}: {name} has shape {arrays[name].shape}, expected (n, {width})')
        self._allocate()
        self.position = self.size = 0
        if self.tree is not None:
            self.tree = SumTree(self.capacity)
        self.add(Transitions(*(arrays[name] for name in COLUMNS)))
        if self.tree is not None and 'priority' in arrays:
            kept = arrays['priority'][-self.size:] if self.size else arrays['priority'][:0]
            self.tree.update(np.arange(self.size), kept)
        self.max_priority = float(metadata.get('max_priority', 1.0))
        self.adds, self.drops, self.samples = (int(metadata[key]) for key in ('adds', 'drops', 'samples'))
        self.drops += max(0, len(arrays['reward']) - self.capacity)
        self.rng.bit_generator.state = metadata['rng']


def stored_sizes(path: str | os.PathLike) -> tuple[int, int]:
    """The (observation_size, action_size) of a replay file, to build a store that can load it.

    :raises PolicyFileError: when the file is not a replay file.
    """
    _, metadata = _read(Path(path), columns=())
    return int(metadata['observation_size']), int(metadata['action_size'])


def _read(path: Path, columns: tuple[str, ...] = COLUMNS + ('priority',)) -> tuple[dict[str, np.ndarray], dict]:
    """The metadata and the named arrays (those present) of a replay file, checked for completeness."""
    try:
        with np.load(path, allow_pickle=False) as archive:
            if _META_KEY not in archive.files:
                raise PolicyFileError(f'{path}: not a replay file (no {_META_KEY})')
            raw = archive[_META_KEY].tobytes()
            arrays = {name: archive[name] for name in columns if name in archive.files}
    except FileNotFoundError:
        raise PolicyFileError(f'{path}: no such file') from None
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as error:
        raise PolicyFileError(f'{path}: unreadable or truncated ({error})') from None
    try:
        metadata = json.load(io.BytesIO(raw))
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise PolicyFileError(f'{path}: replay metadata is not valid JSON ({error})') from None
    version = metadata.get('format_version') if isinstance(metadata, dict) else None
    if version != REPLAY_FORMAT_VERSION:
        raise PolicyFileError(f'{path}: format_version is {version!r}, this build reads {REPLAY_FORMAT_VERSION}')
    missing = [name for name in columns if name not in arrays and name != 'priority']
    if missing:
        raise PolicyFileError(f'{path}: replay columns missing: {", ".join(missing)}')
    lengths = {name: len(arrays[name]) for name in arrays}
    if len(set(lengths.values())) > 1:
        raise PolicyFileError(f'{path}: replay columns have different lengths {lengths}')
    return arrays, metadata
