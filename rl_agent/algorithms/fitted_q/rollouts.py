"""In-process data and Monte-Carlo returns on a sim env (no ROS): what tests and benches fit and score.

``collect_rows`` lays out step rows as the env_sim node publishes them, so
the transitions paired from them are those a bag of the node would give.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = ['collect_rows', 'monte_carlo_returns']


def collect_rows(env, policy: Callable[[np.ndarray], np.ndarray], steps: int, seed: int) -> np.ndarray:
    """Step rows, laid out as ``msg_bridge.codec.step_array`` lays them, from ``steps`` batch steps.

    What the env_sim node would publish for the same env, seed and actions,
    so ``pair_rows`` makes the same transitions a bag of it would give.

    :param policy: actions (N,) for observations (N, D).
    """
    count = env.num_envs
    observation = env.reset(seed=seed)
    episode, step = np.zeros(count), np.zeros(count)
    nan = np.full((count, 1), np.nan)
    zeros = np.zeros(count)
    env_index = np.arange(count, dtype=np.float64)
    rows = [np.column_stack([env_index, episode, step, zeros, zeros, zeros, nan, observation])]
    for _ in range(steps):
        actions = policy(observation)
        result = env.step(actions)
        started = result.started if result.started is not None else np.zeros(count, dtype=bool)
        episode = episode + started
        step = np.where(started, 0.0, step + 1)
        action_column = np.where(started[:, None], np.nan, np.asarray(actions, dtype=np.float64).reshape(count, 1))
        rows.append(np.column_stack([env_index, episode, step, result.reward, result.terminated,
                                     result.truncated, action_column, result.observation]))
        observation = result.observation
    return np.vstack(rows)


def monte_carlo_returns(env, policy: Callable[[np.ndarray], np.ndarray], episodes: int, gamma: float,
                        seed: int, max_steps: int = 1_000_000) -> dict[str, float]:
    """Mean undiscounted and discounted return of ``policy`` over at least ``episodes`` finished episodes."""
    count = env.num_envs
    observation = env.reset(seed=seed)
    total, discounted, discount = np.zeros(count), np.zeros(count), np.ones(count)
    returns, discounted_returns = [], []
    for _ in range(max_steps):
        result = env.step(policy(observation))
        active = ~result.started if result.started is not None else np.ones(count, dtype=bool)
        total += np.where(active, result.reward, 0.0)
        discounted += np.where(active, discount * result.reward, 0.0)
        discount = np.where(active, discount * gamma, discount)
        ended = result.terminated | result.truncated
        returns.extend(total[ended])
        discounted_returns.extend(discounted[ended])
        total[ended], discounted[ended], discount[ended] = 0.0, 0.0, 1.0
        observation = result.observation
        if len(returns) >= episodes:
            break
    return {'mc/mean_return': float(np.mean(returns)), 'mc/discounted_return': float(np.mean(discounted_returns)),
            'mc/episodes': float(len(returns))}
