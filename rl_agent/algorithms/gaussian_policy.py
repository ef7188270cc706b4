"""Policy search for bounded continuous actions: a Gaussian policy whose mean is linear in features.

The notes' policy search (``policy_search``: softmax over features, for
discrete actions) carried over to a Box: the action, scaled so the box is
[-1, 1], is drawn from N(phi(s) . W, std^2) and clipped to the box, phi a
radial basis over the observation box (``gaussian.RadialBasis``) and std a
fixed standard deviation. ``estimator`` picks the gradient estimate:

- ``reinforce``: (1 / E) sum over E whole episodes of
  sum_t gamma^t (G_t - b(s_t)) grad log pi(a_t | s_t), with the
  log-likelihood of the clipped (censored) Gaussian, since the rows carry the
  clipped action. The baseline b is a state value, a ridge regression of the
  returns-to-go on the features refitted after each update; it also ends the
  returns of an episode cut by the time limit.
- ``finite_difference``: the envs run perturbed mean policies (no action
  noise) in antithetic pairs, env slot 2k at W + epsilon d_k and 2k + 1 at
  W - epsilon d_k with standard normal d_k, and
  (1 / K) sum_k (J+ - J-) / (2 epsilon) d_k estimates the gradient, as in
  augmented random search.

Either estimate is followed by an Adam step, whose size does not depend on
the units of the reward (a pendulum returns about -1200 per episode, a bandit
about 1): without it a step large enough to learn in a few dozen updates
drives some states' mean past a bound, where a clipped action's score
vanishes and learning stalls. Episodes are filed by env index and episode
id as the rows arrive (``EpisodeBook``); only episodes run wholly under the
current weights count.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from msg_bridge.config import option, validate
from msg_bridge.contract import EnvInfo
from msg_bridge.env_slots import EnvSlots, grow_rows
from msg_bridge.errors import ConfigError
from msg_bridge.transitions import Transitions
from rl_agent.algorithms.features import parse_bounds
from rl_agent.algorithms.gaussian import ActionScale, RadialBasis, censored_env_density, censored_score
from rl_agent.algorithms.policy_search import Episode

__all__ = ['GaussianPolicyConfig', 'GaussianPolicy', 'EpisodeBook', 'Adam', 'likelihood_ratio_gradient',
           'build_gaussian_policy', 'MAX_FEATURES']

MAX_FEATURES = 1 << 14
"""Most radial basis centres (``centres`` ** observation dimensions) the policy may have."""
RIDGE = 1e-3
"""Ridge penalty of the value baseline's regression, per unit of mean squared feature."""


@dataclass
class GaussianPolicyConfig:
    estimator: str = option('reinforce', 'gradient estimate: reinforce (likelihood ratio with a value baseline) '
                            'or finite_difference (antithetic perturbations of the mean, one per pair of envs)',
                            choices=('reinforce', 'finite_difference'))
    learning_rate: float = option(0.02, 'Adam step size on the mean weights (unit actions)', low=0.0, high=10.0)
    episodes_per_update: int = option(16, 'reinforce: finished episodes per update; finite_difference: '
                                      'episodes each env runs at its perturbation per update', low=1)
    gamma: float = option(0.99, 'discount factor of the returns', low=0.0, high=1.0)
    std: float = option(0.5, 'standard deviation of the actions (reinforce), in half-widths of the action box',
                        low=1e-3, high=10.0)
    perturbation: float = option(0.2, 'finite_difference: epsilon of W +/- epsilon d, d standard normal',
                                 low=1e-9, high=1e6)
    centres: int = option(5, 'radial basis centres per observation dimension (a grid over the box)',
                          low=2, high=64)
    observation_low: str = option('', 'low corner of the observation box the features cover; empty: the '
                                  "env's known box")
    observation_high: str = option('', "high corner of the observation box; empty: the env's known box")
    seed: int = option(0, 'seed of the action noise and the perturbations', low=0)

    def __post_init__(self) -> None:
        validate(self)


