"""Writing recordings: the one writer of ``.h5`` recording files.

:class:`RecordingWriter` takes one :class:`FrameRecord` per emulator frame. Frames go to an
append-only journal (:mod:`collector.journal`) on a background thread, and the session's ``.h5``
is built from that journal when the session closes (:func:`finalise`). Each block of
``CHUNK_FRAMES`` frames is checked against the schema's columns once, when it is handed to the
journal, so a value that does not fit its column is an error, never silently wrapped.

Every recording file, whether finalised from a journal or imported from a public dataset
(:mod:`collector.importers`), is written by :func:`write_recording`: one set of datasets,
compression settings and derived attributes (:func:`write_episode`). The file is written a block
at a time into a temporary file beside the target, made exclusively under a name of its own
(so sessions finishing at once in one process never meet), then fsynced, read back and renamed
into place (:func:`write_atomically`): memory does not grow with the session. HDF5 writes
through a file object (:class:`_DiskFile`) that never reports a refused write to it, so a full
disk is one sentence, never HDF5 failing half-way through its own writes (which, with HDF5 2.0,
can end the process with SIGSEGV when the failed objects are freed).
"""

from __future__ import annotations

import contextlib
import glob
import math
import os
import secrets
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import h5py
import numpy as np

from collector.env_config import (
    ACTION_NAMES,
    SCREEN_SHAPE,
    EnvConfig,
    check_recordable,
    screen_hash,
)
from collector.errors import InvadersError
from collector.journal import (
    BEGIN,
    DISCARD,
    END,
    END_FRAMES,
    JournalContents,
    JournalEpisode,
    JournalWriter,
    journal_blocks,
    journal_path,
    read_journal,
)
from collector.outputs import check_target, writable_folder
from collector.reader import EPISODES, H5_ERRORS, Recording, agent_step_rewards, episode_name
from collector.schema import (
    CHECKPOINT_EVERY,
    CHUNK_FRAMES,
    COLUMNS,
    FRAME_COMPRESSION_LEVEL,
    RESET_FRAME,
    check_seed,
    stamp_metadata,
)

DAMAGED_JOURNAL_SUFFIX = ".damaged-journal"


class FrameRecord(NamedTuple):
    """One emulator frame, as recorded: the input applied and the state after it.

    A typed, immutable record (a named tuple: a game loop makes 60 a second, so it must be
    cheap); :meth:`RecordingWriter.add_frame` checks a block of them against the schema.
    """

    action: int  # the action applied (index into ACTION_NAMES)
    keys: int  # held-keys bitmask
    reward: int  # game reward of the frame
    lives: int  # lives after the frame
    frame_number: int  # ALE episode frame number after the frame
    ram: np.ndarray  # uint8 (128,) RAM after the frame
    time: float  # seconds since the session started
    screen: np.ndarray | None = (
        None  # uint8 (210, 160, 3) screen after it, when the writer wants it
    )


#: Which field of :class:`FrameRecord` fills which column of :data:`collector.schema.COLUMNS`.
FRAME_FIELDS: dict[str, str] = {
    "actions": "action",
    "keys": "keys",
    "rewards": "reward",
    "lives": "lives",
    "frame_number": "frame_number",
    "time": "time",
    "ram": "ram",
}
assert set(FRAME_FIELDS) == set(COLUMNS), "FrameRecord must cover every schema column"
#: Blocks are collected in these wide types, then checked to fit the column's dtype.
_WIDE = {name: (np.float64 if d.kind == "f" else np.int64) for name, (d, _) in COLUMNS.items()}
_WIDE["ram"] = np.uint8


