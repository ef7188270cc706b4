"""The main job (`make demo`): a real closed-loop training through ROS 2, then a short report.

env_sim (FrozenLake-v1 4x4 slippery, 64 envs in one node) and the Q-learning
learner run as two processes over DDS on an isolated local domain. The report
gives episodes, env steps per second, and the learned greedy policy's exact
value from the start state next to the optimum (value iteration on the
env's true model). Artefacts go to ``runs/demo/``.
"""

from __future__ import annotations

import argparse
import os
import random
import sys
import time
from pathlib import Path

from rl_agent.algorithms.planning import evaluate_policy, greedy, start_value, value_iteration
from rl_agent.policy_file import load_arrays
from rl_agent.processes import NodeProcess
from rl_env_sim.envs import make_env

__all__ = ['main']

ENV = 'FrozenLake-v1'
GAMMA = 0.99


def demo_environment() -> dict[str, str]:
    """Keep the demo's DDS traffic on this machine, on a domain of its own unless one is set."""
    environment = dict(os.environ)
    environment.setdefault('ROS_DOMAIN_ID', str(random.randint(1, 100)))
    environment.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    environment.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    environment['PYTHONUNBUFFERED'] = '1'
    return environment


def exact_report(q_values) -> tuple[float, float]:
    model = make_env(ENV, 1).model
    transition, reward = model.transition_matrix(), model.expected_reward()
    optimal = start_value(value_iteration(transition, reward, GAMMA).values, model.initial)
    learned = start_value(evaluate_policy(transition, reward, greedy(q_values), GAMMA), model.initial)
    return learned, optimal


def train_online(out: Path, environment: dict[str, str], num_envs: int, steps: int) -> Path:
    """Run env_sim and learner until the learner has trained for ``steps`` env steps."""
    policy = out / 'q_table'
    nodes = [
        NodeProcess.node('env_sim', {'env': ENV, 'num_envs': num_envs, 'seed': 0}, environment, out),
        NodeProcess.node('learner', {
            'policy_path': str(policy), 'max_steps': steps, 'exit_when_done': True, 'gamma': GAMMA,
            'epsilon_decay_steps': steps // 4, 'seed': 0, 'resume': False,
        }, environment, out),
    ]
    try:
        nodes[1].wait_for(r'training done after \d+ steps', timeout=600)
        nodes[1].process.wait(timeout=10)
    finally:
        for node in reversed(nodes):
            node.stop()
    return policy


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--out', type=Path, default=Path('runs/demo'))
    parser.add_argument('--num-envs', type=int, default=64)
    parser.add_argument('--steps', type=int, default=200_000)
    options = parser.parse_args(argv)
    options.out.mkdir(parents=True, exist_ok=True)
    environment = demo_environment()
    print(f'training Q-learning on {ENV} x{options.num_envs} through ROS 2 '
          f'(domain {environment["ROS_DOMAIN_ID"]}), logs in {options.out}/', flush=True)
    started = time.monotonic()
    policy = train_online(options.out, environment, options.num_envs, options.steps)
    arrays, metadata = load_arrays(policy)
    learned, optimal = exact_report(arrays['q_values'])
    rate = metadata['env_steps'] / metadata['wall_seconds']
    print()
    print(f'{"online Q-learning (ROS 2)":<28} {ENV}, gamma {GAMMA}')
    print(f'{"episodes":<28} {metadata["episodes"]}')
    print(f'{"env steps":<28} {metadata["env_steps"]} ({rate:,.0f} steps/s in the closed loop)')
    print(f'{"learned start value":<28} {learned:.4f}')
    print(f'{"optimal start value":<28} {optimal:.4f} ({100 * learned / optimal:.1f}% of optimal)')
    print(f'{"policy":<28} {policy}.npz')
    print(f'{"wall time":<28} {time.monotonic() - started:.1f} s')
    return 0 if learned >= 0.95 * optimal else 1


if __name__ == '__main__':
    sys.exit(main())
