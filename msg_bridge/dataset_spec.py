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
each raise an error naming what is wrong. Expressions are parsed with
``ast`` and only arithmetic, comparisons, numbers, names and a few numpy
functions are allowed: nothing is ever evaluated as Python. Field extraction
works the same on messages decoded from a bag (``mcap_ros2``) and on live
rclpy messages (``row_values``), so a node can serve a policy fitted from a
spec on the live topics. No ROS import.
"""

from __future__ import annotations

import ast
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from msg_bridge.errors import BagError, ConfigError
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
    'live_observation',
    'fill_command',
    'transitions',
]

NUMERIC = frozenset({
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64',
})
STRINGS = frozenset({'string', 'wstring'})
TOP_KEYS = frozenset({'fields', 'observation', 'action', 'reward', 'episodes', 'sampling'})
_PATH = re.compile(r'^(/[A-Za-z0-9_/~]+?)\.(.+)$')
_STEP = re.compile(r'([A-Za-z_][A-Za-z0-9_]*)|\[(\d+)\]|\[(\d*):(\d*)\]')
_NAME = re.compile(r'^[A-Za-z_][A-Za-z0-9_]*$')
_DELIMITER = re.compile(r'^={3,}$', re.MULTILINE)
_BUILTIN_TIME = 'int32 sec\nuint32 nanosec\n'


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

    :raises ConfigError: naming ``where`` and the text when it is not a field path.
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
            steps.append(name)
        elif index is not None:
            steps.append(int(index))
        else:
            steps.append((int(start) if start else 0, int(stop) if stop else None))
        position = found.end()
    if not isinstance(steps[0], str):
        raise ConfigError(f'{where}: {text!r} must name a field of {topic} before indexing')
    return FieldPath(text.strip(), topic, tuple(steps))


# Message types from the bag's embedded ros2msg schemas


@dataclass(frozen=True)
class FieldType:
    """One field of a message type: a primitive or ``pkg/Type``, maybe a fixed array or a sequence."""

    base: str
    array: str = ''  # '', 'fixed' or 'sequence'
    size: int | None = None


def _parse_definitions(schema_name: str, text: str) -> dict[str, dict[str, FieldType]]:
    """Every type in a concatenated ros2msg schema, with its fields in order (mcap_ros2's parser)."""
    from mcap_ros2._vendor.rosidl_adapter.parser import parse_message_string

    types: dict[str, dict[str, FieldType]] = {}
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


def message_types(reader) -> dict[str, tuple[str, dict[str, dict[str, FieldType]]]]:
    """Topic -> (type name, every type its schema defines), from an open ``bag.Reader``."""
    found: dict[str, tuple[str, dict]] = {}
    time_type = _parse_definitions('builtin_interfaces/msg/Time', _BUILTIN_TIME)['builtin_interfaces/Time']
    for file in reader.files:
        for channel in file.channels.values():
            schema = file.schemas.get(channel.schema_id)
            if channel.topic in found or schema is None or schema.encoding != 'ros2msg':
                continue
            types = {'builtin_interfaces/Time': time_type, 'builtin_interfaces/Duration': time_type}
            types.update(_parse_definitions(schema.name, schema.data.decode()))
            found[channel.topic] = (schema.name, types)
    return found


def _short(type_name: str) -> str:
    parts = type_name.split('/')
    return f'{parts[0]}/{parts[-1]}'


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
            index = steps[position] if position < len(steps) else None
            width = _array_width(path, kind, index, where)
            position += index is not None
            if position < len(steps) and width != 1:
                raise BagError(f'{where}: {path}: a slice must be the last step of a path')
        current = definitions.get(kind.base)
        if current is None and kind.base not in NUMERIC and kind.base not in STRINGS:
            raise BagError(f'{where}: {path}: the bag\'s schema does not define {kind.base}')
    if kind is None or kind.base not in NUMERIC:
        what = kind.base if kind is not None else type_name
        raise BagError(f'{where}: {path}: ends on {what}, not a number; name a numeric field'
                       + (f' (fields: {", ".join(current)})' if current else ''))
    return width


def _array_width(path: FieldPath, kind: FieldType, index, where: str) -> int:
    """Numbers an array step gives: 1 for an index, the slice length, or a fixed array's size."""
    if isinstance(index, str) or index is None:
        if kind.array == 'fixed':
            return int(kind.size)
        raise BagError(f'{where}: {path}: {kind.base}[] is a sequence of varying length; '
                       f'give an index or a slice with an end, e.g. [0:3]')
    bound = kind.size if kind.array == 'fixed' else None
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


def live_observation(spec: Spec, messages: dict[str, Any]) -> np.ndarray:
    """The (1, D) observation of the latest message of each topic (live rclpy messages, same paths).

    :raises BagError: when a message is too short for a path's index or slice.
    """
    columns = {}
    for name in spec.observed_names():
        path = spec.paths[name]
        value = np.asarray(_numbers(_getter(path), messages[path.topic], None, path, 0), dtype=np.float64)
        columns[name] = value.reshape(1, -1)[:, 0] if value.size == 1 else value.reshape(1, -1)
    return spec.observe(columns)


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


@dataclass(frozen=True)
class Expression:
    """An arithmetic expression over named columns, checked once, evaluated on numpy arrays."""

    text: str
    tree: ast.expr
    names: frozenset[str]

    @classmethod
    def parse(cls, text: str, where: str) -> Expression:
        """:raises ConfigError: naming ``where`` and the first construct that is not allowed."""
        try:
            tree = ast.parse(str(text), mode='eval').body
        except SyntaxError as error:
            raise ConfigError(f'{where}: expression {text!r} is not valid ({error.msg})') from None
        names: set[str] = set()
        for node in ast.walk(tree):
            _check_node(node, text, where, names)
        return cls(str(text), tree, frozenset(names))

    def __call__(self, values: dict[str, np.ndarray]) -> np.ndarray:
        return np.asarray(_evaluate(self.tree, values), dtype=np.float64)


def _check_node(node: ast.AST, text: str, where: str, names: set[str]) -> None:
    if isinstance(node, ast.Call):
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS or node.keywords:
            called = node.func.id if isinstance(node.func, ast.Name) else ast.unparse(node.func)
            raise ConfigError(f'{where}: expression {text!r} calls {called!r}; allowed: {", ".join(FUNCTIONS)}')
    elif isinstance(node, ast.Name):
        if node.id not in FUNCTIONS:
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
        if not isinstance(values, list) or len(values) < 2:
            raise ConfigError(f'action.bins: expected a list of at least two numbers, got {values!r}')
        bins = np.array([_number(v, f'action.bins[{i}]') for i, v in enumerate(values)])
        if np.any(np.diff(bins) <= 0):
            raise ConfigError(f'action.bins: must increase strictly, got {values!r}')
    fixed = section.get('fixed', {})
    if not isinstance(fixed, dict):
        raise ConfigError(f'action.fixed: expected a mapping of command fields to numbers, got {fixed!r}')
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
    return _number(section['period'], 'sampling.period', positive=True) if 'period' in section else None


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

    :raises ConfigError: for a missing file, bad YAML or an invalid spec, naming the file.
    """
    try:
        document = yaml.safe_load(Path(path).read_text())
    except OSError as error:
        raise ConfigError(f'{path}: cannot read the spec ({error.strerror})') from None
    except yaml.YAMLError as error:
        raise ConfigError(f'{path}: not YAML ({error})') from None
    return parse_spec(document, str(path))


# Extraction and alignment


@dataclass(frozen=True)
class Series:
    """Every message of one field path: log times (ns) and the (M, W) numbers picked from them."""

    time: np.ndarray
    values: np.ndarray


def extract(spec: Spec, reader) -> tuple[dict[str, Series], dict[str, np.ndarray]]:
    """Series of every field path of the spec, and the message times of every topic it names.

    :raises BagError: for paths the bag's types do not have, and sequences shorter than a slice.
    """
    types = message_types(reader)
    widths = {name: resolve(path, types, f'{spec.source}: {_where(spec, name)}') for name, path in spec.paths.items()}
    if spec.episode_topic is not None and spec.episode_topic not in types:
        listing = ', '.join(sorted(types)) or 'none'
        raise BagError(f'{spec.source}: episodes.topic: the bag has no topic {spec.episode_topic} (topics: {listing})')
    by_topic: dict[str, list[str]] = {}
    for name, path in spec.paths.items():
        by_topic.setdefault(path.topic, []).append(name)
    getters = {name: _getter(path) for name, path in spec.paths.items()}
    times: dict[str, list[int]] = {topic: [] for topic in spec.topics | {spec.episode_topic} - {None}}
    values: dict[str, list] = {name: [] for name in spec.paths}
    for message, decoded in reader.decoded(sorted(times)):
        times[message.topic].append(message.log_time)
        for name in by_topic.get(message.topic, ()):
            values[name].append(_numbers(getters[name], decoded, widths[name], spec.paths[name], message.log_time))
    stamps = {topic: np.array(found, dtype=np.int64) for topic, found in times.items()}
    series = {name: Series(stamps[path.topic], np.array(values[name], dtype=np.float64).reshape(-1, widths[name]))
              for name, path in spec.paths.items()}
    return series, stamps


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


def _sample_times(spec: Spec, series: dict[str, Series]) -> np.ndarray:
    action = series['_action'].time
    if spec.period is None:
        return action
    observed = [series[name].time for name in spec.paths if len(series[name].time)]
    if not observed or not len(action):
        return np.empty(0, np.int64)
    start = max(int(times[0]) for times in observed)
    start = max(start, int(action[0]))
    stop = max(int(times[-1]) for times in observed)
    step = int(round(spec.period * 1e9))
    return np.arange(start, stop + 1, step, dtype=np.int64)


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
    field was non-zero in between. The last transition of each episode but the
    bag's last is truncated unless terminated; moves after a terminal one in
    the same episode are dropped.

    :raises BagError: spec paths the bag lacks, or no transitions at all.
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
    at = _sample_times(spec, series)
    columns, usable = _named_columns(spec, series, at)
    action, has_action = _hold(series['_action'], at)
    labels, labelled = _episode_labels(spec, series, stamps, at)
    keep = usable & has_action & labelled
    at, action, labels = at[keep], action[keep], labels[keep]
    columns = {name: values[keep] for name, values in columns.items()}
    if len(at) < 2:
        return Transitions.empty(1, 1 if spec.bins is not None else action.shape[1])
    observation = spec.observe(columns)
    linked = labels[1:] == labels[:-1]
    start, stop = at[:-1], at[1:]
    reward = _rewards(spec, series, columns, start, stop)
    terminated = np.zeros(len(start), dtype=bool)
    if spec.terminated is not None:
        flags = series['_terminated']
        terminated = _sum_between(Series(flags.time, flags.values != 0), start, stop) > 0
    terminated &= linked
    chosen = linked & ~_after_terminal(terminated, labels[1:])
    last = np.concatenate([labels[2:] != labels[1:-1], [False]])
    truncated = last & ~terminated
    action_column = spec.action_index(action[:, 0]).astype(np.float64)[:, None] if spec.bins is not None else action
    _, episode = np.unique(labels[1:], return_inverse=True)
    return Transitions(
        observation=observation[:-1][chosen], action=action_column[:-1][chosen], reward=reward[chosen],
        next_observation=observation[1:][chosen], terminated=terminated[chosen], truncated=truncated[chosen],
        env_index=np.zeros(int(chosen.sum()), dtype=np.int64), episode=episode.reshape(-1)[chosen].astype(np.int64),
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


def _after_terminal(terminated: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Moves of an episode that come after its terminal one (the episode had already ended)."""
    count = np.cumsum(terminated)
    first = np.concatenate([[True], labels[1:] != labels[:-1]])
    base = np.maximum.accumulate(np.where(first, count - terminated, 0))
    return (count - terminated - base) > 0
