"""Topic names and QoS of the ros2_rl graph, in one place (see the README's topic table)."""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

__all__ = [
    'STEP_TOPIC', 'ACTION_TOPIC', 'ENV_INFO_TOPIC', 'REPLAY_REQUEST_TOPIC', 'REPLAY_BATCH_TOPIC',
    'GROUND_TRUTH_TOPIC',
    'stream_qos', 'latched_qos',
]

STEP_TOPIC = '/rl/step'
ACTION_TOPIC = '/rl/action'
ENV_INFO_TOPIC = '/rl/env_info'
REPLAY_REQUEST_TOPIC = '/rl/replay/request'
REPLAY_BATCH_TOPIC = '/rl/replay/batch'
GROUND_TRUTH_TOPIC = '/rl/ground_truth'


def stream_qos(depth: int = 100) -> QoSProfile:
    """Steps and actions: reliable, so a recorder sees every step; volatile, so nothing stale replays."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
    )


def latched_qos() -> QoSProfile:
    """The env description: the last one is delivered to every subscriber that joins later."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=1,
        reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )
