"""A dataset spec: turn a robot's own bag topics into the transitions data set.

Real logs hold ``nav_msgs/Odometry``, ``geometry_msgs/Twist`` and the like at
their own rates, not our ``/rl/step`` topic. A spec (a small YAML file) names
the observation as field paths (``/odom.twist.twist.linear.x``,
``/joints.position[0:6]``) or expressions over named fields, the action (a
command field, binned for discrete learners or kept continuous), the reward
(a field summed over each step, or an expression), the episode boundaries (a
topic, a time gap or an episode-id field, and optionally a terminated field)
and the sampling rule (a fixed control period with zero-order hold, or one
step per action message). ``transitions(spec, bag)`` reads any message type
through the schemas embedded in the bag, pulls the fields into numpy columns,
aligns them in time and returns ``msg_bridge.transitions.Transitions``, the
same data set ``msg_bridge.bag.transitions`` makes of a step topic.

Everything is checked before a message is read: a spec key, a topic the bag
lacks, a field its type lacks, a path that ends on a string or a message,
each raise an error naming what is wrong (``ConfigError`` for the spec
itself, ``BagError`` for what the bag lacks). Expressions are parsed with
``ast`` and only arithmetic, comparisons, numbers, names and a few numpy
functions are allowed: nothing is ever evaluated as Python. Field extraction
works the same on messages decoded from a bag (``mcap_ros2``) and on live
rclpy messages (``live_observation``), so a node can serve a policy fitted from a
spec on the live topics. Bags are read fast: fields are gathered from the
CDR bytes of all messages of one layout at once with numpy. No ROS import.
"""

from __future__ import annotations

import ast
import re
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from msg_bridge import spec_limits as limits
from msg_bridge.bag_mcap import gather
from msg_bridge.errors import BagError, ConfigError, InvalidMessage
from msg_bridge.spec_types import FLOATS, NUMERIC, STRINGS, FieldType, live_types, message_types
from msg_bridge.spec_types import short_name as _short
from msg_bridge.transitions import Transitions

__all__ = [
    'FieldPath',
    'Expression',
    'Spec',
    'load_spec',
    'parse_spec',
    'parse_path',
    'message_types',
    'resolve',
    'extract',
    'live_widths',
    'live_columns',
    'live_observation',
    'check_command',
    'fill_command',
    'transitions',
]

TOP_KEYS = frozenset({'fields', 'observation', 'action', 'reward', 'episodes', 'sampling'})
_PATH = re.compile(r'^(/[A-Za-z0-9_/~]+?)\.(.+)$')
_STEP = re.compile(r'([A-Za-z_][A-Za-z0-9_]*)|\[(\d{1,10})\]|\[(\d{0,10}):(\d{0,10})\]')
_NAME = re.compile(r'^[A-Za-z_][A-Za-z0-9_]*$')


# Field paths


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


def _getter(path: FieldPath) -> Callable[[Any], Any]:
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


def live_widths(spec: Spec, topic: str, cls: type) -> dict[str, int]:
    """Check the spec's observed paths on ``topic`` against a live message class; how many numbers each gives.

    :raises BagError: naming the spec key and path when the class does not declare a field of it.
    """
    types = {topic: _live_types(cls, topic)}
    return {name: resolve(spec.paths[name], types, f'{spec.source}: {_where(spec, name)}')
            for name in spec.observed_names() if spec.paths[name].topic == topic}


def live_columns(spec: Spec, topic: str, message: Any, widths: dict[str, int], stamp: int = 0) -> dict:
    """The numbers of the paths ``live_widths`` checked, from one live message of ``topic``: (1,) or (1, W).

    :raises BagError: when the message is too short for a path's index or slice.
    """
    columns = {}
    for name, width in widths.items():
        path = spec.paths[name]
        value = np.asarray(_numbers(_getter(path), message, width, path, stamp), dtype=np.float64)
        columns[name] = value.reshape(1, -1)[:, 0] if width == 1 else value.reshape(1, -1)
    return columns


def live_observation(spec: Spec, messages: dict[str, Any]) -> np.ndarray:
    """The (1, D) observation of the latest message of each topic (live rclpy messages, same paths).

    :raises BagError: a path a message's class does not declare, or a message too short for an index or slice.
    """
    columns = {}
    for topic, message in messages.items():
        columns.update(live_columns(spec, topic, message, live_widths(spec, topic, type(message))))
    return spec.observe(columns)


def check_command(spec: Spec, cls: type) -> None:
    """The action field and the ``fixed`` fields must be plain float fields the live command class declares.

    :raises BagError: naming the spec key and the field that is not one.
    """
    type_name, definitions = _live_types(cls, spec.action.topic)
    keys = {'action.field': '.'.join(map(str, spec.action.steps)), **{f'action.fixed.{k}': k for k in spec.fixed}}
    for where, text in keys.items():
        kind, current = None, definitions[_short(type_name)]
        for name in text.split('.'):
            kind = (current or {}).get(name)
            if kind is None or kind.array:
                raise BagError(f'{spec.source}: {where}: {type_name} has no plain field {text}')
            current = definitions.get(kind.base)
        if kind.base not in FLOATS:
            raise BagError(f'{spec.source}: {where}: {text} of {type_name} is {kind.base}, not a float field')


