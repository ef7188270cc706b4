"""Field paths of a dataset spec: ``/topic.field.sub[2]`` or ``/topic.array[0:6]``, parsed and checked.

A path is text from a spec file, and it is followed with ``getattr`` on live
rclpy messages and used to find bytes in recorded ones; so it is parsed into
steps (names, indexes, slices) once, refusing private and dunder names, and
``resolve`` checks it against the message's declared types (``types``) before
a message is read, saying how many numbers it gives per message. No ROS import.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from msg_bridge.errors import BagError, ConfigError
from msg_bridge.spec import limits
from msg_bridge.spec.types import NUMERIC, FieldType
from msg_bridge.spec.types import short_name as _short

__all__ = ['FieldPath', 'parse_path', 'resolve', 'getter', 'numbers']

_PATH = re.compile(r'^(/[A-Za-z0-9_/~]+?)\.(.+)$')
_STEP = re.compile(r'([A-Za-z_][A-Za-z0-9_]*)|\[(\d{1,10})\]|\[(\d{0,10}):(\d{0,10})\]')


@dataclass(frozen=True)
class FieldPath:
    """``/topic.field.sub[index]`` or ``[start:stop]``: steps are names, ints and (start, stop) slices."""

    text: str
    topic: str
    steps: tuple

    def __str__(self) -> str:
        return self.text


def parse_path(text: str, where: str = 'field path') -> FieldPath:
    """Parse ``/topic.a.b[2]`` or ``/topic.a[0:6]``.

    :raises ConfigError: naming ``where`` and the text when it is not a field path or names
        a private or dunder attribute (``__class__``, ``_pose``), which no message type declares.
    """
    match = _PATH.match(text.strip()) if isinstance(text, str) else None
    if match is None:
        raise ConfigError(f'{where}: {text!r} is not a field path like /topic.field.sub or /topic.array[0:3]')
    topic, rest = match.groups()
    steps: list = []
    position = 0
    while position < len(rest):
        dotted = rest[position] == '.' and bool(steps)
        position += dotted
        found = _STEP.match(rest, position)
        if found is None or (found.group(1) is not None and steps and not dotted):
            raise ConfigError(f'{where}: {text!r} cannot be parsed at {rest[position:]!r}')
        name, index, start, stop = found.groups()
        if name is not None:
            limits.check_name(name, text, where)
            steps.append(name)
        elif index is not None:
            steps.append(int(index))
        else:
            steps.append((int(start) if start else 0, int(stop) if stop else None))
            if stop and int(stop) - steps[-1][0] > limits.MAX_WIDTH:
                raise ConfigError(f'{where}: {text!r}: slice [{start}:{stop}] is wider than {limits.MAX_WIDTH}')
        position = found.end()
    if not isinstance(steps[0], str):
        raise ConfigError(f'{where}: {text!r} must name a field of {topic} before indexing')
    return FieldPath(text.strip(), topic, tuple(steps))


def resolve(path: FieldPath, types: dict[str, tuple[str, dict]], where: str) -> int:
    """Check a path against the bag's types; returns how many numbers it gives per message.

    :raises BagError: an unknown topic, an unknown field, an index on a non-array,
        or a path ending on a string, a message or a sequence without a slice.
    """
    if path.topic not in types:
        listing = ', '.join(sorted(types)) or 'none'
        raise BagError(f'{where}: {path}: the bag has no topic {path.topic} (topics: {listing})')
    type_name, definitions = types[path.topic]
    current, shown = definitions[_short(type_name)], type_name
    kind: FieldType | None = None
    width, position = 1, 0
    steps = list(path.steps)
    while position < len(steps):
        step = steps[position]
        if not isinstance(step, str):
            raise BagError(f'{where}: {path}: {shown} is not an array, it cannot be indexed with {step!r}')
        if current is None or step not in current:
            fields = ', '.join(current) if current else 'none'
            raise BagError(f'{where}: {path}: {shown} has no field {step!r} (fields: {fields})')
        kind = current[step]
        shown = kind.base
        position += 1
        if kind.array:
            index = steps[position] if position < len(steps) and not isinstance(steps[position], str) else None
            width = _array_width(path, kind, index, where)
            position += index is not None
            if position < len(steps) and not isinstance(index, int):
                raise BagError(f'{where}: {path}: {kind.base}[] needs an index [i] before a field of its elements; '
                               'a whole array or a slice ends a path')
        current = definitions.get(kind.base)
        if current is None and '/' in kind.base:
            raise BagError(f'{where}: {path}: the bag\'s schema does not define {kind.base}')
    if kind is None or kind.base not in NUMERIC:
        what = kind.base if kind is not None else type_name
        raise BagError(f'{where}: {path}: ends on {what}, not a number; name a numeric field'
                       + (f' (fields: {", ".join(current)})' if current else ''))
    return width


def _array_width(path: FieldPath, kind: FieldType, index, where: str) -> int:
    """Numbers an array step gives: 1 for an index, the slice length, or a fixed array's size."""
    if index is None:
        if kind.array == 'fixed':
            return int(kind.size)
        raise BagError(f'{where}: {path}: {kind.base}[] is a sequence of varying length; '
                       f'give an index or a slice with an end, e.g. [0:3]')
    bound = kind.size  # a fixed array's size or a bounded sequence's bound
    if isinstance(index, int):
        if bound is not None and index >= bound:
            raise BagError(f'{where}: {path}: index {index} is outside {kind.base}[{bound}]')
        return 1
    start, stop = index
    stop = bound if stop is None else stop
    if stop is None:
        raise BagError(f'{where}: {path}: a slice of the sequence {kind.base}[] needs an end, e.g. [0:3]')
    if stop <= start or (bound is not None and stop > bound):
        raise BagError(f'{where}: {path}: slice [{start}:{stop}] is empty or outside {kind.base}'
                       + (f'[{bound}]' if bound is not None else '[]'))
    return stop - start


def getter(path: FieldPath) -> Callable[[Any], Any]:
    """A function from a decoded message (mcap_ros2's or rclpy's) to the path's value."""
    steps = path.steps

    def get(message: Any) -> Any:
        value = message
        for step in steps:
            if isinstance(step, str):
                value = getattr(value, step)
            elif isinstance(step, int):
                value = value[step]
            else:
                value = value[step[0]:step[1]]
        return value

    return get


def numbers(get: Callable[[Any], Any], message: Any, width: int | None, path: FieldPath, log_time: int) -> Any:
    """The path's value in one message (``get`` is its ``getter``), checked to hold ``width`` numbers.

    :raises BagError: naming the path and the message's log time when it is too short for the path.
    """
    try:
        value = get(message)
    except IndexError:
        raise BagError(f'{path}: the message at log time {log_time} ns is too short for the index') from None
    if width is None or (width == 1 and not hasattr(value, '__len__')):
        return value
    if len(value) != width:
        raise BagError(f'{path}: the message at log time {log_time} ns has {len(value)} values '
                       f'there, the path needs {width}')
    return value