class RecordingWriter:
    """Records a session of episodes into one ``.h5`` file, crash-safely.

    Usage::

        with RecordingWriter(path, make_header(config, "scripted:random", "random")) as w:
            w.begin_episode(seed, reset_lives, reset_ram, reset_screen)
            w.add_frame(FrameRecord(action, keys, reward, lives, frame_number, ram, t, screen))
            w.end_episode(terminated, truncated, screen)

    Leaving the ``with`` block (normally, by Ctrl-C or by an exception) finalises the file; an
    episode still open then is kept and marked ``complete = False``.

    Args:
        path: the ``.h5`` to create. Its journal is ``path + ".journal"``.
        header: root attributes from :func:`collector.schema.make_header`.
        store_frames: keep RGB frames (else only what replay needs to rebuild them).
        overwrite: replace an existing ``path`` (only once the new file is complete; never
            something that is not a regular file).
    """

    #: :class:`JournalWriter`'s options (a study server's: its frames' level, background)
    journal_options: dict[str, object] = {}  # noqa: RUF012 (read only)

    def __init__(
        self,
        path: str | os.PathLike,
        header: dict[str, object],
        *,
        store_frames: bool = True,
        overwrite: bool = False,
    ):
        self.path = Path(path)
        if self.path.is_dir():
            raise InvadersError(f"{self.path} is a folder, not a file name")
        check_target(self.path, overwrite=overwrite)
        self._made = missing_folders(self.path.parent)  # removed again by discard()
        writable_folder(self.path.parent)
        self.header = dict(header)
        _check_attrs(self.header, "the recording header")
        self.config = check_recordable(
            EnvConfig.from_json(str(header["env_config"])), str(self.path)
        )
        #: A scripted or agent session can be played again: one whose writing fails (a full
        #: disk) leaves nothing. A person's session stays in its journal for ``recover``.
        self.repeatable = str(header["source"]).startswith(("scripted:", "agent:"))
        self.store_frames = store_frames
        self.header["has_frames"] = store_frames
        remove_orphan_tmp(self.path)
        self._journal = JournalWriter(journal_path(self.path), self.header, **self.journal_options)
        self._episode_index = 0
        self._n = 0
        self._open = False
        self._closed = False

    # -- episodes -------------------------------------------------------------------------------
    @property
    def wants_screen(self) -> bool:
        """Whether :meth:`add_frame` needs the next frame's screen (to store it, or to hash it)."""
        return self.store_frames or self._n % CHECKPOINT_EVERY == CHECKPOINT_EVERY - 1

    @property
    def episodes_written(self) -> int:
        return self._episode_index

    @property
    def in_episode(self) -> bool:
        """Whether an episode has begun and not yet ended."""
        return self._open

    def begin_episode(
        self,
        seed: int,
        reset_lives: int,
        reset_ram: np.ndarray,
        reset_screen: np.ndarray,
        **attrs: object,
    ) -> int:
        """Start an episode; returns its index in the file. Extra ``attrs`` are stored too."""
        if self._open:
            raise RuntimeError("begin_episode called twice without end_episode")
        check_seed(seed)
        _check_attrs(attrs, "the episode attributes")
        self._open = True
        self._n = 0
        self._score = 0
        self._new_buffers()
        begin = {
            "index": self._episode_index,
            "seed": int(seed),
            "reset_lives": int(reset_lives),
            "reset_ram": np.asarray(reset_ram, dtype=np.uint8).tolist(),
            "reset_hash": screen_hash(reset_screen).hex(),
            "started": time.time(),
            **attrs,
        }
        self._put_json(BEGIN, begin)
        return self._episode_index

    def add_frame(self, frame: FrameRecord) -> None:
        """Record one emulator frame (its ``screen`` may be None unless :attr:`wants_screen`)."""
        if self._n - self._block_start == CHUNK_FRAMES:
            # a full block goes to the journal with the next frame, not with its own last:
            # were that the episode's last, end_episode's final checkpoint belongs in it
            self._flush_block()
        i = self._n - self._block_start
        cols = self._cols
        cols["actions"][i] = frame.action
        cols["keys"][i] = frame.keys
        cols["rewards"][i] = frame.reward
        cols["lives"][i] = frame.lives
        cols["frame_number"][i] = frame.frame_number
        cols["time"][i] = frame.time
        cols["ram"][i] = frame.ram
        if self._frames is not None:
            self._frames[i] = frame.screen
        if self._n % CHECKPOINT_EVERY == CHECKPOINT_EVERY - 1:
            self._checkpoints.append((self._n, screen_hash(frame.screen)))
        self._n += 1
        self._score += frame.reward

    def end_episode(
        self, terminated: bool, truncated: bool, final_screen: np.ndarray, **attrs: object
    ) -> None:
        """Close the episode (the journal thread fsyncs it at once). Extra ``attrs`` are stored."""
        if not self._open:
            raise RuntimeError("end_episode without begin_episode")
        _check_attrs(attrs, "the episode attributes")
        last = self._n - 1
        if last >= 0 and not any(i == last for i, _ in self._checkpoints):
            self._checkpoints.append((last, screen_hash(final_screen)))
        self._flush_block()
        self._put_json(
            END,
            {
                **attrs,
                "terminated": bool(terminated),
                "truncated": bool(truncated),
                "complete": True,
                # lets a reader of the journal tell a lost last block from a short episode
                END_FRAMES: self._n,
            },
        )
        self._open = False
        self._episode_index += 1

    def discard_episode(self) -> None:
        """Drop the open episode (a restarted game); its index is reused by the next one."""
        if not self._open:
            raise RuntimeError("discard_episode without begin_episode")
        self._put_json(DISCARD, {"index": self._episode_index})
        self._open = False

    # -- session ----------------------------------------------------------------------------
    @property
    def closed(self) -> bool:
        return self._closed

    def close(self, **attrs: object) -> Path:
        """Finish the session: end an open episode as interrupted (``attrs`` are stored with
        it), then build the ``.h5``."""
        if self._closed:
            return self.path
        if self._open:
            _check_attrs(attrs, "the episode attributes")
        self._closed = True
        try:
            if self._open:
                self._flush_block()
                end = {
                    "terminated": False,
                    "truncated": True,
                    "complete": False,
                    END_FRAMES: self._n,
                }
                self._put_json(END, {**attrs, **end})
                self._open = False
                self._episode_index += 1
            try:
                self._journal.close()
                # The journal stays locked until the file is in place, so no recover races this.
                finalise(journal_path(self.path), self.path, overwrite=True, how="clean")
            except InvadersError as exc:
                raise self._failure(exc) from None
        finally:
            self._journal.release()
        return self.path

    def abandon(self) -> None:
        """Stop writing and leave the journal as a crash would (for tests and fatal errors)."""
        if not self._closed:
            self._closed = True
            self._journal.abandon()

    def discard(self) -> None:
        """Stop writing and delete the journal (and the folders this writer made, if empty):
        the session leaves nothing on disk."""
        self._closed = True
        self._journal.abandon()  # again is harmless: its thread has stopped, its file closed
        journal_path(self.path).unlink(missing_ok=True)
        for folder in self._made:
            with contextlib.suppress(OSError):
                folder.rmdir()  # only if empty

    def _put_json(self, kind: int, data: dict[str, object]) -> None:
        try:
            self._journal.put_json(kind, data)
        except InvadersError as exc:
            raise self._failure(exc) from None

    def _failure(self, exc: InvadersError) -> InvadersError:
        """Writing the journal or the file failed (a full disk): the sentence to raise. A
        :attr:`repeatable` session is discarded; a person's stays in its journal."""
        if self.repeatable:
            self.discard()
            return InvadersError(f"{exc}; nothing of this session was kept")
        journal = journal_path(self.path)
        return InvadersError(
            f"{exc}; what was saved stays in {journal} ('invaders recover {self.path}' finishes it)"
        )

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # -- internals --------------------------------------------------------------------------
    def _new_buffers(self) -> None:
        self._block_start = self._n
        self._cols = {
            name: np.zeros((CHUNK_FRAMES, *shape), dtype=_WIDE[name])
            for name, (_dtype, shape) in COLUMNS.items()
        }
        self._frames = (
            np.empty((CHUNK_FRAMES, *SCREEN_SHAPE), dtype=np.uint8) if self.store_frames else None
        )
        self._checkpoints: list[tuple[int, bytes]] = []

    def _flush_block(self) -> None:
        n = self._n - self._block_start
        if n == 0:
            return
        cols = check_block({name: arr[:n] for name, arr in self._cols.items()}, self._block_start)
        frames = None if self._frames is None else self._frames[:n]
        try:
            self._journal.put_block(self._block_start, cols, self._checkpoints, frames)
        except InvadersError as exc:
            raise self._failure(exc) from None
        self._new_buffers()


