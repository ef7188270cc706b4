"""Fitted Q iteration and evaluation on logged transitions, as small modules a newcomer can read one at a time.

``config`` holds the options; ``qfunctions`` the fitted Q functions as plain
arrays (served without scikit-learn); ``regressors`` what fits them;
``datasets`` checks, merges and splits the data by episode; ``backup`` is the
one Bellman backup loop FQI and FQE share; ``agent`` the learner node's
face; ``checks`` validates a saved Q's arrays. In-process data and
Monte-Carlo returns on a sim env are ``rl_agent.rollouts``. No ROS import here.
"""

from __future__ import annotations

from rl_agent.algorithms.fitted_q.agent import FittedQAgent
from rl_agent.algorithms.fitted_q.backup import (
    FitResult,
    IterationRecord,
    fitted_q_evaluation,
    fitted_q_iteration,
)
from rl_agent.algorithms.fitted_q.checks import check_q_arrays
from rl_agent.algorithms.fitted_q.config import REGRESSORS, FittedQConfig
from rl_agent.algorithms.fitted_q.datasets import (
    check_transitions,
    episode_returns,
    episode_starts,
    merge_datasets,
    split_by_episode,
)
from rl_agent.algorithms.fitted_q.qfunctions import QFunction, q_function
from rl_agent.algorithms.fitted_q.regressors import Regressor, make_regressor

__all__ = [
    'REGRESSORS', 'FittedQConfig', 'QFunction', 'Regressor', 'IterationRecord', 'FitResult',
    'check_transitions', 'merge_datasets', 'split_by_episode', 'episode_starts', 'episode_returns',
    'make_regressor', 'q_function', 'check_q_arrays', 'fitted_q_iteration', 'fitted_q_evaluation', 'FittedQAgent',
]
