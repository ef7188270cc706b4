"""The message types a dataset spec's field paths are checked against, from a bag or from installed classes.

A spec path is followed with ``getattr`` on live rclpy messages and used to find
bytes in recorded ones, so it must name only fields the message type declares:
never ``__class__``, never the ``_pose`` slot behind the ``pose`` property. Both
sources are turned into one description (type name -> field name -> ``FieldType``)
that ``paths.resolve`` checks every path against: the ros2msg schemas a
bag carries (parsed by rosbags' public message-definition parser) and, for live
messages, the rosidl class's own ``get_fields_and_field_types()``.

The classes of nested types are found with ``message_types.message_class``,
which imports only installed interface packages. No ROS import here.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from rosbags.interfaces import Nodetype
from rosbags.typesys import TypesysError, get_types_from_msg

from msg_bridge.errors import BagError, InvalidMessage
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
    """Every type in a concatenated ros2msg schema, with its fields in order (rosbags' msg parser).

    :raises InvalidMessage: when a part does not parse as ros2msg or declares a field name twice.
    """
    types: Definitions = {}
    current = schema_name
    for part in _DELIMITER.split(text):
        lines = [line for line in part.splitlines() if line.strip()]
        if lines and lines[0].startswith('MSG:'):
            current, lines = lines[0].split(None, 1)[1].strip(), lines[1:]
        try:
            parsed = get_types_from_msg('\n'.join(lines) + '\n', current)
        except TypesysError as error:
            rest = str(error).strip().splitlines()[-1][:120]  # rosbags ends its message with the text it stopped at
            raise InvalidMessage(f'{current} does not parse as ros2msg at {rest!r}') from None
        for name, (_, fields) in parsed.items():
            names = [item for item, _ in fields]
            if len(set(names)) < len(names):
                twice = next(item for item in names if names.count(item) > 1)
                raise InvalidMessage(f'{current} declares the field {twice!r} twice')
            types[short_name(name)] = {item: _schema_field(kind) for item, kind in fields}
    return types


def _schema_field(kind: tuple) -> FieldType:
    """A rosbags field description (``(Nodetype, details)``) as a ``FieldType``."""
    node, details = kind
    if node == Nodetype.ARRAY or node == Nodetype.SEQUENCE:
        inner, size = details
        array = 'fixed' if node == Nodetype.ARRAY else 'sequence'
        return FieldType(_schema_base(inner), array, size or None)
    return FieldType(_schema_base(kind))


def _schema_base(kind: tuple) -> str:
    """A primitive's name, or ``pkg/Type``; rosbags reads ROS 2's ``wstring`` as a type of the message's package."""
    node, details = kind
    if node == Nodetype.BASE:
        return details[0]
    return 'wstring' if details.split('/')[-1] == 'wstring' else short_name(details)


def message_types(reader) -> dict[str, tuple[str, Definitions]]:
    """Topic -> (type name, every type its schema defines), from an open ``bags.Reader``.

    :raises BagError: naming the bag, the topic and the schema when a schema does not parse.
    """
    found: dict[str, tuple[str, Definitions]] = {}
    time_type = parse_definitions('builtin_interfaces/msg/Time', _BUILTIN_TIME)['builtin_interfaces/Time']
    for topic in reader.topics:
        schema = reader.schema(topic)
        if schema is None or schema.encoding != 'ros2msg':
            continue
        types = {'builtin_interfaces/Time': time_type, 'builtin_interfaces/Duration': time_type}
        try:
            types.update(parse_definitions(schema.name, schema.data.decode()))
        except (InvalidMessage, UnicodeDecodeError) as error:
            raise BagError(f'{reader.path}: {topic}: schema {schema.name}: {error}') from None
        found[topic] = (schema.name, types)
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