def _live_types(cls: type, topic: str) -> tuple[str, dict]:
    try:
        return live_types(cls)
    except InvalidMessage as error:
        raise BagError(f'{topic}: {error}') from None


def fill_command(spec: Spec, message: Any, value: float) -> Any:
    """Set the spec's action field (and its ``fixed`` fields) on a command message; returns it."""
    for text, number in [*spec.fixed.items(), ('.'.join(map(str, spec.action.steps)), value)]:
        *parents, leaf = text.split('.')
        target = message
        for name in parents:
            target = getattr(target, name)
        setattr(target, leaf, float(number))
    return message


# Safe expressions


def _wrap(angle: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(angle), np.cos(angle))


FUNCTIONS: dict[str, Callable] = {
    'sqrt': np.sqrt, 'abs': np.abs, 'exp': np.exp, 'log': np.log, 'sin': np.sin, 'cos': np.cos,
    'tan': np.tan, 'atan2': np.arctan2, 'hypot': np.hypot, 'min': np.minimum, 'max': np.maximum,
    'clip': np.clip, 'wrap': _wrap, 'sign': np.sign, 'where': np.where,
}
"""What an expression may call: elementwise numpy functions (``wrap`` maps an angle into [-pi, pi])."""
_BINARY = {ast.Add: np.add, ast.Sub: np.subtract, ast.Mult: np.multiply, ast.Div: np.divide,
           ast.Pow: np.power, ast.Mod: np.mod}
_COMPARE = {ast.Lt: np.less, ast.LtE: np.less_equal, ast.Gt: np.greater, ast.GtE: np.greater_equal,
            ast.Eq: np.equal, ast.NotEq: np.not_equal}
_UNARY = {ast.USub: np.negative, ast.UAdd: np.positive}
_ARITY = {'atan2': 2, 'hypot': 2, 'min': 2, 'max': 2, 'clip': 3, 'where': 3}
"""Arguments of the functions that take more than one."""


@dataclass(frozen=True)
class Expression:
    """An arithmetic expression over named columns, checked once, evaluated on numpy arrays."""

    text: str
    tree: ast.expr
    names: frozenset[str]

    @classmethod
    def parse(cls, text: str, where: str) -> Expression:
        """:raises ConfigError: naming ``where`` and the first construct that is not allowed."""
        if len(str(text)) > limits.MAX_EXPRESSION:
            raise ConfigError(f'{where}: expression of {len(str(text))} characters, over {limits.MAX_EXPRESSION}')
        try:
            tree = ast.parse(str(text), mode='eval').body
        except SyntaxError as error:
            raise ConfigError(f'{where}: expression {text!r} is not valid ({error.msg})') from None
        except (RecursionError, MemoryError):
            raise ConfigError(f'{where}: expression {text[:80]!r}... is nested too deeply') from None
        names: set[str] = set()
        called = {id(node.func) for node in ast.walk(tree) if isinstance(node, ast.Call)}
        for node in ast.walk(tree):
            _check_node(node, text, where, names, called)
        return cls(str(text), tree, frozenset(names))

    def __call__(self, values: dict[str, np.ndarray]) -> np.ndarray:
        return np.asarray(_evaluate(self.tree, values), dtype=np.float64)


def _check_node(node: ast.AST, text: str, where: str, names: set[str], called: set[int]) -> None:
    if isinstance(node, ast.Call):
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS or node.keywords:
            name = node.func.id if isinstance(node.func, ast.Name) else ast.unparse(node.func)
            raise ConfigError(f'{where}: expression {text!r} calls {name!r}; allowed: {", ".join(FUNCTIONS)}')
        if len(node.args) != _ARITY.get(node.func.id, 1):
            raise ConfigError(f'{where}: expression {text!r}: {node.func.id} takes '
                              f'{_ARITY.get(node.func.id, 1)} arguments, got {len(node.args)}')
    elif isinstance(node, ast.Name):
        if id(node) not in called:  # a function's name is no column; used as a value, it is an unknown name
            names.add(node.id)
    elif isinstance(node, ast.Constant):
        if not isinstance(node.value, int | float) or isinstance(node.value, bool):
            raise ConfigError(f'{where}: expression {text!r} has the constant {node.value!r}; only numbers')
    elif isinstance(node, ast.BinOp | ast.UnaryOp | ast.Compare):
        operator = node.op if not isinstance(node, ast.Compare) else None
        allowed = (isinstance(node, ast.BinOp) and type(operator) in _BINARY) or (
            isinstance(node, ast.UnaryOp) and type(operator) in _UNARY) or (
            isinstance(node, ast.Compare) and all(type(op) in _COMPARE for op in node.ops))
        if not allowed:
            raise ConfigError(f'{where}: expression {text!r} uses an operator that is not allowed: '
                              f'{ast.unparse(node)!r}')
    elif not isinstance(node, ast.Load | ast.operator | ast.unaryop | ast.cmpop):
        raise ConfigError(f'{where}: expression {text!r} uses {type(node).__name__} '
                          f'({ast.unparse(node)!r}); only arithmetic, comparisons, numbers, names and calls')


