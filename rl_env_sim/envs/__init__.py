"""Pure numpy environments behind one batched interface (no ROS here), and the registry nodes and tests pick from.

``make_env(name, ...)`` is how nodes and tests build them. ``ENVS`` maps a
name to its ``EnvEntry``: ``hallway``, ``gridworld`` (a named or given text
map) and the bandits ``gaussian_bandit``, ``bernoulli_bandit`` and
``contextual_bandit``; any other name is a Gymnasium id (``GYMNASIUM``). An
entry also carries what the env knows that its observation space does not
say, such as the box of a classic-control env's unbounded velocities
(``observation_box``), so that knowledge lives with the envs, not the agents.
A new kind of env is one module and one entry.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from msg_bridge.errors import ConfigError
from rl_env_sim.envs.bandits import BANDITS, make_bandit
from rl_env_sim.envs.base import BatchEnv, StepResult
from rl_env_sim.envs.gridworld import GRID_MAPS, gridworld_model
from rl_env_sim.envs.gym_adapter import GYM_BOXES, gym_model, make_gym_env
from rl_env_sim.envs.hallway import hallway_model
from rl_env_sim.envs.tabular import TabularEnv, TabularModel

__all__ = [
    'BatchEnv', 'StepResult', 'TabularEnv', 'TabularModel', 'EnvEntry', 'ENVS', 'GYMNASIUM', 'Box',
    'env_entry', 'make_env', 'observation_box', 'hallway_model', 'gridworld_model', 'gym_model', 'GRID_MAPS',
]

HALLWAY_MAX_STEPS = 100
GRID_MAX_STEPS = 200
GRID_OPTIONS = ('map', 'slip', 'step_reward', 'goal_reward', 'pit_reward')

Box = tuple[tuple[float, ...], tuple[float, ...]]


@dataclass(frozen=True)
class EnvEntry:
    build: Callable[[str, int, int | None, dict], BatchEnv]
    """(name, num_envs, max_episode_steps or None for the env's own, options) -> N copies of the env"""
    boxes: Mapping[str, Box] = field(default_factory=dict)
    """observation boxes (low, high) of names this entry builds whose observation space is not a useful box"""


def _hallway(name: str, num_envs: int, max_episode_steps: int | None, options: dict) -> TabularEnv:
    if options:
        raise ConfigError(f'hallway takes no options, got {options!r}')
    return TabularEnv(hallway_model(), num_envs, max_episode_steps or HALLWAY_MAX_STEPS, name)


def _gridworld(name: str, num_envs: int, max_episode_steps: int | None, options: dict) -> TabularEnv:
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
    return TabularEnv(gridworld_model(rows, **options), num_envs, max_episode_steps or GRID_MAX_STEPS, name)


ENVS: dict[str, EnvEntry] = {
    'hallway': EnvEntry(_hallway),
    # A text map: a named one of GRID_MAPS (option map) or a list of rows.
    'gridworld': EnvEntry(_gridworld),
    # Multi-armed and contextual bandits, each env its own problem (rl_env_sim/envs/bandits.py).
    **{name: EnvEntry(make_bandit) for name in BANDITS},
}

GYMNASIUM = EnvEntry(make_gym_env, GYM_BOXES)
"""The entry of every name not in ``ENVS``: a registered Gymnasium id (toy text as a TabularEnv)."""


def env_entry(name: str) -> EnvEntry:
    return ENVS.get(name, GYMNASIUM)


def observation_box(name: str) -> Box | None:
    """The env's known observation box (low, high), or None where its observation space is all there is."""
    return env_entry(name).boxes.get(name)


def make_env(name: str, num_envs: int = 1, max_episode_steps: int | None = None,
             options: dict | None = None) -> BatchEnv:
    """Build N copies of the named env.

    :param max_episode_steps: time limit (truncation); None takes the env's own.
    :raises ConfigError: for an unknown name or options the env does not take.
    """
    options = options or {}
    if not isinstance(name, str) or not name:
        raise ConfigError(f'env {name!r}: empty, use one of {", ".join(ENVS)} or a Gymnasium id '
                          'such as FrozenLake-v1')
    if not isinstance(options, dict):
        raise ConfigError(f'env {name!r} options {options!r:.200}: expected a mapping')
    return env_entry(name).build(name, num_envs, max_episode_steps, options)
