"""Fitted Q iteration: ours (rl_agent.algorithms.fitted_q) against MushroomRL's FQI, side by side.

Both fit the same transitions with the same regressor settings: one
extra-trees forest per action (Ernst et al. 2005: 50 trees, at least 2
samples per leaf, scikit-learn's trees on both sides, built on every core:
n_jobs -1 for both), the same iteration count, gamma 0.99, no bootstrap
after ``terminated``, a bootstrap after ``truncated``. Ours runs with no
held-out part (``holdout`` 0) so both regress on every transition; it still
computes the training loss and the largest change every iteration, which
MushroomRL does not. Beside them, ours with the histogram-based boosted
trees (``hist_boosting``: a model per action, 30 rounds of 63 leaves at
learning rate 0.3, its defaults).

Cases: seeded random-policy data sets of CartPole-v1 (4.8k transitions)
and FrozenLake-v1 (8.5k) made in-process, and a bag of 1,000,377
CartPole-v1 transitions of a uniform random policy recorded over DDS
(env_sim, learner and recorder, ``make_bags.record``; kept under
``bench/results/fitted_q_logs/``, out of git, and recorded first when it
is not there). The greedy policy of each is then run on the sim env for
the same seeded episodes (CartPole-v1: mean undiscounted return) or
evaluated exactly on the true model (FrozenLake-v1: start-state value, next
to the optimum); there ours also runs with the exact table.

Times are the best of ``--repeats`` (5) fits of each, interleaved (a shared
machine's load moves single runs by 2x); the million-transition case is
fitted ``--big-repeats`` (3) times by each, and MushroomRL is stopped after the
iteration that passes ``--limit`` seconds (the JSON then says it did not
finish, and gives its seconds per iteration so far and no policy value).
Every fit's policy is scored, and a value is the mean over the fits: ours
fits with seeds ``--seed``, ``--seed`` + 1, ...; MushroomRL's forests take no
seed and differ from fit to fit (its return on the 1M bag was 243 in one run,
349 in the next), so one fit of each decides nothing.

    .venv/bin/python bench/fitted_q.py          # writes bench/results/fitted_q.json

MushroomRL pins old numpy and torch; it is installed without its
dependencies (see requirements-bench.txt).
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from make_bags import BagSpec, record
from mushroom_rl.algorithms.value import FQI
from mushroom_rl.core.environment import MDPInfo
from mushroom_rl.policy import EpsGreedy
from mushroom_rl.utils.spaces import Box, Discrete
from sklearn.ensemble import ExtraTreesRegressor

from msg_bridge.bags import transitions
from msg_bridge.transitions import Transitions, pair_rows
from rl_agent.algorithms.fitted_q import FittedQConfig, fitted_q_iteration
from rl_agent.algorithms.planning import evaluate_policy, start_value, value_iteration
from rl_agent.rollouts import collect_rows, monte_carlo_returns
from rl_env_sim.envs import make_env

RESULTS = Path(__file__).parent / 'results' / 'fitted_q.json'
LOGS = RESULTS.parent / 'fitted_q_logs'
GAMMA = 0.99
TREES, MIN_SAMPLES_LEAF, N_JOBS = 50, 2, -1
BIG_BAG = BagSpec('cartpole_random_1m', 'CartPole-v1', 1_000_000, num_envs=256, algorithm='q_approx')


class OutOfTime(Exception):
    """MushroomRL passed its time limit; raised between two of its iterations."""


def random_data(name: str, num_envs: int, steps: int, seed: int) -> Transitions:
    env = make_env(name, num_envs)
    rng = np.random.default_rng(seed)
    rows = collect_rows(env, lambda observation: rng.integers(env.num_actions, size=len(observation)), steps, seed)
    return pair_rows(rows, 1)


def bag_data(spec: BagSpec) -> tuple[Transitions, dict]:
    """The bag's transitions, recorded first (over DDS) when it is not under LOGS."""
    path, info = LOGS / spec.name, {'bag': f'bench/results/fitted_q_logs/{spec.name}'}
    if not (path / 'metadata.yaml').exists():
        started = time.perf_counter()
        with tempfile.TemporaryDirectory(prefix='fitted_q_') as work:
            record(spec, LOGS, 80 + os.getpid() % 10, Path(work))
        info['record_seconds'] = time.perf_counter() - started
    started = time.perf_counter()
    data = transitions(path)
    info['read_seconds'] = time.perf_counter() - started
    return data, info


