"""The error classes of ros2_rl, one per failure area under a common root.

Every error raised at a boundary (a message, a parameter, a file) is one of
these, with a message that names the field or file and the offending value, so
a user can tell what to fix without reading a traceback.
"""

from __future__ import annotations

__all__ = ['RlError', 'ConfigError', 'InvalidMessage', 'BagError', 'PolicyFileError']


class RlError(Exception):
    """Root of every error ros2_rl raises on purpose."""


class ConfigError(RlError, ValueError):
    """A parameter or option has a value outside what it allows."""


class InvalidMessage(RlError, ValueError):
    """A ROS message does not follow the documented layout."""


class BagError(RlError):
    """A bag cannot be written or read as asked."""


class PolicyFileError(RlError):
    """A saved policy, Q-table or replay file cannot be loaded."""
