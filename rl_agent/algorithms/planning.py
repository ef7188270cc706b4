"""Exact dynamic programming on a known tabular model, for planners, tests and reports.

Both work on the model's dense arrays: ``T[s, a, s']`` holds only the
probability of continuing (terminal outcomes carry no future value) and
``R[s, a]`` the expected immediate reward. Value iteration is one vectorized
Bellman backup per sweep over all states and actions at once; policy
evaluation is a direct linear solve, (I - gamma P_pi) V = r_pi.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ['ValueIterationResult', 'value_iteration', 'evaluate_policy', 'start_value', 'greedy']


@dataclass(frozen=True)
class ValueIterationResult:
    values: np.ndarray
    q_values: np.ndarray
    iterations: int
    converged: bool


def greedy(q_values: np.ndarray) -> np.ndarray:
    """Greedy actions; ties go to the lowest index, so the result is reproducible."""
    return np.argmax(q_values, axis=-1)


def value_iteration(
    transition: np.ndarray, reward: np.ndarray, gamma: float,
    tolerance: float = 1e-10, max_iterations: int = 100_000, initial: np.ndarray | None = None,
) -> ValueIterationResult:
    """Iterate V <- max_a R + gamma T V until the largest change is below ``tolerance``.

    :param transition: T[s, a, s'] of continuing moves.
    :param reward: R[s, a].
    """
    num_states, num_actions = reward.shape
    flat = transition.reshape(num_states * num_actions, num_states)
    values = np.zeros(num_states) if initial is None else initial.astype(np.float64)
    q_values = reward.copy()
    for iteration in range(1, max_iterations + 1):
        q_values = reward + gamma * (flat @ values).reshape(num_states, num_actions)
        updated = q_values.max(axis=1)
        change = np.max(np.abs(updated - values)) if num_states else 0.0
        values = updated
        if change < tolerance:
            return ValueIterationResult(values, q_values, iteration, True)
    return ValueIterationResult(values, q_values, max_iterations, False)


def evaluate_policy(transition: np.ndarray, reward: np.ndarray, policy: np.ndarray, gamma: float) -> np.ndarray:
    """Exact V of a deterministic policy (one action per state), by a linear solve."""
    states = np.arange(reward.shape[0])
    p_pi = transition[states, policy]
    r_pi = reward[states, policy]
    return np.linalg.solve(np.eye(len(states)) - gamma * p_pi, r_pi)


def start_value(values: np.ndarray, initial: np.ndarray) -> float:
    """Expected value over the start distribution."""
    return float(initial @ values)
