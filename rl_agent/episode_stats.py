"""Episode returns, lengths and step counts, accumulated from transitions as they arrive.

Per-env sums are kept by env slot. The learner's stats share the slots of its transition pairing
(``TransitionBuilder.slots``), which knows each move's slot already: a message's moves are then
counted without looking their env indices up again (the moves differ from message to message as
episodes end, so that look-up was a search each time, about 30 us at 1,024 envs).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from msg_bridge.env_slots import EnvSlots, grow_rows
from msg_bridge.transitions import Transitions

__all__ = ['EpisodeStats', 'FINISHED_COLUMNS']

FINISHED_COLUMNS = ('env_index', 'episode', 'episode_return', 'episode_length')
"""The columns of ``EpisodeStats.finished``."""
_NONE_FINISHED = np.empty((0, len(FINISHED_COLUMNS)))
_NONE_FINISHED.flags.writeable = False


class EpisodeStats:
    def __init__(self, window: int = 100) -> None:
        self.steps = 0
        self.episodes = 0
        self.slots = EnvSlots()
        self.running = np.zeros(0)  # return so far of each env's current episode, by env slot
        self.length = np.zeros(0)  # moves so far of each env's current episode, by env slot
        self.recent: deque[float] = deque(maxlen=window)
        self.finished = _NONE_FINISHED
        """the episodes the last ``add`` finished, one row each, in the order they ended"""

    def share_slots(self, slots: EnvSlots) -> None:
        """Key the per-env sums by these slots (a ``TransitionBuilder``'s), so ``add`` may be given the moves'
        slots; only before the first move."""
        if len(self.running):
            raise RuntimeError('EpisodeStats.share_slots after moves were counted')
        self.slots = slots

    def add(self, transitions: Transitions, slot: np.ndarray | None = None) -> int:
        """Count the moves and return how many episodes they finished.

        :param slot: each move's env slot in ``slots``, of distinct envs (``TransitionBuilder.slots_of``);
            None: looked up here.
        """
        self.steps += len(transitions)
        self.finished = _NONE_FINISHED
        if not len(transitions):
            return 0
        env, repeats = self.slots.ranked(transitions.env_index) if slot is None else (slot, None)
        self.running = grow_rows(self.running, len(self.slots))
        self.length = grow_rows(self.length, len(self.slots))
        ended = transitions.terminated | transitions.truncated
        finished = int(np.count_nonzero(ended))
        if repeats is None:
            self.running[env] += transitions.reward
            self.length[env] += 1
            if finished:
                self._finish(env[ended], transitions.env_index[ended], transitions.episode[ended])
        else:  # several moves of one env in a batch: take them in order
            for row in range(len(env)):
                self.running[env[row]] += transitions.reward[row]
                self.length[env[row]] += 1
                if ended[row]:
                    self._finish(env[row:row + 1], transitions.env_index[row:row + 1], transitions.episode[row:row + 1])
        self.episodes += finished
        return finished

    def _finish(self, slots: np.ndarray, env_index: np.ndarray, episode: np.ndarray) -> None:
        """Close the episodes of these env slots, the ones their last moves name."""
        rows = np.empty((len(slots), len(FINISHED_COLUMNS)))
        returns = self.running[slots]
        rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3] = env_index, episode, returns, self.length[slots]
        self.finished = rows if not len(self.finished) else np.concatenate([self.finished, rows])
        self.recent.extend(returns.tolist())
        self.running[slots] = 0.0
        self.length[slots] = 0.0

    def take_finished(self) -> np.ndarray:
        """The episodes the last ``add`` finished, once: a second call returns none."""
        finished, self.finished = self.finished, _NONE_FINISHED
        return finished

    def recent_mean(self) -> float:
        return float(np.mean(self.recent)) if self.recent else float('nan')
