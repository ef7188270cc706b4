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
    """A ROS message does not follow the documented layout.

    ``kind`` names the fault (``reward non-finite``, ``action out of range``,
    ``layout`` ...), so a node can warn once per kind and count the rest;
    without one given, it is the field the message starts with.
    """

    def __init__(self, message: str, kind: str | None = None) -> None:
        super().__init__(message)
        self._kind = kind

    @property
    def kind(self) -> str:
        if self._kind:
            return self._kind
        detail = str(self).split(': ', 1)[-1]
        return detail.split(' ', 1)[0]


class BagError(RlError):
    """A bag cannot be written or read as asked."""


class PolicyFileError(RlError):
    """A saved policy, Q-table or replay file cannot be loaded."""
