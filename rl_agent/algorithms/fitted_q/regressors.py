"""Regressors of Q: fixed (observation, action) inputs prepared once, fitted to a new target every iteration.

Fitted Q regresses the same inputs on a new Bellman target each iteration,
so a regressor does its per-data-set work (features, Gram matrices, one-hot
inputs) in its constructor and only the target-dependent part in ``fit``.
The choice is pluggable (one entry of ``registry.REGRESSORS``): an exact table (fitted Q is then value iteration on
the empirical model), ridge regression on polynomial features,
scikit-learn's extra-trees (the choice of Ernst et al., 2005), its
histogram-based gradient boosting (the one whose iterations stay cheap on
millions of transitions) and a small
neural network (NFQ style, scikit-learn's MLPRegressor, warm-started from
the previous iteration). scikit-learn is imported only when a regressor
needs it, so serving a saved Q does not.
"""

from __future__ import annotations

import copy
import os
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, Protocol

import numpy as np

from rl_agent.algorithms.fitted_q.fit_processes import fit_each
from rl_agent.algorithms.fitted_q.qfunctions import (
    SMALL_BATCH,
    BoostedQ,
    ForestQ,
    LinearQ,
    NetworkQ,
    QFunction,
    Standardizer,
    TableQ,
    network_inputs,
    polynomial_powers,
)

if TYPE_CHECKING:  # the config's allowed regressors are the registry's keys, so it imports this module
    from rl_agent.algorithms.fitted_q.config import FittedQConfig

__all__ = [
    'Regressor', 'TabularRegressor', 'LinearRegressor', 'ExtraTreesRegressor', 'HistBoostingRegressor',
    'NeuralRegressor', 'export_forests', 'export_boosting',
]

UNTRIED_MARGIN = 1e-9


class Regressor(Protocol):
    """Fits Q on fixed (observation, action) inputs to a new target vector each iteration."""

    def fit(self, target: np.ndarray) -> QFunction: ...


class TabularRegressor:
    """The exact table: Q(s, a) is the mean target of the samples of (s, a).

    An (s, a) never tried gets just below the lowest value of its state, so
    neither the max of the backup nor the greedy choice picks an untried action;
    states never seen as a start of a move get 0.
    """

    def __init__(self, observation: np.ndarray, action: np.ndarray, num_states: int, num_actions: int) -> None:
        self.shape = (num_states, num_actions)
        self.index = observation[:, 0].astype(np.int64) * num_actions + action
        counts = np.bincount(self.index, minlength=num_states * num_actions).reshape(self.shape)
        self.counts = np.maximum(counts, 1)
        self.tried = counts > 0

    def fit(self, target: np.ndarray) -> TableQ:
        size = self.shape[0] * self.shape[1]
        q_values = np.bincount(self.index, weights=target, minlength=size).reshape(self.shape) / self.counts
        lowest = np.where(self.tried, q_values, np.inf).min(axis=1, keepdims=True)
        lowest = np.where(np.isfinite(lowest), lowest, 0.0)
        below = lowest - UNTRIED_MARGIN * (1.0 + np.abs(lowest))  # strictly: a tie would go to action 0
        return TableQ(np.where(self.tried, q_values, below))


class LinearRegressor:
    """Ridge regression of each action's Q on the same polynomial features."""

    def __init__(self, observation: np.ndarray, action: np.ndarray, num_actions: int, config: FittedQConfig):
        self.action, self.num_actions = action, num_actions
        self.template = LinearQ(np.empty(0), polynomial_powers(observation.shape[1], config.degree),
                                Standardizer.fit(observation))
        self.features = self.template.features(observation)
        size = self.features.shape[1]
        self.solvers = []
        for a in range(num_actions):
            chosen = self.features[action == a]
            gram = chosen.T @ chosen + config.ridge * max(len(chosen), 1) * np.eye(size)
            self.solvers.append(np.linalg.pinv(gram) @ chosen.T)

    def fit(self, target: np.ndarray) -> LinearQ:
        weights = np.column_stack([solver @ target[self.action == a] for a, solver in enumerate(self.solvers)])
        untried = np.bincount(self.action, minlength=self.num_actions) == 0
        weights[:, untried] = 0.0
        weights[0, untried] = untried_value(target)  # on the constant feature: Q(s, a) the same for every s
        return LinearQ(weights, self.template.powers, self.template.standardize)


