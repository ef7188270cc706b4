"""The one small interface every simulated environment offers: batched, seeded.

``BatchEnv`` hosts N copies of an environment. ``reset(seed=...)`` starts all
of them; ``step(actions)`` advances all of them and returns arrays of shape
(N, ...). Episodes that end are restarted on the *next* step (Gymnasium's
next-step autoreset): the step after a terminated or truncated one returns the
first observation of a new episode, with reward 0, and the action given for it
is ignored. Time limits are applied here, so every env truncates the same way.

An env whose restarts draw from other generators than its steps (``restarts_apart``) can start the
next step's new episodes early, with ``start_ended_episodes()``: an env node does so while it waits for
the actions, off the round trip. Every draw stays the same: the next step returns those episodes, and
a ``reset()`` without a seed first puts ``np_random`` back where the early restarts found it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ['BatchEnv', 'StepResult']


@dataclass(frozen=True)
class StepResult:
    """Arrays over the N envs after one step; ``started`` marks envs that began a new episode."""

    observation: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    started: np.ndarray | None = None


class BatchEnv:
    """Base of the batched envs; subclasses implement the three underscored hooks."""

    num_states: int | None = None
    """Number of discrete states when the observation is a state index, else None."""
    model = None
    """The known TabularModel where there is one (for exact evaluation), else None."""
    has_regret = False
    """Whether ``last_regret()`` gives the expected regret of the last actions (ground truth, the bandits)."""
    action_low: np.ndarray | None = None
    action_high: np.ndarray | None = None
    """The box of continuous actions (one bound per action column), or None for discrete actions."""
    restarts_apart = False
    """Whether ``_reset_rows`` draws from nothing ``_transition`` draws from (and restarts only the rows it is
    given), so restarts may come early."""

    def __init__(
        self, *, num_envs: int, observation_size: int, num_actions: int | None,
        max_episode_steps: int | None, name: str, action_size: int = 1,
    ) -> None:
        self.num_envs = num_envs
        self.observation_size = observation_size
        self.num_actions = num_actions
        self.action_size = action_size
        self.max_episode_steps = max_episode_steps
        self.name = name
        self.np_random = np.random.default_rng()
        self.episode_step = np.zeros(num_envs, dtype=np.int64)
        self._ended = np.zeros(num_envs, dtype=bool)
        self._restarted = np.zeros(num_envs, dtype=bool)
        """envs whose new episode ``start_ended_episodes`` already began, for the next step to return"""
        self._unrestarted: dict | None = None
        """``np_random``'s state before those early restarts drew from it"""

    def _reset_rows(self, rows: np.ndarray) -> None:
        """Start new episodes in the given envs, drawing from ``self.np_random``."""
        raise NotImplementedError

    def _observe(self) -> np.ndarray:
        """Observations of all envs, shape (N, D)."""
        raise NotImplementedError

    def _transition(self, actions: np.ndarray, active: np.ndarray) -> StepResult:
        """Step the envs in ``active`` (a boolean mask); other rows of the result are ignored."""
        raise NotImplementedError

    def reset(self, *, seed: int | None = None) -> np.ndarray:
        """Start a new episode in every env; returns observations (N, D)."""
        if seed is not None:
            self.np_random = np.random.default_rng(seed)
        elif self._restarted.any():  # what the early restarts drew is drawn again here, as if they never were
            self.np_random.bit_generator.state = self._unrestarted
        self._reset_rows(np.arange(self.num_envs))
        self.episode_step[:] = 0
        self._ended[:] = False
        self._restarted[:] = False
        return self._observe()

    def start_ended_episodes(self) -> None:
        """Begin now the new episodes of the envs that ended, which the next step returns whatever its actions.

        Only for envs that are ``restarts_apart``: elsewhere the next step restarts them, as always.
        """
        waiting = self._ended & ~self._restarted
        if self.restarts_apart and waiting.any():
            if not self._restarted.any():
                self._unrestarted = self.np_random.bit_generator.state  # for a reset that comes before the step
            self._reset_rows(np.flatnonzero(waiting))
            self._restarted |= waiting

    def step(self, actions: np.ndarray) -> StepResult:
        """Advance every env by one step; envs that ended on the last step start anew instead."""
        restarting = self._ended.copy()
        active = ~restarting
        result = self._transition(np.asarray(actions), active)
        self.episode_step += 1
        truncated = result.truncated | ~result.terminated & (
            self.episode_step >= (self.max_episode_steps or np.iinfo(np.int64).max)
        )
        reward = np.where(active, result.reward, 0.0)
        terminated = result.terminated & active
        truncated = truncated & active
        if restarting.any():
            late = restarting & ~self._restarted
            if late.any():
                self._reset_rows(np.flatnonzero(late))
            self.episode_step[restarting] = 0
            self._restarted[:] = False
        self._ended = terminated | truncated
        return StepResult(self._observe(), reward, terminated, truncated, restarting)
