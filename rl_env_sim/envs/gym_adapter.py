"""Any Gymnasium env with a discrete or a box (continuous) action space, as a BatchEnv.

Toy-text envs that publish their model (``unwrapped.P`` and the start
distribution: FrozenLake, CliffWalking, Taxi) become a ``TabularEnv``: all N
copies step at once in numpy and the true model is there for exact
evaluation. Other envs (CartPole, MountainCar, ...) run as N Gymnasium
instances stepped in a loop, which is what Gymnasium itself offers.
"""

from __future__ import annotations

import difflib

import gymnasium as gym
import numpy as np

from msg_bridge.errors import ConfigError
from rl_env_sim.envs.base import BatchEnv, StepResult
from rl_env_sim.envs.tabular import TabularEnv, TabularModel

__all__ = ['make_gym_env', 'gym_model', 'GymLoopEnv', 'GYM_BOXES']

GYM_BOXES: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    # Position and angle at their failure limits; velocities where episodes of a
    # reasonable policy stay (the observation space leaves them unbounded).
    'CartPole-v1': ((-2.4, -3.0, -0.21, -3.5), (2.4, 3.0, 0.21, 3.5)),
    'MountainCar-v0': ((-1.2, -0.07), (0.6, 0.07)),
}
"""Observation boxes (low, high) of Gymnasium envs whose observation space is not a useful box."""


def _make(env_id: str, options: dict) -> gym.Env:
    """Build a registered Gymnasium env.

    Only ids in Gymnasium's registry are made: ``gym.make('module:Env-v0')``
    would import any module an env name gives. An env's constructor may raise
    anything on options it does not take (FrozenLake: KeyError for an unknown
    ``map_name``), so every error it raises becomes the one-line ConfigError.

    :raises ConfigError: for an unregistered id or options the env refuses.
    """
    if env_id not in gym.registry:
        close = difflib.get_close_matches(env_id, list(gym.registry), n=3)
        hint = f'; did you mean {", ".join(close)}?' if close else ''
        raise ConfigError(f'env {env_id[:200]!r}: unknown, use hallway, gridworld, a bandit or a registered '
                          f'Gymnasium id such as FrozenLake-v1{hint}')
    try:
        return gym.make(env_id, **options)
    except Exception as error:  # a third-party constructor's refusal, translated once here
        detail = str(error).splitlines()[0][:200] if str(error) else ''
        raise ConfigError(f'env {env_id!r}: options {options!r:.200} refused ({type(error).__name__}: '
                          f'{detail})') from None


def gym_model(env: gym.Env) -> TabularModel | None:
    """The true model of a toy-text env, or None when it has none."""
    unwrapped = env.unwrapped
    outcomes = getattr(unwrapped, 'P', None)
    initial = getattr(unwrapped, 'initial_state_distrib', None)
    if outcomes is None or initial is None:
        return None
    num_states, num_actions = env.observation_space.n, env.action_space.n
    table = [[list(outcomes[s][a]) for a in range(num_actions)] for s in range(num_states)]
    return TabularModel.from_outcomes(table, initial)


class GymLoopEnv(BatchEnv):
    """N Gymnasium instances for envs without a tabular model.

    A restart draws a seed from ``np_random`` and reseeds the instance with it; a step draws from nothing
    (CartPole's dynamics are deterministic; any randomness of an env's step is its instance's own), and an
    ended instance is not stepped: restarts may come early (``restarts_apart``).
    """

    restarts_apart = True

    def __init__(self, env_id: str, num_envs: int, max_episode_steps: int | None, options: dict) -> None:
        self.envs = [_make(env_id, options).unwrapped for _ in range(num_envs)]
        first = self.envs[0]
        self.action_space = first.action_space
        space = first.observation_space
        if isinstance(space, gym.spaces.Discrete):
            size = 1
            self.num_states = int(space.n)
        else:
            size = int(np.prod(space.shape))
        super().__init__(num_envs=num_envs, observation_size=size, max_episode_steps=max_episode_steps,
                         name=env_id, **_action_shape(env_id, self.action_space))
        if isinstance(self.action_space, gym.spaces.Box):
            self.action_low = self.action_space.low.astype(np.float64).reshape(-1)
            self.action_high = self.action_space.high.astype(np.float64).reshape(-1)
        self._observation = np.zeros((num_envs, size))

    def _reset_rows(self, rows: np.ndarray) -> None:
        seeds = self.np_random.integers(2**31, size=len(rows))
        for row, seed in zip(rows, seeds):
            observation, _ = self.envs[row].reset(seed=int(seed))
            self._observation[row] = np.asarray(observation, dtype=np.float64).reshape(-1)

    def _observe(self) -> np.ndarray:
        return self._observation.copy()

    def _transition(self, actions: np.ndarray, active: np.ndarray) -> StepResult:
        # One conversion of all actions and one copy of all observations per batch step; the loop itself
        # only calls each env's step, as Gymnasium's SyncVectorEnv does.
        rows = np.flatnonzero(active)  # an index array: numpy assigns through one faster than through a list
        taken, envs = self._actions(actions.reshape(self.num_envs, -1)), self.envs
        outcomes = [envs[row].step(taken[row]) for row in rows.tolist()]
        reward = np.zeros(self.num_envs)
        terminated = np.zeros(self.num_envs, dtype=bool)
        truncated = np.zeros(self.num_envs, dtype=bool)
        if outcomes:
            observations, rewards, terminations, truncations, _ = zip(*outcomes)
            self._observation[rows] = np.asarray(observations, dtype=np.float64).reshape(len(rows), -1)
            reward[rows], terminated[rows], truncated[rows] = rewards, terminations, truncations
        return StepResult(self._observe(), reward, terminated, truncated)

    def _actions(self, rows: np.ndarray) -> list:
        """Each env's action in the form its space takes: an int64 scalar, or an array of the box's shape and dtype.

        An int64 scalar rather than a Python int: Gymnasium's ``Discrete.contains``, which envs such as
        CartPole assert on every step, checks a Python int against ``np.iinfo`` first, a sixth of the step.
        """
        space = self.action_space
        if isinstance(space, gym.spaces.Discrete):
            return list(rows[:, 0].astype(np.int64))
        return list(rows.astype(space.dtype).reshape(len(rows), *space.shape))


def _action_shape(env_id: str, space: gym.Space) -> dict:
    """``num_actions`` and ``action_size`` of a Discrete or a finite Box action space."""
    if isinstance(space, gym.spaces.Discrete) and int(space.start) == 0:
        return {'num_actions': int(space.n), 'action_size': 1}
    if isinstance(space, gym.spaces.Box) and np.isfinite(space.low).all() and np.isfinite(space.high).all():
        return {'num_actions': None, 'action_size': int(np.prod(space.shape))}
    raise ConfigError(f'env {env_id!r}: action space {space} is neither Discrete from 0 nor a bounded Box')


def make_gym_env(env_id: str, num_envs: int, max_episode_steps: int | None, options: dict) -> BatchEnv:
    probe = _make(env_id, options)
    limit = max_episode_steps or (probe.spec.max_episode_steps if probe.spec else None)
    model = gym_model(probe)
    if model is None:
        return GymLoopEnv(env_id, num_envs, limit, options)
    return TabularEnv(model, num_envs, limit, env_id)
