"""Closed-loop throughput: env_sim <-> learner against a bare rclpy ping-pong, side by side.

For each num_envs, the bare ping-pong sends a Float64MultiArray of the size of
one step message and answers it with one of the size of one action message,
between two processes, with the same QoS (reliable, volatile, depth 100) and
the same executor loop (EventsExecutor, spin_once) as the nodes. Our loop is
the real env_sim (FrozenLake-v1) and learner (Q-learning) processes; its rate
is the learner's env steps over the time from its first step to max_steps.
Then, with py-spy installed (``make bench`` installs it), a second run of the same two nodes is sampled
for ``--profile-seconds`` (``bench/spy_shares.py``), so the rate above is measured unsampled: each
side's wall time in shares (waiting in the executor, publish, decode and checks, pairing and learning,
act or env step, encode, other) with its process's CPU share (all threads, a core = 1) meanwhile.
Not a test: prints the ratios and the shares and writes bench/results/closed_loop.json.
"""

from __future__ import annotations

import argparse
import array
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from spy_shares import LEGEND, py_spy, record, shares  # noqa: E402

from msg_bridge.codec import ACTION_COLUMNS, STEP_COLUMNS  # noqa: E402
from msg_bridge.contract import ACTION_TRAILING  # noqa: E402
from rl_agent.policy_file import load_arrays  # noqa: E402
from rl_agent.processes import NodeProcess, cpu_seconds, local_ros_environment  # noqa: E402

ENV = 'FrozenLake-v1'
STEP_WIDTH = len(STEP_COLUMNS) + 2  # action[1] + obs[1]
ACTION_WIDTH = len(ACTION_COLUMNS) + 1 + len(ACTION_TRAILING)  # action[1], propensity, exploration


def ping_pong(role: str, num_envs: int, seconds: float) -> None:
    """One side of the bare ping-pong; the 'ping' side prints round trips per second."""
    import rclpy
    from rclpy.experimental import EventsExecutor
    from std_msgs.msg import Float64MultiArray

    from msg_bridge.topics import stream_qos

    rclpy.init()
    node = rclpy.create_node(f'bare_{role}')
    out_size, out_topic, in_topic = (
        (num_envs * STEP_WIDTH, 'bare_step', 'bare_action') if role == 'ping'
        else (num_envs * ACTION_WIDTH, 'bare_action', 'bare_step')
    )
    publisher = node.create_publisher(Float64MultiArray, out_topic, stream_qos())
    outgoing = Float64MultiArray()
    outgoing.data = array.array('d', bytes(8 * out_size))
    count = [0]

    def answer(msg: Float64MultiArray) -> None:
        count[0] += 1
        publisher.publish(outgoing)

    node.create_subscription(Float64MultiArray, in_topic, answer, stream_qos())
    executor = EventsExecutor()
    executor.add_node(node)
    deadline = time.monotonic() + seconds + 20
    if role == 'ping':
        while publisher.get_subscription_count() == 0 or node.count_publishers(in_topic) == 0:
            executor.spin_once(timeout_sec=0.05)
        publisher.publish(outgoing)
        warm_until = time.monotonic() + 1.0
        while time.monotonic() < warm_until:
            executor.spin_once(timeout_sec=0.1)
        start, before = time.monotonic(), count[0]
        while time.monotonic() - start < seconds:
            executor.spin_once(timeout_sec=0.1)
        print(json.dumps({'round_trips_per_s': (count[0] - before) / (time.monotonic() - start)}), flush=True)
    else:
        while time.monotonic() < deadline and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    node.destroy_node()
    rclpy.try_shutdown()


def bare_rate(num_envs: int, seconds: float, out: Path) -> float:
    env = local_ros_environment(fresh_domain=True)
    script = [sys.executable, __file__, '--role']
    pong = NodeProcess([*script, 'pong', '--num-envs', str(num_envs), '--seconds', str(seconds)], env,
                       out / f'pong_{num_envs}.log')
    ping = NodeProcess([*script, 'ping', '--num-envs', str(num_envs), '--seconds', str(seconds)], env,
                       out / f'ping_{num_envs}.log')
    try:
        match = ping.wait_for(r'\{"round_trips_per_s": ([\d.]+)\}', timeout=seconds + 60)
        return float(match.group(1)) * num_envs
    finally:
        ping.stop()
        pong.stop()


def loop_rate(num_envs: int, seconds: float, guess: float, out: Path) -> float:
    """Env steps/s of env_sim + learner, sized to run about ``seconds``."""
    env = local_ros_environment(fresh_domain=True)
    steps = max(int(guess * seconds), num_envs * 50)
    policy = out / f'q_{num_envs}'
    nodes = loop_nodes(num_envs, env, out, {'policy_path': str(policy), 'max_steps': steps, 'exit_when_done': True,
                                            'resume': False})
    try:
        nodes[1].wait_for(r'training done', timeout=seconds * 20 + 60)
        nodes[1].process.wait(timeout=10)
    finally:
        for node in reversed(nodes):
            node.stop()
    _, metadata = load_arrays(policy)
    return metadata['env_steps'] / metadata['train_seconds']


