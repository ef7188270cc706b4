"""The quick yes for the messages of the lockstep loop, before the validators' passes.

Why a module of its own: the learner, env_sim and the Gymnasium client check every step and action
message, and a message is nearly always all good. So each check here is a handful of elementwise
comparisons of the whole rows with per-column bounds (and floors, where a column holds integers),
the bounds built once per layout, that says yes to such a message. A no proves nothing: the caller
then runs the per-kind passes of ``validators``, which are the definition of a good row and the only
place that names a fault.
"""

from __future__ import annotations

import numpy as np

from msg_bridge.contract.env_info import EnvInfo, EnvRanges
from msg_bridge.contract.layouts import (
    ACTION,
    ACTION_COLUMNS,
    ACTION_TRAILING,
    ENV_INDEX,
    MAX_EXACT_ID,
    REWARD,
    STEP,
    TERMINATED,
    TRUNCATED,
)

__all__ = ['steps_clean', 'actions_clean', 'PROBABILITY_SLACK']

PROBABILITY_SLACK = 1e-9
"""How far past 1 a discrete action's propensity may round (a peer's sum of float probabilities)."""
LARGEST = float(np.finfo(np.float64).max)
"""The bound of a column that takes any finite number: infinity is past it, and NaN fails every comparison."""

MAX_TILED = 1 << 16
"""Values of a message (rows times columns) up to which its bounds are kept tiled to its shape (512 kB an array):
compared with a (width,) row of bounds, numpy runs an inner loop of ``width`` values per row, about five times
slower at 1,024 FrozenLake rows than one pass over two arrays of the same shape."""
TILED_KEPT = 8
"""Tiled bounds kept at most (a node hears few layouts), so a stream of odd row counts holds 16 MB at most."""

_BOUNDS: dict[tuple, tuple[np.ndarray, ...]] = {}
_TILED: dict[tuple, tuple[np.ndarray, ...]] = {}


def _cached(key: tuple, build, count: int) -> tuple[np.ndarray, ...]:
    """The bounds of ``key`` (per column, as ``build`` makes them) tiled to ``count`` rows when small enough."""
    tiled = _TILED.get((key, count))
    if tiled is not None:
        return tiled
    bounds = _BOUNDS.get(key)
    if bounds is None:
        if len(_BOUNDS) >= 64:  # a node hears few layouts; never let them pile up
            _BOUNDS.clear()
        bounds = _BOUNDS[key] = build()
    if count * len(bounds[0]) > MAX_TILED:
        return bounds
    if len(_TILED) >= TILED_KEPT:
        _TILED.clear()
    tiled = _TILED[(key, count)] = tuple(np.tile(bound, (count, 1)) for bound in bounds)
    return tiled


def steps_clean(rows: np.ndarray, action_size: int, info: EnvInfo | None, envs: EnvRanges | None) -> bool:
    """Whether every step row is good (``validators.step_faults`` finds none), for a discrete-action env.

    Every value against its column's bounds and, where the column holds integers, its floor, elementwise
    and in place (no temporaries of the rows' size but two); a reset row's NaN action is checked on its own.
    The env indices of one accepted range are in the bounds; of several, each row is looked up.
    """
    if info is None or info.num_actions is None or not len(rows):
        return False
    span = (info.first_env_index, info.env_limit) if envs is None else (
        envs.ranges[0] if len(envs.ranges) == 1 else None)
    if span is None and not envs.contains(rows[:, ENV_INDEX]).all():
        return False
    above, below, real = _cached(('step', span, info.num_actions, info.num_states, action_size, rows.shape[1]),
                                 lambda: _step_bounds(info, action_size, rows.shape[1], span), len(rows))
    good = rows > above
    good &= rows < below
    whole = np.equal(rows, np.floor(rows))
    whole |= real
    good &= whole
    first, action = rows[:, STEP] == 0, slice(ACTION, ACTION + action_size)
    if first.any():
        resets = rows.compress(first, axis=0)
        if not (np.isnan(resets[:, action]).all() and not resets[:, REWARD:TRUNCATED + 1].any()):
            return False
        good[:, action] |= first[:, None]
    return bool(good.all())


def _step_bounds(info: EnvInfo, action_size: int, width: int, span: tuple[int, int] | None
                 ) -> tuple[np.ndarray, ...]:
    """Per column of a step row: what every value must be above and below, and which columns need no integer.

    NaN fails both comparisons and infinity one of them, so these bounds also say "finite".

    :param span: the one range of env indices accepted, if one.
    """
    above, below, real = np.full(width, -1.0), np.full(width, float(MAX_EXACT_ID)), np.zeros(width, dtype=bool)
    if span is not None:
        above[ENV_INDEX], below[ENV_INDEX] = span[0] - 1, span[1]
    above[REWARD], below[REWARD], real[REWARD] = -np.inf, np.inf, True
    below[TERMINATED:TRUNCATED + 1] = 2
    below[ACTION:ACTION + action_size] = info.num_actions
    if info.num_states is not None:
        below[ACTION + action_size:] = info.num_states
    else:
        above[ACTION + action_size:], below[ACTION + action_size:] = -np.inf, np.inf
        real[ACTION + action_size:] = True
    return above, below, real


def actions_clean(rows: np.ndarray, info: EnvInfo | None) -> bool:
    """Whether every action row is good (``validators.action_faults`` finds none).

    Every value against its column's inclusive bounds and, where the column holds integers, its floor,
    elementwise over the whole rows (cheaper than per-column minima at every size of the loop). The
    propensity and exploration columns may also be NaN (unknown) in any row.
    """
    if info is None or not len(rows) or rows.shape[1] <= len(ACTION_COLUMNS) + len(ACTION_TRAILING):
        return False  # no action column: the codec's layout check refuses it
    lowest, highest, real, unknown = _cached(
        ('action', info.num_actions, tuple(info.action_low or ()), tuple(info.action_high or ()), rows.shape[1]),
        lambda: _action_bounds(info, rows.shape[1]), len(rows))
    good = rows >= lowest  # NaN fails, infinity too; in place, as in steps_clean
    good &= rows <= highest
    whole = np.equal(rows, np.floor(rows))
    whole |= real
    good &= whole
    return bool(good.all() or (good | unknown & np.isnan(rows)).all())


def _action_bounds(info: EnvInfo, width: int) -> tuple[np.ndarray, ...]:
    """Per column of an action row: the lowest and highest value allowed, whether it may hold a fraction, and
    whether it may be NaN (the trailing columns)."""
    head = width - len(ACTION_TRAILING)
    action = slice(len(ACTION_COLUMNS), head)
    lowest, highest = np.zeros(width), np.full(width, float(MAX_EXACT_ID - 1))
    real, unknown = np.zeros(width, dtype=bool), np.zeros(width, dtype=bool)
    real[head:] = unknown[head:] = True
    if info.num_actions is not None:
        highest[action] = info.num_actions - 1
    else:
        real[action] = True
        if info.action_low is not None and len(info.action_low) == head - len(ACTION_COLUMNS):
            lowest[action] = np.clip(info.action_low, -LARGEST, LARGEST)
            highest[action] = np.clip(info.action_high, -LARGEST, LARGEST)
        else:
            lowest[action], highest[action] = -LARGEST, LARGEST
    highest[head] = 1.0 + PROBABILITY_SLACK if info.num_actions is not None else LARGEST  # the propensity
    highest[head + 1] = 1.0  # the exploration rate
    return lowest, highest, real, unknown
