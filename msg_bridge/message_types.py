"""Message classes from type names that came from outside: a bag's metadata, the ROS graph, a spec file.

A type name is input. ``importlib.import_module(f'{package}.msg')`` on
``os/msg/Path`` imports ``os``; on ``antigravity/msg/X`` it opens a web
browser; on anything, it runs whatever module of that name is installed
(DESIGN rule 9: nothing imports a module named by its input). So
``message_class`` takes only ``pkg/msg/Type`` spelled as ROS spells them
(REP 144 package names, CamelCase message names), and imports only packages
that an installed interface package declares: an ament prefix (the entries of
``AMENT_PREFIX_PATH``, then this interpreter's prefix, where the
``ros-jazzy-*`` wheels install) must hold
``share/ament_index/resource_index/rosidl_interfaces/<pkg>`` listing
``msg/<Type>.msg`` or ``.idl``, which rosidl writes for every generated
interface and nothing else does. The class found must be a rosidl message
(rclpy's own check: type support, create and convert functions).
"""

from __future__ import annotations

import importlib
import os
import re
import sys
from functools import cache
from pathlib import Path

from msg_bridge.errors import InvalidMessage

__all__ = ['PACKAGE_NAME', 'TYPE_NAME', 'share_directories', 'split_type_name', 'interface_index', 'message_class']

PACKAGE_NAME = re.compile(r'^[a-z][a-z0-9]*(?:_[a-z0-9]+)*$')
"""A ROS package name (REP 144): lower case letters, digits and single underscores, starting with a letter."""
TYPE_NAME = re.compile(r'^[A-Z][A-Za-z0-9]*$')
"""A rosidl message name: CamelCase letters and digits."""
INDEX = Path('ament_index') / 'resource_index' / 'rosidl_interfaces'


def share_directories() -> list[Path]:
    """Where interface packages live: the ament prefixes, then this interpreter's prefix."""
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    prefixes.append(sys.prefix)
    return [Path(prefix) / 'share' for prefix in dict.fromkeys(prefixes)]


def split_type_name(type_name: object) -> tuple[str, str]:
    """The package and message name of ``pkg/msg/Type``.

    :raises InvalidMessage: of kind ``type name`` for anything else.
    """
    parts = type_name.split('/') if isinstance(type_name, str) else []
    if len(parts) != 3 or parts[1] != 'msg' or not PACKAGE_NAME.match(parts[0]) or not TYPE_NAME.match(parts[2]):
        raise InvalidMessage(f'message type {str(type_name)[:200]!r}: expected pkg/msg/Type (a ROS package name '
                             'and a CamelCase message name)', kind='type name')
    return parts[0], parts[2]


def interface_index(package: str) -> Path | None:
    """The ament resource index entry of an installed interface package, or None."""
    for share in share_directories():
        entry = share / INDEX / package
        if entry.is_file():
            return entry
    return None


@cache
def message_class(type_name: str) -> type:
    """The Python class of a ROS message type, imported only from an installed interface package.

    :param type_name: ``pkg/msg/Type``
    :raises InvalidMessage: of kind ``type name`` when the name is not ``pkg/msg/Type``, ``type not installed``
        when no installed interface package declares it, ``type not a message`` when what it names is not one.
    """
    package, name = split_type_name(type_name)
    entry = interface_index(package)
    if entry is None:
        searched = ', '.join(str(share / INDEX) for share in share_directories())
        raise InvalidMessage(f'message type {type_name}: no interface package {package!r} is installed '
                             f'(searched {searched})', kind='type not installed')
    declared = set(entry.read_text(errors='replace').split())
    if not declared & {f'msg/{name}.msg', f'msg/{name}.idl'}:
        raise InvalidMessage(f'message type {type_name}: package {package} declares no message {name}',
                             kind='type not installed')
    try:
        cls = getattr(importlib.import_module(f'{package}.msg'), name)
    except (ImportError, AttributeError) as error:
        raise InvalidMessage(f'message type {type_name}: {package}.msg has no class {name} ({error})',
                             kind='type not installed') from None
    _check_message(cls, type_name)
    return cls


def _check_message(cls: object, type_name: str) -> None:
    from rclpy.exceptions import NoTypeSupportImportedException
    from rclpy.type_support import check_is_valid_msg_type

    try:
        check_is_valid_msg_type(cls)
    except (AttributeError, RuntimeError, NoTypeSupportImportedException) as error:
        raise InvalidMessage(f'message type {type_name}: {cls!r} is not a rosidl message ({error})',
                             kind='type not a message') from None
