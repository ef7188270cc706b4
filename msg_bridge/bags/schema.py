"""Message definitions and the two CDR layouts a bag needs without ROS.

rosbag2 stores, for each topic type, the ``.msg`` text of the type followed
by the text of every type it uses, each after a line of 80 ``=`` and a
``MSG: pkg/Type`` line (rosbag2's ``LocalMessageDefinitionSource``; see
``docs/message_definition_encoding.md`` in ros2/rosbag2). The texts come from
the interface packages' ``share/<pkg>/msg/<Type>.msg`` files, which the
``ros-jazzy-*`` wheels install under the venv's prefix, and the type hashes
(``RIHS01_...``) from the ``.json`` type descriptions next to them.

The CDR encoders here are written by hand for the two types ros2_rl itself
records (``Float64MultiArray`` step and action rows, ``String``), so the
benchmark and the tests can build large bags in numpy without rclpy; the
reader's fast path parses the same layout back. No ROS import.
"""

from __future__ import annotations

import json
import re
import struct
from functools import cache
from pathlib import Path

import numpy as np

from msg_bridge.errors import BagError
from msg_bridge.message_types import PACKAGE_NAME, TYPE_NAME, share_directories

__all__ = [
    'DELIMITER',
    'message_definition',
    'type_hash',
    'share_directories',
    'encode_float64_multiarray',
    'encode_string',
    'decode_string',
]

DELIMITER = '=' * 80
PRIMITIVES = frozenset({
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring',
})
_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_STRING_BOUND = re.compile(r'^w?string<=\d+$')
CDR_LE_HEADER = b'\x00\x01\x00\x00'


def _split(type_name: str) -> tuple[str, str, str]:
    """Package, kind and name of ``pkg/msg/Type`` (or ``pkg/Type``), checked: they become a path."""
    parts = type_name.split('/')
    if len(parts) == 2:
        parts.insert(1, 'msg')
    if len(parts) != 3 or not PACKAGE_NAME.match(parts[0]) or parts[1] not in ('msg', 'srv', 'action') \
            or not TYPE_NAME.match(parts[2]):
        raise BagError(f'message type {type_name[:200]!r}: expected pkg/msg/Type')
    return parts[0], parts[1], parts[2]


def _interface_file(type_name: str, suffix: str) -> Path:
    package, kind, name = _split(type_name)
    for share in share_directories():
        candidate = share / package / kind / f'{name}{suffix}'
        if candidate.is_file():
            return candidate
    searched = ', '.join(str(s) for s in share_directories())
    raise BagError(f'message type {type_name}: no {name}{suffix} of package {package} under {searched}')


def _dependencies(text: str, package: str) -> list[str]:
    """The non-primitive field types of a .msg text, as rosbag2 finds them (sorted, unique)."""
    found = set()
    for match in _FIELD_TYPE.finditer(text):
        field_type = match.group(1)
        if field_type in PRIMITIVES or _STRING_BOUND.match(field_type):
            continue
        found.add(field_type if '/' in field_type else f'{package}/{field_type}')
    return sorted(found)


@cache
def message_definition(type_name: str) -> str:
    """The full ``ros2msg`` text of a type, with its dependencies, as rosbag2 writes it.

    :param type_name: ``pkg/msg/Type`` (or ``pkg/Type``).
    :raises BagError: when a .msg file of the type or a dependency is not installed.
    """
    seen: set[str] = set()

    def expand(name: str) -> str:
        text = _interface_file(name, '.msg').read_text()
        result = text
        for dependency in _dependencies(text, _split(name)[0]):
            if dependency not in seen:
                seen.add(dependency)
                result += f'\n{DELIMITER}\nMSG: {dependency}\n' + expand(dependency)
        return result

    return expand(type_name)


@cache
def type_hash(type_name: str) -> str:
    """The ``RIHS01_...`` hash of a type from its installed type description, or '' if none."""
    try:
        path = _interface_file(type_name, '.json')
    except BagError:
        return ''
    package, kind, name = _split(type_name)
    full_name = f'{package}/{kind}/{name}'
    try:
        hashes = json.loads(path.read_text()).get('type_hashes', [])
    except (OSError, json.JSONDecodeError):
        return ''
    return next((h['hash_string'] for h in hashes if h.get('type_name') == full_name), '')


def _cdr_string(text: str) -> bytes:
    """A CDR string: its length with the NUL, its bytes, the NUL (no trailing padding)."""
    raw = text.encode() + b'\x00'
    return struct.pack('<I', len(raw)) + raw


def _align(body: bytearray, size: int) -> None:
    body += b'\x00' * ((-len(body)) % size)


def encode_float64_multiarray(rows: np.ndarray, columns_label: str, row_label: str = 'env') -> bytes:
    """CDR (little endian) of the ``Float64MultiArray`` ``msg_bridge.codec`` builds for these rows.

    Equal to ``rclpy.serialization.serialize_message`` of the codec's message byte for
    byte except for alignment padding, which Fast CDR leaves unset and this zeroes;
    used to build bags without rclpy.
    """
    count, width = rows.shape
    body = bytearray(struct.pack('<I', 2))
    for label, size, stride in ((row_label, count, count * width), (columns_label, width, width)):
        body += _cdr_string(label)
        _align(body, 4)
        body += struct.pack('<II', size, stride)
    body += struct.pack('<II', 0, count * width)  # data_offset, then the length of data
    _align(body, 8)
    return CDR_LE_HEADER + bytes(body) + np.ascontiguousarray(rows, dtype='<f8').tobytes()


def encode_string(text: str) -> bytes:
    """CDR of a ``std_msgs/msg/String``."""
    return CDR_LE_HEADER + _cdr_string(text)


def decode_string(data: bytes, what: str) -> str:
    """The text of a CDR ``std_msgs/msg/String``.

    :raises BagError: naming ``what`` when the bytes are not one.
    """
    if len(data) < 8 or data[:2] != b'\x00\x01':
        raise BagError(f'{what}: not a little-endian CDR std_msgs/msg/String')
    (length,) = struct.unpack_from('<I', data, 4)
    if length < 1 or 8 + length > len(data):
        raise BagError(f'{what}: string length {length} does not fit in {len(data)} bytes')
    return data[8:8 + length - 1].decode(errors='replace')
