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
(atomically, no pickle, read bounded and checked: ``rl_agent.replay_file``),
so a replay node survives restarts; loading against the env's description
leaves out every row outside its spaces. No ROS import.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from msg_bridge.contract import EnvInfo, RowFaults, transition_faults
from msg_bridge.errors import PolicyFileError
from msg_bridge.transitions import Transitions
from rl_agent.replay_file import COLUMNS, REPLAY_FORMAT_VERSION, ReplayFile, read_replay, write_replay
from rl_agent.sum_tree import SumTree

__all__ = ['ReplayStore', 'SampledBatch', 'REPLAY_FORMAT_VERSION', 'record_layout']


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


def record_layout(observation_size: int, action_size: int) -> np.dtype:
    """The packed record of one slot: a store of capacity C holds C times its ``itemsize`` bytes."""
    obs, act = (observation_size,), (action_size,)
    return np.dtype([
        ('observation', np.float64, obs), ('action', np.float64, act), ('reward', np.float64),
        ('next_observation', np.float64, obs), ('terminated', np.bool_), ('truncated', np.bool_),
        ('env_index', np.int64), ('episode', np.int64),
    ])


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
        self.records = np.zeros(self.capacity, dtype=record_layout(self.observation_size, self.action_size))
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

    def save(self, path: str | os.PathLike, info: EnvInfo | None = None) -> Path:
        """Write the window, counters and sampler state to one ``.npz``, atomically.

        :param info: the env the transitions come from, recorded so a restart on another env refuses the file.
        :raises OSError: when it cannot be written; the file written before stays whole.
        """
        metadata = {
            'capacity': self.capacity, 'observation_size': self.observation_size, 'action_size': self.action_size,
            **self.stats(), 'prioritized': self.prioritized, 'max_priority': self.max_priority,
            'rng': self.rng.bit_generator.state, 'env_info': asdict(info) if info is not None else None,
        }
        priority = self._oldest_first(self.tree.leaves(np.arange(self.capacity))) if self.tree is not None else None
        return write_replay(Path(path), self.contents(), priority, metadata)

    def load(self, path: str | os.PathLike, info: EnvInfo | None = None) -> RowFaults:
        """Replace the contents with a file written by ``save`` (its newest ``capacity`` rows).

        :param info: the env the rows must fit; rows outside its spaces are left out (counted as drops).
        :return: what was wrong with the rows left out.
        :raises PolicyFileError: a missing, truncated, corrupt or foreign file, other widths, another env.
        """
        return self.restore(read_replay(path, self.capacity), info)

    def restore(self, file: ReplayFile, info: EnvInfo | None = None) -> RowFaults:
        """Replace the contents with a replay file read by ``read_replay``; see ``load``."""
        got = f'obs[{file.observation_size}] action[{file.action_size}]'
        if (file.observation_size, file.action_size) != (self.observation_size, self.action_size):
            raise PolicyFileError(f'{file.path} holds {got}, this store has '
                                  f'obs[{self.observation_size}] action[{self.action_size}]')
        if info is not None and file.env_info is not None and not file.env_info.same_problem(info):
            raise PolicyFileError(f'{file.path} holds transitions of {file.env_info.env!r} '
                                  f'{file.env_info.options}, the env is {info.env!r} {info.options}')
        rng = np.random.default_rng()
        try:
            rng.bit_generator.state = file.metadata['rng']
        except (TypeError, ValueError, KeyError) as error:
            raise PolicyFileError(f'{file.path}: rng is not a {type(rng.bit_generator).__name__} state '
                                  f'({error})') from None
        faults = transition_faults(file.transitions, info, str(file.path))
        self._allocate()
        self.position = self.size = 0
        self.tree = SumTree(self.capacity) if self.prioritized else None
        self.add(file.transitions.select(faults.ok))
        if self.tree is not None and file.priority is not None:
            self.tree.update(np.arange(self.size), file.priority[faults.ok])
        self.max_priority = float(file.metadata.get('max_priority', 1.0))
        self.adds, self.drops, self.samples = (file.metadata[key] for key in ('adds', 'drops', 'samples'))
        self.drops += file.rows - self.size  # past the capacity, or outside the env
        self.rng = rng
        return faults