def loop_nodes(num_envs: int, env: dict[str, str], out: Path, learner: dict) -> list[NodeProcess]:
    return [NodeProcess.node('env_sim', {'env': ENV, 'num_envs': num_envs}, env, out),
            NodeProcess.node('learner', {'log_every': 10**9, **learner}, env, out)]


def process_cpu(pid: int) -> tuple[float, float]:
    """The CPU seconds of a process, all threads, and of its main thread."""
    return cpu_seconds(pid), cpu_seconds(pid, thread=pid)


def side_shares(num_envs: int, seconds: float, out: Path) -> dict:
    """py-spy shares of env_sim and the learner over ``seconds`` of a run of their own, once it is training."""
    nodes = loop_nodes(num_envs, local_ros_environment(fresh_domain=True), out, {})
    try:
        nodes[1].wait_for(r'train: ', timeout=60)
        time.sleep(0.5)  # the first answers, matching, the first allocations
        pids = {'env_sim': nodes[0].process.pid, 'learner': nodes[1].process.pid}
        cpu, start = {name: process_cpu(pid) for name, pid in pids.items()}, time.monotonic()
        (out / f'spy_{num_envs}').mkdir(exist_ok=True)
        paths = record(pids, seconds, out / f'spy_{num_envs}')
        elapsed = time.monotonic() - start
        return {name: {**shares(paths[name]), **cpu_shares(cpu[name], process_cpu(pid), elapsed)}
                for name, pid in pids.items()}
    finally:
        for node in reversed(nodes):
            node.stop()


def cpu_shares(before: tuple[float, float], after: tuple[float, float], elapsed: float) -> dict[str, float]:
    return {'cpu': round((after[0] - before[0]) / elapsed, 2),
            'main_thread_cpu': round((after[1] - before[1]) / elapsed, 2)}


def shares_line(side: str, row: dict) -> str:
    return (f'    {side:>7}: ' + '  '.join(f'{kind} {row[kind]:.0%}' for kind in LEGEND)
            + f'  (cpu {row["cpu"]:.2f}, main thread {row["main_thread_cpu"]:.2f})')


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--role', choices=('ping', 'pong'))
    parser.add_argument('--num-envs', type=int, nargs='+', default=[1, 64, 1024])
    parser.add_argument('--seconds', type=float, default=5.0)
    parser.add_argument('--out', type=Path, default=ROOT / 'bench' / 'results')
    parser.add_argument('--profile-seconds', type=float, default=2.0,
                        help='py-spy window per num_envs for the per-side shares (0: none)')
    options = parser.parse_args()
    if options.role:
        ping_pong(options.role, options.num_envs[0], options.seconds)
        return 0
    logs = options.out / 'closed_loop_logs'
    logs.mkdir(parents=True, exist_ok=True)
    profiled = options.profile_seconds > 0 and py_spy() is not None
    results = []
    for num_envs in options.num_envs:
        bare = bare_rate(num_envs, options.seconds, logs)
        ours = loop_rate(num_envs, options.seconds, bare, logs)
        row = {'num_envs': num_envs, 'bare_env_steps_per_s': round(bare), 'loop_env_steps_per_s': round(ours),
               'ratio': round(ours / bare, 3)}
        results.append(row)
        print(f'num_envs {num_envs:>5}: bare ping-pong {bare:>11,.0f} env-steps/s   '
              f'env_sim<->learner {ours:>11,.0f} env-steps/s   ratio {ours / bare:.2f}', flush=True)
        if profiled:
            row['shares'] = side_shares(num_envs, options.profile_seconds, logs)
            for side in ('env_sim', 'learner'):
                print(shares_line(side, row['shares'][side]), flush=True)
    report = {'benchmark': 'closed_loop', 'env': ENV, 'executor': 'EventsExecutor (spin_once loop)',
              'seconds_per_run': options.seconds, 'results': results,
              'shares': ({'py_spy_seconds': options.profile_seconds, 'sampling': 'py-spy record --nonblocking --idle, '
                          '200 Hz, of a run of its own', 'kinds': LEGEND,
                          'cpu': 'the process\'s CPU time (all threads) over the window, a core = 1',
                          'main_thread_cpu': 'the same of its main thread, which runs the executor and every '
                                             'callback: on a loaded machine py-spy samples it less often while it '
                                             'runs, so where its CPU share is well above the non-executor shares, '
                                             'the callbacks took more than the shares say'}
                         if profiled else 'none: py-spy is not installed (make bench installs it) or '
                         '--profile-seconds 0')}
    (options.out / 'closed_loop.json').write_text(json.dumps(report, indent=2) + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
