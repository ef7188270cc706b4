"""The quick yes for the messages of the lockstep loop, before the validators' passes.

Why a module of its own: the learner, env_sim and the Gymnasium client check every step and action
message, and a message is nearly always all good. So each check here is a handful of whole-array
reductions (per-column minimum, maximum and integrality against per-column bounds built once per
layout) that says yes to such a message. A no proves nothing: the caller then runs the per-kind passes
of ``validators``, which are the definition of a good row and the only place that names a fault.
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

_BOUNDS: dict[tuple, tuple[np.ndarray, ...]] = {}


def _cached(key: tuple, build) -> tuple[np.ndarray, ...]:
    if key not in _BOUNDS:
        if len(_BOUNDS) >= 64:  # a node hears few layouts; never let them pile up
            _BOUNDS.clear()
        _BOUNDS[key] = build()
    return _BOUNDS[key]


def steps_clean(rows: np.ndarray, action_size: int, info: EnvInfo | None, envs: EnvRanges | None) -> bool:
    """Whether every step row is good (``validators.step_faults`` finds none), for a discrete-action env.

    Every value against its column's bounds and, where the column holds integers, its floor, elementwise;
    a reset row's NaN action is checked on its own.
    """
    if info is None or info.num_actions is None or not len(rows):
        return False
    if envs is not None and not envs.contains(rows[:, ENV_INDEX]).all():
        return False
    above, below, real = _cached(('step', info.first_env_index, info.env_limit, info.num_actions, info.num_states,
                                  action_size, rows.shape[1], envs is None),
                                 lambda: _step_bounds(info, action_size, rows.shape[1], envs is None))
    good = (rows > above) & (rows < below) & ((rows == np.floor(rows)) | real)
    first, action = rows[:, STEP] == 0, slice(ACTION, ACTION + action_size)
    if first.any():
        if not (np.isnan(rows[first, action]).all() and not rows[first, REWARD:TRUNCATED + 1].any()):
            return False
        good[first, action] = True
    return bool(good.all())


def _step_bounds(info: EnvInfo, action_size: int, width: int, own_range: bool) -> tuple[np.ndarray, ...]:
    """Per column of a step row: what every value must be above and below, and which columns need no integer.

    NaN fails both comparisons and infinity one of them, so these bounds also say "finite".
    """
    above, below, real = np.full(width, -1.0), np.full(width, float(MAX_EXACT_ID)), np.zeros(width, dtype=bool)
    if own_range:
        above[ENV_INDEX], below[ENV_INDEX] = info.first_env_index - 1, info.env_limit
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

    Every value against its column's inclusive bounds, elementwise: at the sizes of the loop that is
    cheaper than a minimum and a maximum per column. The propensity and exploration columns may be NaN
    (unknown) in any row, so there a value is only refused for being past a bound.
    """
    if info is None or not len(rows):
        return False
    width, trailing = rows.shape[1], len(ACTION_TRAILING)
    lowest, highest, most, integral = _cached(
        ('action', info.num_actions, tuple(info.action_low or ()), tuple(info.action_high or ()), width),
        lambda: _action_bounds(info, width))
    head, tail = rows[:, :-trailing], rows[:, -trailing:]
    whole = rows[:, :integral]
    return bool(((head >= lowest) & (head <= highest)).all()  # NaN fails both comparisons, infinity one
                and not ((tail < 0.0) | (tail > most)).any()  # NaN is past no bound
                and (whole == np.floor(whole)).all())


def _action_bounds(info: EnvInfo, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Per column of an action row: the lowest and highest value allowed before the trailing columns, the
    highest in the trailing ones (their lowest is 0), and how many leading columns hold integers (the ids,
    and a discrete action)."""
    head = width - len(ACTION_TRAILING)
    action = slice(len(ACTION_COLUMNS), head)
    lowest, highest = np.full(head, 0.0), np.full(head, float(MAX_EXACT_ID - 1))
    integral = len(ACTION_COLUMNS)
    if info.num_actions is not None:
        highest[action] = info.num_actions - 1
        integral = head
    elif info.action_low is not None and len(info.action_low) == head - len(ACTION_COLUMNS):
        lowest[action] = np.clip(info.action_low, -LARGEST, LARGEST)
        highest[action] = np.clip(info.action_high, -LARGEST, LARGEST)
    else:
        lowest[action], highest[action] = -LARGEST, LARGEST
    propensity = 1.0 + PROBABILITY_SLACK if info.num_actions is not None else LARGEST
    return lowest, highest, np.array([propensity, 1.0]), integral  # the propensity, the exploration rate