def _evaluate(node: ast.expr, values: dict[str, np.ndarray]):
    if isinstance(node, ast.Constant):
        return float(node.value)
    if isinstance(node, ast.Name):
        return values[node.id]
    if isinstance(node, ast.UnaryOp):
        return _UNARY[type(node.op)](_evaluate(node.operand, values))
    if isinstance(node, ast.BinOp):
        return _BINARY[type(node.op)](_evaluate(node.left, values), _evaluate(node.right, values))
    if isinstance(node, ast.Compare):
        left, result = _evaluate(node.left, values), True
        for op, right_node in zip(node.ops, node.comparators):
            right = _evaluate(right_node, values)
            result = np.logical_and(result, _COMPARE[type(op)](left, right))
            left = right
        return np.asarray(result, dtype=np.float64)
    return FUNCTIONS[node.func.id](*(_evaluate(argument, values) for argument in node.args))


# The spec


@dataclass(frozen=True)
class Column:
    """One named observation or helper column: a field path, or an expression over other columns."""

    name: str
    path: FieldPath | None = None
    expression: Expression | None = None


@dataclass(frozen=True)
class Spec:
    """A validated dataset spec (see the module docstring and examples/robot_spec.yaml)."""

    fields: dict[str, FieldPath]
    observation: list[Column]
    action: FieldPath
    bins: np.ndarray | None
    """Centres of the discrete actions (an action is the nearest centre's index); None: continuous."""
    fixed: dict[str, float]
    """Other fields of the command message, held at these values when a policy is served."""
    reward_path: FieldPath | None
    reward_reduce: str
    reward_expression: Expression | None
    episode_topic: str | None
    episode_gap: float | None
    """A silence this long (seconds) in the observation and action topics starts a new episode."""
    episode_field: FieldPath | None
    terminated: FieldPath | None
    period: float | None
    """Fixed control period in seconds (zero-order hold); None: one step per action message."""
    source: str = ''
    paths: dict[str, FieldPath] = field(default_factory=dict)
    """Every field path the spec reads, by the name it is known by."""

    @property
    def num_actions(self) -> int | None:
        return None if self.bins is None else len(self.bins)

    @property
    def topics(self) -> set[str]:
        return {path.topic for path in self.paths.values()}

    def action_index(self, values: np.ndarray) -> np.ndarray:
        """The discrete action of each command value: the index of the nearest bin centre."""
        return np.abs(values.reshape(-1, 1) - self.bins[None, :]).argmin(axis=1)

    def observed_names(self) -> list[str]:
        """The fields and the observation paths: every column an observation can be made of."""
        return list(self.fields) + [column.name for column in self.observation if column.path is not None]

    def named(self, columns: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The held field columns plus every observation expression, evaluated in order."""
        values = dict(columns)
        count = len(next(iter(columns.values())))
        for column in self.observation:
            if column.expression is not None:
                values[column.name] = _column(column.expression(values), count)
        return values

    def observe(self, columns: dict[str, np.ndarray]) -> np.ndarray:
        """The (N, D) observation from the named columns (field values and expressions)."""
        values = self.named(columns)
        return np.hstack([values[column.name].reshape(len(values[column.name]), -1) for column in self.observation])


def _column(value: np.ndarray, count: int) -> np.ndarray:
    return np.broadcast_to(value, (count,)) if np.ndim(value) == 0 else value


def _mapping(value: Any, where: str, allowed: Iterable[str]) -> dict:
    if not isinstance(value, dict):
        raise ConfigError(f'{where}: expected a mapping, got {value!r}')
    unknown = set(value) - set(allowed)
    if unknown:
        raise ConfigError(f'{where}: unknown key {sorted(unknown)[0]!r} (allowed: {", ".join(sorted(allowed))})')
    return value


def _number(value: Any, where: str, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
        raise ConfigError(f'{where}: expected a number, got {value!r}')
    if positive and value <= 0:
        raise ConfigError(f'{where}: must be > 0, got {value!r}')
    return float(value)


def _path_or_name(text: Any, fields: dict[str, FieldPath], where: str) -> FieldPath:
    if isinstance(text, str) and text in fields:
        return fields[text]
    return parse_path(text, where)


def _observation(entries: Any, fields: dict[str, FieldPath], paths: dict[str, FieldPath]) -> list[Column]:
    if not isinstance(entries, list) or not entries:
        raise ConfigError(f'observation: expected a non-empty list of field paths, got {entries!r}')
    columns = []
    for number, entry in enumerate(entries):
        where = f'observation[{number}]'
        if isinstance(entry, dict) and len(entry) == 1:
            ((name, text),) = entry.items()
            if not isinstance(name, str) or not _NAME.match(name):
                raise ConfigError(f'{where}: name {name!r} is not an identifier')
            if isinstance(text, str) and text.startswith('/'):
                columns.append(Column(name, path=parse_path(text, where)))
                paths[name] = columns[-1].path
            else:
                columns.append(Column(name, expression=Expression.parse(text, where)))
        elif isinstance(entry, str):
            path = _path_or_name(entry, fields, where)
            name = entry if entry in fields else f'_obs{number}'
            columns.append(Column(name, path=path))
            paths[name] = path
        else:
            raise ConfigError(f'{where}: expected a field path, a field name or {{name: expression}}, got {entry!r}')
    return columns


def _action(section: Any, fields: dict[str, FieldPath]) -> tuple[FieldPath, np.ndarray | None, dict[str, float]]:
    section = _mapping(section, 'action', ('field', 'bins', 'continuous', 'fixed'))
    if 'field' not in section:
        raise ConfigError('action: needs field, the command field the robot was driven by')
    path = _path_or_name(section['field'], fields, 'action.field')
    if ('bins' in section) == bool(section.get('continuous', False)):
        raise ConfigError('action: give exactly one of bins (discrete learners) and continuous: true')
    bins = None
    if 'bins' in section:
        values = section['bins']
        if not isinstance(values, list) or not 2 <= len(values) <= limits.MAX_BINS:
            raise ConfigError(f'action.bins: expected a list of 2 to {limits.MAX_BINS} numbers, got '
                              + (f'{len(values)} of them' if isinstance(values, list) else repr(values)))
        bins = np.array([_number(v, f'action.bins[{i}]') for i, v in enumerate(values)])
        if np.any(np.diff(bins) <= 0):
            raise ConfigError(f'action.bins: must increase strictly, got {values!r}')
    fixed = section.get('fixed', {})
    if not isinstance(fixed, dict):
        raise ConfigError(f'action.fixed: expected a mapping of command fields to numbers, got {fixed!r}')
    for key in fixed:
        if not all(isinstance(step, str) for step in parse_path(f'{path.topic}.{key}', f'action.fixed.{key}').steps):
            raise ConfigError(f'action.fixed.{key}: name a plain field of the command such as linear.x')
    return path, bins, {str(k): _number(v, f'action.fixed.{k}') for k, v in fixed.items()}


def _reward(section: Any, fields: dict[str, FieldPath]):
    section = _mapping(section, 'reward', ('field', 'reduce', 'expression'))
    if ('field' in section) == ('expression' in section):
        raise ConfigError('reward: give exactly one of field (a topic field) and expression')
    reduce = section.get('reduce', 'sum')
    if reduce not in ('sum', 'last'):
        raise ConfigError(f'reward.reduce: {reduce!r}, expected sum (messages in each step) or last')
    if 'field' in section:
        return _path_or_name(section['field'], fields, 'reward.field'), reduce, None
    return None, reduce, Expression.parse(section['expression'], 'reward.expression')


def _episodes(section: Any, fields: dict[str, FieldPath]):
    section = _mapping(section or {}, 'episodes', ('topic', 'gap', 'field', 'terminated'))
    given = [key for key in ('topic', 'gap', 'field') if key in section]
    if len(given) > 1:
        raise ConfigError(f'episodes: give one of topic, gap and field, not {" and ".join(given)}')
    topic = section.get('topic')
    if topic is not None and (not isinstance(topic, str) or not topic.startswith('/')):
        raise ConfigError(f'episodes.topic: expected a topic name, got {topic!r}')
    gap = _number(section['gap'], 'episodes.gap', positive=True) if 'gap' in section else None
    boundary = _path_or_name(section['field'], fields, 'episodes.field') if 'field' in section else None
    terminated = section.get('terminated')
    terminated = _path_or_name(terminated, fields, 'episodes.terminated') if terminated is not None else None
    return topic, gap, boundary, terminated


def _sampling(section: Any) -> float | None:
    section = _mapping(section, 'sampling', ('period', 'per_action'))
    if ('period' in section) == bool(section.get('per_action', False)):
        raise ConfigError('sampling: give exactly one of period (seconds, zero-order hold) and per_action: true')
    if 'period' not in section:
        return None
    period = _number(section['period'], 'sampling.period', positive=True)
    if period < limits.MIN_PERIOD:
        raise ConfigError(f'sampling.period: {period!r} s is shorter than the 1 ns resolution of bag log times')
    return period


def parse_spec(document: Any, source: str = 'spec') -> Spec:
    """Validate a spec document (the YAML's mapping).

    :raises ConfigError: naming the key and value that are wrong.
    """
    try:
        return _parse_spec(_mapping(document, source, TOP_KEYS), source)
    except ConfigError as error:
        raise ConfigError(f'{source}: {error}') from None


def _parse_spec(document: dict, source: str) -> Spec:
    for key in ('observation', 'action', 'reward', 'sampling'):
        if key not in document:
            raise ConfigError(f'missing {key!r}')
    raw_fields = document.get('fields') or {}
    if not isinstance(raw_fields, dict):
        raise ConfigError(f'fields: expected a mapping of names to field paths, got {raw_fields!r}')
    fields = {}
    for name, text in raw_fields.items():
        if not isinstance(name, str) or not _NAME.match(name) or name.startswith('prev_'):
            raise ConfigError(f'fields: name {name!r} must be an identifier not starting with prev_')
        fields[name] = parse_path(text, f'fields.{name}')
    paths = dict(fields)
    observation = _observation(document['observation'], fields, paths)
    action, bins, fixed = _action(document['action'], fields)
    reward_path, reduce, expression = _reward(document['reward'], fields)
    topic, gap, boundary, terminated = _episodes(document.get('episodes'), fields)
    period = _sampling(document['sampling'])
    extra = {'_action': action, '_reward': reward_path, '_episode': boundary, '_terminated': terminated}
    paths.update({name: path for name, path in extra.items() if path is not None})
    spec = Spec(fields, observation, action, bins, fixed, reward_path, reduce, expression, topic, gap,
                boundary, terminated, period, source, paths)
    _check_names(spec)
    return spec


def _check_names(spec: Spec) -> None:
    """Every name an expression uses must be a field or an earlier observation column."""
    known = set(spec.fields)
    for number, column in enumerate(spec.observation):
        if column.expression is not None:
            missing = column.expression.names - known
            if missing:
                raise ConfigError(f'observation[{number}]: expression {column.expression.text!r} uses '
                                  f'unknown name {sorted(missing)[0]!r} (known: {", ".join(sorted(known))})')
        known.add(column.name)
    if spec.reward_expression is not None:
        allowed = known | {f'prev_{name}' for name in known}
        missing = spec.reward_expression.names - allowed
        if missing:
            raise ConfigError(f'reward.expression: {spec.reward_expression.text!r} uses unknown name '
                              f'{sorted(missing)[0]!r} (known: {", ".join(sorted(known))}, and prev_ of each)')


def load_spec(path: str | Path) -> Spec:
    """Read and validate a spec YAML file.

    :raises ConfigError: for a missing or oversized file, bad YAML, YAML anchors or aliases,
        or an invalid spec, naming the file.
    """
    return parse_spec(limits.load_yaml(path), str(path))


# Extraction and alignment


@dataclass(frozen=True)
class Series:
    """Every message of one field path: log times (ns) and the (M, W) numbers picked from them."""

    time: np.ndarray
    values: np.ndarray


def extract(spec: Spec, reader) -> tuple[dict[str, Series], dict[str, np.ndarray]]:
    """Series of every field path of the spec, and the message times of every topic it names.

    Each topic's messages are read as bytes in one pass; their fields are
    picked by the numpy fast path (``_cdr_columns``) and, for what it cannot
    take (big-endian or XCDR2 encodings, wide strings), decoded one by one
    with ``mcap_ros2`` from the bag's schema.

    :raises BagError: for paths the bag's types do not have, and sequences shorter than a slice.
    :raises ConfigError: when the paths read more than ``spec_limits.MAX_WIDTH`` numbers per sample.
    """
    types = message_types(reader)
    widths = {name: resolve(path, types, f'{spec.source}: {_where(spec, name)}') for name, path in spec.paths.items()}
    limits.check_width(sum(widths.values()), spec.source)
    if spec.episode_topic is not None and spec.episode_topic not in types:
        listing = ', '.join(sorted(types)) or 'none'
        raise BagError(f'{spec.source}: episodes.topic: the bag has no topic {spec.episode_topic} (topics: {listing})')
    topics = spec.topics | {spec.episode_topic} - {None}
    parts = _topic_records(reader, topics)
    series, stamps = {}, {}
    for topic in sorted(topics):
        names = [name for name, path in spec.paths.items() if path.topic == topic]
        paths = {name: (spec.paths[name], widths[name]) for name in names}
        found = [(part[3], _columns(reader, topic, types[topic], paths, part)) for part in parts[topic]]
        log_time = np.concatenate([time for time, _ in found]) if found else np.empty(0, np.int64)
        order = np.argsort(log_time, kind='stable')
        stamps[topic] = log_time[order]
        for name, (_, width) in paths.items():
            values = np.vstack([columns[name] for _, columns in found]) if found else np.empty((0, width))
            series[name] = Series(stamps[topic], values[order])
    return series, stamps


def _topic_records(reader, topics: set[str]) -> dict[str, list[tuple]]:
    """(records, data starts, sizes, log times) of each topic's messages, chunk by chunk, without a copy.

    The chunk walk is ``msg_bridge.bag``'s own (the one ``read_steps`` uses).
    """
    from msg_bridge.bag import _channel_ids, _chunk_offsets

    parts: dict[str, list[tuple]] = {topic: [] for topic in topics}
    for chunk in reader._chunks(topics, None, None):
        records = chunk.load()
        if records is not None:
            _add_parts(parts, chunk.file, records, _chunk_offsets(chunk, records, _channel_ids(chunk.file, topics)))
    for file in reader.files:
        if file.loose:
            _add_parts(parts, file, file.buffer, np.array(file.loose, dtype=np.int64))
    return parts


def _add_parts(parts: dict[str, list[tuple]], file, records: np.ndarray, offsets: np.ndarray) -> None:
    from msg_bridge.bag import _message_fields

    if not len(offsets):
        return
    channel, _, log_time, _, start, size = _message_fields(records, offsets)
    for topic, found in parts.items():
        mask = np.isin(channel, [cid for cid, entry in file.channels.items() if entry.topic == topic])
        if mask.any():
            found.append((records, start[mask], size[mask], log_time[mask]))


def _columns(reader, topic: str, topic_types: tuple[str, dict], paths: dict[str, tuple[FieldPath, int]],
             part: tuple) -> dict[str, np.ndarray]:
    try:
        return _cdr_columns(*part, topic_types, paths)
    except _Unsupported:
        return _decoded_columns(*part, reader, topic, paths)


def _decoded_columns(records: np.ndarray, starts: np.ndarray, sizes: np.ndarray, log_times: np.ndarray, reader,
                     topic: str,
                     paths: dict[str, tuple[FieldPath, int]]) -> dict[str, np.ndarray]:
    """The slow path: decode each message with ``mcap_ros2`` and pick the fields in Python."""
    from mcap_ros2.decoder import DecoderFactory

    schema = next(file.schemas[channel.schema_id] for file in reader.files for channel in file.channels.values()
                  if channel.topic == topic)
    decode = DecoderFactory().decoder_for('cdr', schema)
    getters = {name: _getter(path) for name, (path, _) in paths.items()}
    values: dict[str, list] = {name: [] for name in paths}
    for start, size, log_time in zip(starts.tolist(), sizes.tolist(), log_times.tolist()):
        try:
            decoded = decode(records[start:start + size].tobytes())
        except (struct.error, ValueError, IndexError, RecursionError) as error:
            raise BagError(f'{reader.path}: {topic}: the message at log time {log_time} ns does not decode '
                           f'as its schema says ({str(error)[:200]})') from None
        for name, (path, width) in paths.items():
            values[name].append(_numbers(getters[name], decoded, width, path, log_time))
    return {name: np.array(values[name], dtype=np.float64).reshape(-1, paths[name][1]) for name in paths}


# The numpy fast path: field offsets found once per message layout (hand-written; no library gathers CDR in bulk)


_SIZES = {'bool': 1, 'byte': 1, 'char': 1, 'int8': 1, 'uint8': 1, 'int16': 2, 'uint16': 2, 'int32': 4,
          'uint32': 4, 'float32': 4, 'int64': 8, 'uint64': 8, 'float64': 8}
_DTYPES = {'bool': '?', 'byte': 'u1', 'char': 'u1', 'int8': 'i1', 'uint8': 'u1', 'int16': '<i2', 'uint16': '<u2',
           'int32': '<i4', 'uint32': '<u4', 'float32': '<f4', 'int64': '<i8', 'uint64': '<u8', 'float64': '<f8'}
_CDR_LE = b'\x00\x01'
SHARED_LAYOUTS = 64
"""Layouts looked for among all of a chunk's messages of a topic; past these, each message is walked alone."""


class _Unsupported(Exception):
    """A message the fast path does not parse; the caller decodes the topic with mcap_ros2."""


class _Walker:
    """Walks one little-endian CDR message along its type, noting where each primitive lies.

    ``leaves`` maps a field key (names and message-array indexes) to (offset,
    type, count; None for a scalar); ``lengths`` holds the offset of every
    string or sequence length read, the only bytes that move later fields.
    """

    def __init__(self, data: bytes, definitions: dict[str, dict[str, FieldType]]) -> None:
        self.data, self.definitions = data, definitions
        self.leaves: dict[tuple, tuple[int, str, int | None]] = {}
        self.lengths: list[int] = []

    @staticmethod
    def align(position: int, size: int) -> int:
        return position + (-(position - 4)) % size  # CDR aligns from the end of the 4-byte header

    def length(self, position: int) -> tuple[int, int]:
        position = self.align(position, 4)
        if position + 4 > len(self.data):
            raise _Unsupported
        self.lengths.append(position)
        return int.from_bytes(self.data[position:position + 4], 'little'), position + 4

    def within(self, end: int) -> int:
        """``end``, if the message holds that many bytes: a count or size read from it can claim any number."""
        if end > len(self.data):
            raise _Unsupported
        return end

    def message(self, type_name: str, position: int, key: tuple) -> int:
        fields = self.definitions[type_name]
        if not fields:
            return self.within(position + 1)  # the uint8 ROS 2 gives an empty message
        for name, kind in fields.items():
            position = self.field(kind, position, (*key, name))
        return position

    def field(self, kind: FieldType, position: int, key: tuple) -> int:
        if not kind.array:
            return self.value(kind.base, position, key)
        count, position = (kind.size, position) if kind.array == 'fixed' else self.length(position)
        self.within(count)  # every element takes a byte at least
        if kind.base in _SIZES:
            size = _SIZES[kind.base]
            position = self.align(position, size) if count else position
            self.leaves[key] = (position, kind.base, count)
            return self.within(position + size * count)
        for index in range(count):
            position = self.value(kind.base, position, (*key, index))
        return position

    def value(self, base: str, position: int, key: tuple) -> int:
        if base in _SIZES:
            position = self.align(position, _SIZES[base])
            self.leaves[key] = (position, base, None)
            return self.within(position + _SIZES[base])
        if base == 'string':
            size, position = self.length(position)
            return self.within(position + size)
        if base in STRINGS:
            raise _Unsupported
        return self.message(base, position, key)


def _leaf(walker: _Walker, path: FieldPath, width: int, log_time: int) -> tuple[int, str, int]:
    """Byte offset, type and count of the numbers a path picks in the walked message."""
    steps = path.steps
    tail = steps[-1] if not isinstance(steps[-1], str) else None
    key = tuple(steps[:-1]) if tail is not None else tuple(steps)
    found = walker.leaves.get(key)
    if found is None:
        raise BagError(f'{path}: the message at log time {log_time} ns is too short for the index')
    offset, base, count = found
    first = tail if isinstance(tail, int) else tail[0] if tail is not None else 0
    if count is not None and first + width > count:
        raise BagError(f'{path}: the message at log time {log_time} ns has {max(count - first, 0)} values '
                       f'there, the path needs {width}')
    return offset + first * _SIZES[base], base, width


def _cdr_columns(records: np.ndarray, starts: np.ndarray, sizes: np.ndarray, log_times: np.ndarray,
                 topic_types: tuple[str, dict], paths: dict[str, tuple[FieldPath, int]]) -> dict[str, np.ndarray]:
    """Every path's numbers for the messages at ``starts`` in ``records``, gathered with numpy.

    Messages of one byte size whose string and sequence lengths agree share
    one layout: the first of them is walked in Python, the rest are read at
    the same offsets in one gather per path.
    """
    type_name, definitions = topic_types
    columns = {name: np.empty((len(starts), width)) for name, (_, width) in paths.items()}
    pending, layouts = np.arange(len(starts)), 0
    while len(pending):
        first = int(pending[0])
        begin = int(starts[first])
        data = records[begin:begin + int(sizes[first])].tobytes()
        if data[:2] != _CDR_LE:
            raise _Unsupported
        walker = _Walker(data, definitions)
        try:
            walker.message(_short(type_name), 4, ())
        except RecursionError:  # a schema whose type contains itself
            raise _Unsupported from None
        leaves = {name: _leaf(walker, path, width, int(log_times[first])) for name, (path, width) in paths.items()}
        if layouts < SHARED_LAYOUTS:
            match = sizes[pending] == sizes[first]
            match[match] = _same_layout(records, starts[pending[match]], begin, walker.lengths)
            same, pending = pending[match], pending[~match]
        else:  # a layout per message (a counter in a string, say): no more searching for matches
            same, pending = pending[:1], pending[1:]
        layouts += 1
        for name, (offset, base, width) in leaves.items():
            picked = gather(records, starts[same] + offset, _SIZES[base] * width)
            columns[name][same] = np.ascontiguousarray(picked).view(_DTYPES[base]).reshape(len(same), width)
    return columns


def _same_layout(buffer: np.ndarray, starts: np.ndarray, reference: int, lengths: list[int]) -> np.ndarray:
    """Mask of the messages whose encapsulation header and every length field equal the reference's."""
    checked = [0, 1, *(position + i for position in lengths for i in range(4))]
    offsets = np.array(checked, dtype=np.int64)
    return (buffer[starts[:, None] + offsets] == buffer[reference + offsets]).all(axis=1)


def _where(spec: Spec, name: str) -> str:
    labels = {'_action': 'action.field', '_reward': 'reward.field', '_episode': 'episodes.field',
              '_terminated': 'episodes.terminated'}
    if name in labels:
        return labels[name]
    if name.startswith('_obs'):
        return f'observation[{name[4:]}]'
    return f'fields.{name}' if name in spec.fields else f'observation {name}'


def _numbers(getter: Callable, message: Any, width: int | None, path: FieldPath, log_time: int):
    try:
        value = getter(message)
    except IndexError:
        raise BagError(f'{path}: the message at log time {log_time} ns is too short for the index') from None
    if width is None or (width == 1 and not hasattr(value, '__len__')):
        return value
    if len(value) != width:
        raise BagError(f'{path}: the message at log time {log_time} ns has {len(value)} values '
                       f'there, the path needs {width}')
    return value


def _hold(series: Series, at: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order hold: the latest value at or before each time, and a mask of times that have one."""
    index = np.searchsorted(series.time, at, side='right') - 1
    return series.values[np.maximum(index, 0)], index >= 0


def _sum_between(series: Series, start: np.ndarray, stop: np.ndarray) -> np.ndarray:
    """Sum of the (first column of the) values of messages in (start, stop]."""
    total = np.concatenate([[0.0], np.cumsum(series.values[:, 0])])
    after = np.searchsorted(series.time, stop, side='right')
    return total[after] - total[np.searchsorted(series.time, start, side='right')]


def _sample_times(spec: Spec, series: dict[str, Series], stamps: dict[str, np.ndarray]) -> np.ndarray:
    action = series['_action'].time
    if spec.period is None:
        return action
    observed = [series[name].time for name in spec.paths if len(series[name].time)]
    if not observed or not len(action):
        return np.empty(0, np.int64)
    start = max(int(times[0]) for times in observed)
    start = max(start, int(action[0]))
    stop = max(int(times[-1]) for times in observed)
    width = sum(series[name].values.shape[1] for name in spec.paths)
    limits.check_sample_rows(spec.period, max(0, stop - start), sum(map(len, stamps.values())), width, spec.source)
    regular = np.arange(start, stop + 1, int(round(spec.period * 1e9)), dtype=np.int64)
    if spec.terminated is None:
        return regular
    flags = series['_terminated']
    return np.union1d(regular, flags.time[(flags.values[:, 0] != 0) & (flags.time >= start)])


def _episode_labels(spec: Spec, series: dict[str, Series], stamps: dict[str, np.ndarray],
                    at: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An episode label per sample time (equal labels: one episode), and a mask of usable samples."""
    usable = np.ones(len(at), dtype=bool)
    if spec.episode_field is not None:
        values, usable = _hold(series['_episode'], at)
        change = np.concatenate([[False], values[1:, 0] != values[:-1, 0]])
        return np.cumsum(change), usable
    if spec.episode_topic is not None:
        return np.searchsorted(stamps[spec.episode_topic], at, side='right'), usable
    if spec.episode_gap is not None:
        sensed = {spec.action.topic} | {spec.paths[name].topic for name in spec.observed_names()}
        observed = np.unique(np.concatenate([stamps[topic] for topic in sorted(sensed)]))
        gap = int(spec.episode_gap * 1e9)
        index = np.searchsorted(observed, at, side='right') - 1
        usable = (index >= 0) & (at - observed[np.maximum(index, 0)] <= gap)
        breaks = observed[1:][np.diff(observed) > gap]
        return np.searchsorted(breaks, at, side='right'), usable
    return np.zeros(len(at), dtype=np.int64), usable


def _named_columns(spec: Spec, series: dict[str, Series], at: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Every field and observation path held at the sample times, and where all of them exist."""
    columns, usable = {}, np.ones(len(at), dtype=bool)
    for name in spec.observed_names():
        values, present = _hold(series[name], at)
        columns[name] = values[:, 0] if values.shape[1] == 1 else values
        usable &= present
    return columns, usable


def transitions(spec: Spec | str | Path, bag) -> Transitions:
    """The transitions data set a spec makes of a bag (a path or an open ``bag.Reader``).

    Samples are taken at every action message (``per_action``) or every
    ``period`` (zero-order hold of every topic); consecutive samples of one
    episode make a transition whose reward is the reward field summed over
    the messages between them (or its last value, or the expression over the
    next and ``prev_`` columns) and which is terminated when the terminated
    field was non-zero in between. A terminal state ends its episode (with a
    period, each terminated message is also a sample time, so the move into
    it is kept even when the next episode starts before the next tick); the
    last transition of every other episode but the bag's last is truncated.

    :raises BagError: spec paths the bag lacks, or no transitions at all.
    :raises ConfigError: a period or paths that would make more samples or numbers than the bag supports.
    """
    from msg_bridge.bag import Reader

    if not isinstance(spec, Spec):
        spec = load_spec(spec)
    if not isinstance(bag, Reader):
        with Reader(bag) as reader:
            return transitions(spec, reader)
    series, stamps = extract(spec, bag)
    data = _assemble(spec, series, stamps)
    if not len(data):
        counts = ', '.join(f'{topic}: {len(times)}' for topic, times in sorted(stamps.items()))
        raise BagError(f'{spec.source}: {bag.path}: the spec gives no transitions (messages per topic: {counts}); '
                       'need two samples of one episode with every topic seen')
    return data


def _assemble(spec: Spec, series: dict[str, Series], stamps: dict[str, np.ndarray]) -> Transitions:
    at = _sample_times(spec, series, stamps)
    columns, usable = _named_columns(spec, series, at)
    action, has_action = _hold(series['_action'], at)
    labels, labelled = _episode_labels(spec, series, stamps, at)
    keep = usable & has_action & labelled
    at, action, labels = at[keep], action[keep], labels[keep]
    columns = {name: values[keep] for name, values in columns.items()}
    if len(at) < 2:
        return Transitions.empty(1, 1 if spec.bins is not None else action.shape[1])
    observation = spec.observe(columns)
    start, stop = at[:-1], at[1:]
    terminated = _terminal_moves(spec, series, start, stop) & (labels[1:] == labels[:-1])
    labels = labels + np.concatenate([[0, 0], np.cumsum(terminated)[:-1]])  # a terminal state ends its episode
    chosen = labels[1:] == labels[:-1]
    reward = _rewards(spec, series, columns, start, stop)
    truncated = np.concatenate([labels[2:] != labels[1:-1], [False]]) & ~terminated
    action_column = spec.action_index(action[:, 0]).astype(np.float64)[:, None] if spec.bins is not None else action
    _, episode = np.unique(labels[1:][chosen], return_inverse=True)
    return Transitions(
        observation=observation[:-1][chosen], action=action_column[:-1][chosen], reward=reward[chosen],
        next_observation=observation[1:][chosen], terminated=terminated[chosen], truncated=truncated[chosen],
        env_index=np.zeros(int(chosen.sum()), dtype=np.int64), episode=episode.reshape(-1).astype(np.int64),
    )


def _rewards(spec: Spec, series: dict[str, Series], columns: dict[str, np.ndarray], start: np.ndarray,
             stop: np.ndarray) -> np.ndarray:
    if spec.reward_expression is None:
        reward = series['_reward']
        if spec.reward_reduce == 'sum':
            return _sum_between(reward, start, stop)
        return _hold(reward, stop)[0][:, 0]
    values = {}
    for name, value in spec.named(columns).items():
        values[name], values[f'prev_{name}'] = value[1:], value[:-1]
    return np.broadcast_to(spec.reward_expression(values), (len(start),)).astype(np.float64)


def _terminal_moves(spec: Spec, series: dict[str, Series], start: np.ndarray, stop: np.ndarray) -> np.ndarray:
    """Moves during which the terminated field was non-zero (none without one)."""
    if spec.terminated is None:
        return np.zeros(len(start), dtype=bool)
    flags = series['_terminated']
    return _sum_between(Series(flags.time, flags.values != 0), start, stop) > 0
