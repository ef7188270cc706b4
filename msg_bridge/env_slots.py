"""Compact slots for env indices, so per-env state is keyed by env index, not by row order or value.

A learner hears one or more env nodes, each hosting envs ``[first_env_index,
first_env_index + num_envs)``; the first index may be anything up to 2**53
and nodes may join at any time. An agent, the transition pairing or the episode
statistics that keep state per env stores them in arrays with
one row per slot, and ``EnvSlots`` gives each env index it meets the next
free slot: memory grows with the envs actually seen, never with the value
of an index, and the same env finds the same row in ``act`` and ``update``
whatever the row order of a batch. An env node sends the same env indices in every message, so the
slots (and which rows share an env) of the last few index arrays are kept: a step of one env then costs
a dictionary look-up instead of a search, which matters on the learner's every message. So is whether the
slots are a run (one node's envs, in order: slots k .. k + N - 1), so that per-env state may be written
through a slice: an assignment through an index array of 1,024 rows costs about nine times a slice's.
No ROS import here.
"""

from __future__ import annotations

import numpy as np

__all__ = ['EnvSlots', 'grow_rows', 'occurrence']

REMEMBERED = 64
"""Index arrays whose slots are kept (a learner hears a few env nodes; more than this only costs searches)."""
_UNRANKED = object()


class EnvSlots:
    """The env indices met so far, slot i holding ``env_index[i]`` (in order of arrival)."""

    def __init__(self, env_index: np.ndarray | None = None) -> None:
        """:param env_index: the env index of each slot, distinct (as ``state()`` saved it); none by default."""
        self.env_index = np.empty(0, dtype=np.int64)
        self._sorted = np.empty(0, dtype=np.int64)
        self._slot_of_sorted = np.empty(0, dtype=np.int64)
        self._remembered: dict[tuple[str, bytes], list] = {}  # index array -> [slots (read-only), rank, place]
        if env_index is not None:
            self._assign(np.asarray(env_index).astype(np.int64))

    def _assign(self, env_index: np.ndarray) -> None:
        order = np.argsort(env_index, kind='stable')
        self.env_index, self._sorted, self._slot_of_sorted = env_index, env_index[order], order

    def __len__(self) -> int:
        return len(self.env_index)

    def lookup(self, env_index: np.ndarray | None, rows: int = 0) -> np.ndarray:
        """The slot of every env index, giving new indices the next free slots.

        :param env_index: env index of each row; None means rows are envs ``0 .. rows - 1``.
        :param rows: number of rows when ``env_index`` is None.
        """
        return self._remember(env_index, rows)[0]

    def ranked(self, env_index: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """``lookup`` and the ``occurrence`` of its slots, None when every row is of another env."""
        return self.placed(env_index)[:2]

    def placed(self, env_index: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, slice | np.ndarray]:
        """``ranked`` and where to write the rows' per-env state: a slice when the slots are a run in order,
        else the slots. For assignments only: reading through a slice gives a view, not a copy."""
        entry = self._remember(env_index, 0)
        if entry[1] is _UNRANKED:
            slots = entry[0]
            distinct = not len(slots) or np.bincount(slots).max() == 1  # a count, cheaper than the sort
            entry[1] = None if distinct else occurrence(slots)
        return entry[0], entry[1], entry[2]

    def _remember(self, env_index: np.ndarray | None, rows: int) -> list:
        """The slots of these indices (a slot, once given, never changes, so kept answers stay true)."""
        keys = np.arange(rows, dtype=np.int64) if env_index is None else np.asarray(env_index)
        name = (keys.dtype.str, keys.tobytes())
        entry = self._remembered.get(name)
        if entry is None:
            if len(self._remembered) >= REMEMBERED:
                self._remembered.clear()
            slots = self._search(keys.astype(np.int64))
            slots.flags.writeable = False
            entry = self._remembered[name] = [slots, _UNRANKED, _place(slots)]
        return entry

    def _search(self, keys: np.ndarray) -> np.ndarray:
        position, found = self._find(keys)
        if not found.all():
            self._assign(np.concatenate([self.env_index, np.unique(keys[~found])]))
            position, found = self._find(keys)
        return self._slot_of_sorted[position]

    def _find(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        position = np.searchsorted(self._sorted, keys)
        found = position < len(self._sorted)
        found[found] = self._sorted[position[found]] == keys[found]
        return np.where(found, position, 0), found


def _place(slots: np.ndarray) -> slice | np.ndarray:
    """The slice of ``slots`` when they run k, k + 1, ... in order, else the slots."""
    if len(slots) and slots[-1] - slots[0] == len(slots) - 1 and (np.diff(slots) == 1).all():
        return slice(int(slots[0]), int(slots[-1]) + 1)
    return slots


def grow_rows(array: np.ndarray, rows: int, fill: np.ndarray | float = 0.0) -> np.ndarray:
    """``array`` with rows appended (each a copy of ``fill``) up to ``rows`` rows; itself when long enough."""
    missing = rows - len(array)
    if missing <= 0:
        return array
    extra = np.broadcast_to(np.asarray(fill, dtype=array.dtype), (missing,) + array.shape[1:])
    return np.concatenate([array, extra])


def occurrence(slot: np.ndarray) -> np.ndarray:
    """For each row, how many earlier rows of the batch belong to the same env slot (0 for the first)."""
    order = np.argsort(slot, kind='stable')
    ordered = slot[order]
    starts = np.concatenate([[True], ordered[1:] != ordered[:-1]])
    first_of_group = np.maximum.accumulate(np.where(starts, np.arange(len(slot)), 0))
    rank = np.empty(len(slot), dtype=np.int64)
    rank[order] = np.arange(len(slot)) - first_of_group
    return rank
