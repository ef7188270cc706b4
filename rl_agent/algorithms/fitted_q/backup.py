"""One backup loop for fitted Q iteration (FQI) and fitted Q evaluation (FQE), with held-out validation.

Offline RL as the course notes state it: each iteration regresses, on the
whole data set at once, Q_k(s, a) <- r + gamma * V_{k-1}(s'), with no
bootstrap after ``terminated`` (the MDP ended) and a bootstrap after
``truncated`` (only the time limit ended the episode). FQI and FQE differ
only in V: FQI takes max_a' Q_{k-1}(s', a') (the greedy policy's value, so
Q climbs towards the optimum), FQE takes Q_{k-1}(s', pi(s')) of the policy
it evaluates. ``run_backups`` is that loop and ``next_action`` the one
parameter: None for the max, else the evaluated policy's action at each
next state.

FQI holds whole episodes out (``datasets.split_by_episode``): their Bellman
error is reported every iteration and drives early stopping, and FQE of the
final greedy policy on them gives an off-policy value estimate.
No ROS import here.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import cast

import numpy as np

from msg_bridge.transitions import Transitions
from rl_agent.algorithms.fitted_q.action_sets import ActionSetQ
from rl_agent.algorithms.fitted_q.config import FittedQConfig
from rl_agent.algorithms.fitted_q.datasets import (
    DistinctStates,
    action_indices,
    episode_start_rows,
    episode_starts,
    split_by_episode,
)
from rl_agent.algorithms.fitted_q.qfunctions import QFunction
from rl_agent.algorithms.fitted_q.registry import make_regressor
from rl_agent.algorithms.fitted_q.regressors import Regressor
from rl_agent.algorithms.planning import greedy

__all__ = ['IterationRecord', 'FitResult', 'BackupRows', 'Backups', 'run_backups', 'fitted_q_iteration',
           'PolicyEvaluation', 'evaluate_policy_q', 'fitted_q_evaluation']


@dataclass(frozen=True)
class IterationRecord:
    iteration: int
    train_loss: float
    holdout_loss: float
    holdout_relative: float
    """held-out loss over the variance of the held-out targets: scale-free, unlike the loss,
    which grows with Q; early stopping watches it"""
    change: float
    seconds: float
    start_value: float = math.nan
    """FQI: the mean of max_a Q_k(s0, a) over the episodes' first recorded states, the value the greedy
    policy expects from a start; NaN in FQE"""


@dataclass
class FitResult:
    q: QFunction
    history: list[IterationRecord]
    best_iteration: int
    stopped: str
    holdout: np.ndarray
    """Mask of the held-out transitions."""
    config: FittedQConfig
    num_actions: int
    extra: dict = field(default_factory=dict)

    def policy(self, observation: np.ndarray) -> np.ndarray:
        return greedy(self.q.values(observation))


def row_max(values: np.ndarray) -> np.ndarray:
    """Largest value of each row; column by column, which beats ``max(axis=1)`` for a few actions."""
    return functools.reduce(np.maximum, values.T) if values.shape[1] else np.zeros(len(values))


def _mse(error: np.ndarray) -> float:
    return float(np.mean(error**2)) if len(error) else math.nan


def _relative(error: np.ndarray, target: np.ndarray) -> float:
    if not len(error):
        return math.nan
    spread = float(np.var(target))
    return _mse(error) / spread if spread > 0 else _mse(error)


@dataclass(frozen=True)
class BackupRows:
    """A data set laid out for the loop: rows ``[:split]`` are fitted, the rest only scored (held out)."""

    states: DistinctStates
    actions: np.ndarray
    reward: np.ndarray
    continuing: np.ndarray
    """not terminated: the target bootstraps (after a truncation too)"""
    split: int
    num_actions: int
    over_set: bool = False
    """``actions`` are the recorded continuous actions (N, D) and Q's columns a declared candidate set
    (``action_sets``): Q_k is scored at each row's own action, not at a column"""

    @classmethod
    def of(cls, data: Transitions, split: int, num_actions: int, action_set: np.ndarray | None = None) -> BackupRows:
        actions = action_indices(data) if action_set is None else data.action
        return cls(DistinctStates.of(data), actions, data.reward, ~data.terminated, split, num_actions,
                   action_set is not None)

    def fitted(self, q: QFunction, values: np.ndarray) -> np.ndarray:
        """Q_k(s, a) of every row's own move, from ``values`` (Q_k at the distinct states) where it can."""
        if not self.over_set:
            return values[self.states.here, self.actions]
        return cast(ActionSetQ, q).at(self.states.unique[self.states.here], self.actions)


