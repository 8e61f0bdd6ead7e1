"""Atomic file writes: every file followset or trailer_env writes goes through here.

A write goes to a temporary file in the destination's own folder (so the final
rename never crosses a file system), is flushed and fsync'ed, then renamed over
the destination with :func:`os.replace` (atomic on POSIX and Windows), and the
folder is fsync'ed so the rename itself survives a crash. If anything fails —
disk full, a file-size limit, an exception in the writer — the temporary file is
removed and the old destination, if any, is left untouched: a reader sees either
the old file or the new one, never a partial one.

Errors are :class:`AtomicWriteError` (an ``OSError``) with a message naming the
path and the reason, raised *before* any work when the destination cannot be a
file (it is a folder, or a parent is a file).
"""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from pathlib import Path
from typing import BinaryIO, Callable

__all__ = ["AtomicWriteError", "atomic_write", "atomic_write_bytes", "atomic_write_text", "check_writable"]


class AtomicWriteError(OSError):
    """A file could not be written; the destination is unchanged."""


def check_writable(path: str | os.PathLike) -> Path:
    """Fail early (before an expensive computation) if ``path`` cannot become a regular file.

    Refuses a destination that is an existing folder, or whose parent chain
    contains an existing non-folder. Missing parent folders are fine (they are
    created by the write). Returns the path as a :class:`Path`.
    """
    path = Path(path)
    if str(path).strip() == "" or path.name in ("", ".", ".."):
        raise AtomicWriteError(errno.EINVAL, f"cannot write {str(path)!r}: not a file name")
    if path.is_dir():
        raise AtomicWriteError(errno.EISDIR, f"cannot write {str(path)!r}: it is a folder")
    if path.exists() and not path.is_file():
        raise AtomicWriteError(errno.EINVAL, f"cannot write {str(path)!r}: it exists and is not a regular file")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise AtomicWriteError(errno.ENOTDIR, f"cannot write {str(path)!r}: {str(parent)!r} is a file, "
                                                      f"not a folder")
            break
    return path


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], None], mode: int | None = None) -> Path:
    """Write ``path`` atomically: ``write(fh)`` fills a temporary file that then replaces it.

    ``mode``: permission bits of the new file (default 0o644; the temporary file
    is created 0o600 and chmod'ed just before the rename, so a secret written
    with ``mode=0o600`` is never readable by others).
    """
    path = check_writable(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise AtomicWriteError(exc.errno, f"cannot write {str(path)!r}: cannot create its folder ({exc})") from exc
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise AtomicWriteError(exc.errno, f"cannot write {str(path)!r}: {exc.strerror or exc}") from exc
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644 if mode is None else mode)
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and not isinstance(exc, AtomicWriteError):
            raise AtomicWriteError(exc.errno, f"cannot write {str(path)!r}: {exc.strerror or exc}; "
                                              f"the previous file, if any, is unchanged") from exc
        raise
    _fsync_dir(path.parent)
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes, mode: int | None = None) -> Path:
    """Write ``data`` to ``path`` atomically."""
    return atomic_write(path, lambda fh: fh.write(data), mode=mode)


def atomic_write_text(path: str | os.PathLike, text: str, mode: int | None = None) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"), mode=mode)


def _fsync_dir(folder: Path) -> None:
    # makes the rename durable; not possible on every platform (Windows), hence best effort
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
