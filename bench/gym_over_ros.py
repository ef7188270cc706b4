"""Gymnasium agents over ROS: env steps/s of one agent loop through RosVectorEnv against in-process Gymnasium.

Why: ``rl_agent.gym_env.RosVectorEnv`` lets a Gymnasium agent drive an env node in another
process. What that costs is the question here: the same agent loop (a fixed uniformly random
policy, actions drawn per step from a seeded numpy Generator, the same stream for both) runs
CartPole-v1 at N = 1, 8 and 64 envs through

- Gymnasium's own vector env in this process,
  ``gymnasium.make_vec('CartPole-v1', num_envs=N, vectorization_mode='sync')``, and
- ``RosVectorEnv`` over a real env_sim node process (``env_sim -p env:=CartPole-v1 -p num_envs:=N``),
  on a DDS domain of its own (``ROS_DOMAIN_ID`` claimed on this machine,
  ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, set for this process too).

Each measurement resets with the same seed, warms up for ``WARMUP_SECONDS`` and then counts env
steps (N per vector step) in a fixed wall-clock window of ``--seconds``. The two loops alternate
for ``--rounds`` rounds per N (the machine is noisy: a ratio is only read from measurements side
by side) and the median of each is reported, with their ratio and the CPU share of env_sim and of
this process during the over-ROS windows. The issue's goal: over ROS at 64 envs, at least 0.5 of
in-process steps/s for this fixed policy. Then SB3 PPO learns CartPole at 8 and 64 envs over SB3's
own in-process ``DummyVecEnv`` and over ROS (``rl_agent.sb3_vec_env``), its env steps/s side by side
the same way (goal: 0.8, the agent's own compute dominating). env_sim is always stopped (SIGINT, then
SIGKILL).

Run: ``.venv/bin/python bench/gym_over_ros.py`` (about 3 min on a 2-core machine;
``--seconds 1 --rounds 1`` for a quick check). Not a test: prints a table and writes
bench/results/gym_over_ros.json (env_sim's logs go to bench/results/gym_over_ros_logs/).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rl_agent.gym_env import RosVectorEnv  # noqa: E402
from rl_agent.processes import NodeProcess, claim_domain, cpu_seconds, release_domain  # noqa: E402

ENV = 'CartPole-v1'
SEED = 7
WARMUP_SECONDS = 0.5
GOAL_AT_64 = 0.5
PPO_GOAL = 0.8
ROS_KEYS = ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE', 'RMW_IMPLEMENTATION')


def ros_environment(domain: int) -> dict[str, str]:
    """The env node's environment, as the tests make it: its own domain, loopback discovery only."""
    environment = dict(os.environ)
    environment.update({'ROS_DOMAIN_ID': str(domain), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
                        'RMW_IMPLEMENTATION': 'rmw_fastrtps_cpp', 'PYTHONUNBUFFERED': '1',
                        'RCUTILS_LOGGING_BUFFERED_STREAM': '0'})
    environment.pop('ROS_STATIC_PEERS', None)
    return environment


def join_domain(environment: dict[str, str]) -> None:
    """This process's rclpy context (made by RosVectorEnv) reads the domain from os.environ."""
    os.environ.update({key: environment[key] for key in ROS_KEYS})
    os.environ.pop('ROS_STATIC_PEERS', None)



def agent_rate(env: gym.vector.VectorEnv, seconds: float) -> float:
    """Env steps/s of the random policy on ``env`` over a ``seconds`` window, after a warm-up."""
    num_envs = env.num_envs
    rng = np.random.default_rng(SEED)
    env.reset(seed=SEED)

    def run(window: float) -> tuple[int, float]:
        steps, start = 0, time.perf_counter()
        while (elapsed := time.perf_counter() - start) < window:
            env.step(rng.integers(2, size=num_envs))
            steps += 1
        return steps, elapsed

    run(WARMUP_SECONDS)
    steps, elapsed = run(seconds)
    return steps * num_envs / elapsed


def ppo_rate(env, seconds: float) -> float:
    """Env steps/s of SB3 PPO learning on ``env`` (an SB3 VecEnv) for about ``seconds``, after a warm-up.

    The settings test_sb3_over_ros trains with (rl-zoo's for CartPole, constant rates).
    """
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger

    torch.set_num_threads(1)
    model = PPO('MlpPolicy', env, n_steps=32, batch_size=min(256, 32 * env.num_envs), n_epochs=20,
                gae_lambda=0.8, gamma=0.98, ent_coef=0.0, learning_rate=0.001, seed=SEED, device='cpu')
    model.set_logger(Logger(None, []))  # SB3 would make a log folder in /tmp at each learn() call
    chunk = 32 * env.num_envs
    model.learn(chunk)  # warm-up: the first rollout and update
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        model.learn(chunk, reset_num_timesteps=False)
        steps += chunk
    return steps / (time.perf_counter() - start)