@dataclass
class Backups:
    """What ``run_backups`` ends with: the Q kept, every iteration's record, and why it stopped."""

    q: QFunction
    history: list[IterationRecord]
    best_iteration: int
    stopped: str


def _next_values(values: np.ndarray, rows: BackupRows, next_action: np.ndarray | None) -> np.ndarray:
    """V_{k-1}(s') of every row: the max over actions (FQI), the evaluated policy's action, or its expectation
    over the policy's probabilities (FQE of a deterministic or a stochastic policy)."""
    if next_action is None:
        return row_max(values)[rows.states.there]
    if next_action.ndim == 2:
        return np.sum(values[rows.states.there] * next_action, axis=1)
    return values[rows.states.there, next_action]


def _start_value(values: np.ndarray, starts: np.ndarray | None) -> float:
    return float(row_max(values[starts]).mean()) if starts is not None and len(starts) else math.nan


def run_backups(rows: BackupRows, regressor: Regressor, config: FittedQConfig, next_action: np.ndarray | None, *,
                patience: int, progress: Callable[[IterationRecord], None] | None = None,
                starts: np.ndarray | None = None) -> Backups:
    """Regress Q on its own backup until ``config.iterations``, ``config.tolerance`` or ``patience`` stops it.

    ``train_loss`` and ``holdout_loss`` are the mean squared Bellman error of
    Q_k against the backup of Q_{k-1}, on each part. With ``patience``, once
    the score (relative held-out loss, else the training loss) has not
    improved for that many iterations the best Q is kept.

    :param next_action: None for FQI's max over actions; for FQE, the
        evaluated policy's action at the next state of every row (N,), or its
        probabilities of every action there (N, A).
    :param progress: called with each iteration's record (a progress bar).
    :param starts: the start states whose greedy value each record reports (``start_value``), as indices
        into ``rows.states.unique``: their values are among those the iteration computes anyway.
    """
    split, states, actions = rows.split, rows.states, rows.actions
    values = np.zeros((len(states.unique), rows.num_actions))  # Q_0 = 0 at every distinct state
    q, previous = None, np.zeros(split)
    history: list[IterationRecord] = []
    best, best_loss, stopped = None, math.inf, 'iterations'
    for iteration in range(1, config.iterations + 1):
        started = time.perf_counter()
        target = rows.reward + config.gamma * np.where(rows.continuing, _next_values(values, rows, next_action), 0.0)
        q = regressor.fit(target[:split])
        values = q.values(states.unique)
        fitted = rows.fitted(q, values)
        error = target - fitted
        change = float(np.max(np.abs(fitted[:split] - previous))) if split else 0.0
        previous = fitted[:split]
        record = IterationRecord(iteration, _mse(error[:split]), _mse(error[split:]),
                                 _relative(error[split:], target[split:]), change, time.perf_counter() - started,
                                 _start_value(values, starts))
        history.append(record)
        if progress is not None:
            progress(record)
        score = record.holdout_relative if split < len(actions) else record.train_loss
        if score < best_loss:
            best, best_loss = (q, iteration), score
        if change < config.tolerance:
            stopped = 'tolerance'
            break
        if patience and best is not None and iteration - best[1] >= patience:
            q, stopped = best[0], 'patience'
            break
    best_iteration = best[1] if stopped == 'patience' else len(history)
    return Backups(q, history, best_iteration, stopped)


