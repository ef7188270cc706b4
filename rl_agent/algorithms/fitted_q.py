"""Fitted Q iteration on a logged transitions data set, with held-out validation.

Offline RL as the course notes state it: each iteration regresses, on the
whole data set at once, Q_k(s, a) <- r + gamma * max_a' Q_{k-1}(s', a'), with
no bootstrap after ``terminated`` (the MDP ended) and a bootstrap after
``truncated`` (only the time limit ended the episode). The regressor is
pluggable: an exact table (fitted Q is then value iteration on the empirical
model), a linear model on polynomial features, scikit-learn's extra-trees
(the choice of Ernst et al., 2005) and a small neural network (NFQ style,
scikit-learn's MLPRegressor, warm-started from the previous iteration).

The data are split by episode, never inside one, so the held-out part shows
how well Q generalizes to moves the fit did not see: its Bellman error is
reported every iteration and drives early stopping, and fitted-Q evaluation
(FQE) of the final greedy policy on it gives an off-policy value estimate.

Every fitted Q function is plain arrays (``state()``) that ``q_function``
rebuilds and evaluates in numpy, so a policy is saved with
``rl_agent.policy_file`` (no pickle) and served by the learner node without
scikit-learn. Trees are exported node by node rather than through skops: the
arrays are all a forest is, and the numpy traversal reproduces scikit-learn's
predictions (it compares float32 inputs, as scikit-learn's trees do).
No ROS import here.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
import time
import warnings
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from msg_bridge.config import option, validate
from msg_bridge.errors import BagError, ConfigError, PolicyFileError
from msg_bridge.transitions import Transitions
from rl_agent.algorithms.fitted_q_checks import check_q_arrays
from rl_agent.algorithms.planning import greedy
from rl_agent.algorithms.q_learning import epsilon_greedy

__all__ = [
    'REGRESSORS', 'FittedQConfig', 'QFunction', 'Regressor', 'IterationRecord', 'FitResult',
    'check_transitions', 'merge_datasets', 'split_by_episode', 'episode_starts', 'episode_returns',
    'make_regressor', 'q_function', 'fitted_q_iteration', 'fitted_q_evaluation', 'collect_rows',
    'monte_carlo_returns', 'FittedQAgent',
]

REGRESSORS = ('tabular', 'linear', 'extra_trees', 'neural')
SMALL_BATCH = 256
UNTRIED_MARGIN = 1e-9


@dataclass
class FittedQConfig:
    regressor: str = option('tabular', 'regressor of Q(s, a)', choices=REGRESSORS)
    gamma: float = option(0.99, 'discount factor', low=0.0, high=1.0)
    iterations: int = option(100, 'most fitted-Q iterations', low=1, high=1_000_000)
    tolerance: float = option(1e-6, 'stop once no fitted Q(s, a) moves by more than this', low=0.0)
    patience: int = option(0, 'stop once the held-out loss relative to the held-out targets\' variance '
                              'has not improved for this many iterations (0: never); the best is kept', low=0)
    holdout: float = option(0.2, 'fraction of the episodes held out for validation', low=0.0, high=0.9)
    seed: int = option(0, 'seed of the episode split and of the regressors', low=0)
    trees: int = option(50, 'extra_trees: trees per action', low=1, high=10_000)
    min_samples_leaf: int = option(2, 'extra_trees: fewest samples in a leaf', low=1)
    degree: int = option(2, 'linear: degree of the polynomial features', low=1, high=6)
    ridge: float = option(1e-6, 'linear: ridge penalty (relative to the sample count)', low=0.0)
    hidden: int = option(32, 'neural: units in each of the two hidden layers', low=1, high=4096)
    epochs: int = option(100, 'neural: training epochs per iteration (warm-started)', low=1)
    epsilon: float = option(0.1, 'online: exploration rate of the epsilon-greedy behaviour policy',
                            low=0.0, high=1.0)
    refit_every: int = option(1000, 'online (learner train mode): refit on all data gathered so far every '
                                    'this many env steps', low=1)

    def __post_init__(self) -> None:
        validate(self)


class QFunction(Protocol):
    """A fitted Q: action values for every action of each observation row."""

    kind: str

    def values(self, observation: np.ndarray) -> np.ndarray:
        """(N, A) action values of (N, D) observations."""
        ...

    def state(self) -> dict[str, np.ndarray]:
        """The arrays ``q_function`` rebuilds it from."""
        ...


class Regressor(Protocol):
    """Fits Q on fixed (observation, action) inputs to a new target vector each iteration."""

    def fit(self, target: np.ndarray) -> QFunction: ...


# Q functions (numpy only, rebuilt from their arrays)


class TableQ:
    """Q[s, a] over the state index in observation column 0."""

    kind = 'tabular'

    def __init__(self, q_values: np.ndarray) -> None:
        self.q_values = q_values

    def values(self, observation: np.ndarray) -> np.ndarray:
        states = observation[:, 0].astype(np.int64)
        return self.q_values[np.clip(states, 0, len(self.q_values) - 1, out=states)]

    def state(self) -> dict[str, np.ndarray]:
        return {'q_values': self.q_values}


class Standardizer:
    """Centre and scale observation columns (constant columns keep scale 1)."""

    def __init__(self, mean: np.ndarray, scale: np.ndarray) -> None:
        self.mean, self.scale = mean, scale

    @classmethod
    def fit(cls, observation: np.ndarray) -> Standardizer:
        scale = observation.std(axis=0)
        return cls(observation.mean(axis=0), np.where(scale > 1e-12, scale, 1.0))

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        return (observation - self.mean) / self.scale


def polynomial_powers(size: int, degree: int) -> np.ndarray:
    """Exponents (F, D) of every monomial up to ``degree``, the constant first."""
    from sklearn.preprocessing import PolynomialFeatures

    return PolynomialFeatures(degree).fit(np.zeros((1, size))).powers_.astype(np.int64)


class LinearQ:
    """Q(s, .) = phi(s) @ W with polynomial features phi of the standardized observation."""

    kind = 'linear'

    def __init__(self, weights: np.ndarray, powers: np.ndarray, standardize: Standardizer) -> None:
        self.weights, self.powers, self.standardize = weights, powers, standardize

    def features(self, observation: np.ndarray) -> np.ndarray:
        scaled = self.standardize(observation)
        return np.prod(scaled[:, None, :] ** self.powers[None], axis=2)

    def values(self, observation: np.ndarray) -> np.ndarray:
        return self.features(observation) @ self.weights

    def state(self) -> dict[str, np.ndarray]:
        return {'weights': self.weights, 'powers': self.powers,
                'mean': self.standardize.mean, 'scale': self.standardize.scale}


class ForestQ:
    """One forest of regression trees per action, its nodes in flat arrays.

    ``roots[a, t]`` is the root node of tree t of action a; a node is a leaf
    when ``left`` is -1. Inputs are compared as float32, as scikit-learn does.
    """

    kind = 'extra_trees'

    def __init__(self, arrays: dict[str, np.ndarray], predict: Callable | None = None) -> None:
        self.arrays = arrays
        self._predict = predict  # scikit-learn's own, faster, while training

    def values(self, observation: np.ndarray) -> np.ndarray:
        # scikit-learn is faster on a data set, numpy on the few rows of one env step.
        if self._predict is not None and len(observation) > SMALL_BATCH:
            return self._predict(observation)
        return self.traverse(observation)

    def traverse(self, observation: np.ndarray) -> np.ndarray:
        arrays = self.arrays
        left, right, feature = arrays['left'], arrays['right'], arrays['feature']
        threshold, leaf_value, roots = arrays['threshold'], arrays['leaf_value'], arrays['roots']
        inputs = observation.astype(np.float32)
        rows = np.arange(len(observation))[:, None, None]
        node = np.broadcast_to(roots, (len(observation), *roots.shape)).copy()
        while True:
            inner = left[node] >= 0
            if not inner.any():
                break
            go_left = inputs[rows, feature[node]] <= threshold[node]
            node = np.where(inner, np.where(go_left, left[node], right[node]), node)
        return leaf_value[node].mean(axis=2)

    def state(self) -> dict[str, np.ndarray]:
        return self.arrays


class NetworkQ:
    """A multilayer perceptron (ReLU) from (standardized observation, one-hot action) to Q."""

    kind = 'neural'

    def __init__(self, weights: list[np.ndarray], biases: list[np.ndarray], standardize: Standardizer,
                 num_actions: int) -> None:
        self.weights, self.biases = weights, biases
        self.standardize, self.num_actions = standardize, num_actions

    def values(self, observation: np.ndarray) -> np.ndarray:
        return network_inputs_values(self, observation)

    def forward(self, inputs: np.ndarray) -> np.ndarray:
        hidden = inputs
        for weight, bias in zip(self.weights[:-1], self.biases[:-1]):
            hidden = np.maximum(hidden @ weight + bias, 0.0)
        return (hidden @ self.weights[-1] + self.biases[-1])[:, 0]

    def state(self) -> dict[str, np.ndarray]:
        arrays = {'mean': self.standardize.mean, 'scale': self.standardize.scale,
                  'num_actions': np.array(self.num_actions)}
        for layer, (weight, bias) in enumerate(zip(self.weights, self.biases)):
            arrays[f'weight_{layer}'], arrays[f'bias_{layer}'] = weight, bias
        return arrays


def network_inputs(standardize: Standardizer, observation: np.ndarray, action: np.ndarray,
                   num_actions: int) -> np.ndarray:
    return np.hstack([standardize(observation), np.eye(num_actions)[action]])


def network_inputs_values(network: NetworkQ, observation: np.ndarray) -> np.ndarray:
    """Q of every action: the network runs on N x A rows, one per (observation, action)."""
    count, actions = len(observation), network.num_actions
    repeated = np.repeat(observation, actions, axis=0)
    every = np.tile(np.arange(actions), count)
    inputs = network_inputs(network.standardize, repeated, every, actions)
    return network.forward(inputs).reshape(count, actions)


def q_function(kind: str, arrays: dict[str, np.ndarray]) -> QFunction:
    """Rebuild a saved Q function from its arrays.

    :raises PolicyFileError: for an unknown kind or missing arrays.
    """
    try:
        if kind == 'tabular':
            return TableQ(arrays['q_values'].astype(np.float64))
        if kind == 'linear':
            return LinearQ(arrays['weights'], arrays['powers'], Standardizer(arrays['mean'], arrays['scale']))
        if kind == 'extra_trees':
            names = ('left', 'right', 'feature', 'threshold', 'leaf_value', 'roots')
            return ForestQ({name: arrays[name] for name in names})
        if kind == 'neural':
            layers = sum(1 for name in arrays if name.startswith('weight_'))
            return NetworkQ([arrays[f'weight_{i}'] for i in range(layers)],
                            [arrays[f'bias_{i}'] for i in range(layers)],
                            Standardizer(arrays['mean'], arrays['scale']), int(arrays['num_actions']))
    except KeyError as error:
        raise PolicyFileError(f'{kind} Q function: array {error.args[0]!r} is missing') from None
    raise PolicyFileError(f'regressor {kind!r}: unknown, expected one of {", ".join(REGRESSORS)}')


# Regressors (fixed inputs, a new target each iteration)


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
        return LinearQ(weights, self.template.powers, self.template.standardize)


class ExtraTreesRegressor:
    """One scikit-learn extra-trees forest per action (Ernst et al.'s settings by default)."""

    def __init__(self, observation: np.ndarray, action: np.ndarray, num_actions: int, config: FittedQConfig):
        from sklearn.ensemble import ExtraTreesRegressor as Forest

        self.forest_class = Forest  # imported here, so no iteration's time counts the import
        self.observation, self.action, self.num_actions, self.config = observation, action, num_actions, config

    def fit(self, target: np.ndarray) -> ForestQ:
        forests = []
        for a in range(self.num_actions):
            chosen = self.action == a
            forest = self.forest_class(n_estimators=self.config.trees, min_samples_leaf=self.config.min_samples_leaf,
                            random_state=self.config.seed + a, n_jobs=1)
            forests.append(forest.fit(self.observation[chosen], target[chosen]))

        def predict(observation: np.ndarray) -> np.ndarray:
            return np.column_stack([forest.predict(observation) for forest in forests])

        return ForestQ(export_forests(forests), predict)


def export_forests(forests: list) -> dict[str, np.ndarray]:
    """The nodes of every tree of every forest in flat arrays, children as global indices."""
    parts: dict[str, list[np.ndarray]] = {'left': [], 'right': [], 'feature': [], 'threshold': [], 'leaf_value': []}
    roots = np.zeros((len(forests), len(forests[0].estimators_)), dtype=np.int64)
    offset = 0
    for a, forest in enumerate(forests):
        for t, estimator in enumerate(forest.estimators_):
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


def make_regressor(config: FittedQConfig, observation: np.ndarray, action: np.ndarray, num_actions: int,
                   num_states: int | None = None) -> Regressor:
    """The regressor ``config.regressor`` names, prepared on the fixed inputs.

    :raises ConfigError: for an unknown regressor, or tabular without a state count.
    """
    kind = config.regressor
    if kind == 'tabular':
        if num_states is None:
            raise ConfigError('regressor tabular needs a discrete state index (num_states), the data have none')
        return TabularRegressor(observation, action, num_states, num_actions)
    if kind == 'linear':
        return LinearRegressor(observation, action, num_actions, config)
    if kind == 'extra_trees':
        return ExtraTreesRegressor(observation, action, num_actions, config)
    if kind == 'neural':
        return NeuralRegressor(observation, action, num_actions, config)
    raise ConfigError(f'regressor {kind!r}: unknown, expected one of {", ".join(REGRESSORS)}')


# Data sets


def check_transitions(data: Transitions, source: str, num_actions: int | None = None) -> None:
    """Refuse a data set fitted Q cannot use, naming ``source`` and what is wrong.

    :raises BagError: no transitions, non-finite rewards or observations, or
        actions that are not indices below ``num_actions``.
    """
    if not len(data):
        raise BagError(f'{source}: no transitions (an empty bag, or no step topic with two consecutive steps)')
    for name in ('reward', 'observation', 'next_observation', 'action'):
        values = getattr(data, name)
        bad = ~np.isfinite(values.reshape(len(data), -1)).all(axis=1)
        if bad.any():
            row = int(np.argmax(bad))
            raise BagError(f'{source}: {name} in transition {row} is not finite: {np.asarray(values[row]).tolist()!r}')
    action = data.action[:, 0]
    bad = (action < 0) | (action != np.floor(action))
    if num_actions is not None:
        bad |= action >= num_actions
    if bad.any():
        row = int(np.argmax(bad))
        allowed = f'[0, {num_actions})' if num_actions is not None else '[0, inf)'
        raise BagError(
            f'{source}: action {float(action[row])!r} in transition {row} is not a discrete action in {allowed}'
        )


def merge_datasets(parts: Iterable[tuple[str, Transitions]]) -> Transitions:
    """One data set from several (source, transitions); episode ids are renumbered per source.

    Two bags may both hold episode 0 of env 0: renumbering keeps them apart,
    so the split by episode never mixes moves of different recordings.

    :raises BagError: when the sources have different observation sizes.
    """
    merged, offset, sizes = [], 0, {}
    for source, data in parts:
        sizes[source] = data.observation.shape[1]
        if len(set(sizes.values())) > 1:
            listing = ', '.join(f'{name}: {size}' for name, size in sizes.items())
            raise BagError(f'observation sizes differ between data sets ({listing}): one env per training run')
        merged.append(dataclasses.replace(data, episode=data.episode + offset))
        offset += int(data.episode.max()) + 1 if len(data) else 0
    return Transitions.concatenate(merged)


def _episode_keys(data: Transitions) -> tuple[np.ndarray, np.ndarray]:
    """Unique (env_index, episode) pairs and the pair index of every transition."""
    keys = np.column_stack([data.env_index, data.episode])
    unique, inverse = np.unique(keys, axis=0, return_inverse=True)
    return unique, inverse.reshape(-1)


def split_by_episode(data: Transitions, fraction: float, seed: int) -> np.ndarray:
    """Mask of the held-out transitions: whole episodes, about ``fraction`` of them."""
    unique, inverse = _episode_keys(data)
    count = len(unique)
    held = int(round(fraction * count))
    if fraction > 0 and count > 1:
        held = min(max(held, 1), count - 1)
    else:
        held = 0
    chosen = np.zeros(count, dtype=bool)
    chosen[np.random.default_rng(seed).permutation(count)[:held]] = True
    return chosen[inverse]


def episode_starts(data: Transitions) -> np.ndarray:
    """Observations at the first recorded move of each episode (the start states, for a whole recording)."""
    _, first = np.unique(np.column_stack([data.env_index, data.episode]), axis=0, return_index=True)
    return data.observation[np.sort(first)]


def episode_returns(data: Transitions, only_ended: bool = True) -> np.ndarray:
    """Undiscounted return of each recorded episode (those that ended in the data, by default)."""
    unique, inverse = _episode_keys(data)
    returns = np.bincount(inverse, weights=data.reward, minlength=len(unique))
    if not only_ended:
        return returns
    ended = np.bincount(inverse, weights=(data.terminated | data.truncated).astype(float), minlength=len(unique))
    return returns[ended > 0]


# Fitted Q iteration and fitted Q evaluation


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


def _actions(data: Transitions) -> np.ndarray:
    return data.action[:, 0].astype(np.int64)


@dataclass(frozen=True)
class _Inputs:
    """The observations and next observations of a data set as indices into their distinct rows.

    The next observation of one move is the observation of the next, so a
    data set holds about half as many distinct states as it has rows (and a
    tabular one only its state count): every iteration evaluates Q once, on
    the distinct rows, and indexes.
    """

    unique: np.ndarray
    here: np.ndarray
    there: np.ndarray

    @classmethod
    def of(cls, data: Transitions) -> _Inputs:
        unique, inverse = np.unique(np.vstack([data.observation, data.next_observation]), axis=0,
                                    return_inverse=True)
        inverse = inverse.reshape(-1)
        return cls(unique, inverse[: len(data)], inverse[len(data):])


def fitted_q_iteration(data: Transitions, config: FittedQConfig, num_actions: int, num_states: int | None = None,
                       progress: Callable[[IterationRecord], None] | None = None) -> FitResult:
    """Fit Q on the training episodes, validating on the held-out ones every iteration.

    ``train_loss`` and ``holdout_loss`` are the mean squared Bellman error of
    Q_k against the backup of Q_{k-1}, on each part. Stops after
    ``iterations``, when Q moves by less than ``tolerance``, or when the
    relative held-out loss stalls for ``patience`` iterations (then the best
    is kept).

    :param progress: called with each iteration's record (a progress bar).
    """
    holdout = split_by_episode(data, config.holdout, config.seed)
    ordered = Transitions.concatenate([data.select(~holdout), data.select(holdout)])  # training rows first
    split = int(np.count_nonzero(~holdout))
    inputs, actions = _Inputs.of(ordered), _actions(ordered)
    regressor = make_regressor(config, ordered.observation[:split], actions[:split], num_actions, num_states)
    continuing = ~ordered.terminated
    values = np.zeros((len(inputs.unique), num_actions))  # Q_0 = 0 at every distinct state
    q, previous = None, np.zeros(split)
    history: list[IterationRecord] = []
    best, best_loss, stopped = None, math.inf, 'iterations'
    for iteration in range(1, config.iterations + 1):
        started = time.perf_counter()
        target = ordered.reward + config.gamma * np.where(continuing, row_max(values)[inputs.there], 0.0)
        q = regressor.fit(target[:split])
        values = q.values(inputs.unique)
        fitted = values[inputs.here, actions]
        error = target - fitted
        change = float(np.max(np.abs(fitted[:split] - previous))) if split else 0.0
        previous = fitted[:split]
        record = IterationRecord(iteration, _mse(error[:split]), _mse(error[split:]),
                                 _relative(error[split:], target[split:]), change, time.perf_counter() - started)
        history.append(record)
        if progress is not None:
            progress(record)
        score = record.holdout_relative if split < len(ordered) else record.train_loss
        if score < best_loss:
            best, best_loss = (q, iteration), score
        if change < config.tolerance:
            stopped = 'tolerance'
            break
        if config.patience and best is not None and iteration - best[1] >= config.patience:
            q, stopped = best[0], 'patience'
            break
    best_iteration = best[1] if stopped == 'patience' else len(history)
    return FitResult(q, history, best_iteration, stopped, holdout, config, num_actions)


def fitted_q_evaluation(data: Transitions, policy: Callable[[np.ndarray], np.ndarray], config: FittedQConfig,
                        num_actions: int, num_states: int | None = None) -> dict[str, float]:
    """FQE: the value of ``policy`` estimated from ``data`` alone (off-policy).

    The same regression as fitted Q, with the max replaced by the policy's
    own action, Q_k(s, a) <- r + gamma * Q_{k-1}(s', pi(s')); the estimate is
    the mean of Q(s0, pi(s0)) over the episodes' first recorded states. With
    a state index, ``fqe/coverage`` is the fraction of moves whose next
    state's policy action the data also tried there: well below 1, the
    estimate extrapolates.
    """
    inputs, actions = _Inputs.of(data), _actions(data)
    regressor = make_regressor(config, data.observation, actions, num_actions, num_states)
    chosen = np.asarray(policy(inputs.unique), dtype=np.int64)[inputs.there]
    continuing = ~data.terminated
    values = np.zeros((len(inputs.unique), num_actions))
    q, previous, done, error = None, np.zeros(len(data)), 0, np.zeros(len(data))
    for iteration in range(1, config.iterations + 1):
        done = iteration
        target = data.reward + config.gamma * np.where(continuing, values[inputs.there, chosen], 0.0)
        q = regressor.fit(target)
        values = q.values(inputs.unique)
        fitted = values[inputs.here, actions]
        error = target - fitted
        change = float(np.max(np.abs(fitted - previous)))
        previous = fitted
        if change < config.tolerance:
            break
    starts = episode_starts(data)
    start_values = q.values(starts)[np.arange(len(starts)), policy(starts)]
    report = {'fqe/start_value': float(start_values.mean()), 'fqe/episodes': float(len(starts)),
              'fqe/iterations': float(done), 'fqe/bellman_loss': _mse(error)}
    if num_states is not None:
        # The estimate is only as good as the data's cover of the policy's own moves.
        tried = np.zeros((len(inputs.unique), num_actions), dtype=bool)
        tried[inputs.here, actions] = True
        report['fqe/coverage'] = float(np.mean(tried[inputs.there, chosen] | data.terminated))
    return report


# Gathering data and Monte-Carlo evaluation in-process (the sim env, no ROS)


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


# The learner's face: serve a saved fitted policy, or fit online


class FittedQAgent:
    """Fitted Q behind the ``Agent`` protocol of the learner node.

    In eval mode it serves a policy ``fitted_q train`` saved (``load_state``).
    In train mode it is the notes' online fitted Q: it acts epsilon-greedily
    with the current fit, keeps every transition, and every ``refit_every``
    env steps refits from scratch on all of them (with no fit yet it acts
    uniformly at random).
    """

    per_env_arrays: tuple[str, ...] = ()

    def __init__(self, num_actions: int, num_states: int | None, config: FittedQConfig,
                 observation_size: int | None = None) -> None:
        self.num_actions, self.num_states, self.config = num_actions, num_states, config
        self.observation_size = observation_size  # bounds a saved forest's split columns, when known
        self.q: QFunction | None = None
        self.rng = np.random.default_rng(config.seed)
        self.data: list[Transitions] = []
        self.steps = 0
        self.fitted_at = 0
        self.fits = 0

    @property
    def epsilon(self) -> float:
        return self.config.epsilon if self.q is not None else 1.0

    def act(self, observation: np.ndarray, explore: bool = True, env_index: np.ndarray | None = None) -> np.ndarray:
        values = np.zeros((len(observation), self.num_actions)) if self.q is None else self.q.values(observation)
        if not explore:
            return greedy(values)
        return epsilon_greedy(values, self.epsilon, self.rng)

    def update(self, batch: Transitions) -> dict[str, float]:
        self.steps += len(batch)
        if len(batch):
            self.data.append(batch)
        if self.steps - self.fitted_at < self.config.refit_every or not self.data:
            return {}
        everything = Transitions.concatenate(self.data)
        self.data = [everything]
        result = fitted_q_iteration(everything, self.config, self.num_actions, self.num_states)
        self.q, self.fitted_at = result.q, self.steps
        self.fits += 1
        last = result.history[-1]
        return {'losses/train_loss': last.train_loss, 'losses/holdout_loss': last.holdout_loss,
                'charts/fits': float(self.fits), 'charts/iterations': float(len(result.history))}

    def state(self) -> dict[str, np.ndarray]:
        if self.q is None:
            return {}
        return {**self.q.state(), 'regressor': np.array(self.q.kind)}

    def load_state(self, arrays: dict[str, np.ndarray]) -> None:
        """Serve a saved fit.

        :raises PolicyFileError: when it names no regressor, fits another env or is malformed.
        """
        check_q_arrays(arrays, self.num_actions, self.num_states, self.observation_size)
        self.q = q_function(str(arrays['regressor']), arrays)

    def metadata(self) -> dict:
        return {'algorithm': 'fitted_q', 'steps': self.steps, 'config': dataclasses.asdict(self.config),
                'regressor': self.q.kind if self.q is not None else self.config.regressor, 'fits': self.fits,
                'num_actions': self.num_actions, 'num_states': self.num_states}