def ours(regressor: str) -> Callable:
    def fit(data: Transitions, num_actions: int, iterations: int, _limit: float, seed: int) -> dict:
        config = FittedQConfig(regressor=regressor, gamma=GAMMA, iterations=iterations, tolerance=0.0,
                               holdout=0.0, trees=TREES, min_samples_leaf=MIN_SAMPLES_LEAF, n_jobs=N_JOBS, seed=seed)
        started = time.perf_counter()
        result = fitted_q_iteration(data, config, num_actions)
        seconds = time.perf_counter() - started
        # What the per-fit set-up (distinct states, per-action inputs) took beside the iterations themselves.
        setup = seconds - sum(record.seconds for record in result.history)
        return {'policy': result.policy, 'seconds': seconds, 'iterations': iterations, 'setup_seconds': setup}

    return fit


def mushroom(data: Transitions, num_actions: int, iterations: int, limit: float, _seed: int) -> dict:
    """MushroomRL's FQI; its regressor takes no seed (its forests differ run to run)."""
    size = data.observation.shape[1]
    info = MDPInfo(Box(np.full(size, -np.inf), np.full(size, np.inf)), Discrete(num_actions), GAMMA, 1000)
    agent = FQI(info, EpsGreedy(0.0), ExtraTreesRegressor, n_iterations=iterations, quiet=True,
                approximator_params={'input_shape': (size,), 'n_actions': num_actions, 'n_estimators': TREES,
                                     'min_samples_leaf': MIN_SAMPLES_LEAF, 'n_jobs': N_JOBS})
    dataset = [(data.observation[i], data.action[i].astype(np.int64), data.reward[i], data.next_observation[i],
                bool(data.terminated[i]), bool(data.terminated[i] or data.truncated[i])) for i in range(len(data))]
    fit, done = agent.approximator.fit, []

    def timed_fit(*args, **kwargs) -> None:  # its own fit, then the clock: one call per iteration
        fit(*args, **kwargs)
        done.append(time.perf_counter())
        if done[-1] - started > limit and len(done) < iterations:
            raise OutOfTime

    agent.approximator.fit = timed_fit
    started = time.perf_counter()
    try:
        agent.fit(dataset)
    except OutOfTime:
        return {'policy': None, 'seconds': done[-1] - started, 'iterations': len(done), 'finished': False}

    def policy(observation: np.ndarray) -> np.ndarray:
        return np.argmax(agent.approximator.predict(observation), axis=1)

    return {'policy': policy, 'seconds': time.perf_counter() - started, 'iterations': iterations}


FITS = {'ours': ours('extra_trees'), 'ours_hist': ours('hist_boosting'), 'mushroom_rl': mushroom}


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


def value_key(case: dict) -> str:
    return 'exact/start_value' if 'exact/start_value' in case['ours'] else 'mc/mean_return'


def compare(case: dict) -> None:
    """Each of ours against MushroomRL: the speed ratio of seconds per iteration, and the values."""
    theirs = case['mushroom_rl']
    for label in ('ours', 'ours_hist'):
        mine = case[label]
        speedup = theirs['seconds_per_iteration'] / mine['seconds_per_iteration']
        value = mine.get(value_key(case))
        entry = {'speedup': speedup, 'value': value, 'mushroom_rl_value': theirs.get(value_key(case))}
        if theirs.get('finished', True):
            entry['goal_met'] = bool(speedup >= 2.0 and value >= theirs[value_key(case)] - 1e-9)
        else:
            entry['goal_met'] = bool(speedup >= 2.0)
            entry['note'] = (f'MushroomRL did not finish its {case["iterations"]} iterations in the limit '
                             f'({case["limit_seconds"]:.0f} s): its speed is over the iterations it did, '
                             'and it has no policy value')
        case[f'{label}_vs_mushroom_rl'] = entry


