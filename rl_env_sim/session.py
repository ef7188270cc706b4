"""The env side of the closed loop, without ROS: ids, pending actions, lockstep steps.

An ``EnvSession`` owns a BatchEnv and the (episode, step) of each of its N
envs. It hands out the current ``StepBatch``, takes action rows, and steps all
N envs once every env has a valid action for its current step. A second
answer to a step, before or after the env moved on, is a duplicate (a second
learner answering); an answer to any other (episode, step) is stale. Both
are counted and dropped, never applied.

Several env nodes can share one step topic (scale-out): each hosts the env
indices ``first_env_index .. first_env_index + N - 1`` and ignores action rows
of the others. Episode ids count up per env from ``first_episode``; the node
starts them at the wall clock in microseconds, so that (env, episode, step)
stays a unique key when an env node restarts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from msg_bridge.contract import ActionBatch, EnvInfo, StepBatch
from rl_env_sim.envs import BatchEnv

__all__ = ['EnvSession', 'SessionStats', 'describe_env']


def describe_env(env: BatchEnv, *, first_env_index: int = 0, seed: int | None = None,
                 options: dict | None = None) -> EnvInfo:
    """The description an env node announces for ``env``: what a learner builds its agent from.

    One place for it, so the node, the in-process tests and the benchmarks
    hand agents the same description.
    """
    return EnvInfo(env=env.name, num_envs=env.num_envs, observation_size=env.observation_size,
                   action_size=env.action_size, first_env_index=first_env_index, num_actions=env.num_actions,
                   num_states=env.num_states, max_episode_steps=env.max_episode_steps, seed=seed,
                   options=dict(options or {}), action_low=_listed(env.action_low),
                   action_high=_listed(env.action_high))


def _listed(bound: np.ndarray | None) -> list[float] | None:
    return None if bound is None else [float(value) for value in bound]


@dataclass
class SessionStats:
    steps: int = 0
    """env steps taken (summed over envs)"""
    episodes: int = 0
    """episodes started"""
    stale_actions: int = 0
    duplicate_actions: int = 0
    foreign_actions: int = 0
    """rows for envs hosted by another env node"""
    clipped_actions: int = 0
    """continuous action rows clipped into the env's box (with ``clip_actions``)"""


class EnvSession:
    def __init__(self, env: BatchEnv, seed: int, first_env_index: int = 0, first_episode: int = 0,
                 clip_actions: bool = False) -> None:
        self.env = env
        self.clip_actions = clip_actions and env.action_low is not None
        self.seed = seed
        self.first_env_index = first_env_index
        self.env_index = first_env_index + np.arange(env.num_envs)
        self.stats = SessionStats()
        count = env.num_envs
        self.episode = np.full(count, first_episode - 1, dtype=np.int64)
        self.step = np.zeros(count, dtype=np.int64)
        self.answered = np.full((count, 2), -1, dtype=np.int64)  # (episode, step) each env last moved on from
        self.pending = np.full((count, env.action_size), np.nan)
        self.has_action = np.zeros(count, dtype=bool)
        self.current: StepBatch | None = None

    def reset(self, seed: int | None = None) -> StepBatch:
        """Start a new episode in every env; the first call seeds the env, as does a ``seed`` given."""
        seed = seed if seed is not None else self.seed if self.current is None else None
        observation = self.env.reset(seed=seed)
        count = self.env.num_envs
        self.episode += 1
        self.step[:] = 0
        self.stats.episodes += count
        self.has_action[:] = False
        self.current = StepBatch(
            env_index=self.env_index, episode=self.episode.copy(), step=self.step.copy(),
            reward=np.zeros(count), terminated=np.zeros(count, dtype=bool),
            truncated=np.zeros(count, dtype=bool), action=np.full((count, self.env.action_size), np.nan),
            observation=observation,
        )
        return self.current

    def offer(self, actions: ActionBatch) -> StepBatch | None:
        """Take action rows; return the next step batch once every env has its action."""
        if self._answers_every_env(actions):  # the usual lockstep message: the rest would find nothing to count
            self.pending[:] = self._clipped(actions.action)
            self.has_action[:] = True
            return self._advance()
        env = actions.env_index - self.first_env_index
        ours = (env >= 0) & (env < self.env.num_envs)
        if not ours.all():
            self.stats.foreign_actions += int(len(ours) - np.count_nonzero(ours))
            actions = actions.select(ours)
            env = env[ours]
        current = (actions.episode == self.episode[env]) & (actions.step == self.step[env])
        late = (actions.episode == self.answered[env, 0]) & (actions.step == self.answered[env, 1])
        duplicate = current & self.has_action[env]
        fresh = current & ~duplicate
        rows = np.flatnonzero(fresh)
        keep = rows
        if np.bincount(env[rows], minlength=1).max(initial=0) > 1:
            # Within one message, a second row for the same env is a duplicate too.
            _, first = np.unique(env[rows], return_index=True)
            keep = rows[first]
        self.stats.stale_actions += int((~current & ~late).sum())
        self.stats.duplicate_actions += int(duplicate.sum() + late.sum()) + len(rows) - len(keep)
        self.pending[env[keep]] = self._clipped(actions.action[keep])
        self.has_action[env[keep]] = True
        if not self.has_action.all():
            return None
        return self._advance()

    def _answers_every_env(self, actions: ActionBatch) -> bool:
        """One row per env, in env order, each answering its env's current step, none answered before.

        The ids are compared as bytes, a fifth of ``np.array_equal``'s time; ids of another dtype than the
        session's int64 (a caller's own batch) are compared as values.
        """
        if len(actions) != self.env.num_envs or self.has_action.any():
            return False
        ids = (actions.env_index, actions.step, actions.episode)
        own = (self.env_index, self.step, self.episode)
        if all(isinstance(given, np.ndarray) and given.dtype == np.int64 for given in ids):
            return all(given.tobytes() == mine.tobytes() for given, mine in zip(ids, own))
        return all(np.array_equal(given, mine) for given, mine in zip(ids, own))

    def _clipped(self, taken: np.ndarray) -> np.ndarray:
        """Continuous actions clipped into the box (counted) with ``clip_actions``; else as given."""
        if not self.clip_actions:
            return taken
        clipped = np.clip(taken, self.env.action_low, self.env.action_high)
        self.stats.clipped_actions += int((clipped != taken).any(axis=1).sum())
        return clipped

    def _advance(self) -> StepBatch:
        taken = self.pending.copy()
        self.answered[:, 0], self.answered[:, 1] = self.episode, self.step
        result = self.env.step(taken)
        started = result.started
        self.episode += started
        self.step = np.where(started, 0, self.step + 1)
        self.stats.steps += self.env.num_envs
        self.stats.episodes += int(started.sum())
        self.has_action[:] = False
        taken[started] = np.nan
        self.current = StepBatch(
            env_index=self.env_index, episode=self.episode.copy(), step=self.step.copy(),
            reward=result.reward, terminated=result.terminated, truncated=result.truncated,
            action=taken, observation=result.observation,
        )
        return self.current
