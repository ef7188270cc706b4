"""Transitions (s, a, r, s', terminated, truncated) rebuilt from step rows.

The env is the source of truth (DESIGN rule 3): each step row carries its env
index, episode id and step index, the action that led to it and the reward
and flags of that move. Two rows of the same env and episode whose steps are
k and k + 1 make one transition. Pairing is done by sorting, in numpy, so the
online learner (a batch at a time, with the last row of each env kept) and
the offline trainer (a whole bag) rebuild exactly the same data set.
Exact repeats of a row (a step republished for a late subscriber) are dropped.
No ROS import here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ['Transitions', 'pair_rows', 'TransitionBuilder']

KEY_COLUMNS = 3  # env_index, episode, step: the first three columns of a step row
REWARD, TERMINATED, TRUNCATED, ACTION = 3, 4, 5, 6


@dataclass(frozen=True)
class Transitions:
    """Columns of a transitions data set; row i is one (s, a, r, s') move."""

    observation: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_observation: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    env_index: np.ndarray
    episode: np.ndarray

    def __len__(self) -> int:
        return len(self.reward)

    @classmethod
    def empty(cls, observation_size: int, action_size: int = 1) -> Transitions:
        return cls(np.empty((0, observation_size)), np.empty((0, action_size)), np.empty(0),
                   np.empty((0, observation_size)), np.empty(0, bool), np.empty(0, bool),
                   np.empty(0, np.int64), np.empty(0, np.int64))

    def select(self, mask: np.ndarray) -> Transitions:
        return Transitions(*(getattr(self, name)[mask] for name in self.__dataclass_fields__))

    @classmethod
    def concatenate(cls, parts: list[Transitions]) -> Transitions:
        return cls(*(np.concatenate([getattr(p, name) for p in parts]) for name in cls.__dataclass_fields__))


def _sorted_unique(rows: np.ndarray) -> np.ndarray:
    """Rows ordered by (env, episode, step), exact key repeats dropped (first kept)."""
    keys = rows[:, :KEY_COLUMNS]
    order = np.lexsort((np.arange(len(rows)), keys[:, 2], keys[:, 1], keys[:, 0]))
    rows = rows[order]
    if len(rows) > 1:
        repeat = np.all(rows[1:, :KEY_COLUMNS] == rows[:-1, :KEY_COLUMNS], axis=1)
        rows = rows[np.concatenate([[True], ~repeat])]
    return rows


def pair_rows(rows: np.ndarray, action_size: int) -> Transitions:
    """All transitions in step rows (as ``codec.step_array`` lays them out), in key order."""
    rows = _sorted_unique(rows)
    before, after = rows[:-1], rows[1:]
    linked = (
        (before[:, 0] == after[:, 0]) & (before[:, 1] == after[:, 1]) & (after[:, 2] == before[:, 2] + 1)
    )
    return _linked(before[linked], after[linked], action_size)


def _linked(before: np.ndarray, after: np.ndarray, action_size: int) -> Transitions:
    """Transitions from pairs of step rows, ``after[i]`` the step that follows ``before[i]``."""
    obs_start = ACTION + action_size
    return Transitions(
        observation=before[:, obs_start:],
        action=after[:, ACTION:obs_start],
        reward=after[:, REWARD],
        next_observation=after[:, obs_start:],
        terminated=after[:, TERMINATED] == 1.0,
        truncated=after[:, TRUNCATED] == 1.0,
        env_index=after[:, 0].astype(np.int64),
        episode=after[:, 1].astype(np.int64),
    )


class TransitionBuilder:
    """Online pairing: keeps the newest row of each env and pairs it with the next batch.

    Rows that are not newer than what was already seen for their env (a
    republished step, a stale reorder) are counted as ``repeated`` and give
    no transition, so learning never sees a move twice.
    """

    def __init__(self, action_size: int = 1) -> None:
        self.action_size = action_size
        self.last: np.ndarray | None = None  # newest row per env index
        self.seen = np.zeros(0, dtype=bool)
        self.repeated = 0

    def _grow(self, num_envs: int, width: int) -> None:
        if self.last is not None and len(self.last) >= num_envs:
            return
        last = np.zeros((num_envs, width))
        seen = np.zeros(num_envs, dtype=bool)
        if self.last is not None:
            last[: len(self.last)], seen[: len(self.seen)] = self.last, self.seen
        self.last, self.seen = last, seen

    def add(self, rows: np.ndarray) -> tuple[Transitions, np.ndarray]:
        """Pair new rows with the last seen ones.

        :return: the transitions, and a mask of the rows that were new.
        """
        if not len(rows):
            return pair_rows(rows, self.action_size), np.zeros(0, dtype=bool)
        env = rows[:, 0].astype(np.int64)
        self._grow(int(env.max()) + 1, rows.shape[1])
        previous = self.last[env]
        seen = self.seen[env]
        newer = (rows[:, 1] > previous[:, 1]) | ((rows[:, 1] == previous[:, 1]) & (rows[:, 2] > previous[:, 2]))
        new = newer | ~seen
        self.repeated += int(len(new) - np.count_nonzero(new))
        if np.bincount(env, minlength=1).max() == 1:
            transitions = self._pair_with_last(rows, previous, seen & new)
            self.last[env[new]] = rows[new]
            self.seen[env] = True
            return transitions, new
        return self._pair_sorted(rows, env, new), new

    def _pair_with_last(self, rows: np.ndarray, previous: np.ndarray, candidates: np.ndarray) -> Transitions:
        """The usual online case, one row per env: link each row to its env's last row directly."""
        linked = candidates & (rows[:, 1] == previous[:, 1]) & (rows[:, 2] == previous[:, 2] + 1)
        return _linked(previous[linked], rows[linked], self.action_size)

    def _pair_sorted(self, rows: np.ndarray, env: np.ndarray, new: np.ndarray) -> Transitions:
        """Several rows of one env in a batch (a replayed bag): sort and pair them."""
        fresh = rows[new]
        if not len(fresh):
            return pair_rows(fresh, self.action_size)
        envs = np.unique(env[new])
        known = envs[self.seen[envs]]
        transitions = pair_rows(np.vstack([self.last[known], fresh]), self.action_size)
        ordered = _sorted_unique(fresh)
        newest = np.append(ordered[1:, 0] != ordered[:-1, 0], True)
        self.last[ordered[newest, 0].astype(np.int64)] = ordered[newest]
        self.seen[envs] = True
        return transitions