def compare_ppo(num_envs: int, seconds: float, rounds: int, logs: Path) -> dict:
    """SB3 PPO's learning rate in env steps/s over SB3's in-process DummyVecEnv and over ROS, alternating."""
    from stable_baselines3.common.env_util import make_vec_env

    from rl_agent.sb3_vec_env import RosSb3VecEnv

    domain = claim_domain()
    environment = ros_environment(domain)
    join_domain(environment)
    local = make_vec_env(ENV, n_envs=num_envs, seed=SEED)
    node = NodeProcess.node('env_sim', {'env': ENV, 'num_envs': num_envs, 'seed': SEED}, environment, logs)
    remote = None
    try:
        node.wait_for('serving', timeout=60)
        remote = RosSb3VecEnv(RosVectorEnv(timeout=30))
        in_process, over_ros = [], []
        for _ in range(rounds):
            in_process.append(ppo_rate(local, seconds))
            over_ros.append(ppo_rate(remote, seconds))
    finally:
        if remote is not None:
            remote.close()
        node.stop()
        local.close()
        release_domain(domain)
    here, there = statistics.median(in_process), statistics.median(over_ros)
    return {'agent': 'sb3_ppo', 'num_envs': num_envs, 'in_process_steps_per_s': round(here),
            'over_ros_steps_per_s': round(there), 'ratio': round(there / here, 3),
            'in_process_rounds': [round(r) for r in in_process], 'over_ros_rounds': [round(r) for r in over_ros]}


def with_cpu(measure: Callable[[], float], pid: int) -> tuple[float, float, float]:
    """``measure()`` with the CPU shares (of a core) of process ``pid`` and of this process meanwhile."""
    theirs, ours, start = cpu_seconds(pid), time.process_time(), time.monotonic()
    rate = measure()
    elapsed = time.monotonic() - start
    return rate, (cpu_seconds(pid) - theirs) / elapsed, (time.process_time() - ours) / elapsed


def compare(num_envs: int, seconds: float, rounds: int, logs: Path) -> dict:
    """In-process and over-ROS rates at ``num_envs``, alternating for ``rounds`` rounds."""
    domain = claim_domain()
    environment = ros_environment(domain)
    join_domain(environment)
    local = gym.make_vec(ENV, num_envs=num_envs, vectorization_mode='sync')
    node = NodeProcess.node('env_sim', {'env': ENV, 'num_envs': num_envs, 'seed': SEED}, environment, logs)
    remote = None
    try:
        node.wait_for('serving', timeout=60)
        remote = RosVectorEnv(timeout=30)
        in_process, over_ros, env_cpu, agent_cpu = [], [], [], []
        for _ in range(rounds):
            in_process.append(agent_rate(local, seconds))
            rate, theirs, ours = with_cpu(lambda: agent_rate(remote, seconds), node.process.pid)
            over_ros.append(rate)
            env_cpu.append(theirs)
            agent_cpu.append(ours)
    finally:
        if remote is not None:
            remote.close()
        node.stop()
        local.close()
        release_domain(domain)
    here, there = statistics.median(in_process), statistics.median(over_ros)
    return {'agent': 'random', 'num_envs': num_envs, 'in_process_steps_per_s': round(here),
            'over_ros_steps_per_s': round(there),
            'ratio': round(there / here, 3), 'in_process_rounds': [round(r) for r in in_process],
            'over_ros_rounds': [round(r) for r in over_ros],
            'env_sim_cpu': round(statistics.median(env_cpu), 2), 'agent_cpu': round(statistics.median(agent_cpu), 2)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--num-envs', type=int, nargs='+', default=[1, 8, 64])
    parser.add_argument('--ppo-num-envs', type=int, nargs='*', default=[8, 64], help='SB3 PPO learning, [] for none')
    parser.add_argument('--seconds', type=float, default=3.0, help='timed window per measurement')
    parser.add_argument('--rounds', type=int, default=3, help='alternating measurements per num_envs')
    parser.add_argument('--out', type=Path, default=ROOT / 'bench' / 'results')
    parser.add_argument('--note', default='', help='written into the JSON, e.g. what else loaded the machine')
    options = parser.parse_args()
    logs = options.out / 'gym_over_ros_logs'
    logs.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()
    rows = []
    for num_envs in options.num_envs:
        row = compare(num_envs, options.seconds, options.rounds, logs)
        rows.append(row)
        print(f'random   num_envs {num_envs:>3}: in-process {row["in_process_steps_per_s"]:>9,} env-steps/s   '
              f'over ROS {row["over_ros_steps_per_s"]:>9,} env-steps/s   ratio {row["ratio"]:.2f}   '
              f'(env_sim CPU {row["env_sim_cpu"]:.0%}, agent CPU {row["agent_cpu"]:.0%})', flush=True)
    for num_envs in options.ppo_num_envs:
        row = compare_ppo(num_envs, options.seconds * 2, options.rounds, logs)
        rows.append(row)
        print(f'SB3 PPO  num_envs {num_envs:>3}: in-process {row["in_process_steps_per_s"]:>9,} env-steps/s   '
              f'over ROS {row["over_ros_steps_per_s"]:>9,} env-steps/s   ratio {row["ratio"]:.2f}', flush=True)
    report = {'benchmark': 'gym_over_ros', 'env': ENV, 'policy': f'uniform random, default_rng({SEED})',
              'in_process': "gymnasium.make_vec(vectorization_mode='sync')",
              'over_ros': 'rl_agent.gym_env.RosVectorEnv <-> env_sim process',
              'seconds_per_measurement': options.seconds, 'rounds': options.rounds,
              'goal': f'ratio >= {GOAL_AT_64} at 64 envs for the random policy, >= {PPO_GOAL} for SB3 PPO',
              'cores': os.cpu_count(),
              'load_average_at_start': [round(x, 2) for x in load],
              'load_average_at_end': [round(x, 2) for x in os.getloadavg()], 'note': options.note, 'results': rows}
    (options.out / 'gym_over_ros.json').write_text(json.dumps(report, indent=2) + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
