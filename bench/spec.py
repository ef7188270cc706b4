"""Benchmark: dataset-spec extraction against mcap_ros2 decoding plus picking fields in Python.

Builds a bag of 1,000,000 messages of the robot_sim example's four topics
(``nav_msgs/Odometry``, ``geometry_msgs/PointStamped``,
``std_msgs/Float64MultiArray``, ``geometry_msgs/Twist``, a quarter each,
serialized by rclpy as the robot would), then times on it

- ``spec``: ``msg_bridge.spec.extract`` with examples/robot_spec.yaml
  (every field the spec reads, as numpy columns), and the whole
  ``transitions`` call (alignment and episodes included);
- ``mcap_ros2``: ``bag.Reader.decoded`` (mcap_ros2's decoder from the bag's
  schemas) with the same fields picked from each decoded message in Python,

checks both give the same columns, and writes rows/s to bench/results/spec.json.
Run: ``.venv/bin/python bench/spec.py [--messages N]``.
"""

from __future__ import annotations

import argparse
import json
import math
import operator
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
from geometry_msgs.msg import PointStamped, Twist
from nav_msgs.msg import Odometry
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray

from msg_bridge.bags import Reader, Writer
from msg_bridge.spec import extract, load_spec, transitions

SPEC = Path(__file__).parent.parent / 'examples' / 'robot_spec.yaml'
RESULTS = Path(__file__).parent / 'results' / 'spec.json'
TOPICS = {'/robot/status': 'std_msgs/msg/Float64MultiArray', '/goal': 'geometry_msgs/msg/PointStamped',
          '/odom': 'nav_msgs/msg/Odometry', '/cmd_vel': 'geometry_msgs/msg/Twist'}
PERIOD = 10_000_000  # 100 Hz ticks, as the worked example runs


def _messages(step: int, rng: np.random.Generator) -> dict[str, object]:
    episode, within = divmod(step, 40)
    status = Float64MultiArray(data=[float(episode), float(within), float(rng.normal(0, 0.05)),
                                     float(within == 39), 0.0])
    goal = PointStamped()
    goal.header.frame_id = 'odom'
    goal.point.x, goal.point.y = math.cos(episode), math.sin(episode)
    odom = Odometry()
    odom.header.frame_id, odom.child_frame_id = 'odom', 'base_link'
    odom.pose.pose.position.x, odom.pose.pose.position.y = rng.normal(size=2).tolist()
    heading = float(rng.uniform(-math.pi, math.pi))
    odom.pose.pose.orientation.z, odom.pose.pose.orientation.w = math.sin(heading / 2), math.cos(heading / 2)
    command = Twist()
    command.linear.x, command.angular.z = 0.5, float(rng.choice([-2.0, 0.0, 2.0]))
    return {'/robot/status': status, '/goal': goal, '/odom': odom, '/cmd_vel': command}


def build_bag(path: Path, messages: int) -> float:
    """Write the bag (ticks of the four topics, 1 ms apart within a tick); returns the seconds it took."""
    started = time.perf_counter()
    rng = np.random.default_rng(0)
    with Writer(path, compression='none') as writer:
        for topic, type_name in TOPICS.items():
            writer.add_topic(topic, type_name)
        for step in range(messages // len(TOPICS)):
            for offset, (topic, msg) in enumerate(_messages(step, rng).items()):
                writer.write(topic, serialize_message(msg), 10**18 + step * PERIOD + offset * 1_000_000)
    return time.perf_counter() - started


def _picker(steps: tuple):
    names = [step for step in steps if isinstance(step, str)]
    get = operator.attrgetter('.'.join(names))
    index = steps[-1] if not isinstance(steps[-1], str) else None
    return lambda msg: get(msg)[index] if index is not None else get(msg)


def baseline(bag: Path, spec) -> tuple[dict[str, np.ndarray], float, int]:
    """mcap_ros2 decodes every message; each spec field is picked from it in Python."""
    pickers = {name: (path.topic, _picker(path.steps)) for name, path in spec.paths.items()}
    values: dict[str, list] = {name: [] for name in pickers}
    started = time.perf_counter()
    count = 0
    with Reader(bag) as reader:
        for message, decoded in reader.decoded(sorted(spec.topics)):
            count += 1
            for name, (topic, pick) in pickers.items():
                if topic == message.topic:
                    values[name].append(pick(decoded))
    columns = {name: np.array(found, dtype=np.float64).reshape(len(found), -1) for name, found in values.items()}
    return columns, time.perf_counter() - started, count


def fast(bag: Path, spec) -> tuple[dict[str, np.ndarray], float, float]:
    started = time.perf_counter()
    with Reader(bag) as reader:
        series, _ = extract(spec, reader)
    extracted = time.perf_counter() - started
    started = time.perf_counter()
    transitions(spec, bag)
    return {name: found.values for name, found in series.items()}, extracted, time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--messages', type=int, default=1_000_000, help='messages in the bag (default %(default)s)')
    options = parser.parse_args()
    spec = load_spec(SPEC)
    with tempfile.TemporaryDirectory() as directory:
        bag = Path(directory) / 'bench_bag'
        build_seconds = build_bag(bag, options.messages)
        size = sum(file.stat().st_size for file in bag.iterdir())
        columns, extract_seconds, transitions_seconds = fast(bag, spec)
        expected, baseline_seconds, count = baseline(bag, spec)
    for name, values in expected.items():
        np.testing.assert_array_equal(columns[name], values, err_msg=name)
    result = {
        'messages': count, 'bag_bytes': size, 'build_seconds': round(build_seconds, 2),
        'topics': TOPICS, 'spec': str(SPEC.relative_to(SPEC.parent.parent)), 'fields': len(spec.paths),
        'spec_extract_seconds': round(extract_seconds, 3),
        'spec_extract_rows_per_second': round(count / extract_seconds),
        'spec_transitions_seconds': round(transitions_seconds, 3),
        'spec_transitions_rows_per_second': round(count / transitions_seconds),
        'mcap_ros2_pick_seconds': round(baseline_seconds, 3),
        'mcap_ros2_pick_rows_per_second': round(count / baseline_seconds),
        'speedup_extract': round(baseline_seconds / extract_seconds, 2),
        'same_columns': True,
        'python': platform.python_version(), 'numpy': np.__version__,
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + '\n')
    print(json.dumps(result, indent=2))


if __name__ == '__main__':
    main()
