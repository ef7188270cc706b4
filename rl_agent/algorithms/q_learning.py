"""Tabular Q-learning, batched over envs, with epsilon-greedy exploration.

The update is the course notes' one,
Q(s, a) += alpha * (r + gamma * max_a' Q(s', a') - Q(s, a)), where the
bootstrap term is dropped after ``terminated`` (the MDP ended) and kept after
``truncated`` (only the time limit ended the episode). A batch may hold the
same (s, a) several times: their TD errors are averaged, so a batch of N moves
is one step of size alpha towards their mean target, not N compounded steps.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from msg_bridge.config import generator, option, validate
from msg_bridge.transitions import Transitions

__all__ = ['EpsilonSchedule', 'QLearningConfig', 'QLearning', 'TabularExplorer', 'by_action_propensity',
           'epsilon_decay_option', 'epsilon_greedy', 'epsilon_greedy_propensity', 'linear_epsilon']


def epsilon_decay_option(default: int):
    """The decay length option, whose default each learner picks for the envs it is tried on."""
    return option(default, 'env steps of the linear decay from start to end', low=0)


@dataclass
class EpsilonSchedule:
    """The options of a linear epsilon decay, shared by every epsilon-greedy learner's config."""

    epsilon_start: float = option(1.0, 'exploration rate at the first step', low=0.0, high=1.0)
    epsilon_end: float = option(0.05, 'exploration rate after the decay', low=0.0, high=1.0)
    epsilon_decay_steps: int = epsilon_decay_option(20_000)


@dataclass
class QLearningConfig(EpsilonSchedule):
    alpha: float = option(0.1, 'learning rate of the TD update', low=0.0, high=1.0)
    gamma: float = option(0.99, 'discount factor', low=0.0, high=1.0)
    seed: int = option(0, 'seed of the exploration and tie-breaking generator', low=0)

    def __post_init__(self) -> None:
        validate(self)


