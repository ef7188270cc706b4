"""Output paths checked at start-up, and disk errors told in one line.

A node that finds out its output cannot be written only when it first saves
has already spent the run (a learner trains for an hour, then cannot write its
policy). ``check_writable`` proves at start-up that a path can be written, by
creating and removing an empty probe file where the output will go, and says
in one line which parameter, which path and why not. It does not refuse a
full disk: space may come back, and the writers handle ENOSPC when it happens
(``describe_write_error`` and ``DISK_ERRNOS`` are for them). No ROS import.
"""

from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path

from msg_bridge.errors import ConfigError

__all__ = ['DISK_ERRNOS', 'check_writable', 'describe_write_error', 'is_disk_error']

DISK_ERRNOS = frozenset({errno.ENOSPC, errno.EIO, errno.EDQUOT, errno.EROFS, errno.EFBIG})
"""The errors of a disk rather than of a program: a writer reports them in one line and stops or retries."""

_HINTS = {
    errno.ENOSPC: 'the disk is full',
    errno.EDQUOT: 'the disk quota is used up',
    errno.EFBIG: 'the file is larger than the file system or the process file size limit allows',
    errno.EIO: 'the device reported an I/O error',
    errno.EROFS: 'the file system is read-only',
}


def _reason(error: OSError) -> str:
    name = errno.errorcode.get(error.errno, '') if error.errno else ''
    text = error.strerror or str(error)
    return f'{text} ({name})' if name else text


def is_disk_error(error: BaseException) -> bool:
    """Whether ``error`` is a full, failing or read-only disk (as opposed to a bug or a bad path)."""
    return isinstance(error, OSError) and error.errno in DISK_ERRNOS


def describe_write_error(error: OSError, path: str | os.PathLike[str], what: str = 'output') -> str:
    """One line that says what could not be written where, and why, for a log or a status line.

    :param error: the OSError raised by a write, flush, close or rename.
    :param path: the file or directory being written.
    :param what: the parameter or option that named it (``policy_path``, ``output``).
    """
    hint = _HINTS.get(error.errno)
    reason = _reason(error)
    return f'{what}: writing {os.fspath(path)} failed: {reason}' + (f': {hint}' if hint else '')


def _existing_ancestor(path: Path) -> Path:
    for ancestor in path.parents:
        if os.path.lexists(ancestor):
            return ancestor
    return Path(path.anchor or '.')


def _prepare_directory(directory: Path, path: Path, what: str, make_parents: bool) -> None:
    """Make sure ``directory`` (where the output goes) exists as a directory, creating it if allowed."""
    if directory.is_dir():
        return
    ancestor = directory if os.path.lexists(directory) else _existing_ancestor(directory)
    if not ancestor.is_dir():
        raise ConfigError(f'{what}: cannot write {path}: {ancestor} is not a directory')
    if not make_parents:
        raise ConfigError(f'{what}: cannot write {path}: directory {directory} does not exist')
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ConfigError(f'{what}: cannot create directory {directory} for {path}: {_reason(error)}') from None


def check_writable(
    path: str | os.PathLike[str], what: str, *, directory: bool = False, make_parents: bool = True
) -> Path:
    """Prove at start-up that ``path`` can be written, or raise ConfigError in one line.

    A probe file is created and removed next to the target (inside it, for a
    directory that already exists), so a read-only file system, a missing
    permission or a path through a file is found before any work is done.

    :param path: the output file, or with ``directory`` the output directory (which may not exist yet).
    :param what: the parameter or option that named the path, for the message.
    :param directory: the output is a directory the tool creates or writes into.
    :param make_parents: create missing parent directories, as the tool would when it writes.
    :return: the path, as a Path.
    :raises ConfigError: naming ``what``, the path and the reason.
    """
    if not os.fspath(path):
        raise ConfigError(f'{what}: the path is empty')
    target = Path(path)
    if target.is_dir() and not directory:
        raise ConfigError(f'{what}: cannot write {target}: it is a directory')
    if os.path.lexists(target) and directory and not target.is_dir():
        raise ConfigError(f'{what}: cannot write {target}: it exists and is not a directory')
    where = target if directory and target.is_dir() else target.parent
    _prepare_directory(where, target, what, make_parents)
    if target.is_file() and not os.access(target, os.W_OK):
        raise ConfigError(f'{what}: cannot write {target}: Permission denied (EACCES)')
    try:
        handle, probe = tempfile.mkstemp(prefix='.write-probe-', dir=where)
        os.close(handle)
        os.unlink(probe)
    except OSError as error:
        raise ConfigError(f'{what}: cannot write {target}: {_reason(error)}') from None
    return target
