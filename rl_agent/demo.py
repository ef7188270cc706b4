"""The main job (`make demo`): closed-loop training through ROS 2, recorded, then fitted-Q on the bag.

env_sim (FrozenLake-v1 4x4 slippery, 64 envs in one node), the Q-learning
learner and the recorder run as processes over DDS on an isolated local
domain; every step goes into a rosbag2 bag in ``bags/demo_run``. Then
offline fitted-Q (tabular) trains on that bag alone. The report gives
episodes, env steps per second, ``bag info`` of the recording, and the exact
start-state values of the online policy, the fitted one and the optimum
(value iteration on the env's true model). Logs and policies go to
``runs/demo/``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from msg_bridge.bags.cli import format_info
from rl_agent.algorithms.fitted_q import FittedQConfig
from rl_agent.algorithms.planning import evaluate_policy, greedy, start_value, value_iteration
from rl_agent.fitted_q_cli import load_dataset
from rl_agent.fitted_q_cli import train as fit_bag
from rl_agent.policy_file import load_arrays
from rl_agent.processes import NodeProcess, local_ros_environment
from rl_env_sim.envs import make_env

__all__ = ['main']

ENV = 'FrozenLake-v1'
GAMMA = 0.99


def exact_report(q_values) -> tuple[float, float]:
    model = make_env(ENV, 1).model
    transition, reward = model.transition_matrix(), model.expected_reward()
    optimal = start_value(value_iteration(transition, reward, GAMMA).values, model.initial)
    learned = start_value(evaluate_policy(transition, reward, greedy(q_values), GAMMA), model.initial)
    return learned, optimal


def train_online(out: Path, bag: Path, environment: dict[str, str], num_envs: int, steps: int) -> Path:
    """Run env_sim, recorder and learner until the learner has trained for ``steps`` env steps."""
    policy = out / 'q_table'
    shutil.rmtree(bag, ignore_errors=True)
    env = NodeProcess.node('env_sim', {'env': ENV, 'num_envs': num_envs, 'seed': 0}, environment, out)
    nodes = [env, NodeProcess.node('recorder', {'output': str(bag)}, environment, out)]
    try:
        nodes[1].wait_for('subscribed to /rl/step', timeout=60)  # recording before learning starts
        learner = NodeProcess.node('learner', {
            'policy_path': str(policy), 'max_steps': steps, 'exit_when_done': True, 'gamma': GAMMA,
            'epsilon_decay_steps': steps // 4, 'seed': 0, 'resume': False,
        }, environment, out)
        nodes.append(learner)
        learner.wait_for(r'training done after \d+ steps', timeout=600)
        learner.process.wait(timeout=10)
    finally:
        for node in nodes:  # env first: nothing more is sent once the recorder stops
            node.stop()
    return policy


def fit_offline(bag: Path, out: Path) -> float:
    """Tabular fitted-Q on the recorded bag alone; returns the fitted policy's exact start value."""
    summary = fit_bag(load_dataset([str(bag)]), FittedQConfig(regressor='tabular', gamma=GAMMA), out,
                      progress=False)
    return summary['sim']['value']


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--out', type=Path, default=Path('runs/demo'))
    parser.add_argument('--bag', type=Path, default=Path('bags/demo_run'))
    parser.add_argument('--num-envs', type=int, default=64)
    parser.add_argument('--steps', type=int, default=200_000)
    options = parser.parse_args(argv)
    options.out.mkdir(parents=True, exist_ok=True)
    environment = local_ros_environment()
    print(f'training Q-learning on {ENV} x{options.num_envs} through ROS 2 '
          f'(domain {environment["ROS_DOMAIN_ID"]}), logs in {options.out}/', flush=True)
    started = time.monotonic()
    policy = train_online(options.out, options.bag, environment, options.num_envs, options.steps)
    arrays, metadata = load_arrays(policy)
    learned, optimal = exact_report(arrays['q_values'])
    rate = metadata['env_steps'] / metadata['train_seconds']
    print(f'\n$ bag info {options.bag}\n{format_info(options.bag)}\n', flush=True)
    print(f'fitted-Q (tabular) on {options.bag} ...', flush=True)
    fitted = fit_offline(options.bag, options.out / 'fitted_q')
    print()
    print(f'{"env":<30} {ENV} (slippery), gamma {GAMMA}')
    print(f'{"episodes":<30} {metadata["episodes"]}')
    print(f'{"env steps":<30} {metadata["env_steps"]} ({rate:,.0f} steps/s in the closed loop)')
    print(f'{"start value, online Q-learning":<30} {learned:.4f} ({100 * learned / optimal:.1f}% of optimal)')
    print(f'{"start value, fitted-Q on bag":<30} {fitted:.4f} ({100 * fitted / optimal:.1f}% of optimal)')
    print(f'{"start value, optimal":<30} {optimal:.4f}')
    print(f'{"policies":<30} {policy}.npz, {options.out / "fitted_q"}/')
    print(f'{"wall time":<30} {time.monotonic() - started:.1f} s')
    return 0 if min(learned, fitted) >= 0.95 * optimal else 1


if __name__ == '__main__':
    sys.exit(main())
