"""Counting what a node drops, so it warns once per kind of fault and keeps running.

A node fed bad messages (a wrong layout, NaN, an out-of-range action, a stale
or duplicate answer) must neither crash nor flood its log: the first drop of
each kind is worth a warning that says what was wrong, the rest are counted
and summed up when the node stops. No ROS import here.
"""

from __future__ import annotations

from collections import Counter

__all__ = ['DropCounter']


class DropCounter:
    def __init__(self) -> None:
        self.counts: Counter[tuple[str, str]] = Counter()

    def drop(self, topic: str, kind: str, count: int = 1) -> bool:
        """Count dropped messages; True for the first of this topic and kind (worth a warning)."""
        first = (topic, kind) not in self.counts
        self.counts[topic, kind] += count
        return first and count > 0

    def total(self) -> int:
        return sum(self.counts.values())

    def summary(self) -> str:
        if not self.counts:
            return 'nothing'
        return ', '.join(f'{count} {kind} on {topic}' for (topic, kind), count in sorted(self.counts.items()))
