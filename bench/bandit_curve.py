"""The 10-armed testbed's learning curves, drawn for the README (docs/bandits.png).

Sutton and Barto's testbed: arm means ~ N(0, 1), unit reward noise, 2000
independent runs of 1000 pulls, here 2000 envs of ``gaussian_bandit`` stepped
together in numpy (``rl_agent.evaluation.play``, no ROS). Every
strategy plays the same 2000 problems (same env seed). The figure shows the
average reward and the share of pulls of the best arm at each step; the
contextual panel compares LinUCB with the context-free strategies on
``contextual_bandit``. Not a test: writes the PNG and
bench/results/bandit_curve.json with the numbers the README quotes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use('Agg')  # files only, no display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rl_agent.algorithms import ALGORITHMS  # noqa: E402
from rl_agent.evaluation import BanditRun, play  # noqa: E402
from rl_env_sim.envs import make_env  # noqa: E402
from rl_env_sim.session import describe_env  # noqa: E402

TESTBED = {'epsilon_greedy': 'epsilon-greedy, epsilon = 0.1', 'ucb1': 'UCB1, c = 1',
           'thompson': 'Thompson sampling, N(0, 1) prior'}
CONTEXTUAL = {'linucb': 'LinUCB, alpha = 1', 'ucb1': 'UCB1 (context-free)',
              'thompson': 'Thompson (context-free)'}


def run(algorithm: str, env_name: str, runs: int, steps: int, seed: int) -> tuple[BanditRun, float]:
    """One strategy on ``runs`` problems; returns the run and its wall time."""
    env = make_env(env_name, runs, max_episode_steps=steps)
    entry = ALGORITHMS[algorithm]
    agent = entry.build(describe_env(env), entry.config(seed=seed))
    start = time.perf_counter()
    result = play(env, agent, steps, seed)
    return result, time.perf_counter() - start


def summary(result: BanditRun, seconds: float) -> dict:
    return {
        'last_100_mean_reward': float(result.reward[-100:].mean()),
        'best_arm_share_last_100': float((result.regret[-100:] == 0).mean()),
        'cumulative_regret_per_run': float(result.regret.sum(axis=0).mean()),
        'seconds': round(seconds, 3),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--runs', type=int, default=2000)
    parser.add_argument('--steps', type=int, default=1000)
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--png', type=Path, default=ROOT / 'docs' / 'bandits.png')
    parser.add_argument('--out', type=Path, default=ROOT / 'bench' / 'results')
    options = parser.parse_args()
    figure, (reward_axis, best_axis, context_axis) = plt.subplots(1, 3, figsize=(16, 4.5))
    report = {'testbed': {}, 'contextual': {}, 'runs': options.runs, 'steps': options.steps}
    pulls = np.arange(1, options.steps + 1)
    for algorithm, label in TESTBED.items():
        result, seconds = run(algorithm, 'gaussian_bandit', options.runs, options.steps, options.seed)
        report['testbed'][algorithm] = summary(result, seconds)
        reward_axis.plot(pulls, result.reward.mean(axis=1), label=label, linewidth=0.8)
        best_axis.plot(pulls, 100 * (result.regret == 0).mean(axis=1), label=label, linewidth=0.8)
    for algorithm, label in CONTEXTUAL.items():
        result, seconds = run(algorithm, 'contextual_bandit', options.runs, options.steps, options.seed)
        report['contextual'][algorithm] = summary(result, seconds)
        context_axis.plot(pulls, result.reward.mean(axis=1), label=label, linewidth=0.8)
    titles = (f'10-armed Gaussian testbed, {options.runs} runs: average reward',
              'the same runs: % of pulls on the best arm',
              f'contextual bandit (10 arms, 5 features), {options.runs} runs: average reward')
    for axis, title, ylabel in zip((reward_axis, best_axis, context_axis), titles,
                                   ('average reward', '% best arm', 'average reward')):
        axis.set_title(title, fontsize=9)
        axis.set_xlabel('pull')
        axis.set_ylabel(ylabel)
        axis.grid(alpha=0.3)
        axis.legend(fontsize=8, loc='lower right')
    figure.tight_layout()
    options.png.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(options.png, dpi=100)
    options.out.mkdir(parents=True, exist_ok=True)
    (options.out / 'bandit_curve.json').write_text(json.dumps(report, indent=2) + '\n')
    print(json.dumps(report, indent=2))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
