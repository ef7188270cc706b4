"""Tabular MDPs with a known model, stepped for N copies at once in numpy.

A ``TabularModel`` holds every (s, a) as a short list of outcomes (probability,
next state, reward, terminated), padded to the same length, the form
Gymnasium's ``P[s][a]`` lists. Stepping N envs draws one uniform number per
env and picks the outcome from the cumulative probabilities: no Python loop
over envs. The same arrays give the dense T[s, a, s'] and expected R[s, a]
that planners and exact evaluation use.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rl_env_sim.envs.base import BatchEnv, StepResult

__all__ = ['TabularModel', 'TabularEnv']


@dataclass(frozen=True)
class TabularModel:
    """Outcome arrays of shape (S, A, M) and the start distribution (S,)."""

    probability: np.ndarray
    next_state: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    initial: np.ndarray

    @property
    def num_states(self) -> int:
        return self.probability.shape[0]

    @property
    def num_actions(self) -> int:
        return self.probability.shape[1]

    @classmethod
    def from_outcomes(cls, outcomes: list[list[list[tuple]]], initial: np.ndarray) -> TabularModel:
        """Build from ``outcomes[s][a] = [(p, s2, r, terminated), ...]`` (Gymnasium's ``P``)."""
        num_states, num_actions = len(outcomes), len(outcomes[0])
        width = max(len(outcomes[s][a]) for s in range(num_states) for a in range(num_actions))
        shape = (num_states, num_actions, width)
        probability = np.zeros(shape)
        next_state = np.zeros(shape, dtype=np.int64)
        reward = np.zeros(shape)
        terminated = np.zeros(shape, dtype=bool)
        for s in range(num_states):
            for a in range(num_actions):
                for m, (p, s2, r, done) in enumerate(outcomes[s][a]):
                    probability[s, a, m], next_state[s, a, m] = p, s2
                    reward[s, a, m], terminated[s, a, m] = r, done
        probability /= probability.sum(axis=2, keepdims=True)
        return cls(probability, next_state, reward, terminated, np.asarray(initial, dtype=np.float64))

    def transition_matrix(self) -> np.ndarray:
        """Dense T[s, a, s'] over non-terminal continuations (terminal mass is dropped)."""
        matrix = np.zeros((self.num_states, self.num_actions, self.num_states))
        s, a, _ = np.indices(self.probability.shape)
        continuing = np.where(self.terminated, 0.0, self.probability)
        np.add.at(matrix, (s, a, self.next_state), continuing)
        return matrix

    def expected_reward(self) -> np.ndarray:
        """R[s, a] = sum over outcomes of p * r."""
        return (self.probability * self.reward).sum(axis=2)


class TabularEnv(BatchEnv):
    """N copies of a tabular MDP; the observation is the state index as one float."""

    def __init__(self, model: TabularModel, num_envs: int, max_episode_steps: int | None, name: str) -> None:
        super().__init__(num_envs=num_envs, observation_size=1, num_actions=model.num_actions,
                         max_episode_steps=max_episode_steps, name=name)
        self.model = model
        self.num_states = model.num_states
        cumulative = np.cumsum(model.probability, axis=2)
        cumulative[..., -1] = 1.0
        # Each (s, a)'s outcomes as one column of flat tables: a step gathers columns with one take each, which
        # numpy does several times faster than indexing the (S, A, M) arrays by a tuple. Laid out by outcome,
        # (M, S * A), the count over a step's M outcomes runs along rows of N values, not over a short last
        # axis of N rows (4x faster at 1,024 envs).
        self._width = cumulative.shape[2]
        self._cumulative = np.ascontiguousarray(cumulative.reshape(-1, self._width).T)
        self._next_state, self._reward = model.next_state.ravel(), model.reward.ravel().astype(np.float64)
        self._terminated = model.terminated.ravel()
        self.state = np.zeros(num_envs, dtype=np.int64)
        # Start states drawn as Generator.choice(p=initial) draws them, its algorithm (the cumulative sum over
        # its last value, searched on the right for uniform draws; test_envs holds them equal) without its
        # checks of p at every reset, 7 of its 8.6 us a call: they run here, once.
        np.random.default_rng(0).choice(model.num_states, p=model.initial)
        self._initial_cdf = np.cumsum(model.initial)
        self._initial_cdf /= self._initial_cdf[-1]

    def _reset_rows(self, rows: np.ndarray) -> None:
        self.state[rows] = self._initial_cdf.searchsorted(self.np_random.random(len(rows)), side='right')

    def _observe(self) -> np.ndarray:
        return self.state.astype(np.float64)[:, None]

    def _refuse(self, given: np.ndarray) -> None:
        """:raises ValueError: naming the first action that is not one of the env's, as given."""
        with np.errstate(invalid='ignore'):  # NaN and the huge cast to some integer; refused below by value
            actions = given.astype(np.int64)
        bad = given[(actions < 0) | (actions >= self.num_actions) | ~np.isfinite(given)][0]
        raise ValueError(f'{self.name}: action {bad.item()!r} is not in [0, {self.num_actions})')

    def _transition(self, actions: np.ndarray, active: np.ndarray) -> StepResult:
        # Ended rows step too (it is cheaper than masking); the base ignores them.
        given = np.asarray(actions).reshape(-1)
        if given.min() > -1 and given.max() < self.num_actions:  # cast toward zero, each is in [0, num_actions)
            actions = given.astype(np.int64)  # no NaN nor infinity: nothing for numpy to warn of
        else:
            self._refuse(given)
        pair = self.state * self.num_actions + actions  # the (s, a) row
        draw = self.np_random.random(self.num_envs)
        outcome = np.count_nonzero(draw >= self._cumulative.take(pair, axis=1), axis=0)
        index = pair * self._width + np.minimum(outcome, self._width - 1)
        self.state = self._next_state.take(index)
        return StepResult(
            observation=self._observe(),
            reward=self._reward.take(index),
            terminated=self._terminated.take(index),
            truncated=np.zeros(self.num_envs, dtype=bool),
        )
