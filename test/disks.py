"""Real small disks for tests: a tmpfs mounted for one test, and a filler that makes it full.

Root mounts a tmpfs of a few hundred KiB, so writers meet ENOSPC (or EROFS)
from the kernel itself, with no mock of the file system.
"""

from __future__ import annotations

import errno
import os
import subprocess
from contextlib import contextmanager
from pathlib import Path

import pytest

__all__ = ['tmpfs', 'fill']


@contextmanager
def tmpfs(path: Path, size: str = '1m', read_only: bool = False):
    """A tmpfs of ``size`` mounted at ``path`` for the test, unmounted after it."""
    path.mkdir(parents=True, exist_ok=True)
    options = f'size={size}' + (',ro' if read_only else '')
    mounted = subprocess.run(['mount', '-t', 'tmpfs', '-o', options, 'tmpfs', str(path)],
                             capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip(f'cannot mount a tmpfs at {path} ({mounted.stderr.strip()}): these tests need root')
    try:
        yield path
    finally:
        subprocess.run(['umount', '-l', str(path)], check=False)


def fill(disk: Path, leave: int = 0) -> Path:
    """Fill ``disk`` with a filler file, then give back ``leave`` bytes; delete the file to free the disk."""
    filler = disk / 'filler'
    with open(filler, 'wb', buffering=0) as stream:
        try:
            while True:
                stream.write(bytes(1 << 16))
        except OSError as error:
            assert error.errno == errno.ENOSPC
    if leave:
        os.truncate(filler, max(filler.stat().st_size - leave, 0))
    return filler
