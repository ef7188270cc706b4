"""Grid worlds drawn as text maps, compiled once into a tabular model.

Map characters: ``S`` start (one or more, drawn uniformly), ``.`` free,
``#`` wall, ``G`` goal (``goal_reward``, ends the episode), ``P`` pit
(``pit_reward``, ends it). Actions follow FrozenLake: 0 left, 1 down, 2 right,
3 up. With probability ``slip`` the move goes to one of the two perpendicular
directions instead (half each). Bumping a wall or the edge stays in place.
"""

from __future__ import annotations

import math

import numpy as np

from msg_bridge.errors import ConfigError
from rl_env_sim.envs.tabular import TabularModel

__all__ = ['GRID_MAPS', 'gridworld_model', 'parse_map']

GRID_MAPS = {
    'corridor': ['S...G'],
    'cliff': [
        '......',
        '......',
        'SPPPPG',
    ],
    'rooms': [
        'S..#...',
        '...#...',
        '.......',
        '...#..P',
        '...#..G',
    ],
}
MOVES = ((0, -1), (1, 0), (0, 1), (-1, 0))
CELLS = set('S.#GP')
MAX_CELLS = 1 << 16
"""Largest map (cells) compiled: a 256 x 256 grid, a few seconds to build."""


def parse_map(rows: list[str]) -> np.ndarray:
    """Check a text map and return it as a 2-D array of characters.

    :raises ConfigError: naming the row and character that are wrong.
    """
    if not isinstance(rows, list) or not all(isinstance(row, str) for row in rows):
        raise ConfigError(f'grid map {rows!r:.200}: expected a map name or a list of rows (strings)')
    if not rows or not rows[0] or any(len(row) != len(rows[0]) for row in rows):
        raise ConfigError(f'grid map: rows must be non-empty and of equal length, got {rows!r:.200}')
    if len(rows) * len(rows[0]) > MAX_CELLS:
        raise ConfigError(f'grid map of {len(rows)} x {len(rows[0])} cells: at most {MAX_CELLS} cells')
    for number, row in enumerate(rows):
        unknown = set(row) - CELLS
        if unknown:
            raise ConfigError(f'grid map row {number} {row!r:.200}: unknown cells {sorted(unknown)}, use S . # G P')
    grid = np.array([list(row) for row in rows])
    if not (grid == 'S').any():
        raise ConfigError(f'grid map: no start cell S in {rows!r:.200}')
    return grid


def gridworld_model(
    rows: list[str], slip: float = 0.0, step_reward: float = 0.0,
    goal_reward: float = 1.0, pit_reward: float = -1.0,
) -> TabularModel:
    for name, value in (('slip', slip), ('step_reward', step_reward), ('goal_reward', goal_reward),
                        ('pit_reward', pit_reward)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f'grid {name} = {value!r:.100}: expected a finite number')
    if not 0.0 <= slip <= 1.0:
        raise ConfigError(f'grid slip = {slip!r}: must be in [0, 1]')
    grid = parse_map(rows)
    height, width = grid.shape
    index = {cell: i for i, cell in enumerate(np.ndindex(height, width))}

    def land(cell: tuple[int, int], move: int) -> tuple[int, int]:
        row, col = cell[0] + MOVES[move][0], cell[1] + MOVES[move][1]
        inside = 0 <= row < height and 0 <= col < width
        return (row, col) if inside and grid[row, col] != '#' else cell

    outcomes = []
    for cell in np.ndindex(height, width):
        per_action = []
        for action in range(4):
            if grid[cell] in 'GP#':
                per_action.append([(1.0, index[cell], 0.0, True)])
                continue
            moves = [(1.0 - slip, action), (slip / 2, (action + 1) % 4), (slip / 2, (action + 3) % 4)]
            options = []
            for probability, move in moves:
                target = land(cell, move)
                kind = grid[target]
                reward = step_reward + (goal_reward if kind == 'G' else pit_reward if kind == 'P' else 0.0)
                options.append((probability, index[target], reward, kind in 'GP'))
            per_action.append(options)
        outcomes.append(per_action)
    starts = (grid == 'S').reshape(-1).astype(np.float64)
    return TabularModel.from_outcomes(outcomes, starts / starts.sum())
