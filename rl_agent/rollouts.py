"""In-process data and Monte-Carlo returns of a fixed policy on a sim env (no ROS), for tests and benches.

Both run the one in-process loop (``rl_agent.evaluation.run_loop``, the
nodes' path), so ``collect_rows`` gives exactly the step rows the env_sim node
would publish for the same env, seed and actions, and ``pair_rows`` makes from
them the transitions a bag of the node would give.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from msg_bridge.contract import StepBatch
from msg_bridge.transitions import Transitions
from rl_agent.evaluation import run_loop

__all__ = ['FixedPolicy', 'collect_rows', 'monte_carlo_returns']

Policy = Callable[[np.ndarray], np.ndarray]


class FixedPolicy:
    """A policy (actions (N,) for observations (N, D)) with an agent's face: it acts and learns nothing."""

    per_env_arrays: tuple[str, ...] = ()

    def __init__(self, policy: Policy) -> None:
        self.policy = policy
        self.steps = 0

    def act(self, observation: np.ndarray, explore: bool = True, env_index: np.ndarray | None = None) -> np.ndarray:
        return self.policy(observation)

    def update(self, batch: Transitions) -> dict[str, float]:
        return {}

    def state(self) -> dict[str, np.ndarray]:
        return {}

    def load_state(self, arrays: dict[str, np.ndarray]) -> None:
        """Nothing to load: the policy is code."""

    def metadata(self) -> dict:
        return {'steps': self.steps}


def collect_rows(env, policy: Policy, steps: int, seed: int) -> np.ndarray:
    """The step rows (``StepBatch.to_rows`` layout) of the reset and ``steps`` batch steps of ``policy``."""
    rows: list[np.ndarray] = []

    def keep(batch: StepBatch, transitions: Transitions) -> None:
        rows.append(batch.to_rows())

    run_loop(FixedPolicy(policy), env, learn=False, seed=seed, on_batch=keep, until=lambda stats: len(rows) > steps)
    return np.vstack(rows)


def monte_carlo_returns(env, policy: Policy, episodes: int, gamma: float,
                        seed: int, max_steps: int = 1_000_000) -> dict[str, float]:
    """Mean undiscounted and discounted return of ``policy`` over at least ``episodes`` finished episodes.

    :param max_steps: batch steps at most, for a policy whose episodes never end.
    """
    count = env.num_envs
    total, discounted, discount = np.zeros(count), np.zeros(count), np.ones(count)
    returns: list[float] = []
    discounted_returns: list[float] = []
    batches = [0]

    def score(batch: StepBatch, moves: Transitions) -> None:
        batches[0] += 1
        rows = moves.env_index.astype(np.int64)
        total[rows] += moves.reward
        discounted[rows] += discount[rows] * moves.reward
        discount[rows] *= gamma
        ended = rows[moves.terminated | moves.truncated]
        returns.extend(total[ended])
        discounted_returns.extend(discounted[ended])
        total[ended], discounted[ended], discount[ended] = 0.0, 0.0, 1.0

    run_loop(FixedPolicy(policy), env, learn=False, seed=seed, on_batch=score,
             until=lambda stats: len(returns) >= episodes or batches[0] > max_steps)
    return {'mc/mean_return': float(np.mean(returns)), 'mc/discounted_return': float(np.mean(discounted_returns)),
            'mc/episodes': float(len(returns))}
