"""The message types a dataset spec's field paths are checked against, from a bag or from installed classes.

A spec path is followed with ``getattr`` on live rclpy messages and used to find
bytes in recorded ones, so it must name only fields the message type declares:
never ``__class__``, never the ``_pose`` slot behind the ``pose`` property. Both
sources are turned into one description (type name -> field name -> ``FieldType``)
that ``paths.resolve`` checks every path against: the ros2msg schemas a
bag carries (parsed by mcap_ros2's vendored rosidl parser) and, for live
messages, the rosidl class's own ``get_fields_and_field_types()``.

The classes of nested types are found with ``message_types.message_class``,
which imports only installed interface packages. No ROS import here.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from msg_bridge.message_types import message_class

__all__ = [
    'NUMERIC', 'STRINGS', 'FLOATS', 'FieldType', 'Definitions', 'short_name', 'parse_definitions',
    'message_types', 'live_types',
]

NUMERIC = frozenset({
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64',
})
STRINGS = frozenset({'string', 'wstring'})
FLOATS = frozenset({'float32', 'float64'})
_DELIMITER = re.compile(r'^={3,}$', re.MULTILINE)
_BUILTIN_TIME = 'int32 sec\nuint32 nanosec\n'
_LIVE_PRIMITIVES = {'double': 'float64', 'float': 'float32', 'boolean': 'bool', 'char': 'character'}
"""rclpy's names of the numeric primitives; its ``char`` is a one-letter str and ``octet`` a bytes, not numbers."""
_LIVE_SEQUENCE = re.compile(r'^sequence<(.+?)(?:, (\d+))?>$')
_LIVE_ARRAY = re.compile(r'^(.+)\[(\d+)\]$')


@dataclass(frozen=True)
class FieldType:
    """One field of a message type: a primitive or ``pkg/Type``, maybe a fixed array or a sequence.

    ``size`` is a fixed array's length or a bounded sequence's bound (None: unbounded).
    """

    base: str
    array: str = ''  # '', 'fixed' or 'sequence'
    size: int | None = None


Definitions = dict[str, dict[str, FieldType]]
"""Every type a message type uses, ``pkg/Type`` -> field name -> type, fields in order."""


def short_name(type_name: str) -> str:
    """``pkg/msg/Type`` (or ``pkg/Type``) as ``pkg/Type``, the key of ``Definitions``."""
    parts = type_name.split('/')
    return f'{parts[0]}/{parts[-1]}'


def parse_definitions(schema_name: str, text: str) -> Definitions:
    """Every type in a concatenated ros2msg schema, with its fields in order (mcap_ros2's parser)."""
    from mcap_ros2._vendor.rosidl_adapter.parser import parse_message_string

    types: Definitions = {}
    current = schema_name
    for part in _DELIMITER.split(text):
        lines = [line for line in part.splitlines() if line.strip()]
        if lines and lines[0].startswith('MSG:'):
            current, lines = lines[0].split(None, 1)[1].strip(), lines[1:]
        package, name = current.split('/')[0], current.split('/')[-1]
        spec = parse_message_string(package, name, '\n'.join(lines))
        fields = {}
        for item in spec.fields:
            kind = item.type
            base = kind.type if kind.is_primitive_type() else f'{kind.pkg_name}/{kind.type}'
            array = '' if not kind.is_array else 'fixed' if kind.is_fixed_size_array() else 'sequence'
            fields[item.name] = FieldType(base, array, kind.array_size)
        types[f'{package}/{name}'] = fields
    return types


def message_types(reader) -> dict[str, tuple[str, Definitions]]:
    """Topic -> (type name, every type its schema defines), from an open ``bag.Reader``."""
    found: dict[str, tuple[str, Definitions]] = {}
    time_type = parse_definitions('builtin_interfaces/msg/Time', _BUILTIN_TIME)['builtin_interfaces/Time']
    for file in reader.files:
        for channel in file.channels.values():
            schema = file.schemas.get(channel.schema_id)
            if channel.topic in found or schema is None or schema.encoding != 'ros2msg':
                continue
            types = {'builtin_interfaces/Time': time_type, 'builtin_interfaces/Duration': time_type}
            types.update(parse_definitions(schema.name, schema.data.decode()))
            found[channel.topic] = (schema.name, types)
    return found


def live_types(cls: type) -> tuple[str, Definitions]:
    """(type name, definitions) of an installed rosidl message class and every type its fields use.

    :raises InvalidMessage: when a field's type is not an installed interface.
    """
    package, name = cls.__module__.split('.')[0], cls.__name__
    definitions: Definitions = {}
    pending = [(f'{package}/{name}', cls)]
    while pending:
        key, current = pending.pop()
        fields = {field: _live_field(text) for field, text in current.get_fields_and_field_types().items()}
        definitions[key] = fields
        for kind in fields.values():
            if kind.base in definitions or kind.base in NUMERIC or kind.base in STRINGS or '/' not in kind.base:
                continue
            nested_package, _, nested_name = kind.base.partition('/')
            pending.append((kind.base, message_class(f'{nested_package}/msg/{nested_name}')))
    return f'{package}/msg/{name}', definitions


def _live_field(text: str) -> FieldType:
    """A rosidl field type string (``double``, ``double[36]``, ``sequence<geometry_msgs/Point, 5>``)."""
    sequence = _LIVE_SEQUENCE.match(text)
    if sequence is not None:
        return FieldType(_live_base(sequence.group(1)), 'sequence',
                         int(sequence.group(2)) if sequence.group(2) else None)
    array = _LIVE_ARRAY.match(text)
    if array is not None:
        return FieldType(_live_base(array.group(1)), 'fixed', int(array.group(2)))
    return FieldType(_live_base(text))


def _live_base(text: str) -> str:
    if text.startswith(('string', 'wstring')):
        return text.split('<', 1)[0]
    return _LIVE_PRIMITIVES.get(text, text)