def missing_folders(folder: Path) -> list[Path]:
    """``folder`` and those of its parents that do not exist yet, deepest first."""
    out = []
    while not folder.exists() and folder != folder.parent:
        out.append(folder)
        folder = folder.parent
    return out


def _check_attrs(attrs: dict[str, object], what: str) -> None:
    """Header and episode attributes become HDF5 attributes: text, booleans, finite-size
    numbers only."""
    for key, value in attrs.items():
        ok = isinstance(value, str | bool | float | np.floating | np.bool_) or (
            isinstance(value, int | np.integer) and -(2**63) <= value < 2**63
        )
        if not ok:
            raise InvadersError(f"{what} field {key!r} is {value!r:.60}, not a number or text")


def check_block(columns: dict[str, np.ndarray], start: int) -> dict[str, np.ndarray]:
    """The block's columns cast to the schema's dtypes, after checking that every value fits.

    Args:
        columns: name -> wide array ``(n, *shape)`` for every column of the schema.
        start: the block's first frame (for the message).
    """
    out = {}
    for name, (dtype, _shape) in COLUMNS.items():
        arr = columns[name]
        if dtype.kind == "f":
            bad = np.flatnonzero(~np.isfinite(arr))
            span = "finite"
        else:
            lo, hi = np.iinfo(dtype).min, np.iinfo(dtype).max
            hi = len(ACTION_NAMES) - 1 if name == "actions" else hi
            bad = np.flatnonzero((arr < lo) | (arr > hi))
            span = f"from {lo} to {hi}"
        if bad.size:
            i = int(bad[0])
            raise InvadersError(
                f"frame {start + i} has {name} {arr[i]}; the {name!r} column holds values {span}"
            )
        out[name] = arr.astype(dtype)
    return out