def run_case(name: str, data: Transitions, iterations: int, episodes: int, seed: int, repeats: int,
             limit: float, extra: dict) -> dict:
    num_actions = make_env(name, 1).num_actions
    case = {'env': name, **extra, 'transitions': len(data), 'iterations': iterations, 'repeats': repeats,
            'limit_seconds': limit}
    runs: dict[str, list[dict]] = {label: [] for label in FITS}
    values: dict[str, list[dict]] = {label: [] for label in FITS}
    for repeat in range(repeats):  # interleaved, so a busy moment of the machine hits both
        for label, fit in FITS.items():
            run = fit(data, num_actions, iterations, limit, seed + repeat)  # ours: a seed a fit
            runs[label].append(run)
            if run['policy'] is not None:  # each fit's policy scored on the same seeded episodes
                values[label].append(policy_value(name, run['policy'], episodes, seed))
            print(f'{name} ({len(data)}): {label:12s} {run["seconds"] / run["iterations"]:.3f} s/iteration '
                  f'({run["iterations"]} iterations) {values[label][-1] if run["policy"] else ""}', flush=True)
    for label in FITS:
        best = min(runs[label], key=lambda run: run['seconds'] / run['iterations'])
        scored = values[label]
        case[label] = {key: float(np.mean([value[key] for value in scored])) for key in (scored[0] if scored else {})}
        if scored:
            case[label]['values_by_fit'] = scored  # the mean above is what the goal compares
        case[label].update(seconds=best['seconds'], iterations=best['iterations'],
                           seconds_per_iteration=best['seconds'] / best['iterations'],
                           finished=best.get('finished', True), all_seconds=[run['seconds'] for run in runs[label]],
                           **({'setup_seconds': best['setup_seconds']} if 'setup_seconds' in best else {}))
        print(f'{name}: {label:12s} {case[label]["seconds_per_iteration"]:.3f} s/iteration  {case[label]}', flush=True)
    compare(case)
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
    parser.add_argument('--big-iterations', type=int, default=12, help='iterations on the 1M-transition bag')
    parser.add_argument('--episodes', type=int, default=50, help='greedy episodes where no model is known')
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--repeats', type=int, default=5, help='timed fits of each on the small cases; the best counts')
    parser.add_argument('--big-repeats', type=int, default=3,
                        help='fits of each on the 1M-transition bag (the value is their mean)')
    parser.add_argument('--limit', type=float, default=600.0, help='seconds MushroomRL gets on the 1M-transition bag')
    options = parser.parse_args()
    small = {'iterations': options.iterations, 'episodes': options.episodes, 'seed': options.seed,
             'repeats': options.repeats, 'limit': float('inf')}
    big_data, big_info = bag_data(BIG_BAG)
    cases = [
        run_case('CartPole-v1', random_data('CartPole-v1', 20, 250, options.seed), **small,
                 extra={'data': 'random policy, in-process'}),
        run_case('FrozenLake-v1', random_data('FrozenLake-v1', 32, 300, options.seed), **small,
                 extra={'data': 'random policy, in-process'}),
        run_case('CartPole-v1', big_data, options.big_iterations, options.episodes, options.seed, options.big_repeats,
                 options.limit, extra={'data': 'random policy, a bag recorded over DDS', **big_info}),
    ]
    versions = {name: importlib.metadata.version(name) for name in ('numpy', 'scikit-learn', 'mushroom-rl')}
    goals = {f'{case["env"]} {case["transitions"]}: {label} >= 2x MushroomRL at equal or better value':
             case[f'{label}_vs_mushroom_rl']['goal_met'] for case in cases for label in ('ours', 'ours_hist')}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({'python': platform.python_version(), 'cores': os.cpu_count(),
                                   'load_average': os.getloadavg(), 'versions': versions, 'trees': TREES,
                                   'min_samples_leaf': MIN_SAMPLES_LEAF, 'n_jobs': N_JOBS, 'gamma': GAMMA,
                                   'goals_met': goals, 'cases': cases}, indent=2) + '\n')
    print(json.dumps(goals, indent=2))
    print(f'wrote {RESULTS}')


if __name__ == '__main__':
    main()
