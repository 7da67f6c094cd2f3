"""Atomic file writes: a crash or an error never leaves a half-written file in place of a
good one."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

__all__ = ["atomic_write"]

# mkstemp creates 0600 files; results should get the permissions a plain open() would give
# (0666 less the umask). The umask can only be read by setting it, so read it once, at import.
_UMASK = os.umask(0)
os.umask(_UMASK)
_FILE_MODE = 0o666 & ~_UMASK


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], None]) -> Path:
    """Run ``write(handle)`` on a temporary file beside ``path``, then rename it onto ``path``.

    The temporary file lives in the same folder because ``os.replace`` is atomic only within one
    file system. The data is fsynced before the rename and the folder after it, so that after a
    power loss the name never points at data that was not yet on disk. On any error the
    temporary file is removed and ``path`` keeps its previous content.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, _FILE_MODE)
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_folder(path.parent)
    return path


def _fsync_folder(folder: Path) -> None:
    """Persist a rename in ``folder``; best effort (Windows cannot open folders this way)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
