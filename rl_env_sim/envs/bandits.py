"""Multi-armed and contextual bandits as batched envs, with their regret as ground truth.

A bandit is a one-state decision problem repeated: each step is one pull, so
in the closed loop one round trip is one pull and the learner sees every pull
as an ordinary transition. Episodes are only chunks of pulls cut by the time
limit (truncated, never terminated): the problem itself, the arm means of
each of the N envs, is drawn once from the seed given to ``reset`` and kept
for the env's life, the way a tabular env keeps its model. Each env is an
independent problem, so N envs are N runs of a testbed in one numpy step.

Because the env knows its arm means, it can say how much a pull cost:
``last_regret()`` is the expected (pseudo-)regret of the last actions,
max over arms of the expected reward minus that of the arm pulled, which the
env_sim node publishes as ground truth.
"""

from __future__ import annotations

import math

import numpy as np

from msg_bridge.errors import ConfigError
from rl_env_sim.envs.base import BatchEnv, StepResult

__all__ = ['ArmedBandit', 'ContextualBandit', 'make_bandit', 'BANDITS']

BANDIT_MAX_STEPS = 1000
BANDITS = ('gaussian_bandit', 'bernoulli_bandit', 'contextual_bandit')
"""The env names ``make_env`` hands to ``make_bandit``."""


class ArmedBandit(BatchEnv):
    """N independent k-armed bandits with Gaussian or Bernoulli arms; the observation is a constant 0.

    Gaussian arms: means ~ N(0, 1) per env, rewards mean + N(0, noise**2)
    (the 10-armed testbed of Sutton and Barto). Bernoulli arms: success
    probabilities ~ U(0, 1), rewards 0 or 1. Given ``means``, every env uses them.
    """

    num_states = 1
    has_regret = True

    def __init__(self, num_envs: int, max_episode_steps: int | None, *, arms: str = 'gaussian',
                 num_arms: int = 10, means: list[float] | None = None, noise: float = 1.0) -> None:
        if means is not None:
            num_arms = len(means)
        super().__init__(num_envs=num_envs, observation_size=1, num_actions=num_arms,
                         max_episode_steps=max_episode_steps, name=f'{arms}_bandit')
        self.arms = arms
        self.noise = noise
        self.given_means = None if means is None else np.asarray(means, dtype=np.float64)
        self.means = np.zeros((num_envs, num_arms))
        self.drawn = False
        self._regret = np.full(num_envs, np.nan)

    def reset(self, *, seed: int | None = None) -> np.ndarray:
        """Start all envs; a seed (or the first reset) also draws a new problem (arm means) for each env."""
        observation = super().reset(seed=seed)
        if seed is not None or not self.drawn:
            self.means = self._draw_means()
            self.drawn = True
        self._regret[:] = np.nan
        return observation

    def _draw_means(self) -> np.ndarray:
        shape = self.means.shape
        if self.given_means is not None:
            return np.broadcast_to(self.given_means, shape).copy()
        if self.arms == 'bernoulli':
            return self.np_random.random(shape)
        return self.np_random.standard_normal(shape)

    def _reset_rows(self, rows: np.ndarray) -> None:
        """Nothing to draw: a new episode of a bandit is the same problem again."""

    def _observe(self) -> np.ndarray:
        return np.zeros((self.num_envs, 1))

    def _transition(self, actions: np.ndarray, active: np.ndarray) -> StepResult:
        arm = actions.reshape(-1).astype(np.int64)
        expected = np.take_along_axis(self.means, arm[:, None], axis=1)[:, 0]
        if self.arms == 'bernoulli':
            reward = (self.np_random.random(self.num_envs) < expected).astype(np.float64)
        else:
            reward = expected + self.noise * self.np_random.standard_normal(self.num_envs)
        self._regret = np.where(active, self.means.max(axis=1) - expected, np.nan)
        idle = np.zeros(self.num_envs, dtype=bool)
        return StepResult(self._observe(), reward, idle, idle.copy())

    def last_regret(self) -> np.ndarray:
        """Expected regret of the last step's pull in each env; NaN where the env restarted instead."""
        return self._regret.copy()