def _threads(n_jobs: int) -> int:
    return (os.cpu_count() or 1) if n_jobs == -1 else n_jobs


_POOLS: dict[tuple[int, int], ThreadPoolExecutor] = {}


def _tree_pool(threads: int) -> ThreadPoolExecutor | None:
    """The process's one pool of ``threads`` threads for trees (none for one thread: the work runs inline).

    Started once and shared by every fit and prediction of every run, so a long-lived process (the fitted_q
    command, a test session) keeps at most one such pool per thread count, whatever Q functions it keeps;
    a forked child, where the parent's threads do not run, gets its own.
    """
    if threads <= 1:
        return None
    key = (os.getpid(), threads)
    if key not in _POOLS:
        _POOLS[key] = ThreadPoolExecutor(threads, 'fitted_q_trees')
    return _POOLS[key]


def untried_value(target: np.ndarray) -> float:
    """The Q of an action the data never take: below every target by more than their range, so neither
    the max of the backup nor the greedy choice picks it while another action has data (as the exact
    table treats an untried (s, a)); an average of targets (a tree's leaf) never reaches it."""
    low, high = float(target.min()), float(target.max())
    return low - (high - low) - 1.0


class PerAction:
    """Each action's rows of the fixed inputs, cut out once in the dtype its trees read, not every iteration."""

    def __init__(self, observation: np.ndarray, action: np.ndarray, num_actions: int, dtype: type) -> None:
        self.rows = [np.flatnonzero(action == a) for a in range(num_actions)]
        self.inputs = [np.ascontiguousarray(observation[rows], dtype=dtype) for rows in self.rows]
        self.one_row = np.zeros((1, observation.shape[1]), dtype=dtype)

    def part(self, action: int, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """An action's inputs and targets; for an action without rows (a scikit-learn model fitted on none
        fails, a tree bypassing its checks predicts NaN), one row whose target is ``untried_value``."""
        rows = self.rows[action]
        if len(rows):
            return self.inputs[action], np.ascontiguousarray(target[rows])
        return self.one_row, np.array([untried_value(target)])


def _in_row_chunks(predict: Callable[[np.ndarray], np.ndarray], pool: ThreadPoolExecutor | None, threads: int,
                   dtype: type) -> Callable[[np.ndarray], np.ndarray]:
    """``predict`` on row chunks in ``pool``'s threads (trees walk rows without the GIL); with no pool, in this
    one. A row's values do not depend on the chunks, so neither does the result on the thread count."""

    def chunked(observation: np.ndarray) -> np.ndarray:
        inputs = np.ascontiguousarray(observation, dtype=dtype)
        if pool is None or len(inputs) < 2 * threads * SMALL_BATCH:
            return predict(inputs)
        return np.vstack(list(pool.map(predict, np.array_split(inputs, threads))))

    return chunked


MAX_INT = np.iinfo(np.int32).max
OPENMP_ROWS = 100_000
"""Fewest rows (per action to fit, in all to predict) on which boosting runs on more than one OpenMP thread."""


class ExtraTreesRegressor:
    """One extra-trees forest per action (Ernst et al.'s settings by default), its trees built on n_jobs threads.

    The trees are scikit-learn's ``ExtraTreeRegressor``, seeded as its
    ``ExtraTreesRegressor`` seeds them (``random_state`` ``seed + a`` for action
    a), so the forests are the ones it would fit; fitting them directly skips
    the forest's per-fit cloning and input checks, which cost as much as
    building the trees on a few thousand transitions. The inputs are cut
    per action once, as the float32 the trees compare.
    """

    def __init__(self, observation: np.ndarray, action: np.ndarray, num_actions: int, config: FittedQConfig):
        from sklearn.tree import ExtraTreeRegressor as Tree

        self.tree_class = Tree  # imported here, so no iteration's time counts the import
        self.config, self.threads = config, _threads(config.n_jobs)
        self.pool = _tree_pool(self.threads)  # threads started once, not twice an iteration
        self.data = PerAction(observation, action, num_actions, np.float32)
        self.seeds = [np.random.RandomState(config.seed + a).randint(MAX_INT, size=config.trees)
                      for a in range(num_actions)]

    def _tree(self, seed: int, inputs: np.ndarray, target: np.ndarray):
        tree = self.tree_class(min_samples_leaf=self.config.min_samples_leaf, max_features=1.0, random_state=seed)
        return tree.fit(inputs, target, check_input=False)

    def fit(self, target: np.ndarray) -> ForestQ:
        parts = [self.data.part(a, target) for a in range(len(self.seeds))]  # cut once, not once a tree
        jobs = [(int(seed), *parts[a]) for a, seeds in enumerate(self.seeds) for seed in seeds]
        trees = list((self.pool.map if self.pool else map)(lambda job: self._tree(*job), jobs))
        count = self.config.trees
        forests = [trees[a * count:(a + 1) * count] for a in range(len(self.seeds))]

        def predict(inputs: np.ndarray) -> np.ndarray:
            # As the forest's predict: the trees' sum in order, over their count.
            return np.column_stack([sum(tree.predict(inputs, check_input=False) for tree in forest) / len(forest)
                                    for forest in forests])

        return ForestQ(lambda: export_forests(forests), _in_row_chunks(predict, self.pool, self.threads, np.float32))


class HistBoostingRegressor:
    """One scikit-learn histogram-based gradient-boosting model per action: features binned (at most 255 bins),
    so a tree's split search costs the bins, not the rows, and the work per round grows linearly with the data.

    No early stopping (it would hold out a random part of the rows): every round of ``boosting_rounds`` is fitted.
    Below ``OPENMP_ROWS`` rows an action, where a fit would keep to one OpenMP thread, the actions' models are
    fitted side by side in worker processes (``fit_processes``), the same models on n_jobs cores.
    """

    def __init__(self, observation: np.ndarray, action: np.ndarray, num_actions: int, config: FittedQConfig):
        from sklearn.ensemble import HistGradientBoostingRegressor as Boosting
        from threadpoolctl import ThreadpoolController

        self.model_class, self.config, self.threads = Boosting, config, _threads(config.n_jobs)
        self.data = PerAction(observation, action, num_actions, np.float64)
        self.fewest_rows = min(len(rows) for rows in self.data.rows)  # of an action: what its fit's threads share
        # Found once: threadpoolctl's threadpool_limits looks the libraries up again at every call (~2 ms; the
        # models' own fits on side-by-side threads gain nothing on a few thousand rows, their Python holds the GIL).
        self.controller = ThreadpoolController()

    def _openmp(self, rows: int):
        """OpenMP's thread count for work on ``rows`` rows: its loops pay a start-up per tree node, which on
        fewer than ``OPENMP_ROWS`` costs more than they share (ten times the one-thread time on 2.4k rows of
        a loaded 2-core machine); the fit is the same."""
        return self.controller.limit(limits=self.threads if rows >= OPENMP_ROWS else 1, user_api='openmp')

    def _settings(self, action: int) -> dict:
        config = self.config
        return {'max_iter': config.boosting_rounds, 'learning_rate': config.learning_rate,
                'max_leaf_nodes': config.leaves, 'early_stopping': False, 'random_state': config.seed + action}

    def fit(self, target: np.ndarray) -> BoostedQ:
        jobs = [(self._settings(a), *self.data.part(a, target)) for a in range(len(self.data.rows))]
        if self.threads > 1 and len(jobs) > 1 and self.fewest_rows < OPENMP_ROWS:
            # One OpenMP thread a model would leave the other cores idle: the actions' models on processes.
            models = fit_each(jobs, self.threads)
        else:
            with self._openmp(self.fewest_rows):
                models = [self.model_class(**kwargs).fit(inputs, y) for kwargs, inputs, y in jobs]

        def predict(observation: np.ndarray) -> np.ndarray:
            with self._openmp(len(observation)):
                return np.column_stack([model.predict(observation) for model in models])

        return BoostedQ(lambda: export_boosting(models), predict)


def export_forests(forests: list[list]) -> dict[str, np.ndarray]:
    """The nodes of every tree of every action's forest (its list of trees) in flat arrays, children as global
    indices."""
    parts: dict[str, list[np.ndarray]] = {'left': [], 'right': [], 'feature': [], 'threshold': [], 'leaf_value': []}
    roots = np.zeros((len(forests), len(forests[0])), dtype=np.int64)
    offset = 0
    for a, forest in enumerate(forests):
        for t, estimator in enumerate(forest):
            tree = estimator.tree_
            roots[a, t] = offset
            leaf = tree.children_left < 0
            parts['left'].append(np.where(leaf, -1, tree.children_left + offset))
            parts['right'].append(np.where(leaf, -1, tree.children_right + offset))
            parts['feature'].append(np.where(leaf, 0, tree.feature))
            parts['threshold'].append(tree.threshold)
            parts['leaf_value'].append(tree.value[:, 0, 0])
            offset += tree.node_count
    arrays = {name: np.concatenate(values) for name, values in parts.items()}
    arrays['left'], arrays['right'] = arrays['left'].astype(np.int64), arrays['right'].astype(np.int64)
    arrays['feature'] = arrays['feature'].astype(np.int64)
    arrays['roots'] = roots
    return arrays


def export_boosting(models: list) -> dict[str, np.ndarray]:
    """Every boosted tree of every action's model in ``export_forests``' flat arrays, and each model's baseline.

    Reads scikit-learn's fitted predictors (``_predictors``, ``_baseline_prediction``: private, so the
    pinned version is the one this is checked against, test_fitted_q).
    """
    parts: dict[str, list[np.ndarray]] = {'left': [], 'right': [], 'feature': [], 'threshold': [], 'leaf_value': []}
    roots = np.zeros((len(models), len(models[0]._predictors)), dtype=np.int64)
    offset = 0
    for a, model in enumerate(models):
        for t, (predictor,) in enumerate(model._predictors):
            nodes = predictor.nodes
            roots[a, t] = offset
            leaf = nodes['is_leaf'].astype(bool)
            parts['left'].append(np.where(leaf, -1, nodes['left'].astype(np.int64) + offset))
            parts['right'].append(np.where(leaf, -1, nodes['right'].astype(np.int64) + offset))
            parts['feature'].append(np.where(leaf, 0, nodes['feature_idx'].astype(np.int64)))
            parts['threshold'].append(nodes['num_threshold'].astype(np.float64))
            parts['leaf_value'].append(np.where(leaf, nodes['value'], 0.0))
            offset += len(nodes)
    arrays = {name: np.concatenate(values) for name, values in parts.items()}
    arrays['roots'] = roots
    arrays['baseline'] = np.array([float(np.ravel(model._baseline_prediction)[0]) for model in models])
    return arrays


class NeuralRegressor:
    """NFQ style: one MLP on (observation, one-hot action), warm-started every iteration."""

    def __init__(self, observation: np.ndarray, action: np.ndarray, num_actions: int, config: FittedQConfig):
        from sklearn.neural_network import MLPRegressor

        self.standardize = Standardizer.fit(observation)
        self.num_actions = num_actions
        self.inputs = network_inputs(self.standardize, observation, action, num_actions)
        self.model = MLPRegressor(hidden_layer_sizes=(config.hidden, config.hidden), max_iter=config.epochs,
                                  warm_start=True, random_state=config.seed, learning_rate_init=1e-3)

    def fit(self, target: np.ndarray) -> NetworkQ:
        from sklearn.exceptions import ConvergenceWarning

        self.model = copy.deepcopy(self.model)  # earlier iterations keep their own weights
        with warnings.catch_warnings():
            warnings.simplefilter('ignore', ConvergenceWarning)
            self.model.fit(self.inputs, target)
        weights = [w.copy() for w in self.model.coefs_]
        biases = [b.copy() for b in self.model.intercepts_]
        return NetworkQ(weights, biases, self.standardize, self.num_actions)

