"""ROS parameters declared from a core's config dataclass.

``declare_config`` turns every ``option`` field into a parameter with its
description and range, reads the values (from the command line or a
``--params-file``), and builds the config, so a node's settings and the core's
have the same names and the same checks (DESIGN rule 6).
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node

from msg_bridge.config import describe
from msg_bridge.errors import ConfigError

__all__ = ['declare_config']

Config = TypeVar('Config')


def _descriptor(field: dataclasses.Field) -> ParameterDescriptor:
    meta = field.metadata
    descriptor = ParameterDescriptor(
        description=meta['help'], additional_constraints=describe(field), read_only=True
    )
    low, high = meta.get('low'), meta.get('high')
    if low is not None and high is not None:
        if isinstance(field.default, float):
            descriptor.floating_point_range = [FloatingPointRange(from_value=float(low), to_value=float(high))]
        elif isinstance(field.default, int) and not isinstance(field.default, bool):
            descriptor.integer_range = [IntegerRange(from_value=int(low), to_value=int(high), step=1)]
    return descriptor


def declare_config(node: Node, config_class: type[Config], **overrides: Any) -> Config:
    """Declare one parameter per config field and build the config from their values.

    The descriptor carries the range, so ``ros2 param describe`` shows it; a
    value rclpy refuses, or one the config's own validation refuses, becomes the
    same one-line ConfigError.

    :raises ConfigError: naming the parameter and its allowed values.
    """
    values = {}
    for field in dataclasses.fields(config_class):
        if 'help' not in field.metadata:
            continue
        default = overrides.get(field.name, field.default)
        try:
            parameter = node.declare_parameter(field.name, default, _descriptor(field))
        except Exception:  # rclpy raises several types for a wrongly typed or ranged value
            raise ConfigError(
                f'parameter {field.name}: invalid value, must be {describe(field)} '
                f'(default {field.default!r})'
            ) from None
        values[field.name] = parameter.value
    return config_class(**values)
