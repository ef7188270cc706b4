"""The learner node's cost per step message, in this process: what its Python adds to each closed-loop round trip.

Why: the closed loop (bench/closed_loop.py) runs two processes over DDS, where a round trip also waits
on the transport and the scheduler; this times only the learner's side of it. A LearnerNode (rclpy,
Q-learning, FrozenLake-v1, ``--seed``) is built in this process and fed the step messages an
``EnvSession`` of the same env produces, as the bytes env_sim sends (``msg_bridge.wire``); each answer
it publishes is read back (``accept_actions``) and offered to the env session, so the loop is the real
one with DDS taken out. Timed per message: ``on_step`` (reading, checks, pairing, learning, acting,
the answer's bytes and their publish with no subscriber, metrics) and the one read of ``finished``
the spin loop makes. It prints the microseconds a message and an env step, and a hash of the Q table
with the counts, which stay the same for a seed whatever is made faster. The env's side is timed too
(``env_us_per_message``): what env_sim's Python does per message, the step message's bytes, the
answer read from its bytes (``accept_action_bytes``, as env_sim reads it) and the env session's step.
The node publishes on a DDS domain of its own, heard by nobody. Not a test; writes bench/results/learner_step.json.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rl_agent.processes import local_ros_environment  # noqa: E402

MESSAGES = {1: 20_000, 64: 3_000, 1024: 300}


class Tap:
    """The node's action publisher, keeping the last message it sent."""

    def __init__(self, publisher) -> None:
        self.publisher, self.last = publisher, None

    def publish(self, message) -> None:
        self.last = message
        self.publisher.publish(message)


def run(num_envs: int, messages: int, seed: int) -> dict:
    from msg_bridge.codec import accept_actions, encode_env_info
    from msg_bridge.wire import accept_action_bytes, action_wire, step_wire
    from rl_agent.learner_node import LearnerNode
    from rl_env_sim.envs import make_env
    from rl_env_sim.session import EnvSession, describe_env

    node = LearnerNode()
    env = make_env('FrozenLake-v1', num_envs)
    session, info = EnvSession(env, seed), describe_env(env, seed=seed)
    node.on_env_info(encode_env_info(info))
    tap = node.action_publisher = Tap(node.action_publisher)
    wire, answers, batch = step_wire(info), action_wire(info), session.reset()
    spent = env_spent = 0.0
    for _ in range(messages):
        start = time.perf_counter()
        serialized = wire.encode(batch.to_rows())
        learner_start = time.perf_counter()
        node.on_step(serialized)
        node.finished  # noqa: B018 (run_node reads it before every callback)
        env_start = time.perf_counter()
        answer = tap.last
        actions = (accept_action_bytes(answer, answers, info) if isinstance(answer, bytes)
                   else accept_actions(answer, info))[0]
        batch = session.offer(actions)
        spent += env_start - learner_start
        env_spent += learner_start - start + time.perf_counter() - env_start
    stats = node.session.stats
    node.destroy_node()
    return {'num_envs': num_envs, 'messages': messages, 'us_per_message': round(1e6 * spent / messages, 1),
            'us_per_env_step': round(1e6 * spent / messages / num_envs, 3),
            'env_us_per_message': round(1e6 * env_spent / messages, 1),
            'q_sha256': hashlib.sha256(node.session.agent.q_values.tobytes()).hexdigest()[:16],
            'env_steps': stats.steps, 'episodes': stats.episodes}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--num-envs', type=int, nargs='+', default=list(MESSAGES))
    parser.add_argument('--seed', type=int, default=3)
    parser.add_argument('--out', type=Path, default=ROOT / 'bench' / 'results')
    options = parser.parse_args()
    os.environ.update(local_ros_environment(fresh_domain=True))
    import rclpy

    rclpy.init(args=['learner_step', '--ros-args', '-p', 'log_every:=1000000000', '-p', f'seed:={options.seed}',
                     '-p', 'epsilon_decay_steps:=20000', '--log-level', 'warn'])
    results = []
    for num_envs in options.num_envs:
        row = run(num_envs, MESSAGES.get(num_envs, max(300, 300_000 // num_envs)), options.seed)
        results.append(row)
        print(f'num_envs {num_envs:>5}: {row["us_per_message"]:>8.1f} us a message, {row["us_per_env_step"]:.3f} us '
              f'an env step (env side {row["env_us_per_message"]:.1f} us); Q {row["q_sha256"]}, {row["env_steps"]} '
              f'steps, {row["episodes"]} episodes', flush=True)
    rclpy.try_shutdown()
    options.out.mkdir(parents=True, exist_ok=True)
    report = {'benchmark': 'learner_step', 'env': 'FrozenLake-v1', 'algorithm': 'q_learning', 'seed': options.seed,
              'results': results}
    (options.out / 'learner_step.json').write_text(json.dumps(report, indent=2) + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
