"""Params files with no entry for the node that reads them: one warning, where rclpy is silent.

rcl takes from a ``--params-file`` only the entries whose key matches the
node's full name (``learner:`` reads as ``/learner``; in a key, ``*`` matches
one name token and ``**`` any number, ``/**`` every node), and ignores the
others without a word, so a misspelled node key, or a node started in a
namespace (``/robot1/learner``) with a file keyed ``learner:``, sends every
value of the file nowhere. A file that also holds entries for other nodes is
usual (one file for a whole launch) and fine; a file with none for this node
gets one warning naming the file, its keys and the keys that would match. The
node starts all the same, as ROS nodes do.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import yaml

__all__ = ['params_files', 'key_matches', 'unmatched_params_files']


def params_files(arguments: Sequence[str]) -> list[str]:
    """The paths given with ``--params-file`` inside the command line's ``--ros-args`` blocks, in order."""
    paths, in_ros_args = [], False
    for argument, following in zip(arguments, [*arguments[1:], None]):
        if argument == '--ros-args':
            in_ros_args = True
        elif argument == '--':
            in_ros_args = False
        elif in_ros_args and argument == '--params-file' and following is not None:
            paths.append(following)
    return paths


def _node_keys(path: str) -> list[str] | None:
    """The top-level keys of a params file, each as rcl reads it (a leading '/'); None if unreadable here
    (rcl parsed it already, or refused it with its own error)."""
    try:
        entries = yaml.safe_load(Path(path).read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return None
    if not isinstance(entries, dict):
        return None
    return [str(key) if str(key).startswith('/') else f'/{key}' for key in entries]


def key_matches(key: str, full_name: str) -> bool:
    """Whether a params file's node key (with its leading /) names the node ``full_name``: whole tokens
    only, ``*`` one of them, ``**`` none or more."""
    parts = {'**': '(?:/[^/]+)*', '*': '/[^/]+'}
    pattern = ''.join(parts.get(token, '/' + re.escape(token)) for token in key.strip('/').split('/'))
    return re.fullmatch(pattern, full_name) is not None


def unmatched_params_files(arguments: Sequence[str], full_name: str) -> list[str]:
    """One warning line per params file with no entry this node (``full_name``, e.g. /robot1/learner) reads."""
    lines = []
    for path in params_files(arguments):
        keys = _node_keys(path)
        if keys is None or any(key_matches(key, full_name) for key in keys):
            continue
        shown = ', '.join(repr(key) for key in keys[:5]) + (', ...' if len(keys) > 5 else '')
        lines.append(f'params file {path}: no entry for this node, none of its values were read (its keys: '
                     f'{shown or "none"}; this node reads the entries keyed {full_name!r}, the leading / may be '
                     "left out, or a pattern such as '/**')")
    return lines
