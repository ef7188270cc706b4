"""EnvSlots.placed: a run of slots in order is a slice, anything else the slots, and writing through either is
the same as writing through the slots (the ground truth: numpy's assignment by index array)."""

from __future__ import annotations

import numpy as np
import pytest

from msg_bridge.env_slots import EnvSlots


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_writes_through_the_place_equal_writes_through_the_slots(seed):
    rng = np.random.default_rng(seed)
    slots = EnvSlots()
    first = rng.integers(0, 2**40)
    node = np.arange(first, first + 64, dtype=np.float64)  # one env node's envs, in order
    others = [node[::-1].copy(), rng.permutation(node), node[:10], np.array([first + 70.0, first + 71.0]),
              np.concatenate([node[:3], node[5:9]])]
    for env_index in (node, *others):
        slot, rank, place = slots.placed(env_index)
        assert rank is None and slot.tolist() == slots.lookup(env_index).tolist()
        state = rng.normal(size=(80, 3))
        expected = state.copy()
        values = rng.normal(size=(len(env_index), 3))
        expected[slot] = values
        state[place] = values
        assert state.tolist() == expected.tolist()
        in_order = bool((np.diff(slot) == 1).all())
        assert isinstance(place, slice) is in_order, (env_index, slot)
    assert slots.placed(node)[2] == slice(0, 64) and slots.placed(np.array([first + 70.0]))[2] == slice(64, 65)


def test_the_place_of_rows_sharing_an_env_is_the_slots():
    slot, rank, place = EnvSlots().placed(np.array([5.0, 6.0, 5.0]))
    assert rank.tolist() == [0, 0, 1] and place is slot
