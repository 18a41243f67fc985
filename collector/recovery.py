"""Turning a journal into a recording: at a session's clean close, or by ``invaders recover``.

:func:`finalise` writes the ``.h5`` from the journal atomically (a temporary file, checked to
read back, renamed into place). The journal is deleted only if every byte of it was used; a
journal from which anything was skipped is kept beside the result as ``x.h5.damaged-journal``.
:func:`recover` refuses a journal that a running session holds locked, and removes temporary
files that a killed finalisation left.
"""

from __future__ import annotations

import glob
import os
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np

from collector.env import SCREEN_SHAPE, EnvConfig
from collector.errors import InvadersError
from collector.journal import (
    JournalContents,
    JournalEpisode,
    journal_path,
    locked_journal,
    read_journal,
)
from collector.outputs import atomic_write, check_target
from collector.reader import EPISODES, H5_ERRORS, Recording, agent_step_rewards, episode_name
from collector.schema import (
    CHUNK_FRAMES,
    COLUMNS,
    FRAME_COMPRESSION_LEVEL,
    RESET_FRAME,
    stamp_metadata,
)

DAMAGED_JOURNAL_SUFFIX = ".damaged-journal"


def _episode_arrays(ep: JournalEpisode) -> dict[str, np.ndarray]:
    out = {}
    for name, (dtype, shape) in COLUMNS.items():
        parts = [b.columns[name] for b in ep.blocks]
        out[name] = np.concatenate(parts) if parts else np.zeros((0, *shape), dtype=dtype)
    return out


def write_hdf5(contents: JournalContents, out: Path, how: str) -> None:
    """Write ``contents`` as a version-1 recording at ``out`` (which must not exist)."""
    header = contents.header
    config = EnvConfig.from_json(str(header["env_config"]))
    has_frames = bool(header.get("has_frames", True))
    with h5py.File(out, "w") as f:
        for key, value in header.items():
            f.attrs[key] = value
        f.attrs["finalised"] = how
        root = f.create_group(EPISODES)
        for ep in contents.episodes:
            g = root.create_group(episode_name(ep.index))
            cols = _episode_arrays(ep)
            n = len(cols["actions"])
            for name, arr in cols.items():
                kw = (
                    dict(chunks=True, compression="gzip", shuffle=arr.dtype.itemsize > 1)
                    if n
                    else {}
                )
                g.create_dataset(name, data=arr, **kw)
            if has_frames:
                frames = g.create_dataset(
                    "frames",
                    shape=(n, *SCREEN_SHAPE),
                    maxshape=(None, *SCREEN_SHAPE),
                    dtype=np.uint8,
                    chunks=(CHUNK_FRAMES, *SCREEN_SHAPE),
                    compression="gzip",
                    compression_opts=FRAME_COMPRESSION_LEVEL,
                )
                for b in ep.blocks:
                    frames.id.write_direct_chunk((b.start, 0, 0, 0), b.frames_chunk)
            checkpoints = [(RESET_FRAME, bytes.fromhex(str(ep.begin["reset_hash"])))]
            checkpoints += [c for b in ep.blocks for c in b.checkpoints]
            g.create_dataset("checkpoint_frames", data=np.array([i for i, _ in checkpoints], "<i4"))
            g.create_dataset(
                "checkpoint_hashes",
                data=np.frombuffer(b"".join(h for _, h in checkpoints), np.uint8).reshape(-1, 16),
            )
            g.create_dataset("reset_ram", data=np.array(ep.begin["reset_ram"], dtype=np.uint8))
            end = ep.end or {"terminated": False, "truncated": True, "complete": False}
            reset_lives = int(ep.begin["reset_lives"])
            _raw, shaped = agent_step_rewards(cols["rewards"], cols["lives"], reset_lives, config)
            for key, value in ep.begin.items():
                if key not in ("index", "reset_ram", "reset_hash"):
                    g.attrs[key] = value
            g.attrs["score"] = int(cols["rewards"].sum(dtype=np.int64))
            g.attrs["shaped_score"] = float(shaped.sum())
            g.attrs["length"] = n
            g.attrs["agent_steps"] = len(shaped)
            g.attrs["terminated"] = bool(end["terminated"])
            g.attrs["truncated"] = bool(end["truncated"])
            g.attrs["complete"] = bool(end["complete"])
            for key, value in end.items():
                if key not in ("terminated", "truncated", "complete"):
                    g.attrs[key] = value
            stamp_metadata(g.attrs)
        f.attrs["episode_count"] = len(contents.episodes)
        stamp_metadata(f.attrs)


