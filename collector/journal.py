"""The append-only journal that makes recording crash-safe.

While a session records, everything goes to ``<file>.h5.journal``: a magic line, then records
``kind (u8) | length (u32) | crc32 (u32) | payload``. Frames are compressed on a writer thread
into exactly the bytes of an HDF5 gzip chunk, so turning a journal into the final ``.h5`` (at the
end of a session, or by ``invaders recover`` after a crash) is a copy, not a recompression.

A SIGKILL loses only what had not yet been handed to the OS: the block of frames being filled
(< ``CHUNK_FRAMES`` frames) and any block still on the writer queue. The writer holds an OS lock
(``flock``) on the journal while it writes, so ``recover`` and a second writer refuse a live one.

Reading keeps every intact record: after a record that fails its CRC (or is malformed), it
scans forward for the next record that passes its CRC and goes on from there, reporting what it
skipped (:class:`JournalContents`). Only an incomplete last record is a torn write.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import queue
import re
import secrets
import struct
import threading
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from collector.env_config import RAM_SIZE, SCREEN_SHAPE, EnvConfig
from collector.errors import InvadersError
from collector.reader import bad_actions, bad_times
from collector.schema import (
    CHUNK_FRAMES,
    COLUMNS,
    FORMAT_NAME,
    FRAME_COMPRESSION_LEVEL,
    SCHEMA_VERSION,
)

MAGIC = b"INVADERS-JOURNAL 1\n"
SESSION, BEGIN, BLOCK, END, DISCARD, CLOSE = 1, 2, 3, 4, 5, 6
KIND_NAMES = {1: "session", 2: "begin", 3: "block", 4: "end", 5: "discard", 6: "close"}
_RECORD = struct.Struct("<BII")
_BLOCK = struct.Struct("<IIII")  # start frame, n frames, n checkpoints, compressed frame bytes
_CHECKPOINT = struct.Struct("<i16s")
#: fsync at most this often (SIGKILL needs none; power loss does).
FSYNC_INTERVAL_S = 1.0
#: A background journal's writer thread: its nice (Linux nice is per thread) and the blocks
#: that may wait for it (each 32 frames, about half a second of play).
BACKGROUND_NICE = 10
BACKGROUND_QUEUE = 1
#: Bytes of one frame's columns in a block.
_ROW_BYTES = sum(d.itemsize * math.prod(s) for d, s in COLUMNS.values())
_CHUNK_BYTES = CHUNK_FRAMES * math.prod(SCREEN_SHAPE)
#: The largest payloads the writer produces (zlib's worst case is a few bytes per 16 KiB).
MAX_BLOCK_BYTES = (
    _BLOCK.size
    + CHUNK_FRAMES * (_ROW_BYTES + _CHECKPOINT.size)
    + _CHUNK_BYTES
    + _CHUNK_BYTES // 1000
    + 1024
)
MAX_JSON_BYTES = 1 << 20
_HEX_HASH = re.compile(r"^[0-9a-f]{32}$")
_EPISODE_LIMIT = 10**6
#: The key of an end record that counts the episode's frames (so a lost last block shows).
END_FRAMES = "frames"
_SCAN_WINDOW = 1 << 22


def journal_path(recording_path: str | os.PathLike) -> Path:
    return Path(f"{os.fspath(recording_path)}.journal")


def recording_of(journal: Path) -> Path:
    """The recording a journal becomes (``x.h5`` for ``x.h5.journal``)."""
    return journal.with_name(journal.name.removesuffix(".journal"))


@dataclass
class Block:
    """``CHUNK_FRAMES`` (or, at an episode's end, fewer) consecutive frames of one episode."""

    start: int
    columns: dict[str, np.ndarray]
    checkpoints: list[tuple[int, bytes]]
    frames_chunk: bytes  # zlib stream of a full (CHUNK_FRAMES, 210, 160, 3) chunk, or b""

    @property
    def length(self) -> int:
        return len(self.columns["actions"])


def encode_block(
    start: int,
    columns: dict[str, np.ndarray],
    checkpoints: list[tuple[int, bytes]],
    frames: np.ndarray | None,
    level: int = FRAME_COMPRESSION_LEVEL,
) -> bytes:
    """Serialise a block; compresses ``frames`` ``(n, 210, 160, 3)`` padded to a full chunk
    at zlib ``level``."""
    n = len(columns["actions"])
    chunk = b"" if frames is None else encode_frames_chunk(frames[:n], level)
    parts = [_BLOCK.pack(start, n, len(checkpoints), len(chunk))]
    for name, (dtype, _shape) in COLUMNS.items():
        parts.append(np.ascontiguousarray(columns[name][:n], dtype=dtype).tobytes())
    parts.extend(_CHECKPOINT.pack(i, h) for i, h in checkpoints)
    parts.append(chunk)
    return b"".join(parts)


def encode_frames_chunk(frames: np.ndarray, level: int = FRAME_COMPRESSION_LEVEL) -> bytes:
    """``(n <= CHUNK_FRAMES, 210, 160, 3)`` uint8 frames as the bytes of one HDF5 gzip chunk of
    ``frames`` (padded to a full chunk: HDF5 stores edge chunks full size). Any ``level``
    (1-9) decodes the same: a lower one is faster and larger (benchmarks/RESULTS.md, "Serve
    capacity, round 6")."""
    n = len(frames)
    if n < CHUNK_FRAMES:
        padded = np.zeros((CHUNK_FRAMES, *SCREEN_SHAPE), dtype=np.uint8)
        padded[:n] = frames
        frames = padded
    return zlib.compress(np.ascontiguousarray(frames).data, level)


def decode_block(payload: bytes) -> Block:
    """Parse a block record, checking its sizes and checkpoint indices (``ValueError`` if not)."""
    if len(payload) < _BLOCK.size:
        raise ValueError("block payload is shorter than its header")
    start, n, n_ck, n_chunk = _BLOCK.unpack_from(payload, 0)
    if not 1 <= n <= CHUNK_FRAMES or n_ck > n:
        raise ValueError(f"block claims {n} frames and {n_ck} checkpoints")
    if len(payload) != _BLOCK.size + n * _ROW_BYTES + n_ck * _CHECKPOINT.size + n_chunk:
        raise ValueError("block payload has the wrong size")
    off = _BLOCK.size
    columns = {}
    for name, (dtype, shape) in COLUMNS.items():
        count = n * math.prod(shape)
        arr = np.frombuffer(payload, dtype=dtype, count=count, offset=off).reshape((n, *shape))
        columns[name] = arr
        off += count * dtype.itemsize
    checkpoints = []
    for _ in range(n_ck):
        i, h = _CHECKPOINT.unpack_from(payload, off)
        if not start <= i < start + n or (checkpoints and i <= checkpoints[-1][0]):
            raise ValueError(f"block checkpoint at frame {i} is outside its frames")
        checkpoints.append((i, h))
        off += _CHECKPOINT.size
    return Block(start, columns, checkpoints, payload[off:])


# --------------------------------------------------------------------------------------------
# Locking
# --------------------------------------------------------------------------------------------
def _try_lock(fd: int) -> bool:
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def _create_locked(path: Path) -> int:
    """Create ``path`` exclusively and return its descriptor holding the lock (-1: a recover
    locked it first). The file is made and locked under a name of its own, then linked to
    ``path``: a journal is never seen unlocked, so another process's session cannot take a
    just-created one for a leftover and delete it. Where hard links are not to be had, the
    file is created in place (that brief window then remains)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND
    staged = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.new")
    try:
        fd = os.open(staged, flags, 0o644)
    except OSError:
        fd = -1
    if fd >= 0:
        try:
            _try_lock(fd)  # a name no one else knows: the lock is free
            os.link(staged, path)  # FileExistsError: taken
            return fd
        except FileExistsError:
            os.close(fd)
            raise
        except OSError:  # no hard links on this file system
            os.close(fd)
        finally:
            with contextlib.suppress(OSError):
                os.unlink(staged)
    fd = os.open(path, flags, 0o644)
    if not _try_lock(fd):
        os.close(fd)
        return -1
    return fd


def _is_locked(path: Path) -> bool:
    try:
        with open(path, "rb") as fh:
            return not _try_lock(fh.fileno())
    except OSError:
        return False


def _being_written(path: Path) -> InvadersError:
    return InvadersError(
        f"{recording_of(path)} is being recorded by a running session (its journal is locked); "
        "wait for that session to end"
    )


@contextlib.contextmanager
def locked_journal(path: Path) -> Iterator[None]:
    """Hold the journal's OS lock; refuse (one sentence) a journal that a live session writes."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        raise InvadersError(f"{path}: no such file") from None
    except OSError as exc:
        raise InvadersError(f"cannot read {path}: {exc.strerror}") from None
    try:
        if not _try_lock(fd):
            raise _being_written(path)
        yield
    finally:
        os.close(fd)


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------
class JournalWriter:
    """Appends records to a journal from a background thread, so the caller never waits on disk.

    ``put_*`` calls return at once; a bounded queue applies back-pressure only if the disk cannot
    keep up. A write error is raised (as :class:`InvadersError`) by the next call. The journal
    stays locked until :meth:`release` (after :meth:`close`) or :meth:`abandon`.

    ``frame_level``: the zlib level of the frames' chunks (None: the format's). ``background``
    (a server stepping many games in one process): the writer thread runs at the lowest
    priority (Linux, per thread: SCHED_IDLE, and BACKGROUND_NICE nice levels below its process
    where that is refused), so that the thread stepping the games preempts its compression at
    once (at nice +10 alone a woken game still waited a few ms behind it); and since a thread
    that waits could fall behind its game, at most BACKGROUND_QUEUE blocks wait for it (a kill
    still loses only about the last second): past that the producer waits for it, and
    :attr:`lagged` counts the times it did.
    """

    def __init__(self, path: Path, header: dict[str, object], *,
                 frame_level: int | None = None, background: bool = False):  # fmt: skip
        self.path = path
        self.frame_level = frame_level
        self.background = background
        self.lagged = 0  # puts that found the queue full (background: the writer fell behind)
        self._fd = self._create(path)
        try:
            self._queue: queue.Queue = queue.Queue(maxsize=BACKGROUND_QUEUE if background else 32)
            self._error: BaseException | None = None
            self._last_fsync = 0.0
            self._write(MAGIC)
            if frame_level is not None:  # so the finished file's frames say their level
                header = {**header, "frame_level": frame_level}
            self._write_record(SESSION, json.dumps(header).encode())
            self._fsync()
            self._thread = threading.Thread(target=self._run, name="journal-writer", daemon=True)
            self._thread.start()
        except BaseException as exc:  # a Ctrl-C here must not leave a journal behind
            os.close(self._fd)
            path.unlink(missing_ok=True)
            if isinstance(exc, OSError):
                raise InvadersError(f"cannot write {path}: {exc.strerror}") from None
            raise

    @staticmethod
    def _create(path: Path) -> int:
        for attempt in range(2):
            try:
                fd = _create_locked(path)
            except FileExistsError:
                if attempt == 0 and _holds_no_episode(path):
                    path.unlink(missing_ok=True)  # left by a session stopped as it started
                    continue
                if not path.is_file():
                    raise InvadersError(f"{path} exists and is not a regular file") from None
                if _is_locked(path):
                    raise _being_written(path) from None
                raise InvadersError(
                    f"{path} exists: an earlier session was interrupted; "
                    "run 'invaders recover' on it"
                ) from None
            except OSError as exc:
                raise InvadersError(f"cannot create {path}: {exc.strerror}") from None
            if fd < 0:  # a recover got in first
                raise _being_written(path)
            return fd
        raise AssertionError("unreachable")

    # -- producer side --------------------------------------------------------------------------
    def put_json(self, kind: int, data: dict[str, object]) -> None:
        self._put((kind, json.dumps(data).encode(), None))

    def put_block(
        self,
        start: int,
        columns: dict[str, np.ndarray],
        checkpoints: list[tuple[int, bytes]],
        frames: np.ndarray | None,
    ) -> None:
        """Hand over a block; the arrays must not be modified afterwards."""
        self._put((BLOCK, None, (start, columns, checkpoints, frames)))

    def close(self) -> None:
        """Write the CLOSE record, drain the queue and fsync; the lock is kept until
        :meth:`release`."""
        self._put((CLOSE, b"{}", None))
        self._put(None)
        self._thread.join()
        self._raise_if_failed()

    def flush(self) -> None:
        """Wait until everything put so far is written (benchmarks/bench_serve.py counts the
        writer thread's work so)."""
        self._queue.join()
        self._raise_if_failed()

    def release(self) -> None:
        """Close the file, which releases its lock."""
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def abandon(self) -> None:
        """Stop without a CLOSE record (what a crash leaves, minus the lost tail)."""
        self._put(None)
        self._thread.join()
        self.release()

    def _put(self, item) -> None:
        self._raise_if_failed()
        if self._queue.full():
            self.lagged += 1
        self._queue.put(item)

    def _raise_if_failed(self) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            msg = getattr(err, "strerror", None) or str(err)
            raise InvadersError(
                f"writing the journal of {recording_of(self.path)} failed: {msg}"
            ) from None

    # -- writer thread --------------------------------------------------------------------------
    def _run(self) -> None:
        if self.background:
            with contextlib.suppress(AttributeError, OSError):  # not Linux: as it was
                tid = threading.get_native_id()  # relative: a niced server stays below
                niced = min(os.getpriority(os.PRIO_PROCESS, tid) + BACKGROUND_NICE, 19)
                os.setpriority(os.PRIO_PROCESS, tid, niced)
                os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))  # runs when idle
        while True:
            item = self._queue.get()
            if item is None:
                self._queue.task_done()
                return
            try:
                self._write_item(item)
            finally:
                self._queue.task_done()  # (flush)

    def _write_item(self, item) -> None:
        if self._error is not None:
            return  # keep draining so the producer never blocks
        kind, payload, block = item
        try:
            if block is not None:
                payload = encode_block(*block, self.frame_level or FRAME_COMPRESSION_LEVEL)
            self._write_record(kind, payload)
            now = time.monotonic()
            if kind in (END, DISCARD, CLOSE) or now - self._last_fsync >= FSYNC_INTERVAL_S:
                self._fsync()
        except BaseException as exc:
            self._error = exc

    def _write_record(self, kind: int, payload: bytes) -> None:
        self._write(_RECORD.pack(kind, len(payload), zlib.crc32(payload)) + payload)

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            written = os.write(self._fd, view)
            view = view[written:]

    def _fsync(self) -> None:
        os.fsync(self._fd)
        self._last_fsync = time.monotonic()


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class BlockRef:
    """Where an intact, checked block record lies in the journal: what :func:`read_journal`
    keeps of a block, so that an index of a long session holds no frames."""

    offset: int  # of the record's payload
    size: int  # payload bytes
    crc: int
    start: int  # the block's first frame
    length: int  # its frames


