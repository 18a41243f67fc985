"""Writing outputs safely: one sentence for a folder that cannot be written, a full disk, a target
that is not a regular file, or a stdout that fails; never a half-written file left in place.

Every command that writes (``train``, ``evaluate``, ``view --save``, the recorders) goes through
these, so the checks live in one place.
"""

from __future__ import annotations

import contextlib
import errno
import os
import sys
from collections.abc import Callable
from pathlib import Path

from collector.errors import InvadersError

#: Below this many free bytes after writing a streamed file, it may have been cut short.
FULL_DISK_BYTES = 1 << 16


def reason(exc: BaseException) -> str:
    """The OS's words for an error (``No space left on device``), else the message."""
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def check_target(path: Path, *, overwrite: bool) -> None:
    """Refuse an existing ``path`` unless ``overwrite``, and one that is not a regular file
    (a folder, a device, a pipe, a link) even then."""
    if path.is_symlink() or (path.exists() and not path.is_file()):
        raise InvadersError(f"{path} exists and is not a regular file; not replacing it")
    if path.exists() and not overwrite:
        raise InvadersError(f"{path} already exists; pass --overwrite to replace it")


def writable_folder(folder: Path) -> Path:
    """Create ``folder`` (and its parents) if needed and check that files can be made in it."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise InvadersError(f"{folder} exists and is not a folder") from None
    except OSError as exc:
        raise InvadersError(f"cannot create the folder {folder}: {reason(exc)}") from None
    probe = folder / f".invaders-write-test-{os.getpid()}"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        os.close(fd)
        probe.unlink()
    except OSError as exc:
        raise InvadersError(f"cannot write in {folder}: {reason(exc)}") from None
    return folder


def atomic_write(
    path: Path, write: Callable[[Path], object], check: Callable[[Path], object] | None = None
) -> None:
    """Call ``write(tmp)`` for a temporary file beside ``path``, fsync it, ``check(tmp)`` it if
    given, and rename it into place (never over something that is not a regular file). A
    failure (full disk, read-only folder) removes the temporary file and is one sentence;
    ``path`` is then as it was."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        if check is not None:
            check(tmp)
        check_target(path, overwrite=True)
        os.replace(tmp, path)
    except (OSError, RuntimeError) as exc:
        raise InvadersError(f"cannot write {path}: {reason(exc)}") from None
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


def write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_write`)."""
    atomic_write(path, lambda tmp: tmp.write_text(text))


def check_complete(path: Path) -> None:
    """After a file was streamed by a library that does not report write errors (rerun):
    refuse it if it is missing, empty, or the disk it is on is full (it may be cut short)."""
    try:
        size = path.stat().st_size
        st = os.statvfs(path.parent)
    except OSError as exc:
        raise InvadersError(f"cannot write {path}: {reason(exc)}") from None
    if size == 0 or st.f_bavail * st.f_frsize < FULL_DISK_BYTES:
        with contextlib.suppress(OSError):
            path.unlink()
        why = "the disk is full" if size else "nothing was written"
        raise InvadersError(f"cannot write {path}: {why}; the partial file was removed")


def silence_stdout() -> None:
    """After stdout failed: point it at /dev/null so the exit-time flush does not fail too."""
    with contextlib.suppress(OSError, ValueError):
        fd = os.open(os.devnull, os.O_WRONLY)
        os.dup2(fd, sys.stdout.fileno())
        os.close(fd)


def stdout_failed(exc: OSError) -> bool:
    """Whether ``exc`` is stdout failing (a closed pipe, a full disk, /dev/full)."""
    return isinstance(exc, BrokenPipeError) or exc.errno in (errno.ENOSPC, errno.EIO, errno.EPIPE)


def write_json(path: Path, value: object) -> None:
    """Write ``value`` as indented JSON (one trailing newline) to ``path`` atomically: every
    JSON output (config.json, data.json, manifests, summaries) goes through here."""
    import json

    write_text(path, json.dumps(value, indent=2) + "\n")


def write_csv(path: Path, rows: list[list[object]]) -> None:
    """Write ``rows`` (the header first) as CSV to ``path`` atomically."""
    import csv
    import io

    buffer = io.StringIO(newline="")
    csv.writer(buffer).writerows(rows)
    atomic_write(path, lambda tmp: tmp.write_text(buffer.getvalue(), newline=""))