def finalise(journal: Path, out: Path, *, overwrite: bool, how: str) -> JournalContents:
    """Build ``out`` from ``journal`` atomically and check it opens; then delete the journal,
    or, if anything in it was skipped, keep it as ``out + ".damaged-journal"``."""
    check_target(out, overwrite=overwrite)
    contents = read_journal(journal)
    write_atomically(out, lambda tmp: write_hdf5(contents, tmp, how))
    _dispose(journal, out, contents)
    return contents


def write_atomically(out: Path, write: Callable[[Path], object]) -> None:
    """``write(tmp)`` a recording to a temporary sibling of ``out``, fsync it, check that it reads
    back, and rename it to ``out``; on any failure nothing is left behind, and the message names
    ``out``, not the temporary file."""
    tmp = out.with_name(f".{out.name}.tmp{os.getpid()}")
    try:
        atomic_write(out, write, check=lambda t: Recording(t, shown_as=out).close())
        _fsync_dir(out.parent)
    except H5_ERRORS as exc:
        detail = getattr(exc, "strerror", None) or str(exc).replace(str(tmp), str(out))
        raise InvadersError(f"cannot write {out}: {detail}") from None
    except InvadersError as exc:
        raise InvadersError(str(exc).replace(str(tmp), str(out))) from None
    finally:
        if tmp.exists():
            tmp.unlink()


def _dispose(journal: Path, out: Path, contents: JournalContents) -> None:
    """Delete a journal that ``out`` holds in full; keep, renamed, one it does not."""
    if contents.lossless:
        journal.unlink()
        return
    kept = out.with_name(out.name + DAMAGED_JOURNAL_SUFFIX)
    n = 1
    while kept.exists():
        kept = out.with_name(f"{out.name}{DAMAGED_JOURNAL_SUFFIX}.{n}")
        n += 1
    os.replace(journal, kept)
    contents.kept_as = kept


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_orphan_tmp(out: Path) -> list[Path]:
    """Delete ``.NAME.tmpPID`` files that a finalisation killed mid-way left beside ``out``
    (only those whose process is gone); returns what was removed."""
    removed = []
    pattern = os.path.join(glob.escape(str(out.parent)), f".{glob.escape(out.name)}.tmp*")
    for name in glob.glob(pattern):
        q = Path(name)
        pid = q.name.rsplit(".tmp", 1)[-1]
        if not pid.isdigit() or int(pid) == os.getpid() or _pid_alive(int(pid)):
            continue
        if q.is_file() and not q.is_symlink():
            q.unlink(missing_ok=True)
            removed.append(q)
    return removed


def recover(path: str | os.PathLike, *, overwrite: bool = False) -> JournalContents:
    """Turn an interrupted session's journal into a valid recording.

    Args:
        path: the recording (``x.h5``) or its journal (``x.h5.journal``).
        overwrite: replace an existing ``x.h5``.
    Returns:
        What the journal held (episodes recovered, whether it had closed cleanly, what was
        skipped and, if anything was, where the journal was kept).
    """
    p = Path(path)
    if p.name.endswith(".journal"):
        journal, out = p, p.with_name(p.name.removesuffix(".journal"))
    else:
        journal, out = journal_path(p), p
    if not journal.exists():
        if out.exists():
            raise InvadersError(f"{out} has no journal to recover from; it was finalised already")
        raise InvadersError(f"{journal}: no such file")
    if not journal.is_file():
        raise InvadersError(f"{journal} is not a regular file")
    with locked_journal(journal):
        remove_orphan_tmp(out)
        if out.exists() and not overwrite and out.is_file():
            contents = _already_finalised(journal, out)
            if contents is not None:
                # Killed between renaming the finished file into place and deleting the journal.
                _dispose(journal, out, contents)
                return contents
        return finalise(journal, out, overwrite=overwrite, how="recovered")


def _already_finalised(journal: Path, out: Path) -> JournalContents | None:
    """The journal's contents if ``out`` is the complete file built from it (a journal that had
    closed cleanly), else None."""
    try:
        contents = read_journal(journal)
        with Recording(out) as rec:
            lengths = list(rec.lengths)
    except InvadersError:
        return None
    if contents.closed and lengths == [ep.length for ep in contents.episodes]:
        return contents
    return None
