"""Pure numpy environments behind one batched interface (no ROS here).

``make_env(name, ...)`` is how nodes and tests build them: ``hallway``,
``gridworld`` (a named or given text map), the bandits ``gaussian_bandit``,
``bernoulli_bandit`` and ``contextual_bandit``, or any Gymnasium id.
"""

from __future__ import annotations

from msg_bridge.errors import ConfigError
from rl_env_sim.envs.bandits import BANDITS, make_bandit
from rl_env_sim.envs.base import BatchEnv, StepResult
from rl_env_sim.envs.gridworld import GRID_MAPS, gridworld_model
from rl_env_sim.envs.gym_adapter import gym_model, make_gym_env
from rl_env_sim.envs.hallway import hallway_model
from rl_env_sim.envs.tabular import TabularEnv, TabularModel

__all__ = [
    'BatchEnv', 'StepResult', 'TabularEnv', 'TabularModel', 'make_env',
    'hallway_model', 'gridworld_model', 'gym_model', 'GRID_MAPS',
]

HALLWAY_MAX_STEPS = 100
GRID_MAX_STEPS = 200


GRID_OPTIONS = ('map', 'slip', 'step_reward', 'goal_reward', 'pit_reward')
OWN_ENVS = ('hallway', 'gridworld') + BANDITS


def _gridworld(options: dict) -> TabularModel:
    unknown = sorted(set(options) - set(GRID_OPTIONS))
    if unknown:
        raise ConfigError(f'gridworld options {unknown}: unknown, allowed are {", ".join(GRID_OPTIONS)}')
    options = dict(options)
    rows = options.pop('map', 'rooms')
    if isinstance(rows, str):
        if rows not in GRID_MAPS:
            raise ConfigError(f'gridworld map {rows[:100]!r}: unknown, use one of {sorted(GRID_MAPS)} '
                              'or a list of rows')
        rows = GRID_MAPS[rows]
    return gridworld_model(rows, **options)


def make_env(name: str, num_envs: int = 1, max_episode_steps: int | None = None,
             options: dict | None = None) -> BatchEnv:
    """Build N copies of the named env.

    :param max_episode_steps: time limit (truncation); None takes the env's own.
    :raises ConfigError: for an unknown name or options the env does not take.
    """
    options = options or {}
    if not isinstance(name, str) or not name:
        raise ConfigError(f'env {name!r}: empty, use one of {", ".join(OWN_ENVS)} or a Gymnasium id '
                          'such as FrozenLake-v1')
    if not isinstance(options, dict):
        raise ConfigError(f'env {name!r} options {options!r:.200}: expected a mapping')
    if name == 'hallway':
        if options:
            raise ConfigError(f'hallway takes no options, got {options!r}')
        return TabularEnv(hallway_model(), num_envs, max_episode_steps or HALLWAY_MAX_STEPS, name)
    if name == 'gridworld':
        return TabularEnv(_gridworld(options), num_envs, max_episode_steps or GRID_MAX_STEPS, name)
    if name in BANDITS:
        return make_bandit(name, num_envs, max_episode_steps, options)
    return make_gym_env(name, num_envs, max_episode_steps, options)