# --------------------------------------------------------------------------------------------
# Recording files: every .h5 is written here
# --------------------------------------------------------------------------------------------
@dataclass
class Piece:
    """Consecutive frames of an episode as they go into its file: the same run of rows of every
    column (none at all for a piece of checkpoints only), their checkpoints and their
    ``(first frame, zlib bytes)`` frame chunks."""

    columns: dict[str, np.ndarray]
    checkpoints: list[tuple[int, bytes]]
    frame_chunks: list[tuple[int, bytes]]


@dataclass
class EpisodeData:
    """One episode as it goes into a recording file, held whole in memory (an import's).

    ``columns`` are per-frame arrays ``(N, ...)`` in the schema's dtypes (:data:`COLUMNS`; a
    frames-only import lacks ``ram`` and ``lives``) followed by any extra arrays a source keeps
    (an import's ``source_actions``, ``gaze_xy``, ...). ``frame_chunks`` are ``(first frame,
    zlib bytes of a full CHUNK_FRAMES chunk)`` (:func:`collector.journal.encode_frames_chunk`),
    ``None`` for a recording without frames. ``attrs`` hold what the reader requires beside
    what is derived here (``seed``, ``reset_lives``, ``terminated``, ``truncated``,
    ``complete``) and anything else to keep.

    A journal's episode (:class:`JournalEpisodeData`) offers the same members and comes in
    blocks; :func:`write_episode` writes either.
    """

    index: int
    columns: dict[str, np.ndarray]
    checkpoints: list[tuple[int, bytes]]  # (frame, 16-byte screen hash); RESET_FRAME first
    attrs: dict[str, object]
    frame_chunks: list[tuple[int, bytes]] | None = None
    reset_ram: np.ndarray | None = None
    reset_frame: np.ndarray | None = None
    extra_attrs: dict[str, object] = field(default_factory=dict)  # stored after the derived ones
    frame_level: int = FRAME_COMPRESSION_LEVEL  # the zlib level of ``frame_chunks``

    @property
    def length(self) -> int:
        return len(self.columns["actions"])

    @property
    def has_frames(self) -> bool:
        return self.frame_chunks is not None

    @property
    def column_types(self) -> dict[str, tuple[np.dtype, tuple[int, ...], int]]:
        """name -> (dtype, shape of a row, rows): an extra column need not have a row a frame."""
        return {name: (a.dtype, a.shape[1:], len(a)) for name, a in self.columns.items()}

    def pieces(self) -> Iterator[Piece]:
        yield Piece(self.columns, self.checkpoints, self.frame_chunks or [])


