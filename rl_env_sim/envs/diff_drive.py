"""A differential-drive robot driving to a goal: the continuous-control core of the robot_sim node.

It exists to show the dataset spec on the kind of data real robots log: the
node publishes it as ``nav_msgs/Odometry``, a goal point and a status array,
and takes ``geometry_msgs/Twist``, so nothing about it looks like our step
topic. The robot is a unicycle (forward speed and turn rate, Euler steps of
``dt`` seconds) in a square arena with walls; each episode starts at the
origin with a random heading and a random goal. The reward is the progress
toward the goal each step, plus ``goal_reward`` on reaching it (terminated);
``max_episode_steps`` truncates. No ROS import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from msg_bridge.config import option, validate

__all__ = ['DiffDriveConfig', 'DiffDrive', 'DriveStep', 'heuristic_turn']


@dataclass
class DiffDriveConfig:
    dt: float = option(0.2, 'seconds of robot time per step', low=0.001, high=10.0)
    max_linear: float = option(0.5, 'forward speed limit in m/s (commands are clipped to [0, this])',
                               low=0.0, high=100.0)
    max_angular: float = option(2.0, 'turn rate limit in rad/s (commands are clipped to +-this)',
                                low=0.0, high=100.0)
    goal_radius: float = option(0.2, 'the goal is reached within this distance (m)', low=0.001, high=100.0)
    goal_min: float = option(0.8, 'nearest goal distance from the start (m)', low=0.0, high=100.0)
    goal_max: float = option(1.5, 'farthest goal distance from the start (m)', low=0.0, high=100.0)
    goal_reward: float = option(1.0, 'reward for reaching the goal', low=-1e6, high=1e6)
    arena: float = option(2.5, 'half-width of the square arena (m); walls stop the robot', low=0.1, high=1e6)
    max_episode_steps: int = option(40, 'steps before the episode is truncated', low=1, high=1_000_000)
    seed: int = option(0, 'seed of the start headings and the goals', low=0)

    def __post_init__(self) -> None:
        validate(self)


@dataclass(frozen=True)
class DriveStep:
    """What one step did: its reward, and whether the episode ended (reached the goal, or out of time)."""

    reward: float
    terminated: bool
    truncated: bool


class DiffDrive:
    """One robot; ``reset()`` starts an episode, ``step(linear, angular)`` moves it ``dt`` seconds."""

    def __init__(self, config: DiffDriveConfig) -> None:
        self.config = config
        self.np_random = np.random.default_rng(config.seed)
        self.x = self.y = self.heading = 0.0
        self.goal = (0.0, 0.0)
        self.steps = 0

    def reset(self) -> None:
        config = self.config
        self.x = self.y = 0.0
        self.heading = float(self.np_random.uniform(-math.pi, math.pi))
        distance = float(self.np_random.uniform(config.goal_min, config.goal_max))
        bearing = float(self.np_random.uniform(-math.pi, math.pi))
        self.goal = (distance * math.cos(bearing), distance * math.sin(bearing))
        self.steps = 0

    @property
    def distance(self) -> float:
        return math.hypot(self.goal[0] - self.x, self.goal[1] - self.y)

    def step(self, linear: float, angular: float) -> DriveStep:
        config = self.config
        before = self.distance
        speed = min(max(linear, 0.0), config.max_linear)
        turn = min(max(angular, -config.max_angular), config.max_angular)
        self.x = min(max(self.x + speed * math.cos(self.heading) * config.dt, -config.arena), config.arena)
        self.y = min(max(self.y + speed * math.sin(self.heading) * config.dt, -config.arena), config.arena)
        self.heading = math.atan2(math.sin(self.heading + turn * config.dt), math.cos(self.heading + turn * config.dt))
        self.steps += 1
        reached = self.distance <= config.goal_radius
        reward = before - self.distance + (config.goal_reward if reached else 0.0)
        return DriveStep(reward, reached, not reached and self.steps >= config.max_episode_steps)


def heuristic_turn(robot: DiffDrive) -> float:
    """The turn rate that points the robot at its goal (a reference policy for tests)."""
    error = math.atan2(robot.goal[1] - robot.y, robot.goal[0] - robot.x) - robot.heading
    error = math.atan2(math.sin(error), math.cos(error))
    return robot.config.max_angular * float(np.clip(error / (robot.config.max_angular * robot.config.dt), -1, 1))
