"""Scale-out: steps/s of one learner fed by 1, 2 and 4 env_sim nodes (separate processes).

Each env node hosts 256 envs (FrozenLake-v1) on its own env index range; the
learner (Q-learning) answers them all. Alongside the rate, the CPU share of
every process over the run says where the bottleneck is: the learner's core
(near 100%), the env nodes, or the machine (all cores busy). Not a test:
prints a table and writes bench/results/scale_out.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rl_agent.policy_file import load_arrays  # noqa: E402
from rl_agent.processes import NodeProcess, cpu_seconds, local_ros_environment  # noqa: E402

ENVS_PER_NODE = 256



def run(env_nodes: int, seconds: float, out: Path) -> dict:
    ros = local_ros_environment(fresh_domain=True)
    policy = out / f'q_{env_nodes}'
    envs = [NodeProcess.node('env_sim', {'env': 'FrozenLake-v1', 'num_envs': ENVS_PER_NODE,
                                         'first_env_index': k * ENVS_PER_NODE, 'seed': k}, ros, out)
            for k in range(env_nodes)]
    learner = NodeProcess.node('learner', {'policy_path': str(policy), 'log_every': 10**9, 'resume': False},
                               ros, out)
    try:
        learner.wait_for(r'train: q_learning on ', timeout=60)
        for node in envs:
            node.wait_for('serving', timeout=30)
        warm = time.monotonic() + 2.0
        while time.monotonic() < warm:  # let discovery settle and every node join the loop
            time.sleep(0.1)
        processes = [learner, *envs]
        before = [cpu_seconds(node.process.pid) for node in processes]
        start = time.monotonic()
        time.sleep(seconds)  # the measurement window itself
        elapsed = time.monotonic() - start
        used = [cpu_seconds(node.process.pid) - b for node, b in zip(processes, before)]
    finally:
        learner.stop()
        for node in envs:
            node.stop()
    _, metadata = load_arrays(policy)
    rate = metadata['env_steps'] / metadata['train_seconds']
    shares = [round(u / elapsed, 2) for u in used]
    return {'env_nodes': env_nodes, 'env_steps_per_s': round(rate), 'learner_cpu': shares[0],
            'env_cpu': shares[1:], 'machine_cpu': round(sum(used) / elapsed, 2)}


def bottleneck(row: dict, cores: int) -> str:
    if row['learner_cpu'] >= 0.85:
        return "learner's core saturated"
    if row['machine_cpu'] >= 0.85 * cores:
        return f'all {cores} cores busy'
    return 'latency of the lockstep round trips'


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--env-nodes', type=int, nargs='+', default=[1, 2, 4])
    parser.add_argument('--seconds', type=float, default=8.0)
    parser.add_argument('--out', type=Path, default=ROOT / 'bench' / 'results')
    options = parser.parse_args()
    logs = options.out / 'scale_out_logs'
    logs.mkdir(parents=True, exist_ok=True)
    cores = os.cpu_count() or 1
    rows = []
    for count in options.env_nodes:
        row = run(count, options.seconds, logs)
        row['bottleneck'] = bottleneck(row, cores)
        row['speedup'] = round(row['env_steps_per_s'] / rows[0]['env_steps_per_s'], 2) if rows else 1.0
        rows.append(row)
        print(f'{count} env node(s) x {ENVS_PER_NODE} envs: {row["env_steps_per_s"]:>9,} env-steps/s  '
              f'speed-up {row["speedup"]:.2f}  learner CPU {row["learner_cpu"]:.0%}  '
              f'env CPU {row["env_cpu"]}  machine {row["machine_cpu"]:.2f}/{cores} cores  -> {row["bottleneck"]}',
              flush=True)
    report = {'benchmark': 'scale_out', 'envs_per_node': ENVS_PER_NODE, 'cores': cores, 'results': rows}
    (options.out / 'scale_out.json').write_text(json.dumps(report, indent=2) + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