@dataclass
class JournalEpisode:
    index: int
    seed: int
    begin: dict[str, object]
    blocks: list[BlockRef] = field(default_factory=list)
    end: dict[str, object] | None = None  # None: the session stopped mid-episode
    cut: bool = False  # a block was lost: later frames of the episode cannot be placed
    length: int = 0  # frames in ``blocks``
    last_time: float | None = None  # the ``time`` of its last frame (times never decrease)

    def add(self, ref: BlockRef, block: Block) -> None:
        self.blocks.append(ref)
        self.length += ref.length
        self.last_time = float(block.columns["time"][-1])


@dataclass(frozen=True)
class Skipped:
    """A stretch of the journal that did not hold a usable record."""

    offset: int
    length: int  # bytes
    why: str

    def __str__(self) -> str:
        return f"{self.length} bytes at offset {self.offset} ({self.why})"


@dataclass
class JournalContents:
    header: dict[str, object]
    episodes: list[JournalEpisode]
    closed: bool  # the session ended cleanly (CLOSE record present)
    damaged_bytes: int  # bytes of an incomplete last record (a torn write)
    #: damaged stretches followed by intact records, and intact records that could not be placed
    skipped: list[Skipped] = field(default_factory=list)
    kept_as: Path | None = None  # where recover kept a journal it could not use in full
    path: Path | None = None  # the journal read (its blocks: :func:`journal_blocks`)

    @property
    def lossless(self) -> bool:
        """Nothing but (at most) a torn last write was left out."""
        return not self.skipped


