"""Run every benchmark in bench/ and print one table of their headline ratios (``make bench``).

Why: each benchmark measures ours against a reference side by side and writes
bench/results/<name>.json, but reading fourteen files to see where the project stands is
slow. This runs each script as its own process (so one failing or hanging does not stop
the rest: it gets a time limit, then SIGINT and SIGKILL for its whole process group),
keeps each one's output in bench/results/run_all_logs/<name>.log, then reads the JSON files
it rewrote and prints one table: what is compared, the headline ratio(s) of ours against
the reference, the goal where the JSON states one, and the wall time. The same rows go to
bench/results/summary.json. A failed benchmark's row has its exit status and the tail of
its output; the exit status of this script is 1 if any failed.

``make_bags.py`` is not run: it regenerates the small bags shipped in bags/ rather than
measuring anything, and no benchmark reads them. Every benchmark runs with its defaults
(about 50 minutes in all on 2 busy cores).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

BENCH = Path(__file__).resolve().parent
RESULTS = BENCH / 'results'
LOGS = RESULTS / 'run_all_logs'


def _x(value: float) -> str:
    return f'{value:.2f}x' if value < 10 else f'{value:.0f}x'


def closed_loop(d: dict) -> str:
    return ', '.join(f'{r["num_envs"]} envs {r["ratio"]:.2f}' for r in d['results'])


def scale_out(d: dict) -> str:
    return ', '.join(f'{r["env_nodes"]} nodes {r["speedup"]:.2f}x' for r in d['results'])


def planning(d: dict) -> str:
    return ', '.join(f'{c["states"]:,} {c["storage"]} {_x(c["speedup"]["run"])}' for c in d['cases'])


def replay(d: dict) -> str:
    p, ros = d['in_process'], d['over_ros']
    return (f'add {p["add_transitions_per_s"] / 1e6:.1f}M/s, sample {p["sample_transitions_per_s"] / 1e6:.1f}M/s, '
            f'memory {p["resident_over_raw"]:.2f}x raw; over ROS '
            f'{ros["in_flight_1"]["transitions_per_s"] / 1e3:.0f}k/s (1 in flight), '
            f'{ros["in_flight_16"]["transitions_per_s"] / 1e3:.0f}k/s (16)')


def bags(d: dict) -> str:
    reads = ', '.join(f'{r["num_envs"]}-row messages {_x(r["fast_vs_mcap_ros2"])} mcap_ros2, '
                      f'{_x(r["fast_vs_rosbags"])} rosbags' for r in d['read'])
    dropped = sum(r['dropped_step_rows'] for r in d['record'])
    return f'fast path: {reads}; recorder dropped {dropped} rows'


def fitted_q(d: dict) -> str:
    parts = []
    for case in d['cases']:
        ours, theirs = case['ours'], case.get('mushroom_rl', {})
        value = next(k for k in ours if k in ('mc/mean_return', 'exact/start_value'))
        size = f'{case["env"]} {case["transitions"] / 1e3:.0f}k'
        if 'seconds_per_iteration' not in theirs:
            parts.append(f'{size} ours alone {ours["seconds_per_iteration"]:.2f} s/it, value {ours[value]:.3g}')
            continue
        mine = []
        for label in ('ours', 'ours_hist'):
            if label in case:
                versus = case.get(f'{label}_vs_mushroom_rl', {})
                speed = theirs['seconds_per_iteration'] / case[label]['seconds_per_iteration']
                mine.append(f'{label} {_x(speed)} value {case[label].get(value, float("nan")):.3g}'
                            + ('' if versus.get('goal_met', True) else ' (goal not met)'))
        shown = f'{theirs[value]:.3g}' if value in theirs else 'none (did not finish)'
        parts.append(f'{size}: ' + ', '.join(mine) + f' vs value {shown}')
    return '; '.join(parts)


def spec(d: dict) -> str:
    return f'{_x(d["speedup_extract"])} ({d["spec_extract_seconds"]:.2f} s vs {d["mcap_ros2_pick_seconds"]:.1f} s)'


def fuzz_step_size(d: dict) -> str:
    return '; '.join(f'{s["setting"]}: min {s["min"]:.3f}, {s["seeds_at_threshold"]}/{s["seeds"]} >= {d["threshold"]}'
                     for s in d['settings'])


def fault_training(d: dict) -> str:
    return '; '.join(f'{s["name"]}: min {s["min"]:.3f}, {s["seeds_at_threshold"]}/{s["seeds"]} >= {d["threshold"]}'
                     for s in d['settings'])


def gym_over_ros(d: dict) -> str:
    return ', '.join(f'{r.get("agent", "random")} {r["num_envs"]} envs {r["ratio"]:.2f}' for r in d['results'])


def bandit_curve(d: dict) -> str:
    testbed = ', '.join(f'{k} {v["last_100_mean_reward"]:.2f}' for k, v in d['testbed'].items())
    contextual = ', '.join(f'{k} {v["last_100_mean_reward"]:.2f}' for k, v in d['contextual'].items())
    return f'last-100 mean reward: testbed {testbed}; contextual {contextual}'


def gaussian_pendulum(d: dict) -> str:
    means = ', '.join(f'{k} {v["mean_policy_return_mean"]:.0f}' for k, v in d['estimators'].items())
    return f'mean policy return {means} vs random {d["random_policy_return"]:.0f}'


def offline_peers(d: dict) -> str:
    parts = []
    for case in d['cases']:
        key = 'exact/start_value' if 'exact/start_value' in case['ours_extra_trees'] else 'mc/mean_return'
        fits = [(label.removeprefix('d3rlpy_').removeprefix('ours_'), fit) for label, fit in case.items()
                if label.startswith(('ours_', 'd3rlpy_'))]
        parts.append(f'{case["env"]} ' + ', '.join(f'{label} {fit[key]:.3g} in {fit["seconds"]:.0f} s'
                                                   for label, fit in fits))
    return '; '.join(parts)


def learner_step(d: dict) -> str:
    return ', '.join(f'{r["num_envs"]} envs {r["us_per_message"]:.0f} us' for r in d['results'])


def goal(d: dict) -> str:
    if 'goal' in d:
        return str(d['goal'])
    met = d.get('goals_met', {})
    return ', '.join(f'{k}: {"met" if v else "NOT met"}' for k, v in met.items())


# (script, what is compared, headline of its JSON); cheap in-process ones first, then those over DDS
BENCHMARKS: list[tuple[str, str, Callable[[dict], str]]] = [
    ('planning', 'value iteration vs pymdptoolbox run(), speedup by states and storage', planning),
    ('fitted_q', "fitted-Q vs MushroomRL's FQI, s/iteration", fitted_q),
    ('offline_peers', 'fitted-Q vs d3rlpy DiscreteCQL and NFQ from bag to-d3rlpy, policy value and fit s',
     offline_peers),
    ('spec', 'dataset-spec extraction vs mcap_ros2 + Python picking, 1M messages', spec),
    ('bags', '1M-step bag read vs mcap_ros2 and rosbags, messages/s; recorder over ROS', bags),
    ('replay', 'replay store in-process and over ROS (no reference)', replay),
    ('fuzz_step_size', 'Q-learning with replay, start value / optimal, 40 seeds', fuzz_step_size),
    ('fault_training', "the kill -9 test's Q-learning, start value / optimal, 200 seeds", fault_training),
    ('bandit_curve', '10-armed testbed, 2000 x 1000 (no reference)', bandit_curve),
    ('gaussian_pendulum', 'Gaussian policy search on Pendulum-v1 vs random torques', gaussian_pendulum),
    ('learner_step', "the learner node's Python per step message, in-process (no reference)", learner_step),
    ('closed_loop', 'env_sim <-> learner vs bare rclpy ping-pong, env-steps/s ratio', closed_loop),
    ('scale_out', 'one learner fed by 1, 2, 4 env nodes, speedup over 1', scale_out),
    ('gym_over_ros', 'RosVectorEnv over env_sim vs in-process Gymnasium, env-steps/s ratio', gym_over_ros),
]


def run(name: str, timeout: float) -> tuple[str, float, str]:
    """Run bench/<name>.py in its own process group; its status ('ok', 'exit N', 'timeout'), seconds, log."""
    log = LOGS / f'{name}.log'
    start = time.monotonic()
    with log.open('w') as out:
        process = subprocess.Popen([sys.executable, str(BENCH / f'{name}.py')], cwd=BENCH.parent, stdout=out,
                                   stderr=subprocess.STDOUT, start_new_session=True)
        try:
            code = process.wait(timeout=timeout)
            status = 'ok' if code == 0 else f'exit {code}'
        except subprocess.TimeoutExpired:
            status = f'timeout after {timeout:.0f} s'
        finally:
            for sig in (signal.SIGINT, signal.SIGKILL):
                try:
                    os.killpg(process.pid, sig)  # the benchmark and every node it started
                    process.wait(timeout=10)
                except (ProcessLookupError, subprocess.TimeoutExpired):
                    pass
    return status, time.monotonic() - start, log.read_text()


def row(name: str, compared: str, headline: Callable[[dict], str], timeout: float) -> dict:
    started = time.time()
    status, seconds, output = run(name, timeout)
    entry = {'benchmark': name, 'compared': compared, 'status': status, 'seconds': round(seconds)}
    result = RESULTS / f'{name}.json'
    if status == 'ok' and (not result.exists() or result.stat().st_mtime < started):
        status = entry['status'] = f'ok but {result.name} not rewritten'
    if status != 'ok':
        entry['tail'] = output.strip().splitlines()[-8:]
        return entry
    data = json.loads(result.read_text())
    try:
        entry.update(headline=headline(data), goal=goal(data))
    except (KeyError, TypeError, ValueError, StopIteration) as error:
        entry['status'] = f'{result.name} unreadable ({type(error).__name__}: {error})'
    return entry


def table(rows: list[dict]) -> str:
    lines = ['| benchmark | compared | headline (ours vs reference) | goal | status | s |', '|---|---|---|---|---|---|']
    for r in rows:
        lines.append(f'| {r["benchmark"]} | {r["compared"]} | {r.get("headline", "")} | {r.get("goal", "")} '
                     f'| {r["status"]} | {r["seconds"]} |')
    for r in rows:
        if 'tail' in r:
            lines += ['', f'{r["benchmark"]} ({r["status"]}), last lines of {LOGS / r["benchmark"]}.log:', *r['tail']]
    return '\n'.join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('names', nargs='*', help='benchmarks to run (default: all)')
    parser.add_argument('--timeout', type=float, default=2700,
                        help='seconds per benchmark (default %(default)s: fitted_q takes up to about 30 min when busy)')
    options = parser.parse_args()
    unknown = set(options.names) - {name for name, _, _ in BENCHMARKS}
    if unknown:
        parser.error(f'unknown benchmark(s): {", ".join(sorted(unknown))}')
    LOGS.mkdir(parents=True, exist_ok=True)
    rows = []
    chosen = [b for b in BENCHMARKS if not options.names or b[0] in options.names]
    for number, (name, compared, headline) in enumerate(chosen, 1):
        print(f'[{number}/{len(chosen)}] {name} ...', end=' ', flush=True)
        rows.append(row(name, compared, headline, options.timeout))
        print(f'{rows[-1]["status"]} ({rows[-1]["seconds"]} s)', flush=True)
    (RESULTS / 'summary.json').write_text(json.dumps({'cores': os.cpu_count(), 'rows': rows}, indent=2) + '\n')
    print(table(rows))
    return 0 if all(r['status'] == 'ok' for r in rows) else 1


if __name__ == '__main__':
    sys.exit(main())
