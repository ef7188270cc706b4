"""Episode returns and step counts, accumulated from transitions as they arrive."""

from __future__ import annotations

from collections import deque

import numpy as np

from msg_bridge.env_slots import EnvSlots, grow_rows
from msg_bridge.transitions import Transitions

__all__ = ['EpisodeStats']


class EpisodeStats:
    def __init__(self, window: int = 100) -> None:
        self.steps = 0
        self.episodes = 0
        self.slots = EnvSlots()
        self.running = np.zeros(0)  # return so far of each env's current episode, by env slot
        self.recent: deque[float] = deque(maxlen=window)

    def add(self, transitions: Transitions) -> int:
        """Count the moves and return how many episodes they finished."""
        self.steps += len(transitions)
        if not len(transitions):
            return 0
        env = self.slots.lookup(transitions.env_index)
        self.running = grow_rows(self.running, len(self.slots))
        ended = transitions.terminated | transitions.truncated
        if np.bincount(env).max() == 1:
            self.running[env] += transitions.reward
            self.recent.extend(self.running[env[ended]].tolist())
            self.running[env[ended]] = 0.0
        else:  # several moves of one env in a batch: take them in order
            for row in range(len(env)):
                self.running[env[row]] += transitions.reward[row]
                if ended[row]:
                    self.recent.append(float(self.running[env[row]]))
                    self.running[env[row]] = 0.0
        finished = int(ended.sum())
        self.episodes += finished
        return finished

    def recent_mean(self) -> float:
        return float(np.mean(self.recent)) if self.recent else float('nan')
