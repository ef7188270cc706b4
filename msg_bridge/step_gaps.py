"""Steps missing from a stream of step rows, counted from each env's step ids: one count for the learner and recorder.

A step row names its env, episode and step (DESIGN rule 3), so a lost message
shows as a gap in an env's ids, whatever the transport said. What the ids tell:

- Inside one episode, steps k and k + j: exactly j - 1 steps are missing.
- Across episodes, the next episode's steps before the one seen are missing
  (a new episode starts at step 0). When the old episode's last row was seen
  (terminated or truncated) and the new one is the next episode id, that is all.
- Otherwise the old episode's unseen end, and any episode lost whole, have
  lengths no row states. Then the other envs of the same message tell it: an
  env node steps its N envs together and sends them in one message, so every
  env whose previous row came in the same earlier message lost the same number
  of batch steps. One env whose gap is exact (same episode, or an ended one and
  the next id) gives that number to the others, when it fits their own least.

What cannot be known: a gap at an episode boundary with no such env beside it
(one env per node, or a loss longer than every episode in flight), counted at
its least (the new episode's first steps, plus one for an end not seen; with
other envs beside it, the largest least of them all, as they lost as many) and
counted again in ``uncertain``; steps lost before an env's first row seen (a
late subscriber joins mid-episode) or after its last one; how many episodes
were lost whole (a restarted env node starts its episode ids at its start time,
so a jump in ids is not a count). A repeat (a step sent again) is not a loss; a
row that goes back (a restarted env node, or the newest row was bogus) becomes
the env's newest without a count, so no single row can hide later losses.

Per-env state is keyed by env index through compact slots, so memory follows
the number of envs seen, never the value of an index. Each env's next (episode, step), when nothing is
lost, is kept too: the usual message, every row the next step of its env, is known by one comparison
and counts nothing, and ``in_order`` says so to the transitions pairing. No ROS import here.
"""

from __future__ import annotations

import numpy as np

from msg_bridge.contract import ENV_INDEX, EPISODE, STEP, TERMINATED, TRUNCATED
from msg_bridge.env_slots import EnvSlots, grow_rows

__all__ = ['StepGaps']

_EPISODE, _STEP, _ENDED, _MESSAGE = range(4)  # the columns of StepGaps.last


class StepGaps:
    """Counts the step rows missing between the rows seen of each env.

    ``missing`` is exact while ``uncertain`` is 0; each uncertain gap adds only its least to it.

    :param max_envs: envs followed at most; rows of further envs are not counted (``untracked``).
    """

    def __init__(self, max_envs: int = 1 << 20) -> None:
        self.max_envs = max_envs
        self.slots = EnvSlots()
        self.last = np.zeros((0, 4), dtype=np.int64)  # episode, step, ended, message of each env's newest row
        self.seen = np.zeros(0, dtype=bool)
        self.next = np.zeros((0, 2))  # the (episode, step) of each env's next row when none is lost; NaN: none seen
        self.in_order = False
        """whether every row of the last message was the next step of its env (as ``next`` says): nothing lost,
        repeated or gone back"""
        self.messages = 0
        self.missing = 0
        """steps missing between rows seen (their least for uncertain gaps)"""
        self.uncertain = 0
        """gaps at an episode boundary whose length the ids do not tell"""
        self.untracked = 0

    def summary(self) -> str:
        if not self.uncertain:
            return f'{self.missing} steps missing'
        return f'at least {self.missing} steps missing ({self.uncertain} gaps of unknown length)'

    def add(self, rows: np.ndarray) -> int:
        """Take the good rows of one message (as ``step_faults`` passed them); return the steps missing before them."""
        self.in_order = False
        tracked = True
        if len(self.slots) >= self.max_envs:
            known = np.isin(rows[:, ENV_INDEX].astype(np.int64), self.slots.env_index)
            self.untracked += int(np.count_nonzero(~known))
            rows, tracked = rows[known], bool(known.all())
        if not len(rows):
            return 0
        slot, rank, place = self.slots.placed(rows[:, ENV_INDEX])
        self.last = grow_rows(self.last, len(self.slots))
        self.seen = grow_rows(self.seen, len(self.slots), False)
        self.next = grow_rows(self.next, len(self.slots), np.nan)  # an env never seen matches no row
        if rank is None and (rows[:, EPISODE:STEP + 1] == self.next.take(slot, 0)).all():
            self.in_order = tracked  # the usual message: every row its env's next step, nothing to count
            self.messages += 1
            self._keep(rows, place)  # a slice for one node's envs: written at a copy's cost
            return 0
        if rank is None:  # one row per env
            found = self._add_once(rows, slot)
            self.missing += found
            return found
        found = 0
        for turn in range(int(rank.max()) + 1):  # several rows of one env: one at a time, in order
            chosen = rank == turn
            found += self._add_once(rows[chosen], slot[chosen])
        self.missing += found
        return found

    def _add_once(self, rows: np.ndarray, slot: np.ndarray) -> int:
        """Rows of distinct envs, taken as one message."""
        self.messages += 1
        episode, step = rows[:, EPISODE].astype(np.int64), rows[:, STEP].astype(np.int64)
        last, seen = self.last[slot], self.seen[slot]
        ended = last[:, _ENDED] == 1
        same = seen & (episode == last[:, _EPISODE]) & (step > last[:, _STEP])
        later = seen & (episode > last[:, _EPISODE])
        following = later & ended & (episode == last[:, _EPISODE] + 1)
        exact = np.where(same, step - last[:, _STEP] - 1, np.where(following, step, -1))
        least = np.where(later & ~following, step + np.where(ended, 0, 1), 0)
        missing = np.where(exact >= 0, exact, least)
        open_gaps = np.flatnonzero(later & ~following)
        if len(open_gaps):
            missing[open_gaps] = self._in_lockstep(exact, least, last[:, _MESSAGE], open_gaps)
        repeat = seen & (episode == last[:, _EPISODE]) & (step == last[:, _STEP])
        self._keep(rows[~repeat], slot[~repeat])  # a repeat was seen: its env's newest row stays
        return int(missing.sum())

    def _keep(self, rows: np.ndarray, slot: np.ndarray | slice) -> None:
        """Make rows of distinct envs their envs' newest, of the current message, and the next step expected."""
        ids = rows[:, EPISODE:STEP + 1]
        ended = (rows[:, TERMINATED] == 1.0) | (rows[:, TRUNCATED] == 1.0)
        last = self.last
        last[slot, _EPISODE:_STEP + 1] = ids  # ids are integers below 2**53: exact either way
        last[slot, _ENDED] = ended
        last[slot, _MESSAGE] = self.messages
        self.next[slot, 0] = ids[:, 0] + ended  # after an end, the next episode's step 0
        self.next[slot, 1] = np.where(ended, 0.0, ids[:, 1] + 1.0)
        self.seen[slot] = True

    def _in_lockstep(self, exact: np.ndarray, least: np.ndarray, message: np.ndarray, gaps: np.ndarray) -> np.ndarray:
        """The length of each open gap: the exact gap of the envs whose previous row came in the same message."""
        lengths = least[gaps].copy()
        for previous in np.unique(message[gaps]):
            group = message == previous
            anchors = np.unique(exact[group & (exact >= 0)])
            members = message[gaps] == previous
            if len(anchors) == 1 and anchors[0] >= lengths[members].max():
                lengths[members] = anchors[0]
                continue
            if not len(anchors):  # in lockstep all lost the same number: at least the largest least
                lengths[members] = lengths[members].max()
            self.uncertain += int(np.count_nonzero(members))
        return lengths
