"""The project's cache on disk: ``invaders cache`` shows its size, ``invaders cache clear``
empties it.

The cache root is ``$XDG_CACHE_HOME/invaders-lab`` (``~/.cache/invaders-lab`` where
``XDG_CACHE_HOME`` is unset); each kind of cached thing has a folder of its own under it. The
one kind today is ``agent-steps``, the agent's view of recorded episodes that training builds
(:mod:`models.data`). Sizes are shown for every folder under the root; clearing removes only
the files a kind's writer makes (by their names), never follows a symbolic link, and refuses a
root that is not a folder of ours. Nothing here imports torch: ``invaders cache`` is quick.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import stat
import time
from dataclasses import dataclass
from pathlib import Path

from collector.errors import InvadersError
from collector.outputs import reason, write_text

AGENT_STEPS = "agent-steps"
#: The files each kind's writer makes, by name: what ``clear`` may remove. Agent steps are
#: ``<key>.frames.npy`` and ``<key>.steps.npz``, written through ``.<name>.tmp<pid>``
#: (:func:`collector.outputs.atomic_write`; before it, ``<name>.tmp<pid>.npy|npz``).
WRITTEN = {
    AGENT_STEPS: re.compile(
        r"\.?[0-9a-f]{32}\.(?:frames\.npy|steps\.npz)(?:\.tmp(\d+)(?:\.np[yz])?)?"
    ),
}
#: Marks the root as a cache (https://bford.info/cachedir/): backup tools skip it, and
#: ``clear`` knows the folder is ours.
TAG_NAME = "CACHEDIR.TAG"
TAG = (
    "Signature: 8a477f597d28d172789f06886806bc55\n"
    "# This file is a cache directory tag created by invaders-lab.\n"
    "# `invaders cache` shows its size; `invaders cache clear` empties it.\n"
)


def cache_root() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "invaders-lab"


def kind_folder(kind: str) -> Path:
    """Where one kind of cached thing lives, e.g. ``kind_folder("agent-steps")``."""
    return cache_root() / kind


def mark_root(root: Path | None = None) -> None:
    """Write the root's ``CACHEDIR.TAG`` if it is not there (the writers call this)."""
    root = root or cache_root()
    tag = root / TAG_NAME
    if not tag.exists() and not tag.is_symlink():
        root.mkdir(parents=True, exist_ok=True)
        write_text(tag, TAG)


def format_bytes(n: int) -> str:
    """``0 B``, ``812 B``, ``4.2 kB``, ``753.2 MB``, ``1.3 GB`` (powers of 1000)."""
    if n < 1000:
        return f"{n} B"
    power = min(int(math.log(n, 1000)), 4)
    return f"{n / 1000**power:.1f} {'kMGT'[power - 1]}B"


@dataclass
class Usage:
    """One kind's folder: its regular files and their bytes (links not followed)."""

    kind: str
    files: int = 0
    bytes: int = 0
    link: bool = False  # the kind's folder is a symbolic link (not looked into)


def check_root(root: Path) -> None:
    """Refuse, in one sentence, a root that exists but is not a folder of ours: a symbolic
    link, not a folder, owned by someone else, or holding neither our ``CACHEDIR.TAG`` nor a
    kind's folder."""
    try:
        info = os.lstat(root)
    except FileNotFoundError:
        return
    if stat.S_ISLNK(info.st_mode):
        raise InvadersError(f"the cache root {root} is a symbolic link; not looking into it")
    if not stat.S_ISDIR(info.st_mode):
        raise InvadersError(f"the cache root {root} is not a folder; not touching it")
    if hasattr(os, "getuid") and info.st_uid != os.getuid():
        raise InvadersError(f"the cache root {root} belongs to another user; not touching it")
    tag = root / TAG_NAME
    ours = False
    if tag.is_file() and not tag.is_symlink():
        with open(tag, "rb") as fh:
            ours = fh.read(len(TAG) + 1) == TAG.encode()
    if not ours and not any((root / kind).is_dir() for kind in WRITTEN):
        raise InvadersError(
            f"{root} does not look like the invaders-lab cache (no {TAG_NAME}, no "
            f"{', '.join(f'{k}/' for k in WRITTEN)}); not touching it"
        )


