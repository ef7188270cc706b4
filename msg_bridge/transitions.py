"""Transitions (s, a, r, s', terminated, truncated) rebuilt from step rows.

The env is the source of truth (DESIGN rule 3): each step row carries its env
index, episode id and step index, the action that led to it and the reward
and flags of that move. Two rows of the same env and episode whose steps are
k and k + 1 make one transition. Pairing is done by sorting, in numpy, so the
online learner (a batch at a time, with the last row of each env kept) and
the offline trainer (a whole bag) rebuild exactly the same data set.
Exact repeats of a row (a step republished for a late subscriber) are dropped.
The column positions come from ``msg_bridge.contract``. No ROS import here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from msg_bridge.contract import (
    ACTION,
    ACTION_TRAILING,
    ENV_INDEX,
    EPISODE,
    PROPENSITY,
    REWARD,
    STEP,
    TERMINATED,
    TRUNCATED,
)
from msg_bridge.env_slots import EnvSlots, grow_rows
from msg_bridge.step_gaps import StepGaps

__all__ = ['Transitions', 'pair_rows', 'answered_propensity', 'TransitionBuilder']

KEY_COLUMNS = STEP + 1  # env_index, episode, step: the first columns of a step row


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
    propensity: np.ndarray | None = None
    """float64, one per move: what the behaviour policy gave ``action`` in ``observation`` (a probability, or a
    density over a Box: ``msg_bridge.contract.ACTION_TRAILING``), joined from the action row that answered the
    step; NaN where unknown (no action row recorded, an older bag, a peer that did not say). None is all NaN."""

    def __post_init__(self) -> None:
        if self.propensity is None:
            object.__setattr__(self, 'propensity', np.full(len(self.reward), np.nan))

    def __len__(self) -> int:
        return len(self.reward)

    @classmethod
    def empty(cls, observation_size: int, action_size: int = 1) -> Transitions:
        return cls(np.empty((0, observation_size)), np.empty((0, action_size)), np.empty(0),
                   np.empty((0, observation_size)), np.empty(0, bool), np.empty(0, bool),
                   np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0))

    def select(self, mask: np.ndarray | slice) -> Transitions:
        return Transitions(*(getattr(self, name)[mask] for name in self.__dataclass_fields__))

    @classmethod
    def concatenate(cls, parts: list[Transitions]) -> Transitions:
        return cls(*(np.concatenate([getattr(p, name) for p in parts]) for name in cls.__dataclass_fields__))


def _sorted_unique(rows: np.ndarray) -> np.ndarray:
    """Rows (step or action rows: both begin with the key) ordered by (env, episode, step), exact key repeats
    dropped (first kept)."""
    keys = rows[:, :KEY_COLUMNS]
    order = np.lexsort((np.arange(len(rows)), keys[:, STEP], keys[:, EPISODE], keys[:, ENV_INDEX]))
    rows = rows[order]
    if len(rows) > 1:
        repeat = np.all(rows[1:, :KEY_COLUMNS] == rows[:-1, :KEY_COLUMNS], axis=1)
        rows = rows[np.concatenate([[True], ~repeat])]
    return rows


def pair_rows(rows: np.ndarray, action_size: int, answers: np.ndarray | None = None) -> Transitions:
    """All transitions in step rows (as ``codec.step_array`` lays them out), in key order.

    :param answers: action rows (the contract's current layout, ``ACTION_TRAILING`` last) that answered these steps:
        each transition's propensity is that of the answer to its first step, NaN where none was recorded.
    """
    rows = _sorted_unique(rows)
    before, after = rows[:-1], rows[1:]
    linked = (
        (before[:, ENV_INDEX] == after[:, ENV_INDEX]) & (before[:, EPISODE] == after[:, EPISODE])
        & (after[:, STEP] == before[:, STEP] + 1)
    )
    before, after = before[linked], after[linked]
    propensity = None if answers is None else answered_propensity(before, after[:, ACTION:ACTION + action_size],
                                                                  answers)
    return _linked(before, after, action_size, propensity)


def answered_propensity(asked: np.ndarray, taken: np.ndarray, answers: np.ndarray) -> np.ndarray:
    """The propensity of the answer to each asked step row, NaN where there is none or it is not ``taken``.

    The answer to step (env, episode, k) is the action row of that key (the first one recorded, as the env
    applies the first); its propensity counts only when its action is the one the next step row says was
    taken, so an answer the env did not apply (another client's, a restarted learner's) lends none.

    :param asked: rows whose first columns are the keys, unique; :param taken: the action that followed each.
    """
    propensity = np.full(len(asked), np.nan)
    if not len(asked) or not len(answers):
        return propensity
    answers = _sorted_unique(answers)
    keys = np.vstack([answers[:, :KEY_COLUMNS], asked[:, :KEY_COLUMNS]])
    asking = np.arange(len(keys)) >= len(answers)
    order = np.lexsort((asking, keys[:, STEP], keys[:, EPISODE], keys[:, ENV_INDEX]))
    place = np.empty(len(keys), dtype=np.int64)
    place[order] = np.arange(len(keys))
    candidate = order[np.maximum(place[asking] - 1, 0)]  # what sorts just before each asked key
    found = ~asking[candidate] & (keys[candidate] == asked[:, :KEY_COLUMNS]).all(axis=1)
    answer = answers[candidate[found]]
    applied = (answer[:, KEY_COLUMNS:-len(ACTION_TRAILING)] == taken[found]).all(axis=1)
    propensity[np.flatnonzero(found)[applied]] = answer[applied, PROPENSITY]
    return propensity


def _linked(before: np.ndarray, after: np.ndarray, action_size: int,
            propensity: np.ndarray | None = None) -> Transitions:
    """Transitions from pairs of step rows, ``after[i]`` the step that follows ``before[i]``."""
    obs_start = ACTION + action_size
    return Transitions(
        observation=before[:, obs_start:],
        action=after[:, ACTION:obs_start],
        reward=after[:, REWARD],
        next_observation=after[:, obs_start:],
        terminated=after[:, TERMINATED] == 1.0,
        truncated=after[:, TRUNCATED] == 1.0,
        env_index=after[:, ENV_INDEX].astype(np.int64),
        episode=after[:, EPISODE].astype(np.int64),
        propensity=propensity,
    )


class TransitionBuilder:
    """Online pairing: keeps the newest row of each env and pairs it with the next one.

    Rows are taken in the order they arrive, which is the order the env
    produced them. A row equal in (episode, step) to its env's newest is a
    republished step: counted as ``repeated``, giving no transition, so
    learning never sees a move twice. The steps lost between the rows of an
    env are counted in ``gaps`` (a ``StepGaps``, the recorder's count too); a
    row that goes back (an env node restarted, or the newest row was bogus)
    is counted in ``rewound`` and becomes the env's newest. Neither is ever
    ignored, so no single row can stop an env's later steps from being learned.
    When ``gaps`` found every row of a message its env's next step (``StepGaps.in_order``, the usual
    message), there is no repeat and nothing went back: each row only links to its env's newest.
    Per-env state kept elsewhere (the learner's episode statistics) may share ``slots`` and ask
    ``slots_of`` for the slots of the last transitions, instead of looking their env indices up again.
    """

    def __init__(self, action_size: int = 1) -> None:
        self.action_size = action_size
        self.slots = EnvSlots()
        self.last = np.zeros((0, 0))  # newest row per env slot
        self.seen = np.zeros(0, dtype=bool)
        self.repeated = 0
        self.gaps = StepGaps()
        self.rewound = 0
        self._moved: tuple[Transitions, np.ndarray | None] | None = None  # the last add's transitions, their slots

    def slots_of(self, transitions: Transitions) -> np.ndarray | None:
        """The env slot (of ``slots``) of each move of ``transitions`` when they are those the last ``add``
        returned and of distinct envs (the usual message); None otherwise."""
        moved = self._moved
        return moved[1] if moved is not None and moved[0] is transitions else None

    def add(self, rows: np.ndarray) -> tuple[Transitions, np.ndarray]:
        """Pair new rows with the newest ones of their envs.

        :return: the transitions, and a mask of the rows that were new (not repeats).
        """
        self._moved = None
        if not len(rows):
            return pair_rows(rows, self.action_size), np.zeros(0, dtype=bool)
        self.gaps.add(rows)
        slot, rank, place = self.slots.placed(rows[:, ENV_INDEX])
        self._grow(len(self.slots), rows.shape[1])
        if rank is None and self.gaps.in_order:
            return self._add_next(rows, slot, place)
        if rank is None:
            return self._add_once(rows, slot)
        new = np.zeros(len(rows), dtype=bool)
        parts = []
        for turn in range(int(rank.max()) + 1):  # several rows of one env: one at a time, in order
            chosen = rank == turn
            transitions, new[chosen] = self._add_once(rows[chosen], slot[chosen])
            parts.append(transitions)
        return Transitions.concatenate(parts), new

    def _grow(self, count: int, width: int) -> None:
        if self.last.shape[1] != width:
            self.last = np.zeros((len(self.last), width))
        self.last = grow_rows(self.last, count)
        self.seen = grow_rows(self.seen, count, False)

    def _add_next(self, rows: np.ndarray, slot: np.ndarray, place: slice | np.ndarray
                  ) -> tuple[Transitions, np.ndarray]:
        """Rows of distinct envs, each its env's next step after a row seen: ``_add_once`` less what cannot be.

        The next step of an env is step + 1 of its episode, or step 0 of the next episode after an end, so a
        row links to its env's newest exactly when it is not a step 0. Rows are read by ``take`` and
        ``compress`` and written through ``place`` (``EnvSlots.placed``): numpy's indexing of 2-D arrays by
        an index array or a mask costs 3 to 6 times these at 1,024 envs.
        """
        linked = rows[:, STEP] != 0.0
        moved = slot.compress(linked)
        transitions = _linked(self.last.take(moved, axis=0), rows.compress(linked, axis=0), self.action_size)
        self.last[place] = rows
        self._moved = (transitions, moved)
        return transitions, np.ones(len(rows), dtype=bool)

    def _add_once(self, rows: np.ndarray, slot: np.ndarray) -> tuple[Transitions, np.ndarray]:
        """Rows of distinct envs: link each to its env's newest row."""
        previous, seen = self.last.take(slot, axis=0), self.seen[slot]
        same_episode = rows[:, EPISODE] == previous[:, EPISODE]
        repeat = seen & same_episode & (rows[:, STEP] == previous[:, STEP])
        newer = (rows[:, EPISODE] > previous[:, EPISODE]) | same_episode & (rows[:, STEP] > previous[:, STEP])
        linked = seen & same_episode & (rows[:, STEP] == previous[:, STEP] + 1)
        self.repeated += int(np.count_nonzero(repeat))
        self.rewound += int(np.count_nonzero(seen & ~newer & ~repeat))
        new = ~repeat
        self.last[slot[new]] = rows[new]
        self.seen[slot] = True
        transitions = _linked(previous.compress(linked, axis=0), rows.compress(linked, axis=0), self.action_size)
        self._moved = (transitions, slot.compress(linked))  # distinct envs: their slots, for slots_of
        return transitions, new

