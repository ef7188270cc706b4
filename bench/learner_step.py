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
Two more figures bound what the closed loop can reach: the part of ``on_step`` after its answer is
published (``us_after_answer``: counting and metrics, which run while env_sim steps), and the bare
ping-pong's own Python a round trip timed the same way (``bare_python_us_per_round_trip``), which its
round trip already holds. The node publishes on a DDS domain of its own, heard by nobody. Not a test;
writes bench/results/learner_step.json.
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
        self.publisher, self.last, self.sent_at = publisher, None, 0.0

    def publish(self, message) -> None:
        self.last = message
        self.publisher.publish(message)
        self.sent_at = time.perf_counter()  # what on_step does after this runs while env_sim steps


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
    spent = env_spent = after_answer = 0.0
    for _ in range(messages):
        start = time.perf_counter()
        serialized = wire.encode(batch.to_rows())
        learner_start = time.perf_counter()
        node.on_step(serialized)
        node.finished  # noqa: B018 (run_node reads it before every callback)
        env_start = time.perf_counter()
        after_answer += env_start - tap.sent_at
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
            'us_after_answer': round(1e6 * after_answer / messages, 1),
            'q_sha256': hashlib.sha256(node.session.agent.q_values.tobytes()).hexdigest()[:16],
            'env_steps': stats.steps, 'episodes': stats.episodes}


def bare_python(num_envs: int, messages: int) -> float:
    """The bare ping-pong's own Python a round trip (bench/closed_loop.py), timed the same way: each side's
    rclpy reading of the message it hears and publishing of its preallocated answer (no subscriber)."""
    import array

    import rclpy
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import Float64MultiArray

    from bench.closed_loop import ACTION_WIDTH, STEP_WIDTH
    from msg_bridge.topics import stream_qos

    node = rclpy.create_node('bare_python')
    publisher = node.create_publisher(Float64MultiArray, 'bare_python', stream_qos())
    spent = 0.0
    for heard, sent in ((ACTION_WIDTH, STEP_WIDTH), (STEP_WIDTH, ACTION_WIDTH)):  # ping's side, pong's
        incoming, answer = Float64MultiArray(), Float64MultiArray()
        incoming.data = array.array('d', bytes(8 * num_envs * heard))
        answer.data = array.array('d', bytes(8 * num_envs * sent))
        serialized = serialize_message(incoming)
        start = time.perf_counter()
        for _ in range(messages):
            deserialize_message(serialized, Float64MultiArray)
            publisher.publish(answer)
        spent += time.perf_counter() - start
    node.destroy_node()
    return round(1e6 * spent / messages, 1)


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
        messages = MESSAGES.get(num_envs, max(300, 300_000 // num_envs))
        row = run(num_envs, messages, options.seed)
        row['bare_python_us_per_round_trip'] = bare_python(num_envs, messages)
        results.append(row)
        print(f'num_envs {num_envs:>5}: {row["us_per_message"]:>8.1f} us a message ({row["us_after_answer"]:.1f} after '
              f'the answer), {row["us_per_env_step"]:.3f} us an env step (env side {row["env_us_per_message"]:.1f} '
              f'us; the bare ping-pong\'s own Python {row["bare_python_us_per_round_trip"]:.1f} us a round trip); '
              f'Q {row["q_sha256"]}, {row["env_steps"]} steps, {row["episodes"]} episodes', flush=True)
    rclpy.try_shutdown()
    options.out.mkdir(parents=True, exist_ok=True)
    report = {'benchmark': 'learner_step', 'env': 'FrozenLake-v1', 'algorithm': 'q_learning', 'seed': options.seed,
              'results': results}
    (options.out / 'learner_step.json').write_text(json.dumps(report, indent=2) + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
