"""Exact dynamic programming on a known tabular model, for planners, tests and reports.

All work on the model's arrays: ``T[s, a, s']`` holds only the probability
of continuing (terminal outcomes carry no future value) and ``R[s, a]`` the
expected immediate reward. Value iteration is one vectorized Bellman backup
per sweep over all states and actions at once; it also takes T already
flattened to an (S * A, S) matrix, dense or ``scipy.sparse`` (anything with
``@``), which is how 10,000-state MDPs fit in memory. Its stopping rule is
either the largest change of V or, as pymdptoolbox uses, the span
(max - min) of the change. Policy evaluation is a direct linear solve,
(I - gamma P_pi) V = r_pi. Expectimax searches h moves ahead of given states,
one vectorized backup per depth over the states reachable at that depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    'ValueIterationResult', 'value_iteration', 'evaluate_policy', 'start_value', 'greedy', 'expectimax',
    'STOPPING_RULES',
]

STOPPING_RULES = ('max_change', 'span')


@dataclass(frozen=True)
class ValueIterationResult:
    values: np.ndarray
    q_values: np.ndarray
    iterations: int
    converged: bool


def greedy(q_values: np.ndarray) -> np.ndarray:
    """Greedy actions; ties go to the lowest index, so the result is reproducible."""
    return np.argmax(q_values, axis=-1)


def _best(q_values: np.ndarray) -> np.ndarray:
    """max over actions; A elementwise maxima of columns beat numpy's reduction along a short last axis ~10x."""
    values = q_values[:, 0].copy()
    for action in range(1, q_values.shape[1]):
        np.maximum(values, q_values[:, action], out=values)
    return values


def _change(updated: np.ndarray, values: np.ndarray, stopping: str) -> float:
    if not len(values):
        return 0.0
    difference = updated - values
    if stopping == 'span':
        return float(difference.max() - difference.min())
    return float(np.abs(difference).max())


def value_iteration(
    transition: np.ndarray, reward: np.ndarray, gamma: float,
    tolerance: float = 1e-10, max_iterations: int = 100_000, initial: np.ndarray | None = None,
    stopping: str = 'max_change',
) -> ValueIterationResult:
    """Iterate V <- max_a R + gamma T V until the change of V is below ``tolerance``.

    :param transition: T[s, a, s'] of continuing moves, or the same as an
        (S * A, S) matrix (row s * A + a), dense or sparse.
    :param reward: R[s, a].
    :param stopping: ``max_change`` (the largest |V_new - V|) or ``span``
        (max - min of V_new - V, pymdptoolbox's rule).
    :raises ValueError: for another stopping rule.
    """
    if stopping not in STOPPING_RULES:
        raise ValueError(f'stopping = {stopping!r}: must be one of {", ".join(STOPPING_RULES)}')
    num_states, num_actions = reward.shape
    flat = transition.reshape(num_states * num_actions, num_states) if transition.ndim == 3 else transition
    values = np.zeros(num_states) if initial is None else initial.astype(np.float64)
    q_values = reward.copy()
    for iteration in range(1, max_iterations + 1):
        q_values = reward + gamma * (flat @ values).reshape(num_states, num_actions)
        updated = _best(q_values)
        change = _change(updated, values, stopping)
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


def expectimax(
    transition: np.ndarray, reward: np.ndarray, gamma: float, roots: np.ndarray, horizon: int,
) -> np.ndarray:
    """Q-values of a depth-``horizon`` expectimax search from each root state.

    Max nodes are states, chance nodes (state, action) pairs weighted by T;
    leaves at depth ``horizon`` are worth 0 and terminal outcomes end a branch
    (T holds only continuing mass). A state met at the same depth on several
    branches is backed up once, so the cost is one backup per depth over the
    states reachable at that depth, not A^h branches.

    :param roots: state indices to search from.
    :return: Q of shape (len(roots), A); their max equals ``horizon`` sweeps of
        value iteration from V = 0.
    """
    roots = np.asarray(roots, dtype=np.int64)
    layers = [np.unique(roots)]
    for _ in range(horizon - 1):
        reachable = transition[layers[-1]].reshape(-1, transition.shape[2]).any(axis=0)
        layers.append(np.flatnonzero(reachable))
    values = np.zeros(0)
    below = np.zeros(0, dtype=np.int64)
    q_values = np.zeros((len(layers[0]), reward.shape[1]))
    for layer in reversed(layers):
        continuation = transition[np.ix_(layer, np.arange(reward.shape[1]), below)] @ values
        q_values = reward[layer] + gamma * continuation
        values, below = q_values.max(axis=1), layer
    return q_values[np.searchsorted(layers[0], roots)]
