"""The safe expression language of a dataset spec: arithmetic over named columns, never Python.

A spec's observation may hold ``{speed: hypot(vx, vy)}`` and its reward an
expression over the next and ``prev_`` columns. The text comes from a file, so
it is parsed with ``ast`` once and checked node by node: only numbers, names,
arithmetic, comparisons and calls of the elementwise numpy functions in
``FUNCTIONS`` are allowed, and evaluation walks the checked tree itself on
numpy arrays; nothing is ever given to ``eval``. No ROS import.
"""

from __future__ import annotations

import ast
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from msg_bridge.errors import ConfigError
from msg_bridge.spec import limits

__all__ = ['FUNCTIONS', 'Expression']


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

