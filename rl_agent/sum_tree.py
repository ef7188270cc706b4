"""A sum-tree over priorities, vectorized in numpy, for prioritized replay.

Prioritized sampling needs two things fast on a window of up to millions of
slots: change the priorities of a batch of slots, and find the slot where a
running sum of priorities crosses a given value. A complete binary tree whose
nodes hold the sum of their children does both in O(log n) per item; here
each level is one numpy operation over the whole batch, so a batch of 256
costs about 2 * log2(capacity) array operations, not 256 Python loops.
No library on our list has one, hence this file. No ROS import.
"""

from __future__ import annotations

import numpy as np

__all__ = ['SumTree']


class SumTree:
    """Priorities of ``capacity`` slots, with batched update and prefix-sum search.

    Node 1 is the root, node i has children 2i and 2i + 1, and leaf j is
    node ``leaf_base + j``; unused leaves hold 0.

    :param capacity: the number of slots.
    """

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.depth = max(1, int(np.ceil(np.log2(max(capacity, 2)))))
        self.leaf_base = 1 << self.depth
        self.nodes = np.zeros(2 * self.leaf_base)

    @property
    def total(self) -> float:
        return float(self.nodes[1])

    @property
    def nbytes(self) -> int:
        return self.nodes.nbytes

    def leaves(self, slots: np.ndarray) -> np.ndarray:
        """The priorities of the given slots."""
        return self.nodes[self.leaf_base + np.asarray(slots)]

    def update(self, slots: np.ndarray, priorities: np.ndarray) -> None:
        """Set leaf priorities, then recompute every ancestor from its two children.

        Recomputing (rather than adding the change) keeps each sum exact whatever
        the order of updates, and a slot given twice takes its last value.
        """
        node = self.leaf_base + np.asarray(slots, dtype=np.int64)
        self.nodes[node] = priorities
        node = np.unique(node)  # sorted once; parents of sorted nodes stay sorted
        for _ in range(self.depth):
            node = node >> 1
            if len(node) > 1:
                node = node[np.append(True, node[1:] != node[:-1])]
            self.nodes[node] = self.nodes[2 * node] + self.nodes[2 * node + 1]

    def fill(self, start: int, stop: int, priority: float) -> None:
        """Give slots start..stop-1 one priority; their ancestors are contiguous too, so slices do it."""
        if stop <= start:
            return
        low, high = self.leaf_base + start, self.leaf_base + stop - 1
        self.nodes[low:high + 1] = priority
        for _ in range(self.depth):
            low, high = low >> 1, high >> 1
            self.nodes[low:high + 1] = self.nodes[2 * low:2 * high + 2:2] + self.nodes[2 * low + 1:2 * high + 2:2]

    def find(self, values: np.ndarray) -> np.ndarray:
        """For each value in [0, total), the slot whose priority interval contains it."""
        node = np.ones(len(values), dtype=np.int64)
        remaining = np.asarray(values, dtype=np.float64).copy()
        for _ in range(self.depth):
            left = self.nodes[2 * node]
            right = remaining >= left
            remaining -= np.where(right, left, 0.0)
            node = 2 * node + right
        return node - self.leaf_base