def fitted_q_iteration(data: Transitions, config: FittedQConfig, num_actions: int, num_states: int | None = None,
                       progress: Callable[[IterationRecord], None] | None = None,
                       action_set: np.ndarray | None = None) -> FitResult:
    """FQI: fit Q on the training episodes, validating on the held-out ones every iteration.

    Stops after ``iterations``, when Q moves by less than ``tolerance``, or
    when the relative held-out loss stalls for ``patience`` iterations (then
    the best is kept).

    :param progress: called with each iteration's record (a progress bar).
    :param action_set: continuous actions' candidates (``num_actions`` of them); the data's actions are
        then the recorded continuous ones, and Q's columns (the max, the greedy choice) are the candidates.
    """
    holdout = split_by_episode(data, config.holdout, config.seed)
    order = np.concatenate([np.flatnonzero(~holdout), np.flatnonzero(holdout)])  # training rows first
    ordered = data.select(order)
    rows = BackupRows.of(ordered, int(np.count_nonzero(~holdout)), num_actions, action_set)
    place = np.empty(len(order), dtype=np.int64)
    place[order] = np.arange(len(order))  # each row of data's row in ordered
    starts = rows.states.here[place[episode_start_rows(data)]]
    regressor = make_regressor(config, ordered.observation[:rows.split], rows.actions[:rows.split], num_actions,
                               num_states, action_set)
    run = run_backups(rows, regressor, config, None, patience=config.patience, progress=progress,
                      starts=starts)
    return FitResult(run.q, run.history, run.best_iteration, run.stopped, holdout, config, num_actions)


@dataclass(frozen=True)
class PolicyEvaluation:
    """FQE's fitted Q of the evaluated policy, and its report."""

    q: QFunction
    report: dict[str, float]


def _policy_table(policy: Callable[[np.ndarray], np.ndarray], observation: np.ndarray) -> np.ndarray:
    """The policy at ``observation``: action indices (N,), or probabilities of every action (N, A)."""
    chosen = np.asarray(policy(observation))
    return chosen.astype(np.float64) if chosen.ndim == 2 else chosen.astype(np.int64)


def _policy_values(values: np.ndarray, chosen: np.ndarray) -> np.ndarray:
    """Q(s, pi(s)), or sum_a pi(a | s) Q(s, a) for a stochastic policy, of each row of ``values``."""
    return np.sum(values * chosen, axis=1) if chosen.ndim == 2 else values[np.arange(len(values)), chosen]


def evaluate_policy_q(data: Transitions, policy: Callable[[np.ndarray], np.ndarray], config: FittedQConfig,
                      num_actions: int, num_states: int | None = None,
                      action_set: np.ndarray | None = None) -> PolicyEvaluation:
    """FQE: the Q of ``policy`` fitted from ``data`` alone (off-policy), and the report ``fitted_q_evaluation`` gives.

    The same backups as fitted Q on every row (none held out, no patience),
    with the max replaced by the policy's own action, Q_k(s, a) <- r + gamma *
    Q_{k-1}(s', pi(s')) (for a stochastic policy, the expectation over its
    actions); the estimate is the mean of V(s0) = Q(s0, pi(s0)) over the
    episodes' first recorded states. With a state index, ``fqe/coverage`` is
    the fraction of moves whose next state's policy action the data also
    tried there (for a stochastic policy, the probability it gives tried ones):
    well below 1, the estimate extrapolates.

    :param policy: the action index (a candidate's, over an ``action_set``) at each observation (N,), or the
        probability of every action there (N, A).
    """
    rows = BackupRows.of(data, len(data), num_actions, action_set)
    states = rows.states
    regressor = make_regressor(config, data.observation, rows.actions, num_actions, num_states, action_set)
    chosen = _policy_table(policy, states.unique)[states.there]
    run = run_backups(rows, regressor, config, chosen, patience=0)
    starts = episode_starts(data)
    start_values = _policy_values(run.q.values(starts), _policy_table(policy, starts))
    report = {'fqe/start_value': float(start_values.mean()), 'fqe/episodes': float(len(starts)),
              'fqe/iterations': float(len(run.history)), 'fqe/bellman_loss': run.history[-1].train_loss}
    if num_states is not None and action_set is None:
        # The estimate is only as good as the data's cover of the policy's own moves.
        tried = np.zeros((len(states.unique), num_actions), dtype=bool)
        tried[states.here, rows.actions] = True
        covered = _policy_values(tried[states.there].astype(np.float64), chosen)
        report['fqe/coverage'] = float(np.mean(np.where(data.terminated, 1.0, covered)))
    return PolicyEvaluation(run.q, report)


def fitted_q_evaluation(data: Transitions, policy: Callable[[np.ndarray], np.ndarray], config: FittedQConfig,
                        num_actions: int, num_states: int | None = None,
                        action_set: np.ndarray | None = None) -> dict[str, float]:
    """FQE's report of ``policy``'s value from ``data`` (``evaluate_policy_q``)."""
    return evaluate_policy_q(data, policy, config, num_actions, num_states, action_set).report