@dataclass
class JournalEpisodeData:
    """A journal's episode as it goes into the recording file: its blocks are read from the
    journal one at a time (:func:`collector.journal.journal_blocks`) while it is written."""

    journal: Path
    episode: JournalEpisode
    has_frames: bool
    frame_level: int = FRAME_COMPRESSION_LEVEL  # the zlib level of its blocks' frame chunks
    index: int = field(init=False)
    attrs: dict[str, object] = field(init=False)
    reset_ram: np.ndarray = field(init=False)
    extra_attrs: dict[str, object] = field(init=False)
    reset_frame: None = None

    def __post_init__(self) -> None:
        ep = self.episode
        end = ep.end or {"terminated": False, "truncated": True, "complete": False}
        attrs = {k: v for k, v in ep.begin.items() if k not in ("index", "reset_ram", "reset_hash")}
        attrs.update(
            terminated=bool(end["terminated"]),
            truncated=bool(end["truncated"]),
            complete=bool(end["complete"]),
        )
        skip = ("terminated", "truncated", "complete", END_FRAMES)
        self.index = ep.index
        self.attrs = attrs
        self.reset_ram = np.array(ep.begin["reset_ram"], dtype=np.uint8)
        self.extra_attrs = {k: v for k, v in end.items() if k not in skip}

    @property
    def length(self) -> int:
        return self.episode.length

    @property
    def column_types(self) -> dict[str, tuple[np.dtype, tuple[int, ...], int]]:
        return {name: (dtype, shape, self.length) for name, (dtype, shape) in COLUMNS.items()}

    def pieces(self) -> Iterator[Piece]:
        yield Piece({}, [(RESET_FRAME, bytes.fromhex(str(self.episode.begin["reset_hash"])))], [])
        for b in journal_blocks(self.journal, self.episode):
            chunks = [(b.start, b.frames_chunk)] if self.has_frames else []
            yield Piece(b.columns, b.checkpoints, chunks)


def _column_storage(dtype: np.dtype, size: int) -> dict[str, object]:
    # an empty dataset cannot be chunked; a chunk never needs to fit inside a short one
    return dict(chunks=True, compression="gzip", shuffle=dtype.itemsize > 1) if size else {}


def _column(group: h5py.Group, name: str, arr: np.ndarray) -> None:
    group.create_dataset(name, data=arr, **_column_storage(arr.dtype, arr.size))


class _ColumnWriter:
    """Writes one per-frame dataset of ``n`` rows from consecutive pieces.

    A column that comes whole is written as :func:`_column` writes it. One that comes in
    blocks gets the same dataset (h5py chooses the same chunk shape for the same shape and
    dtype) and is written a whole HDF5 chunk at a time from a buffer of one chunk, so each chunk
    is compressed once, from the same values: the file holds the same bytes as if the column
    had been written at once, and memory holds one chunk (at most 1 MiB) per column.
    """

    def __init__(self, group: h5py.Group, name: str, dtype, shape: tuple, n: int, keep: bool):
        self.group, self.name, self.n = group, name, n
        self.dtype, self.shape = np.dtype(dtype), tuple(shape)
        self.rows = 0  # handed over so far
        self.kept: list[np.ndarray] | None = [] if keep else None
        self.ds: h5py.Dataset | None = None
        self.whole = False  # written at once by _column

    def add(self, arr: np.ndarray) -> None:
        arr = np.asarray(arr)
        if self.kept is not None:
            self.kept.append(arr.copy())
        if self.rows == 0 and len(arr) == self.n:
            _column(self.group, self.name, arr)
            self.rows, self.whole = self.n, True
            return
        if self.ds is None:  # the dataset _column makes of the whole column
            self.ds = self.group.create_dataset(
                self.name,
                shape=(self.n, *self.shape),
                dtype=self.dtype,
                **_column_storage(self.dtype, self.n * math.prod(self.shape)),
            )
            rows = self.ds.chunks[0] if self.ds.chunks else self.n
            self.buffer = np.empty((rows, *self.shape), dtype=self.dtype)
            self.filled = 0  # rows in the buffer
            self.written = 0  # rows in the dataset
        if self.rows + len(arr) > self.n:
            raise ValueError(f"column {self.name!r} gets more than its {self.n} rows")
        self.rows += len(arr)
        while len(arr):
            take = min(len(arr), len(self.buffer) - self.filled)
            self.buffer[self.filled : self.filled + take] = arr[:take]
            self.filled += take
            arr = arr[take:]
            if self.filled == len(self.buffer):
                self._write()

    def _write(self) -> None:
        end = self.written + self.filled
        self.ds[self.written : end] = self.buffer[: self.filled]
        self.written, self.filled = end, 0

    def finish(self) -> np.ndarray | None:
        """Write what is left; returns the column's values if they were kept."""
        if self.rows != self.n:
            raise ValueError(f"column {self.name!r} got {self.rows} of its {self.n} rows")
        if self.ds is None and not self.whole:  # an episode without frames
            self.add(np.zeros((0, *self.shape), dtype=self.dtype))
        if self.ds is not None and self.filled:
            self._write()
        if self.kept is None:
            return None
        return np.concatenate(self.kept) if self.kept else np.zeros(0, self.dtype)


