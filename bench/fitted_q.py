"""Fitted Q iteration: ours (rl_agent.algorithms.fitted_q) against MushroomRL's FQI, side by side.

Both fit the same transitions (a seeded random-policy data set of the sim
env, as a bag of it would hold) with the same regressor settings: one
scikit-learn extra-trees forest per action (Ernst et al. 2005: 50 trees,
at least 2 samples per leaf), the same iteration count, gamma 0.99, no
bootstrap after ``terminated``, a bootstrap after ``truncated``. Ours runs
with no held-out part (``holdout`` 0) so both regress on every transition;
it still computes the training loss and the largest change every
iteration, which MushroomRL does not. The greedy policy of each is then
run on the sim env for the same seeded episodes (CartPole-v1: mean
undiscounted return) or evaluated exactly on the true model (FrozenLake-v1:
start-state value, next to the optimum); there ours also runs with the
exact table, which needs no forest.

Times are the best of ``--repeats`` fits of each, interleaved (a shared
machine's load moves single runs by 2x).

    .venv/bin/python bench/fitted_q.py          # writes bench/results/fitted_q.json

MushroomRL pins old numpy and torch; it is installed without its
dependencies (see requirements-bench.txt).
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import platform
import time
from pathlib import Path

import numpy as np
from mushroom_rl.algorithms.value import FQI
from mushroom_rl.core.environment import MDPInfo
from mushroom_rl.policy import EpsGreedy
from mushroom_rl.utils.spaces import Box, Discrete
from sklearn.ensemble import ExtraTreesRegressor

from msg_bridge.transitions import Transitions, pair_rows
from rl_agent.algorithms.fitted_q import FittedQConfig, fitted_q_iteration
from rl_agent.algorithms.planning import evaluate_policy, start_value, value_iteration
from rl_agent.rollouts import collect_rows, monte_carlo_returns
from rl_env_sim.envs import make_env

RESULTS = Path(__file__).parent / 'results' / 'fitted_q.json'
GAMMA = 0.99
TREES, MIN_SAMPLES_LEAF = 50, 2


def random_data(name: str, num_envs: int, steps: int, seed: int) -> Transitions:
    env = make_env(name, num_envs)
    rng = np.random.default_rng(seed)
    rows = collect_rows(env, lambda observation: rng.integers(env.num_actions, size=len(observation)), steps, seed)
    return pair_rows(rows, 1)


def ours(data: Transitions, num_actions: int, iterations: int):
    config = FittedQConfig(regressor='extra_trees', gamma=GAMMA, iterations=iterations, tolerance=0.0,
                           holdout=0.0, trees=TREES, min_samples_leaf=MIN_SAMPLES_LEAF)
    started = time.perf_counter()
    result = fitted_q_iteration(data, config, num_actions)
    seconds = time.perf_counter() - started
    return result.policy, seconds


def mushroom(data: Transitions, num_actions: int, iterations: int):
    size = data.observation.shape[1]
    info = MDPInfo(Box(np.full(size, -np.inf), np.full(size, np.inf)), Discrete(num_actions), GAMMA, 1000)
    agent = FQI(info, EpsGreedy(0.0), ExtraTreesRegressor, n_iterations=iterations, quiet=True,
                approximator_params={'input_shape': (size,), 'n_actions': num_actions, 'n_estimators': TREES,
                                     'min_samples_leaf': MIN_SAMPLES_LEAF, 'n_jobs': 1})
    dataset = [(data.observation[i], data.action[i].astype(np.int64), data.reward[i], data.next_observation[i],
                bool(data.terminated[i]), bool(data.terminated[i] or data.truncated[i])) for i in range(len(data))]
    started = time.perf_counter()
    agent.fit(dataset)
    seconds = time.perf_counter() - started

    def policy(observation: np.ndarray) -> np.ndarray:
        return np.argmax(agent.approximator.predict(observation), axis=1)

    return policy, seconds


def policy_value(name: str, policy, episodes: int, seed: int) -> dict:
    env = make_env(name, 16)
    if env.model is None:
        return monte_carlo_returns(env, policy, episodes, GAMMA, seed)
    model = env.model
    transition, reward = model.transition_matrix(), model.expected_reward()
    actions = np.asarray(policy(np.arange(model.num_states, dtype=np.float64)[:, None]))
    value = start_value(evaluate_policy(transition, reward, actions, GAMMA), model.initial)
    optimal = start_value(value_iteration(transition, reward, GAMMA).values, model.initial)
    return {'exact/start_value': value, 'exact/optimal': optimal}


def run_case(name: str, num_envs: int, steps: int, iterations: int, episodes: int, seed: int,
             repeats: int) -> dict:
    data = random_data(name, num_envs, steps, seed)
    num_actions = make_env(name, 1).num_actions
    case = {'env': name, 'transitions': len(data), 'iterations': iterations}
    fits = {'ours': ours, 'mushroom_rl': mushroom}
    times: dict[str, list[float]] = {label: [] for label in fits}
    for repeat in range(repeats):  # interleaved, so a busy moment of the machine hits both
        for label, fit in fits.items():
            policy, seconds = fit(data, num_actions, iterations)
            times[label].append(seconds)
            if repeat == 0:
                case[label] = policy_value(name, policy, episodes, seed)
    for label in fits:
        best = min(times[label])
        case[label].update(seconds=best, seconds_per_iteration=best / iterations, all_seconds=times[label])
        print(f'{name}: {label:12s} {best / iterations:.3f} s/iteration  {case[label]}', flush=True)
    if make_env(name, 1).model is not None:
        # Beside them, ours with the exact table (fitted Q as value iteration on the empirical model).
        config = FittedQConfig(gamma=GAMMA, iterations=iterations * 50, holdout=0.0)
        started = time.perf_counter()
        result = fitted_q_iteration(data, config, num_actions, make_env(name, 1).num_states)
        seconds = time.perf_counter() - started
        case['ours_tabular'] = {'seconds': seconds, 'iterations': len(result.history),
                                'seconds_per_iteration': seconds / len(result.history),
                                **policy_value(name, result.policy, episodes, seed)}
        print(f'{name}: ours tabular {case["ours_tabular"]}', flush=True)
    return case


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--iterations', type=int, default=20)
    parser.add_argument('--episodes', type=int, default=50, help='greedy episodes where no model is known')
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--repeats', type=int, default=3, help='timed fits of each; the best counts')
    options = parser.parse_args()
    cases = [
        run_case('CartPole-v1', 20, 250, options.iterations, options.episodes, options.seed, options.repeats),
        run_case('FrozenLake-v1', 32, 300, options.iterations, options.episodes, options.seed, options.repeats),
    ]
    versions = {name: importlib.metadata.version(name) for name in ('numpy', 'scikit-learn', 'mushroom-rl')}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({'python': platform.python_version(), 'versions': versions,
                                   'trees': TREES, 'min_samples_leaf': MIN_SAMPLES_LEAF, 'gamma': GAMMA,
                                   'cases': cases}, indent=2))
    print(f'wrote {RESULTS}')


if __name__ == '__main__':
    main()
