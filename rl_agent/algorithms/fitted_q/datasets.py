"""Data sets for fitted Q: checked, merged across bags, split by whole episodes, indexed by distinct state.

The data are split by episode, never inside one, so the held-out part shows
how well Q generalizes to moves the fit did not see. Merging renumbers
episodes per source so the split never mixes recordings.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from msg_bridge.errors import BagError
from msg_bridge.transitions import Transitions

__all__ = [
    'check_transitions', 'merge_datasets', 'split_by_episode', 'episode_starts', 'episode_returns', 'DistinctStates',
    'action_indices',
]


def check_transitions(data: Transitions, source: str, num_actions: int | None = None,
                      continuous: bool = False) -> None:
    """Refuse a data set fitted Q cannot use, naming ``source`` and what is wrong.

    :param continuous: the actions are continuous (fitted over a declared action set), not indices.
    :raises BagError: no transitions, non-finite rewards, observations or
        actions, or (discrete) actions that are not indices below ``num_actions``.
    """
    if not len(data):
        raise BagError(f'{source}: no transitions (an empty bag, or no step topic with two consecutive steps)')
    for name in ('reward', 'observation', 'next_observation', 'action'):
        values = getattr(data, name)
        bad = ~np.isfinite(values.reshape(len(data), -1)).all(axis=1)
        if bad.any():
            row = int(np.argmax(bad))
            raise BagError(f'{source}: {name} in transition {row} is not finite: {np.asarray(values[row]).tolist()!r}')
    if continuous:
        return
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


def episode_start_rows(data: Transitions) -> np.ndarray:
    """Row of the first recorded move of each episode, in row order."""
    _, first = np.unique(np.column_stack([data.env_index, data.episode]), axis=0, return_index=True)
    return np.sort(first)


def episode_starts(data: Transitions) -> np.ndarray:
    """Observations at the first recorded move of each episode (the start states, for a whole recording)."""
    return data.observation[episode_start_rows(data)]


def episode_returns(data: Transitions, only_ended: bool = True) -> np.ndarray:
    """Undiscounted return of each recorded episode (those that ended in the data, by default)."""
    unique, inverse = _episode_keys(data)
    returns = np.bincount(inverse, weights=data.reward, minlength=len(unique))
    if not only_ended:
        return returns
    ended = np.bincount(inverse, weights=(data.terminated | data.truncated).astype(float), minlength=len(unique))
    return returns[ended > 0]


def action_indices(data: Transitions) -> np.ndarray:
    return data.action[:, 0].astype(np.int64)


@dataclass(frozen=True)
class DistinctStates:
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
    def of(cls, data: Transitions) -> DistinctStates:
        every = np.vstack([data.observation, data.next_observation])
        # np.unique(axis=0)'s rows, sorted by column 0 first, by a lexsort of the columns: faster on millions.
        order = np.lexsort(every.T[::-1])
        ordered = every[order]
        starts = np.ones(len(ordered), dtype=bool)
        starts[1:] = (ordered[1:] != ordered[:-1]).any(axis=1)
        inverse = np.empty(len(every), dtype=np.int64)
        inverse[order] = np.cumsum(starts) - 1
        return cls(ordered[starts], inverse[: len(data)], inverse[len(data):])