#: Columns whose values the derived attributes need (kept while an episode is written).
_KEPT = ("rewards", "lives")


def write_episode(
    group: h5py.Group,
    ep: EpisodeData | JournalEpisodeData,
    config: EnvConfig,
    after_piece: Callable[[], object] = lambda: None,
) -> None:
    """Write ``ep`` into the empty episode group ``group``, piece by piece (``after_piece`` is
    called after each), with the derived attributes (``score``, ``shaped_score``, ``length``,
    ``agent_steps``) and the metadata checksum."""
    n = ep.length
    columns = {
        name: _ColumnWriter(group, name, dtype, shape, rows, keep=name in _KEPT)
        for name, (dtype, shape, rows) in ep.column_types.items()
    }
    frames = None
    if ep.has_frames:
        frames = group.create_dataset(
            "frames",
            shape=(n, *SCREEN_SHAPE),
            maxshape=(None, *SCREEN_SHAPE),  # so a chunk may be longer than a short episode
            dtype=np.uint8,
            chunks=(CHUNK_FRAMES, *SCREEN_SHAPE),
            compression="gzip",
            compression_opts=ep.frame_level,  # what the chunks were compressed at
        )
    checkpoints: list[tuple[int, bytes]] = []
    for piece in ep.pieces():
        for name, arr in piece.columns.items():
            columns[name].add(arr)
        if frames is not None:
            for start, chunk in piece.frame_chunks:
                frames.id.write_direct_chunk((start, 0, 0, 0), chunk)
        checkpoints += piece.checkpoints
        after_piece()
    kept = {name: column.finish() for name, column in columns.items()}
    group.create_dataset("checkpoint_frames", data=np.array([i for i, _ in checkpoints], "<i4"))
    group.create_dataset(
        "checkpoint_hashes",
        data=np.frombuffer(b"".join(h for _, h in checkpoints), np.uint8).reshape(-1, 16),
    )
    if ep.reset_ram is not None:
        group.create_dataset("reset_ram", data=np.asarray(ep.reset_ram, dtype=np.uint8))
    if ep.reset_frame is not None:
        group.create_dataset("reset_frame", data=np.asarray(ep.reset_frame, dtype=np.uint8))
    rewards = kept["rewards"]
    reset_lives = int(ep.attrs["reset_lives"])
    _raw, shaped = agent_step_rewards(rewards, kept.get("lives"), reset_lives, config)
    a = group.attrs
    for key, value in ep.attrs.items():
        a[key] = value
    a["score"] = int(np.sum(rewards, dtype=np.int64))
    a["shaped_score"] = float(shaped.sum())
    a["length"] = n
    a["agent_steps"] = len(shaped)
    for key, value in ep.extra_attrs.items():
        a[key] = value
    stamp_metadata(a)