def usage(root: Path | None = None) -> list[Usage]:
    """Every kind's folder under the root (sorted), with its size; empty if there is none."""
    root = root or cache_root()
    check_root(root)
    if not root.exists():
        return []
    kinds = []
    for entry in sorted(os.scandir(root), key=lambda e: e.name):
        if entry.is_symlink():
            if entry.is_dir():  # a link to a folder: shown, never followed
                kinds.append(Usage(entry.name, link=True))
            continue
        if not entry.is_dir(follow_symlinks=False):
            continue  # CACHEDIR.TAG
        kinds.append(folder_usage(Path(entry.path)))
    return kinds


def folder_usage(path: Path) -> Usage:
    """The regular files under ``path`` and their bytes, links not followed (named after the
    folder: its kind)."""
    found = Usage(path.name)
    for folder, _dirs, names in os.walk(path, followlinks=False):
        for name in names:
            try:
                info = os.lstat(os.path.join(folder, name))
            except FileNotFoundError:  # removed while we looked
                continue
            if stat.S_ISREG(info.st_mode):
                found.files += 1
                found.bytes += info.st_size
    return found


@dataclass
class Cleared:
    removed: int = 0
    removed_bytes: int = 0
    #: entries left, by why: "newer", "in use" (a writer's temporary file), "not ours" (of
    #: another name or kind, a link, a folder)
    kept: dict[str, int] | None = None


def _writer_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def clear(
    root: Path | None = None, older_than_days: float | None = None, now: float | None = None
) -> Cleared:
    """Remove the files a kind's writer made under the root (:data:`WRITTEN`), only those last
    used (modified) more than ``older_than_days`` ago if given. A writer's temporary file is
    kept while its process lives; files of other names, and anything behind a symbolic link,
    are left as they are."""
    if older_than_days is not None and not (
        math.isfinite(older_than_days) and older_than_days >= 0
    ):
        raise InvadersError(f"--older-than must be a number of days >= 0, not {older_than_days}")
    root = root or cache_root()
    check_root(root)
    done = Cleared(kept={"newer": 0, "in use": 0, "not ours": 0})
    if not root.exists():
        return done
    now = time.time() if now is None else now
    cutoff = None if older_than_days is None else now - older_than_days * 86400
    for kind in usage(root):
        names = WRITTEN.get(kind.kind)
        if names is None or kind.link:
            done.kept["not ours"] += 1 if kind.link else kind.files
            continue
        # the folder is opened once, without following a link, and every name is looked up
        # and removed relative to it: a folder swapped for a link meanwhile is not followed
        try:
            fd = os.open(root / kind.kind, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW)
        except OSError as exc:
            raise InvadersError(f"cannot open {root / kind.kind}: {reason(exc)}") from None
        try:
            for entry in os.scandir(fd):
                match = names.fullmatch(entry.name)
                try:
                    info = os.stat(entry.name, dir_fd=fd, follow_symlinks=False)
                except FileNotFoundError:
                    continue
                if match is None or not stat.S_ISREG(info.st_mode):  # a link, a folder, ...
                    done.kept["not ours"] += 1
                elif cutoff is not None and info.st_mtime > cutoff:
                    done.kept["newer"] += 1
                elif match.group(1) and _writer_alive(int(match.group(1))):
                    done.kept["in use"] += 1
                else:
                    try:
                        os.unlink(entry.name, dir_fd=fd)
                    except FileNotFoundError:
                        continue
                    except OSError as exc:
                        raise InvadersError(
                            f"cannot remove {root / kind.kind / entry.name}: {reason(exc)}"
                        ) from None
                    done.removed += 1
                    done.removed_bytes += info.st_size
        finally:
            os.close(fd)
    return done


def touch(*paths: Path) -> None:
    """Mark cached files as just used (``clear --older-than`` goes by it); a cache that cannot
    be written is still read."""
    for p in paths:
        with contextlib.suppress(OSError):
            os.utime(p)