class ContextualBandit(BatchEnv):
    """N independent linear contextual bandits; the observation is the context of the next pull.

    Each step shows a context z ~ N(0, I_d); arm a pays
    ``z @ weights[a] + bias[a]`` plus N(0, noise**2), with weights ~ N(0, I/d)
    and bias ~ N(0, 1) drawn per env. The expected reward is linear in the
    context with an intercept, so the best arm changes from context to
    context and a context-free strategy can at best find the best bias.
    """

    has_regret = True

    def __init__(self, num_envs: int, max_episode_steps: int | None, *, num_arms: int = 10,
                 context_size: int = 5, noise: float = 1.0) -> None:
        super().__init__(num_envs=num_envs, observation_size=context_size, num_actions=num_arms,
                         max_episode_steps=max_episode_steps, name='contextual_bandit')
        self.noise = noise
        self.weights = np.zeros((num_envs, num_arms, context_size))
        self.bias = np.zeros((num_envs, num_arms))
        self.context = np.zeros((num_envs, context_size))
        self.drawn = False
        self._regret = np.full(num_envs, np.nan)

    def reset(self, *, seed: int | None = None) -> np.ndarray:
        """Start all envs; a seed (or the first reset) also draws a new problem for each env."""
        super().reset(seed=seed)
        if seed is not None or not self.drawn:
            size = self.observation_size
            self.weights = self.np_random.standard_normal(self.weights.shape) / np.sqrt(size)
            self.bias = self.np_random.standard_normal(self.bias.shape)
            self.drawn = True
        self._regret[:] = np.nan
        return self._observe()

    def expected_rewards(self, context: np.ndarray) -> np.ndarray:
        """Expected reward of every arm in every env, (N, K), for contexts (N, d)."""
        return np.einsum('nkd,nd->nk', self.weights, context) + self.bias

    def _reset_rows(self, rows: np.ndarray) -> None:
        self.context[rows] = self.np_random.standard_normal((len(rows), self.observation_size))

    def _observe(self) -> np.ndarray:
        return self.context.copy()

    def _transition(self, actions: np.ndarray, active: np.ndarray) -> StepResult:
        arm = actions.reshape(-1).astype(np.int64)
        values = self.expected_rewards(self.context)
        expected = np.take_along_axis(values, arm[:, None], axis=1)[:, 0]
        reward = expected + self.noise * self.np_random.standard_normal(self.num_envs)
        self._regret = np.where(active, values.max(axis=1) - expected, np.nan)
        self.context = self.np_random.standard_normal(self.context.shape)
        idle = np.zeros(self.num_envs, dtype=bool)
        return StepResult(self._observe(), reward, idle, idle.copy())

    def last_regret(self) -> np.ndarray:
        """Expected regret of the last step's pull in each env; NaN where the env restarted instead."""
        return self._regret.copy()


MAX_ARMS = 10_000
MAX_CONTEXT_SIZE = 10_000
MAX_NOISE = 1e12
MAX_BANDIT_ENTRIES = 1 << 27
"""Most numbers the arm means (or weights) of all envs may take: 1 GiB of float64."""


def _positive(name: str, options: dict, key: str, default, kind: type, high: float):
    value = options.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value <= high or (
        kind is int and value != int(value)
    ):
        raise ConfigError(f'{name} option {key} = {value!r:.100}: expected a positive {kind.__name__} up to {high:g}')
    return kind(value)


def _means(name: str, options: dict, arms: str) -> list[float] | None:
    means = options.get('means')
    if means is None:
        return None
    if not isinstance(means, list) or not 2 <= len(means) <= MAX_ARMS or not all(
        isinstance(m, (int, float)) and not isinstance(m, bool) and math.isfinite(m) for m in means
    ):
        raise ConfigError(f'{name} option means = {means!r:.200}: expected a list of 2 to {MAX_ARMS} finite numbers')
    if arms == 'bernoulli' and not all(0.0 <= m <= 1.0 for m in means):
        raise ConfigError(f'{name} option means = {means!r:.200}: Bernoulli arms need probabilities in [0, 1]')
    return [float(m) for m in means]


def make_bandit(name: str, num_envs: int, max_episode_steps: int | None, options: dict) -> BatchEnv:
    """Build one of ``BANDITS`` from its options.

    ``gaussian_bandit`` and ``bernoulli_bandit`` take ``num_arms`` (10) or
    ``means`` (a list, the same for every env), and the Gaussian one ``noise``
    (1.0); ``contextual_bandit`` takes ``num_arms`` (10), ``context_size`` (5)
    and ``noise`` (1.0). Episodes last ``max_episode_steps`` pulls (1000).

    :raises ConfigError: for an unknown option or a value out of range.
    """
    allowed = {'gaussian_bandit': {'num_arms', 'means', 'noise'}, 'bernoulli_bandit': {'num_arms', 'means'},
               'contextual_bandit': {'num_arms', 'context_size', 'noise'}}[name]
    unknown = set(options) - allowed
    if unknown:
        raise ConfigError(f'{name} options {sorted(unknown)}: unknown, allowed are {sorted(allowed)}')
    limit = max_episode_steps or BANDIT_MAX_STEPS
    num_arms = _positive(name, options, 'num_arms', 10, int, MAX_ARMS)
    noise = _positive(name, options, 'noise', 1.0, float, MAX_NOISE)
    context_size = _positive(name, options, 'context_size', 5, int, MAX_CONTEXT_SIZE)
    arms = name.removesuffix('_bandit')
    means = None if name == 'contextual_bandit' else _means(name, options, arms)
    per_env = (len(means) if means else num_arms) * (context_size + 1 if name == 'contextual_bandit' else 1)
    if num_envs * per_env > MAX_BANDIT_ENTRIES:
        raise ConfigError(f'{name}: {num_envs} envs of {per_env} arm parameters each are more than '
                          f'{MAX_BANDIT_ENTRIES} numbers; use fewer envs or arms')
    if name == 'contextual_bandit':
        return ContextualBandit(num_envs, limit, num_arms=num_arms, noise=noise, context_size=context_size)
    return ArmedBandit(num_envs, limit, arms=arms, num_arms=num_arms, means=means, noise=noise)