class _DiskFile:
    """The file object HDF5 writes a recording through (h5py's ``fileobj`` driver).

    Every write goes straight to the temporary file, so nothing grows in memory with the
    recording. A write the OS refuses (a full disk) is never reported to HDF5: failing inside
    its own writes can end the process with SIGSEGV (HDF5 2.0) when the failed objects are
    freed. The refused bytes are held in memory instead (and read back from there, so HDF5 sees
    a consistent file), the error is remembered, and :meth:`raise_if_failed`, called by the
    writer after every block, stops the writing: memory then holds at most a block's worth.
    """

    def __init__(self, fd: int):
        self.fd = fd
        self.pos = 0
        self.size = 0
        self.error: BaseException | None = None
        self.held: list[tuple[int, bytes]] = []  # (offset, bytes) the OS refused, in order

    def seek(self, pos: int, whence: int = os.SEEK_SET) -> int:
        base = {os.SEEK_SET: 0, os.SEEK_CUR: self.pos, os.SEEK_END: self.size}[whence]
        self.pos = base + pos
        return self.pos

    def tell(self) -> int:
        return self.pos

    def write(self, data) -> int:
        view = memoryview(data).cast("B")
        n, off = len(view), self.pos
        if self.error is None:
            try:
                while view:
                    written = os.pwrite(self.fd, view, off)
                    view, off = view[written:], off + written
            except BaseException as exc:  # a Ctrl-C too: raised by raise_if_failed, not here
                self.error = exc
        if view:
            self.held.append((off, bytes(view)))
        self.pos += n
        self.size = max(self.size, self.pos)
        return n

    def readinto(self, buffer) -> int:
        view = memoryview(buffer).cast("B")
        n, off = len(view), self.pos
        try:
            data = os.pread(self.fd, n, off) if n else b""
        except BaseException as exc:
            self.error, data = self.error or exc, b""
        view[: len(data)] = data
        view[len(data) :] = bytes(n - len(data))
        for at, held in self.held:
            lo, hi = max(at, off), min(at + len(held), off + n)
            if lo < hi:
                view[lo - off : hi - off] = held[lo - at : hi - at]
        self.pos += n
        return n

    def read(self, n: int = -1) -> bytes:
        buffer = bytearray(max(0, self.size - self.pos) if n < 0 else n)
        self.readinto(buffer)
        return bytes(buffer)

    def truncate(self, size: int) -> int:
        if self.error is None:
            try:
                os.ftruncate(self.fd, size)
            except BaseException as exc:
                self.error = exc
        self.size = size
        return size

    def flush(self) -> None:
        pass  # every write went to the OS already; the writer fsyncs the finished file

    def raise_if_failed(self) -> None:
        if self.error is not None:
            raise self.error


def _open_h5(sink: _DiskFile, mode: str) -> h5py.File:
    # No chunk cache: columns come a whole chunk at a time (_ColumnWriter), frames as
    # compressed chunks, so nothing would be read back from it.
    return h5py.File(sink, mode, rdcc_nbytes=0)


def _write_file(
    tmp: Path, header: dict[str, object], episodes: Iterable[EpisodeData | JournalEpisodeData],
    how: str,
) -> None:  # fmt: skip
    """Write the recording holding ``episodes`` into the (empty) file ``tmp``, a block at a time.

    ``how`` is stored as ``finalised`` (``clean``, ``recovered``, ``import``)."""
    config = EnvConfig.from_json(str(header["env_config"]))
    fd = os.open(tmp, os.O_RDWR | os.O_CLOEXEC)
    try:
        sink = _DiskFile(fd)
        with _open_h5(sink, "w") as f:
            for key, value in header.items():
                f.attrs[key] = value
            f.attrs["finalised"] = how
            f.create_group(EPISODES)
        count = 0
        for ep in episodes:
            # Each episode in the file opened afresh: HDF5's metadata cache (its objects, not
            # their bytes on disk, which its size counts) otherwise grows with every episode.
            with _open_h5(sink, "r+") as f:
                group = f[EPISODES].create_group(episode_name(ep.index))
                write_episode(group, ep, config, after_piece=sink.raise_if_failed)
            count += 1
        with _open_h5(sink, "r+") as f:
            f.attrs["episode_count"] = count
            stamp_metadata(f.attrs)
        sink.raise_if_failed()
    finally:
        os.close(fd)


