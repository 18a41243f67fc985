"""Reading inputs safely: regular files only, bounded in size, never waited on.

Every file a command reads from a source it did not write (a public dataset's files and
archive members, an answers file) goes through :func:`read_regular_file` or
:func:`open_regular_file`: a FIFO, a device or a folder is refused in one sentence instead of
blocking or being read forever, and a file larger than its kind can be is refused before it is
read, so no input makes a command hold more than that many bytes of it.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import BinaryIO

from collector.errors import InvadersError
from collector.outputs import reason


def _open_checked(path: Path, limit: int) -> int:
    """A descriptor of ``path``, opened without blocking and checked on the descriptor itself
    (so what is read is what was checked): a regular file of at most ``limit`` bytes."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        raise InvadersError(f"{path}: no such file") from None
    except OSError as exc:
        raise InvadersError(f"cannot read {path}: {reason(exc)}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise InvadersError(f"{path} is not a regular file")
        if st.st_size > limit:
            raise _too_big(path, limit)
    except BaseException:
        os.close(fd)
        raise
    return fd


def _too_big(path: Path, limit: int) -> InvadersError:
    return InvadersError(
        f"{path} holds more than {limit:,} bytes, more than a file of its kind can"
    )


def read_regular_file(path: str | os.PathLike, limit: int) -> bytes:
    """The bytes of ``path``, a regular file of at most ``limit`` bytes, or one sentence."""
    path = Path(path)
    fd = _open_checked(path, limit)
    try:
        parts, size = [], 0
        while chunk := os.read(fd, min(1 << 20, limit + 1 - size)):
            parts.append(chunk)
            size += len(chunk)
            if size > limit:  # it grew while being read
                raise _too_big(path, limit)
        return b"".join(parts)
    except OSError as exc:
        raise InvadersError(f"cannot read {path}: {reason(exc)}") from None
    finally:
        os.close(fd)


def open_regular_file(path: str | os.PathLike, limit: int) -> BinaryIO:
    """``path`` opened for reading as a binary stream, once checked as a regular file of at most
    ``limit`` bytes (for a file read as a stream, never held whole)."""
    return os.fdopen(_open_checked(Path(path), limit), "rb")