def _epsilon_greedy(by_action: np.ndarray, epsilon: float, rng: np.random.Generator
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The actions of ``epsilon_greedy`` for (A, N) values (row a: action a's value in each of the N states), and
    the (A, N) mask of each state's best actions they were drawn among.

    Laid out by action, the reductions over the actions run along rows of N values: numpy's reduction over the
    short last axis of (N, A) (the max, the any, the count) cost 10 to 30 us each at 1,024 envs, these 1 or 2.
    """
    num_actions, count = by_action.shape
    highest = by_action.max(axis=0)
    best = by_action == highest
    no_maximum = np.isnan(highest)  # a column with a NaN: no value equals its max, so no best action
    if no_maximum.any():
        best[0, no_maximum] = True  # action 0 (the argmax of the -1 keys)
    # Random tie-breaking: the arg-max of random keys among the best actions (drawn (N, A), as always).
    keys = rng.random((count, num_actions))
    actions = np.where(best.T, keys, -1.0).argmax(axis=1)
    explore = rng.random(count) < epsilon
    actions[explore] = rng.integers(num_actions, size=int(np.count_nonzero(explore)))
    return actions, best


def _by_action(q_values: np.ndarray) -> np.ndarray:
    """(N, A) values as ``_epsilon_greedy`` takes them, (A, N) and contiguous (a copy: a transposed view's
    reductions are as slow as the ones avoided)."""
    return np.ascontiguousarray(q_values.T)


def epsilon_greedy(q_values: np.ndarray, epsilon: float, rng: np.random.Generator) -> np.ndarray:
    """Greedy actions with random tie-breaking; a uniform action with probability epsilon.

    :param q_values: (N, A) action values of the N current states.
    """
    return _epsilon_greedy(_by_action(q_values), epsilon, rng)[0]


def epsilon_greedy_propensity(q_values: np.ndarray, epsilon: float, rng: np.random.Generator
                              ) -> tuple[np.ndarray, np.ndarray]:
    """``epsilon_greedy``'s actions (the same draws) and the probability each had.

    With B the row's best actions (ties broken uniformly, as drawn): epsilon / A + (1 - epsilon) / |B| for an
    action of B, epsilon / A for any other; epsilon 0 is the greedy policy, 1 / |B| (1 without a tie).
    """
    return by_action_propensity(_by_action(q_values), epsilon, rng)


def by_action_propensity(by_action: np.ndarray, epsilon: float, rng: np.random.Generator
                         ) -> tuple[np.ndarray, np.ndarray]:
    """``epsilon_greedy_propensity`` of (A, N) contiguous values (a table's rows gathered as
    ``table.T.take(states, axis=1)``, no transposed copy)."""
    if by_action.shape[1] == 1:
        return _one_state_propensity(by_action[:, 0].tolist(), epsilon, rng)
    return _rows_propensity(by_action, epsilon, rng)


def _one_state_propensity(values: list[float], epsilon: float, rng: np.random.Generator
                          ) -> tuple[np.ndarray, np.ndarray]:
    """``_rows_propensity`` of one state (one env), in Python floats: the same draws in the same order and the
    same IEEE arithmetic, without eighteen numpy calls on arrays of one column (13 -> 5 us)."""
    num_actions = len(values)
    if any(value != value for value in values):  # a NaN: no maximum, so action 0 alone is best
        best = [action == 0 for action in range(num_actions)]
    else:
        highest = max(values)
        best = [value == highest for value in values]
    keys = rng.random((1, num_actions))[0].tolist()
    chosen = max(range(num_actions), key=lambda action: keys[action] if best[action] else -1.0)  # the first
    if rng.random(1)[0] < epsilon:
        chosen = int(rng.integers(num_actions, size=1)[0])  # (size 0 draws nothing: no call when not exploring)
    share = (1.0 - epsilon) / max(sum(best), 1) if best[chosen] else 0.0
    return np.array([chosen], dtype=np.int64), np.array([epsilon / num_actions + share])


def _rows_propensity(by_action: np.ndarray, epsilon: float, rng: np.random.Generator
                     ) -> tuple[np.ndarray, np.ndarray]:
    actions, best = _epsilon_greedy(by_action, epsilon, rng)
    num_actions, count = by_action.shape
    chosen_best = best[actions, np.arange(count)]
    greedy_share = (1.0 - epsilon) / np.maximum(best.sum(axis=0), 1)
    return actions, epsilon / num_actions + np.where(chosen_best, greedy_share, 0.0)


def linear_epsilon(config: EpsilonSchedule, steps: int) -> float:
    """The exploration rate after ``steps`` env steps of a linear decay.

    ``config`` has ``epsilon_start``, ``epsilon_end`` and ``epsilon_decay_steps``
    (0: ``epsilon_end`` from the start), as every epsilon-greedy learner's does.
    """
    if config.epsilon_decay_steps == 0:
        return config.epsilon_end
    fraction = min(1.0, steps / config.epsilon_decay_steps)
    return config.epsilon_start + fraction * (config.epsilon_end - config.epsilon_start)


class TabularExplorer:
    """What the tabular epsilon-greedy learners share: a state index per observation row, and
    the exploration rate after the env steps they have counted in ``steps``."""

    config: EpsilonSchedule
    steps: int

    @property
    def epsilon(self) -> float:
        return linear_epsilon(self.config, self.steps)

    @staticmethod
    def states(observation: np.ndarray) -> np.ndarray:
        return observation[:, 0].astype(np.int64)


class QLearning(TabularExplorer):
    """Q-table learner over a discrete state index (observation column 0)."""

    per_env_arrays: tuple[str, ...] = ()

    def __init__(self, num_states: int, num_actions: int, config: QLearningConfig) -> None:
        self.config = config
        self.q_values = np.zeros((num_states, num_actions))
        self.rng = generator(config.seed, 'q_learning')
        self.steps = 0

    def act(self, observation: np.ndarray, explore: bool = True, env_index: np.ndarray | None = None) -> np.ndarray:
        return self.act_with_propensity(observation, explore, env_index)[0]

    def act_with_propensity(self, observation: np.ndarray, explore: bool = True,
                            env_index: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Epsilon-greedy actions and their probabilities (``epsilon_greedy_propensity``)."""
        by_action = self.q_values.T.take(self.states(observation), axis=1)  # (A, N), contiguous
        return by_action_propensity(by_action, self.epsilon if explore else 0.0, self.rng)

    def update(self, batch: Transitions) -> dict[str, float]:
        """Learn from new env moves: ``steps`` (which drives epsilon) counts them, then one TD update."""
        self.steps += len(batch)
        return self.gradient_step(batch)

    def gradient_step(self, batch: Transitions) -> dict[str, float]:
        """One batched TD update, counting no env step: how replayed mini-batches are learned."""
        if not len(batch):
            return {}
        loss = self._one_move(batch) if len(batch) == 1 else self._rows_update(batch)
        return {'losses/td_loss': loss, 'charts/epsilon': self.epsilon}

    def _rows_update(self, batch: Transitions) -> float:
        """The batched update; returns the mean squared TD error."""
        states = self.states(batch.observation)
        actions = batch.action[:, 0].astype(np.int64)
        # gathered by action, (A, N): the max over the actions runs along rows (``_epsilon_greedy`` says why)
        next_values = self.q_values.T.take(self.states(batch.next_observation), axis=1).max(axis=0)
        target = batch.reward + self.config.gamma * np.where(batch.terminated, 0.0, next_values)
        cell, shape = states * self.q_values.shape[1] + actions, self.q_values.shape
        td_error = target - self.q_values.reshape(-1).take(cell)
        # the TD errors summed per (state, action) in row order, as np.add.at sums them, with their counts
        total = np.bincount(cell, weights=td_error, minlength=self.q_values.size).reshape(shape)
        count = np.bincount(cell, minlength=self.q_values.size).reshape(shape)
        visited = count > 0
        self.q_values[visited] += self.config.alpha * total[visited] / count[visited]
        return float((td_error**2).sum() / len(td_error))

    def _one_move(self, batch: Transitions) -> float:
        """``_rows_update`` of one move (one env), in Python floats: the same IEEE arithmetic (a cell's sum of
        one TD error is 0.0 + it, its count 1), 9 -> 4 us."""
        q_values = self.q_values
        state, action = int(batch.observation[0, 0]), int(batch.action[0, 0])
        following = q_values[int(batch.next_observation[0, 0])].tolist()
        next_value = math.nan if any(value != value for value in following) else max(following)  # numpy's max
        target = float(batch.reward[0]) + self.config.gamma * (0.0 if batch.terminated[0] else next_value)
        td_error = target - float(q_values[state, action])
        q_values[state, action] += self.config.alpha * (0.0 + td_error)
        return td_error * td_error

    def state(self) -> dict[str, np.ndarray]:
        return {'q_values': self.q_values}

    def load_state(self, arrays: dict[str, np.ndarray]) -> None:
        self.q_values = arrays['q_values'].astype(np.float64)

    def metadata(self) -> dict:
        return {'steps': self.steps, 'config': dataclasses.asdict(self.config)}
