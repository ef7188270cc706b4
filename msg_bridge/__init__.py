"""msg_bridge: the one codec between numpy, ROS 2 messages and bags."""

from msg_bridge.errors import BagError, ConfigError, InvalidMessage, PolicyFileError, RlError

__all__ = ['RlError', 'ConfigError', 'InvalidMessage', 'BagError', 'PolicyFileError']