class _Bad(ValueError):
    """A CRC-valid record whose content is not what the writer writes."""


def _scalar_attrs(info: dict, where: str) -> None:
    for key, value in info.items():
        if isinstance(value, bool | str):
            continue
        if isinstance(value, int) and -(2**63) <= value < 2**63:
            continue
        if isinstance(value, float):
            continue
        raise _Bad(f"{where} field {key!r} is not a number or text")


def _int(info: dict, key: str, lo: int, hi: int, where: str) -> int:
    value = info.get(key)
    if not isinstance(value, int) or isinstance(value, bool) or not lo <= value < hi:
        raise _Bad(f"{where} field {key!r} is not an integer in [{lo}, {hi})")
    return value


def _json(payload: bytes, where: str) -> dict:
    try:
        info = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as exc:
        raise _Bad(f"{where} is not JSON ({exc})") from None
    if not isinstance(info, dict):
        raise _Bad(f"{where} is not a JSON object")
    return info


def _check_header(info: dict) -> None:
    _scalar_attrs(info, "session header")
    if info.get("format") != FORMAT_NAME or info.get("schema_version") != SCHEMA_VERSION:
        raise _Bad("session header is not an invaders version-1 header")
    for key in ("env_config", "source", "player", "created", "rom_md5"):
        if not isinstance(info.get(key), str):
            raise _Bad(f"session header field {key!r} is missing or not text")
    if not isinstance(info.get("has_frames", True), bool):
        raise _Bad("session header field 'has_frames' is not true or false")
    level = info.get("frame_level", FRAME_COMPRESSION_LEVEL)
    if type(level) is not int or not 1 <= level <= 9:
        raise _Bad("session header field 'frame_level' is not a zlib level from 1 to 9")
    try:
        EnvConfig.from_json(info["env_config"])
    except InvadersError as exc:
        raise _Bad(f"session header: {exc}") from None


