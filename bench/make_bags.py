"""Regenerate the small bags shipped in bags/: real runs recorded by the recorder through ROS.

Each bag is env_sim + learner + recorder as separate processes over DDS (its
own domain), recording everything under /rl. A random-policy run is the
learner in train mode with epsilon fixed at 1.0; the trained-policy run first
trains Q-learning without recording, then records the learner acting greedily
(eval mode) from that table. Usage: ``.venv/bin/python bench/make_bags.py
[names...]``; an existing bag of the same name is replaced.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from msg_bridge.bags import read_steps  # noqa: E402
from msg_bridge.bags.cli import format_info  # noqa: E402
from rl_agent.processes import NodeProcess, wait_until  # noqa: E402

RANDOM = {'epsilon_start': 1.0, 'epsilon_end': 1.0}
TRAIN_STEPS = 200_000


@dataclass(frozen=True)
class BagSpec:
    name: str
    env: str
    steps: int
    num_envs: int = 64
    trained: bool = False
    algorithm: str = 'q_learning'  # the learner's (q_approx for a Box observation such as CartPole's)


BAGS = [
    BagSpec('frozenlake_random', 'FrozenLake-v1', 50_000),
    BagSpec('frozenlake_trained', 'FrozenLake-v1', 20_000, trained=True),
    BagSpec('cliffwalking_random', 'CliffWalking-v1', 50_000),
    BagSpec('taxi_random', 'Taxi-v4', 100_000),
]


def ros_environment(domain: int) -> dict[str, str]:
    env = dict(os.environ)
    env.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               RMW_IMPLEMENTATION='rmw_fastrtps_cpp', PYTHONUNBUFFERED='1')
    return env


def train(spec: BagSpec, env: dict[str, str], work: Path) -> Path:
    """A Q-table for the trained-policy run (not recorded)."""
    policy = work / f'{spec.name}_q'
    nodes = [NodeProcess.node('env_sim', {'env': spec.env, 'num_envs': spec.num_envs, 'seed': 1}, env, work)]
    try:
        nodes.append(NodeProcess.node('learner', {
            'policy_path': str(policy), 'max_steps': TRAIN_STEPS, 'epsilon_decay_steps': 50_000,
            'seed': 1, 'exit_when_done': True,
        }, env, work))
        nodes[-1].wait_for('training done', timeout=600)
        nodes[-1].process.wait(timeout=30)
    finally:
        for node in reversed(nodes):
            node.stop()
    return policy


STAGING = '.recording'
"""Where ``record`` writes a bag until it holds every step (under the output folder, so the move is a rename)."""


def learner_steps(learner: NodeProcess) -> int:
    found = re.findall(r'\bsteps=(\d+)', learner.output())  # not missing_steps=
    return int(found[-1]) if found else 0


def record(spec: BagSpec, out: Path, domain: int, work: Path) -> Path:
    env = ros_environment(domain)
    learner_parameters = {'algorithm': spec.algorithm, 'max_steps': spec.steps, 'exit_when_done': True, 'seed': 2,
                          'log_every': 50, **RANDOM}
    if spec.trained:
        learner_parameters = {'mode': 'eval', 'policy_path': str(train(spec, env, work)), 'log_every': 50}
    # Recorded into a staging folder and moved into place only once every step is in: a recording cut short
    # (a timeout, a learner that died) also closes its bag cleanly, and must never pass for the whole one.
    target, staged = out / spec.name, out / STAGING / spec.name
    if staged.exists():
        shutil.rmtree(staged)
    staged.parent.mkdir(parents=True, exist_ok=True)
    recorder = NodeProcess.node('recorder', {'output': str(staged)}, env, work)
    nodes = [recorder, NodeProcess.node('env_sim', {'env': spec.env, 'num_envs': spec.num_envs, 'seed': 2}, env,
                                        work)]
    try:
        recorder.wait_for('subscribed to /rl/env_info', timeout=60)
        recorder.wait_for('subscribed to /rl/step', timeout=60)
        learner = NodeProcess.node('learner', learner_parameters, env, work)
        nodes.append(learner)
        wait_until(lambda: learner_steps(learner) >= spec.steps or learner.process.poll() is not None, 600,
                   f'{spec.steps} steps of {spec.name} (the cut recording stays in {staged})')
        steps = learner_steps(learner)
        learner.stop()
        recorder.stop()
    finally:
        for node in reversed(nodes):
            node.stop()
    if steps < spec.steps:
        raise RuntimeError(f'{spec.name}: the learner stopped after {steps} of {spec.steps} steps; the cut recording '
                           f'stays in {staged}:\n{learner.output()[-2000:]}')
    if 'dropped step rows' not in recorder.output():
        raise RuntimeError(f'recorder of {spec.name} did not close cleanly (its bag stays in {staged}):\n'
                           f'{recorder.output()[-2000:]}')
    if target.exists():  # the bag this one replaces goes only now, with the new one whole
        shutil.rmtree(target)
    staged.rename(target)
    if not any(staged.parent.iterdir()):
        staged.parent.rmdir()
    return target


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('names', nargs='*', help='bags to make (default: all)')
    parser.add_argument('--out', type=Path, default=ROOT / 'bags')
    options = parser.parse_args()
    chosen = [spec for spec in BAGS if not options.names or spec.name in options.names]
    work = Path(tempfile.mkdtemp(prefix='make_bags_'))
    try:
        for number, spec in enumerate(chosen):
            path = record(spec, options.out, 80 + (os.getpid() + number) % 10, work)
            size = sum(f.stat().st_size for f in path.iterdir())
            print(format_info(path))
            print(f'{spec.name}: {len(read_steps(path))} step rows, {size / 1e6:.2f} MB\n', flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
