"""Value iteration: ours (rl_agent.algorithms.planning) against pymdptoolbox's ValueIteration.

Both solve the same random MDPs (4 actions; 100, 1,000 and 10,000 states),
each from its own native input built beforehand (untimed): ours one
(S * A, S) matrix, pymdptoolbox a tuple of A (S, S) matrices. Every state-
action pair has ``--successors`` random next states, so T is stored sparse
(a dense T at 10,000 states would be 3.2 GB); the 100- and 1,000-state MDPs
are also solved dense. The stopping rule is pymdptoolbox's: stop when the
span of V_n - V_(n-1) is below epsilon (1 - gamma) / gamma, or at the
iteration bound its constructor computes; ours is given that threshold, the
span rule and the same bound, so both run the same sweeps and their values
must agree to 1e-8. Times are the best of ``--repeats`` runs (fewer once
10 s are spent): pymdptoolbox's ``run()`` alone, and with its constructor,
which checks the input and computes the iteration bound (needed to use it).

    .venv/bin/python bench/planning.py            # writes bench/results/planning.json
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import platform
import time
from pathlib import Path

import mdptoolbox.mdp
import numpy as np
import scipy
import scipy.sparse as sparse

from rl_agent.algorithms.planning import value_iteration

RESULTS = Path(__file__).parent / 'results' / 'planning.json'
NUM_ACTIONS = 4


def random_mdp(num_states: int, successors: int, seed: int) -> tuple[sparse.csr_array, np.ndarray]:
    """T as an (S * A, S) CSR matrix (row s * A + a) with ``successors`` next states per row, and R[s, a]."""
    rng = np.random.default_rng(seed)
    rows = num_states * NUM_ACTIONS
    width = min(successors, num_states)
    columns = rng.integers(num_states, size=(rows, width))
    probability = rng.random((rows, width))
    probability /= probability.sum(axis=1, keepdims=True)
    matrix = sparse.csr_array((probability.ravel(), columns.ravel(), np.arange(0, rows * width + 1, width)),
                              shape=(rows, num_states))
    matrix.sum_duplicates()  # a next state drawn twice in a row gets both probabilities
    return matrix, rng.random((num_states, NUM_ACTIONS))


def best_time(solve, repeats: int, budget: float = 10.0):
    """Best wall time of ``solve()`` over ``repeats`` runs (fewer once ``budget`` seconds are spent)."""
    best, result, spent = float('inf'), None, 0.0
    for _ in range(repeats):
        start = time.perf_counter()
        result = solve()
        elapsed = time.perf_counter() - start
        best, spent = min(best, elapsed), spent + elapsed
        if spent > budget:
            break
    return best, result


def toolbox_times(per_action, reward: np.ndarray, gamma: float, epsilon: float, repeats: int):
    """Best (run, constructor + run) times of pymdptoolbox's ValueIteration, and the last solver."""
    best_run, best_total, solver, spent = float('inf'), float('inf'), None, 0.0
    for _ in range(repeats):
        start = time.perf_counter()
        solver = mdptoolbox.mdp.ValueIteration(per_action, reward, gamma, epsilon=epsilon, max_iter=100_000)
        built = time.perf_counter()
        solver.run()
        done = time.perf_counter()
        best_run, best_total = min(best_run, done - built), min(best_total, done - start)
        spent += done - start
        if spent > 10.0:
            break
    return best_run, best_total, solver


def compare(num_states: int, storage: str, args: argparse.Namespace) -> dict:
    flat, reward = random_mdp(num_states, args.successors, args.seed + num_states)
    if storage == 'dense':
        flat = flat.toarray()
        per_action = np.stack([flat[action::NUM_ACTIONS] for action in range(NUM_ACTIONS)])
    else:
        per_action = tuple(sparse.csr_matrix(flat[action::NUM_ACTIONS]) for action in range(NUM_ACTIONS))
    gamma, epsilon = args.gamma, args.epsilon
    toolbox_run, toolbox_total, solver = toolbox_times(per_action, reward, gamma, epsilon, args.repeats)
    threshold = epsilon * (1 - gamma) / gamma
    ours_time, ours = best_time(lambda: value_iteration(
        flat, reward, gamma, tolerance=threshold, max_iterations=solver.max_iter, stopping='span',
    ), args.repeats)
    difference = float(np.max(np.abs(ours.values - np.asarray(solver.V))))
    same_policy = bool(np.array_equal(np.argmax(ours.q_values, axis=1), np.asarray(solver.policy)))
    return {
        'states': num_states, 'actions': NUM_ACTIONS, 'storage': storage, 'nonzeros': int(np.count_nonzero(flat))
        if storage == 'dense' else int(flat.nnz),
        'iterations': {'ours': ours.iterations, 'pymdptoolbox': solver.iter},
        'seconds': {'ours': ours_time, 'pymdptoolbox_run': toolbox_run, 'pymdptoolbox_total': toolbox_total},
        'speedup': {'run': toolbox_run / ours_time, 'total': toolbox_total / ours_time},
        'max_value_difference': difference, 'same_policy': same_policy,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--sizes', type=int, nargs='+', default=[100, 1_000, 10_000])
    parser.add_argument('--dense-up-to', type=int, default=1_000, help='also solve dense T up to this many states')
    parser.add_argument('--successors', type=int, default=10, help='next states per state-action pair')
    parser.add_argument('--gamma', type=float, default=0.95)
    parser.add_argument('--epsilon', type=float, default=1e-8, help="pymdptoolbox's epsilon")
    parser.add_argument('--repeats', type=int, default=5)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--output', type=Path, default=RESULTS)
    args = parser.parse_args()
    cases = []
    for num_states in args.sizes:
        for storage in (('sparse', 'dense') if num_states <= args.dense_up_to else ('sparse',)):
            case = compare(num_states, storage, args)
            cases.append(case)
            print(f"{num_states:>6} states {storage:>6}: ours {case['seconds']['ours'] * 1e3:8.2f} ms, "
                  f"pymdptoolbox run {case['seconds']['pymdptoolbox_run'] * 1e3:8.2f} ms "
                  f"(total {case['seconds']['pymdptoolbox_total'] * 1e3:8.2f} ms), "
                  f"speedup {case['speedup']['run']:5.1f}x run / {case['speedup']['total']:6.1f}x total, "
                  f"{case['iterations']['ours']} sweeps, |dV| {case['max_value_difference']:.1e}")
    document = {
        'benchmark': 'value iteration, rl_agent.algorithms.planning vs pymdptoolbox ValueIteration',
        'settings': {'gamma': args.gamma, 'epsilon': args.epsilon, 'span_threshold':
                     args.epsilon * (1 - args.gamma) / args.gamma, 'successors': args.successors,
                     'repeats': args.repeats, 'seed': args.seed},
        'versions': {'python': platform.python_version(), 'numpy': np.__version__, 'scipy': scipy.__version__,
                     'pymdptoolbox': importlib.metadata.version('pymdptoolbox')},
        'machine': {'processor': platform.machine(), 'cpus': os.cpu_count(),
                    'load_average_1_5_15_min': [round(load, 2) for load in os.getloadavg()]},
        'cases': cases,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(document, indent=2) + '\n')
    print(f'wrote {args.output}')


if __name__ == '__main__':
    main()