def _check_begin(info: dict) -> None:
    ram = info.get("reset_ram")
    if (
        not isinstance(ram, list)
        or len(ram) != RAM_SIZE
        or not all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 256 for v in ram)
    ):
        raise _Bad(f"episode begin field 'reset_ram' is not {RAM_SIZE} bytes")
    if not isinstance(info.get("reset_hash"), str) or not _HEX_HASH.match(info["reset_hash"]):
        raise _Bad("episode begin field 'reset_hash' is not a 16-byte hex hash")
    _int(info, "index", 0, _EPISODE_LIMIT, "episode begin")
    _int(info, "seed", 0, 2**63, "episode begin")
    _int(info, "reset_lives", 0, 256, "episode begin")
    _scalar_attrs({k: v for k, v in info.items() if k != "reset_ram"}, "episode begin")


def _check_end(info: dict) -> None:
    for key in ("terminated", "truncated", "complete"):
        if not isinstance(info.get(key), bool):
            raise _Bad(f"episode end field {key!r} is not true or false")
    if END_FRAMES in info:
        _int(info, END_FRAMES, 0, 2**31, "episode end")
    _scalar_attrs(info, "episode end")


def _block_problem(block: Block, episode: JournalEpisode, max_frames: int) -> str | None:
    """Why a well-formed block's values cannot go into a recording (checked as the reader checks
    a recording's), or None."""
    if episode.length + block.length > max_frames:
        return f"takes the episode past the env config's limit of {max_frames} frames"
    return bad_actions(block.columns["actions"], block.start) or bad_times(
        block.columns["time"], episode.last_time
    )


