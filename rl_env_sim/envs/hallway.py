"""The hallway of the course notes: the smallest MDP where patience pays.

States 0..10, actions 0 = left and 1 = right, episodes start in state 0. Left
from 0 takes the small sure reward 1 and ends the episode; right walks towards
state 10, and the step from 9 into 10 pays 1000 and ends it. For gamma above
about 0.5 the optimal action at 0 is right, which a myopic learner misses.
"""

from __future__ import annotations

import numpy as np

from rl_env_sim.envs.tabular import TabularModel

__all__ = ['hallway_model', 'LEFT', 'RIGHT']

LEFT, RIGHT = 0, 1
NUM_STATES = 11
GOAL = NUM_STATES - 1


def hallway_model(exit_reward: float = 1.0, goal_reward: float = 1000.0) -> TabularModel:
    outcomes = []
    for state in range(NUM_STATES):
        left = (1.0, 0, exit_reward, True) if state == 0 else (1.0, state - 1, 0.0, False)
        if state == GOAL - 1:
            right = (1.0, GOAL, goal_reward, True)
        else:
            right = (1.0, min(state + 1, GOAL), 0.0, state == GOAL)
        outcomes.append([[left], [right]])
    initial = np.zeros(NUM_STATES)
    initial[0] = 1.0
    return TabularModel.from_outcomes(outcomes, initial)