def write_recording(
    out: Path,
    header: dict[str, object],
    episodes: Iterable[EpisodeData | JournalEpisodeData],
    *,
    how: str,
) -> None:
    """Write a recording file at ``out`` atomically (see :func:`write_atomically`), streaming:
    each episode, and each block of one, goes to the temporary file as it comes."""
    write_atomically(out, lambda tmp: _write_file(tmp, header, episodes, how))


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def check_recording(path: Path, shown_as: Path) -> None:
    """Open ``path`` and check every episode's values as every reader of recordings does."""
    with Recording(path, shown_as=shown_as) as rec:
        for ep in rec:
            ep.check_values()


#: A recording's temporary file: ``.NAME.tmpPID-TOKEN`` (``.NAME.tmpPID`` before issue 35).
_TMP_INFIX = ".tmp"


def _create_tmp(out: Path) -> Path:
    """A new, empty temporary file beside ``out``, created exclusively under a name no other
    writer (another thread of this process included) uses."""
    while True:
        tmp = out.with_name(f".{out.name}{_TMP_INFIX}{os.getpid()}-{secrets.token_hex(6)}")
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o666))
        except FileExistsError:
            continue
        return tmp


def write_atomically(out: Path, write: Callable[[Path], object]) -> None:
    """``write(tmp)`` a recording into a new temporary file beside ``out`` (:func:`_create_tmp`),
    fsync it, check that it reads back (:func:`check_recording`), and rename it to ``out``; on
    any failure (a full disk included) nothing is left behind, and the one sentence names
    ``out``, not the temporary file."""
    tmp: Path | None = None
    try:
        tmp = _create_tmp(out)
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        check_recording(tmp, out)
        check_target(out, overwrite=True)
        os.replace(tmp, out)
        _fsync_dir(out.parent)
    except H5_ERRORS as exc:
        detail = getattr(exc, "strerror", None) or _first_line(exc)
        raise InvadersError(f"cannot write {out}: {_named(detail, tmp, out)}") from None
    except InvadersError as exc:
        raise InvadersError(_named(str(exc), tmp, out)) from None
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                tmp.unlink()


def _named(text: str, tmp: Path | None, out: Path) -> str:
    return text if tmp is None else text.replace(str(tmp), str(out))


def journal_episode_data(
    journal: Path, ep: JournalEpisode, has_frames: bool, frame_level: int = FRAME_COMPRESSION_LEVEL
) -> JournalEpisodeData:
    """A journal's episode as it goes into the recording file."""
    return JournalEpisodeData(journal, ep, has_frames, frame_level)


def finalise(journal: Path, out: Path, *, overwrite: bool, how: str) -> JournalContents:
    """Build ``out`` from ``journal`` atomically and check it reads back; then delete the
    journal, or, if anything in it was skipped, keep it as ``out + ".damaged-journal"``. If
    ``out`` cannot be written (a full disk), the journal stays as it was.

    The journal is read twice, a record at a time: once to index and check it
    (:func:`collector.journal.read_journal`), once to copy its blocks into the file, so memory
    does not grow with the session."""
    check_target(out, overwrite=overwrite)
    contents = read_journal(journal)
    has_frames = bool(contents.header.get("has_frames", True))
    level = int(contents.header.get("frame_level", FRAME_COMPRESSION_LEVEL))  # checked on read
    episodes = (journal_episode_data(journal, ep, has_frames, level) for ep in contents.episodes)
    write_recording(out, contents.header, episodes, how=how)
    dispose_journal(journal, out, contents)
    return contents


def dispose_journal(journal: Path, out: Path, contents: JournalContents) -> None:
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


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists (a temporary file's owner, for example)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_orphan_tmp(out: Path) -> list[Path]:
    """Delete temporary files (``.NAME.tmpPID-TOKEN``, or ``.NAME.tmpPID`` as older versions
    named them) that a write killed mid-way left beside ``out`` (only those whose process is
    gone: another thread of this one may be writing its own); returns what was removed."""
    removed = []
    pattern = os.path.join(glob.escape(str(out.parent)), f".{glob.escape(out.name)}{_TMP_INFIX}*")
    for name in glob.glob(pattern):
        q = Path(name)
        pid = q.name.rsplit(_TMP_INFIX, 1)[-1].split("-", 1)[0]
        if not pid.isdigit() or int(pid) == os.getpid() or pid_alive(int(pid)):
            continue
        if q.is_file() and not q.is_symlink():
            q.unlink(missing_ok=True)
            removed.append(q)
    return removed