class _BytesSource:
    """A journal held in memory, read as :class:`_FileSource` reads one on disk."""

    def __init__(self, data: bytes):
        self.data = data
        self.size = len(data)

    def read(self, off: int, n: int) -> bytes:
        return self.data[off : off + n]


class _FileSource:
    """A journal on disk, read where it is needed (``pread``): reading never holds more than
    one record, however long the session."""

    def __init__(self, fd: int):
        self.fd = fd
        self.size = os.fstat(fd).st_size

    def read(self, off: int, n: int) -> bytes:
        n = max(0, min(n, self.size - off))
        data = os.pread(self.fd, n, off)
        while len(data) < n:  # a regular file reads short only at its end
            more = os.pread(self.fd, n - len(data), off + len(data))
            if not more:
                break
            data += more
        return data


_Source = _BytesSource | _FileSource


def _intact_record(src: _Source, off: int) -> tuple[int, bytes] | None:
    """``(kind, payload)`` if an intact record starts at ``off``, else None."""
    head = src.read(off, _RECORD.size + _BLOCK.size)
    if len(head) < _RECORD.size:
        return None
    kind, length, crc = _RECORD.unpack_from(head, 0)
    start = off + _RECORD.size
    limit = MAX_BLOCK_BYTES if kind == BLOCK else MAX_JSON_BYTES
    if kind not in KIND_NAMES or length > limit or start + length > src.size:
        return None
    # What the writer always writes; it keeps resync from taking zero bytes for a record.
    if kind == BLOCK:
        if length < _BLOCK.size:
            return None
        _start, n, n_ck, n_chunk = _BLOCK.unpack_from(head, _RECORD.size)
        if length != _BLOCK.size + n * _ROW_BYTES + n_ck * _CHECKPOINT.size + n_chunk:
            return None
    elif length < 2 or head[_RECORD.size] != ord("{") or src.read(start + length - 1, 1) != b"}":
        return None
    payload = src.read(start, length)
    if zlib.crc32(payload) != crc:
        return None
    return kind, payload


