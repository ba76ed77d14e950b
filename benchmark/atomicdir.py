"""A directory that appears complete or not at all: built in a staging directory beside its place, then swapped in.

:func:`new_staging` makes the staging directory (named after the process, so that a later call removes what a
killed one left); :func:`install` puts it at its place in one rename, or swaps it with the previous directory
atomically (Linux ``renameat2(RENAME_EXCHANGE)``), so that readers see the previous directory or the new one,
never a mix. Used by :mod:`benchmark.report`.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import socket
import uuid
from pathlib import Path

__all__ = ["install", "new_staging"]

_RENAME_EXCHANGE = 2  # <linux/fs.h>
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux ``renameat2(RENAME_EXCHANGE)``); ``False`` where unsupported."""
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    return renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0


def _staging_prefix(out: Path) -> str:
    return f".{out.name}.staging-{socket.gethostname()}-"


def _remove_stale_staging(out: Path) -> None:
    """Remove staging directories beside ``out`` left by report processes of this host that died.

    A previous directory that such a process had moved aside but not replaced (see :func:`install`) goes back
    to ``out``.
    """
    prefix = _staging_prefix(out)
    for path in sorted(out.parent.glob(f"{prefix}*")):
        try:
            pid = int(path.name[len(prefix) :].split("-", 1)[0])
            os.kill(pid, 0)
        except ProcessLookupError:
            if path.name.endswith("-previous") and not out.exists():
                os.rename(path, out)
            else:
                shutil.rmtree(path, ignore_errors=True)
        except (ValueError, PermissionError):
            continue


def install(staging: Path, out: Path) -> None:
    """Put the complete ``staging`` directory at ``out``, replacing an earlier report only now."""
    if not out.exists():
        try:
            os.rename(staging, out)
            return
        except OSError:  # another report got there first: replace it as below
            if not out.is_dir():
                raise
    if _exchange(staging, out):  # out is the new report now, staging the previous one
        shutil.rmtree(staging)
    else:  # two renames: between them only ``previous`` exists (put back by the next report if killed there)
        previous = staging.with_name(staging.name + "-previous")
        os.rename(out, previous)
        try:
            os.rename(staging, out)
        except BaseException:
            os.rename(previous, out)
            raise
        shutil.rmtree(previous)


def new_staging(out: Path) -> Path:
    """A new, empty staging directory beside ``out`` (stale ones of dead processes of this host removed first).

    :raises OSError: the parent cannot be created or written
    """
    out.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_staging(out)
    staging = out.parent / f"{_staging_prefix(out)}{os.getpid()}-{uuid.uuid4().hex[:8]}"
    staging.mkdir()  # not mkdtemp: the directory gets the usual permissions, not 0700
    return staging