class EpisodeBook:
    """Whole episodes by env slot, counting only those begun since the last ``restart``."""

    def __init__(self) -> None:
        self.slots = EnvSlots()
        self.current: dict[int, Episode] = {}
        self.finished: list[tuple[int, Episode]] = []
        self.fresh_from = np.zeros(0, dtype=np.int64)  # by env slot: the first episode of these weights

    def lookup(self, env_index: np.ndarray | None, rows: int) -> np.ndarray:
        slots = self.slots.lookup(env_index, rows)
        self.fresh_from = grow_rows(self.fresh_from, len(self.slots))
        return slots

    def add(self, batch: Transitions, unit_actions: np.ndarray) -> None:
        slots = self.lookup(batch.env_index, len(batch))
        for row, slot in enumerate(slots.tolist()):
            episode = int(batch.episode[row])
            current = self.current.get(slot)
            if current is None or current.episode != episode:
                current = self.current[slot] = Episode(episode)
            current.observations.append(batch.observation[row])
            current.actions.append(unit_actions[row])
            current.rewards.append(float(batch.reward[row]))
            if batch.terminated[row] or batch.truncated[row]:
                current.bootstrap = None if batch.terminated[row] else batch.next_observation[row]
                if current.episode >= self.fresh_from[slot]:
                    self.finished.append((slot, current))
                del self.current[slot]

    def counts(self, slots: int) -> np.ndarray:
        return np.bincount([slot for slot, _ in self.finished], minlength=slots)[:slots]

    def restart(self) -> None:
        """New weights: forget the finished episodes; one in progress began under the old ones."""
        self.finished = []
        for slot, episode in self.current.items():
            self.fresh_from[slot] = episode.episode + 1


class Adam:
    """Adam ascent (Kingma and Ba), its moments kept as arrays so a policy file resumes it exactly."""

    BETAS = (0.9, 0.999)
    EPSILON = 1e-8

    def __init__(self, shape: tuple[int, ...], learning_rate: float) -> None:
        self.learning_rate = learning_rate
        self.first = np.zeros(shape)
        self.second = np.zeros(shape)
        self.count = 0

    def step(self, gradient: np.ndarray) -> np.ndarray:
        """The change of the parameters for one ascent step on ``gradient``."""
        beta1, beta2 = self.BETAS
        self.count += 1
        self.first = beta1 * self.first + (1.0 - beta1) * gradient
        self.second = beta2 * self.second + (1.0 - beta2) * gradient**2
        first = self.first / (1.0 - beta1**self.count)
        second = self.second / (1.0 - beta2**self.count)
        return self.learning_rate * first / (np.sqrt(second) + self.EPSILON)


def likelihood_ratio_gradient(features: np.ndarray, actions: np.ndarray, weights: np.ndarray, std: float,
                              weighted: np.ndarray, episodes: int) -> np.ndarray:
    """(1 / episodes) sum_t weighted_t grad_W log pi(a_t | s_t), of the shape of the mean weights (F, K).

    :param actions: unit actions (T, K), clipped to [-1, 1].
    :param weighted: gamma^t (G_t - b_t) per row.
    """
    return features.T @ (censored_score(actions, features @ weights, std) * weighted[:, None]) / episodes


def returns_to_go(rewards: list[float], gamma: float, following: float = 0.0) -> np.ndarray:
    returns = np.zeros(len(rewards))
    for step in reversed(range(len(rewards))):
        following = rewards[step] + gamma * following
        returns[step] = following
    return returns