def _resync(src: _Source, off: int) -> int | None:
    """The offset of the next intact record after ``off`` (``None`` if there is none).

    Cheap necessary conditions (a known kind byte, a length that fits and, for JSON records, a
    payload that starts with ``{``) select the candidates; the CRC decides. The journal is
    scanned a window at a time.
    """
    n = src.size
    last = n - _RECORD.size  # a record needs its header
    for lo in range(off + 1, last + 1, _SCAN_WINDOW):
        hi = min(lo + _SCAN_WINDOW, last + 1)
        window = np.frombuffer(src.read(lo, hi - lo + _RECORD.size + 1), dtype=np.uint8)
        kinds = window[: hi - lo]
        rel = np.flatnonzero((kinds >= SESSION) & (kinds <= CLOSE))
        length = window[rel + 1].astype(np.int64) | window[rel + 2].astype(np.int64) << 8
        length |= window[rel + 3].astype(np.int64) << 16 | window[rel + 4].astype(np.int64) << 24
        is_block = window[rel] == BLOCK
        room = n - (lo + rel) - _RECORD.size
        fits = length <= np.minimum(room, np.where(is_block, MAX_BLOCK_BYTES, MAX_JSON_BYTES))
        rel, length, is_block = rel[fits], length[fits], is_block[fits]
        brace = np.zeros(len(rel), dtype=bool)
        brace[length > 0] = window[rel[length > 0] + _RECORD.size] == ord("{")
        for p in (lo + rel[is_block | brace]).tolist():
            if _intact_record(src, p) is not None:
                return p
    return None


def _records(data: bytes | _Source, start: int) -> Iterator[tuple[int, int, bytes] | Skipped]:
    """Intact records ``(offset, kind, payload)`` from ``start``, and the stretches between."""
    src = data if isinstance(data, _FileSource | _BytesSource) else _BytesSource(data)
    off = start
    while off < src.size:
        record = _intact_record(src, off)
        if record is not None:
            kind, payload = record
            yield off, kind, payload
            off += _RECORD.size + len(payload)
            continue
        nxt = _resync(src, off)
        if nxt is None:
            yield Skipped(off, src.size - off, "torn")
            return
        yield Skipped(off, nxt - off, "failed its checksum")
        off = nxt


def _holds_no_episode(path: Path) -> bool:
    """True for an unlocked journal with no intact episode record (a session stopped before
    its first episode began): replacing it loses nothing."""
    try:
        with open(path, "rb") as fh:
            if not _try_lock(fh.fileno()):
                return False
            data = fh.read()
    except OSError:
        return False
    if not data.startswith(MAGIC[: len(data)]) or len(data) > 8 * MAX_JSON_BYTES:
        return False
    return not any(
        isinstance(r, tuple) and r[1] in (BEGIN, BLOCK, END) for r in _records(data, len(MAGIC))
    )


def read_journal(path: Path) -> JournalContents:
    """Index a journal, keeping every intact record; discarded episodes are dropped.

    Every record is read and checked (CRC, content, every block's values as the reader checks a
    recording's), one at a time; what is kept of a block is where it lies
    (:class:`BlockRef`), so the index of a long session is small and
    :func:`journal_blocks` reads the frames when they are written out.

    Damage in the middle is skipped (the reader resynchronises on the next record that passes its
    CRC) and listed in :attr:`JournalContents.skipped`, as are intact records that cannot be
    placed (a block of an episode whose begin record was lost, the frames of an episode after a
    lost block). Raises :class:`InvadersError` only if no session header can be found.
    """
    with _open_journal(path) as fd:
        try:
            return _index(_FileSource(fd), path)
        except OSError as exc:
            raise InvadersError(f"cannot read {path}: {exc.strerror}") from None


@contextlib.contextmanager
def _open_journal(path: Path) -> Iterator[int]:
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except FileNotFoundError:
        raise InvadersError(f"{path}: no such file") from None
    except OSError as exc:
        raise InvadersError(f"cannot read {path}: {exc.strerror}") from None
    try:
        yield fd
    finally:
        os.close(fd)


def _index(src: _Source, path: Path) -> JournalContents:
    """:func:`read_journal` of ``src``: one pass, one record in memory at a time."""
    skipped: list[Skipped] = []
    if src.read(0, len(MAGIC)) != MAGIC:
        record = _intact_record(src, len(MAGIC))
        if record is None or record[0] != SESSION:
            raise InvadersError(f"{path} is not an invaders recording journal")
        skipped.append(Skipped(0, len(MAGIC), "its first line is damaged"))
    header: dict[str, object] | None = None
    episodes: list[JournalEpisode] = []
    current: JournalEpisode | None = None
    last_index = -1
    closed = False
    torn = 0
    max_frames = 0

    def unused(off: int, kind: int, length: int, why: str) -> None:
        skipped.append(Skipped(off, _RECORD.size + length, f"{KIND_NAMES[kind]} record {why}"))

    for item in _records(src, len(MAGIC)):
        if isinstance(item, Skipped):
            if item.why == "torn" and _RECORD.size + _declared_length(src, item.offset) > (
                item.length
            ):
                torn = item.length  # an incomplete last record: the write a crash cut off
            else:
                skipped.append(Skipped(item.offset, item.length, "damaged"))
            continue
        off, kind, payload = item
        try:
            if kind == SESSION:
                info = _json(payload, "session header")
                if header is not None:
                    raise _Bad("is a second session header")
                _check_header(info)
                header = info
                max_frames = EnvConfig.from_json(info["env_config"]).max_episode_frames
            elif header is None:
                raise _Bad("comes before the session header")
            elif kind == BLOCK:
                block = decode_block(payload)
                if current is None:
                    raise _Bad("belongs to no open episode (its begin record was lost)")
                if bool(block.frames_chunk) != bool(header.get("has_frames", True)):
                    raise _Bad("disagrees with the session about storing frames")
                if current.cut or block.start != current.length:
                    current.cut = True
                    raise _Bad(
                        f"of episode {current.index} follows a lost block (frames "
                        f"{current.length}-{block.start - 1} are missing)"
                    )
                why = _block_problem(block, current, max_frames)
                if why is not None:
                    current.cut = True  # the episode is kept up to this block
                    raise _Bad(f"of episode {current.index} cannot be kept: {why}")
                body = off + _RECORD.size
                ref = BlockRef(body, len(payload), zlib.crc32(payload), block.start, block.length)
                current.add(ref, block)
            elif kind == BEGIN:
                info = _json(payload, "episode begin")
                _check_begin(info)
                index = info["index"]
                if index <= last_index:
                    raise _Bad(f"reuses episode index {index}")
                if current is not None and index == current.index:
                    episodes.pop()  # its discard record was lost: a restarted game
                elif current is not None:
                    last_index = current.index  # its end record was lost: kept as interrupted
                current = JournalEpisode(index, info["seed"], info)
                episodes.append(current)
            elif kind == END:
                info = _json(payload, "episode end")
                _check_end(info)
                if current is None:
                    raise _Bad("belongs to no open episode")
                ended = current
                last_index, current = ended.index, None
                frames = info.get(END_FRAMES)
                if not ended.cut and frames is not None and frames != ended.length:
                    # its last blocks were lost: the episode is kept, interrupted at the cut
                    ended.cut = True
                    raise _Bad(
                        f"of episode {ended.index} counts {frames} frames, of which "
                        f"{ended.length} are intact"
                    )
                if not ended.cut:
                    ended.end = info
            elif kind == DISCARD:
                info = _json(payload, "discard")
                if current is None or info.get("index") != current.index:
                    raise _Bad("belongs to no open episode")
                episodes.pop()
                current = None
            elif kind == CLOSE:
                _json(payload, "close")
                closed = True
        except (_Bad, ValueError) as exc:
            unused(off, kind, len(payload), str(exc).removeprefix(f"{KIND_NAMES[kind]} "))
    if header is None:
        bad = [s.why for s in skipped if s.why.startswith("session record")]
        why = f" ({bad[0].removeprefix('session record ')})" if bad else ""
        raise InvadersError(f"{path} is too damaged to recover: its session header is missing{why}")
    for ep in episodes:
        if ep.cut:
            ep.end = None
    return JournalContents(header, episodes, closed, torn, skipped, path=path)