class GaussianPolicy:
    """A clipped Gaussian policy over radial basis features, trained by REINFORCE or finite differences."""

    per_env_arrays: tuple[str, ...] = ()

    def __init__(self, features: RadialBasis, scale: ActionScale, num_envs: int,
                 config: GaussianPolicyConfig) -> None:
        self.config = config
        self.features = features
        self.scale = scale
        self.num_envs = num_envs
        self.weights = np.zeros((features.size, len(scale.half)))
        self.baseline = np.zeros(features.size)
        self.adam = Adam(self.weights.shape, config.learning_rate)
        self.rng = np.random.default_rng(config.seed)
        self.steps = 0
        self.updates = 0
        self.book = EpisodeBook()
        self.pairs = num_envs // 2
        self.directions = self._draw_directions()

    def _draw_directions(self) -> np.ndarray:
        """The Gaussian directions d_k the env pairs run at during this update, (K, F, actions)."""
        pairs = self.pairs if self.config.estimator == 'finite_difference' else 0
        return self.rng.normal(size=(pairs,) + self.weights.shape)

    def mean(self, observation: np.ndarray) -> np.ndarray:
        """The unit mean action of each row under the current weights."""
        return self.features(observation) @ self.weights

    def _perturbed_mean(self, observation: np.ndarray, env_index: np.ndarray | None) -> np.ndarray:
        """Each row's unit mean under its pair's weights: W + epsilon d_k for slot 2k, W - epsilon d_k for 2k + 1."""
        slots = self.book.lookup(env_index, len(observation))
        paired = slots < 2 * self.pairs
        sign = np.where(slots % 2 == 0, 1.0, -1.0)[paired]
        features = self.features(observation)
        mean = features @ self.weights
        shift = self.config.perturbation * sign[:, None, None] * self.directions[slots[paired] // 2]
        mean[paired] += np.einsum('nf,nfk->nk', features[paired], shift)
        return mean

    def act(self, observation: np.ndarray, explore: bool = True, env_index: np.ndarray | None = None) -> np.ndarray:
        """Env actions (N, K) in the box: sampled (perturbed, in finite differences), or the mean without exploring."""
        return self.act_with_propensity(observation, explore, env_index)[0]

    def act_with_propensity(self, observation: np.ndarray, explore: bool = True,
                            env_index: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The actions of ``act`` and their propensities: the clipped Gaussian's censored density of the action
        sent (``censored_env_density``, env units), 1 for the deterministic (perturbed) mean."""
        if not explore:
            return self.scale.to_env(self.mean(observation)), np.ones(len(observation))
        if self.config.estimator == 'finite_difference':
            return self.scale.to_env(self._perturbed_mean(observation, env_index)), np.ones(len(observation))
        noise = self.rng.normal(size=(len(observation), len(self.scale.half)))
        mean = self.mean(observation)
        actions = self.scale.to_env(mean + self.config.std * noise)
        return actions, censored_env_density(actions, mean, self.config.std, self.scale)

    def update(self, batch: Transitions) -> dict[str, float]:
        """File the moves into episodes; take a gradient step once enough whole episodes are in."""
        self.steps += len(batch)
        self.book.add(batch, self.scale.to_unit(batch.action))
        if not self._ready():
            return {}
        if self.config.estimator == 'reinforce':
            gradient, metrics = self.reinforce_gradient()
        else:
            gradient, metrics = self.finite_difference_gradient()
        self.weights = self.weights + self.adam.step(gradient)
        self.updates += 1
        self.book.restart()
        self.pairs = max(self.num_envs, len(self.book.slots)) // 2
        self.directions = self._draw_directions()
        return metrics

    def _ready(self) -> bool:
        needed = self.config.episodes_per_update
        if self.config.estimator == 'reinforce':
            return len(self.book.finished) >= needed
        return bool(self.pairs) and bool((self.book.counts(2 * self.pairs) >= needed).all())

    def _returns(self, episode: Episode) -> np.ndarray:
        """Returns-to-go, an episode cut by the time limit ending on the value baseline of where it stopped."""
        following = 0.0
        if episode.bootstrap is not None:
            following = float(self.features(episode.bootstrap[None])[0] @ self.baseline)
        return returns_to_go(episode.rewards, self.config.gamma, following)

    def reinforce_gradient(self) -> tuple[np.ndarray, dict[str, float]]:
        """The likelihood-ratio estimate from the finished episodes, then the baseline refitted to them."""
        episodes = [episode for _, episode in self.book.finished]
        returns = [self._returns(episode) for episode in episodes]
        features = self.features(np.vstack([np.vstack(episode.observations) for episode in episodes]))
        actions = np.vstack([np.vstack(episode.actions) for episode in episodes])
        discount = np.concatenate([self.config.gamma ** np.arange(len(values)) for values in returns])
        targets = np.concatenate(returns)
        advantage = targets - features @ self.baseline
        gradient = likelihood_ratio_gradient(features, actions, self.weights, self.config.std,
                                             discount * advantage, len(episodes))
        self._fit_baseline(features, targets)
        return gradient, {'charts/episodic_return': float(np.mean([np.sum(episode.rewards) for episode in episodes])),
                          'losses/baseline_loss': float(np.mean(advantage**2))}

    def _fit_baseline(self, features: np.ndarray, targets: np.ndarray) -> None:
        """Ridge regression of the returns-to-go on the features, from this batch's episodes."""
        gram = features.T @ features
        penalty = RIDGE * (np.trace(gram) / len(gram) + 1.0)
        self.baseline = np.linalg.solve(gram + penalty * np.eye(len(gram)), features.T @ targets)

    def finite_difference_gradient(self) -> tuple[np.ndarray, dict[str, float]]:
        """(1 / K) sum_k (J+ - J-) / (2 epsilon) d_k, J the mean discounted return of a slot's episodes."""
        paired = 2 * self.pairs
        totals, counts = np.zeros(paired), np.zeros(paired)
        for slot, episode in self.book.finished:
            if slot < paired:
                totals[slot] += returns_to_go(episode.rewards, self.config.gamma)[0]
                counts[slot] += 1
        mean = totals / counts
        slopes = (mean[0::2] - mean[1::2]) / (2.0 * self.config.perturbation)
        gradient = np.tensordot(slopes, self.directions, axes=1) / self.pairs
        undiscounted = [np.sum(episode.rewards) for slot, episode in self.book.finished if slot < paired]
        return gradient, {'charts/episodic_return': float(np.mean(undiscounted))}

    def state(self) -> dict[str, np.ndarray]:
        return {'weights': self.weights, 'baseline': self.baseline, 'adam_first': self.adam.first,
                'adam_second': self.adam.second, 'adam_count': np.array(self.adam.count, dtype=np.int64)}

    def load_state(self, arrays: dict[str, np.ndarray]) -> None:
        self.weights = arrays['weights'].astype(np.float64)
        self.baseline = arrays['baseline'].astype(np.float64)
        self.adam.first = arrays['adam_first'].astype(np.float64)
        self.adam.second = arrays['adam_second'].astype(np.float64)
        self.adam.count = int(arrays['adam_count'])

    def metadata(self) -> dict:
        return {'steps': self.steps, 'updates': self.updates, 'config': dataclasses.asdict(self.config)}


def build_gaussian_policy(info: EnvInfo, config: GaussianPolicyConfig) -> GaussianPolicy:
    """The Gaussian policy for a Box-action env.

    :raises ConfigError: discrete actions, finite differences on fewer than 2 envs, no observation box,
        or too many centres.
    """
    if info.action_low is None or info.action_high is None:
        raise ConfigError(f"algorithm 'gaussian_policy_search' needs continuous actions (a Box), env {info.env!r} "
                          f'has num_actions={info.num_actions}')
    if config.estimator == 'finite_difference' and info.num_envs < 2:
        raise ConfigError(f'parameter estimator = finite_difference runs perturbations in pairs of envs, '
                          f'env {info.env!r} has num_envs={info.num_envs}: use 2 or more')
    low, high = parse_bounds(config.observation_low, config.observation_high, info.env, info.observation_size)
    if config.centres ** info.observation_size > MAX_FEATURES:
        raise ConfigError(f'parameter centres = {config.centres}: {config.centres}^{info.observation_size} '
                          f'radial basis centres for env {info.env!r}, more than {MAX_FEATURES}')
    return GaussianPolicy(RadialBasis(low, high, config.centres), ActionScale(info.action_low, info.action_high),
                          info.num_envs, config)