def _declared_length(src: _Source, off: int) -> int:
    head = src.read(off, _RECORD.size)
    if len(head) < _RECORD.size:
        return 1 << 32  # not even a whole record header: torn
    return _RECORD.unpack_from(head, 0)[1]


def journal_blocks(path: Path, episode: JournalEpisode) -> Iterator[Block]:
    """The blocks of an episode of :func:`read_journal`'s index, read from the journal one at a
    time (so a long episode is never in memory at once), each checked against its CRC again."""
    with _open_journal(path) as fd:
        for ref in episode.blocks:
            try:
                payload = os.pread(fd, ref.size, ref.offset)
            except OSError as exc:
                raise InvadersError(f"cannot read {path}: {exc.strerror}") from None
            if len(payload) != ref.size or zlib.crc32(payload) != ref.crc:
                raise InvadersError(f"{path} changed while it was being read; nothing was written")
            yield decode_block(payload)


def episodes_begun(path: Path) -> int:
    """Episodes a journal has begun and not discarded, counted from its records' headers alone
    (payloads are skipped, not checked): a cheap count of a live or crashed session's games, as
    ``invaders serve`` keeps a participant's games per study. Stops at the first record whose
    header is implausible (damage, or the torn end of a live journal); 0 for an unreadable one."""
    begun = 0
    try:
        with _open_journal(path) as fd:
            if os.pread(fd, len(MAGIC), 0) != MAGIC:
                return 0
            off = len(MAGIC)
            while len(head := os.pread(fd, _RECORD.size, off)) == _RECORD.size:
                kind, length, _ = _RECORD.unpack(head)
                if kind not in KIND_NAMES or length > (
                    MAX_BLOCK_BYTES if kind == BLOCK else MAX_JSON_BYTES
                ):
                    break
                begun += kind == BEGIN
                begun -= kind == DISCARD
                off += _RECORD.size + length
    except (InvadersError, OSError):
        return 0
    return max(begun, 0)
