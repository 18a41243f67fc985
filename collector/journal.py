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
) -> bytes:
    """Serialise a block; compresses ``frames`` ``(n, 210, 160, 3)`` padded to a full chunk."""
    n = len(columns["actions"])
    chunk = b"" if frames is None else encode_frames_chunk(frames[:n])
    parts = [_BLOCK.pack(start, n, len(checkpoints), len(chunk))]
    for name, (dtype, _shape) in COLUMNS.items():
        parts.append(np.ascontiguousarray(columns[name][:n], dtype=dtype).tobytes())
    parts.extend(_CHECKPOINT.pack(i, h) for i, h in checkpoints)
    parts.append(chunk)
    return b"".join(parts)


def encode_frames_chunk(frames: np.ndarray) -> bytes:
    """``(n <= CHUNK_FRAMES, 210, 160, 3)`` uint8 frames as the bytes of one HDF5 gzip chunk of
    ``frames`` (padded to a full chunk: HDF5 stores edge chunks full size)."""
    n = len(frames)
    if n < CHUNK_FRAMES:
        padded = np.zeros((CHUNK_FRAMES, *SCREEN_SHAPE), dtype=np.uint8)
        padded[:n] = frames
        frames = padded
    return zlib.compress(np.ascontiguousarray(frames).data, FRAME_COMPRESSION_LEVEL)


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
    """

    def __init__(self, path: Path, header: dict[str, object]):
        self.path = path
        self._fd = self._create(path)
        try:
            self._queue: queue.Queue = queue.Queue(maxsize=32)
            self._error: BaseException | None = None
            self._last_fsync = 0.0
            self._write(MAGIC)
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
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND
        for attempt in range(2):
            try:
                fd = os.open(path, flags, 0o644)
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
            if not _try_lock(fd):  # a recover got in first
                os.close(fd)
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
        while True:
            item = self._queue.get()
            if item is None:
                return
            if self._error is not None:
                continue  # keep draining so the producer never blocks
            kind, payload, block = item
            try:
                if block is not None:
                    payload = encode_block(*block)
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
@dataclass
class JournalEpisode:
    index: int
    seed: int
    begin: dict[str, object]
    blocks: list[Block] = field(default_factory=list)
    end: dict[str, object] | None = None  # None: the session stopped mid-episode
    cut: bool = False  # a block was lost: later frames of the episode cannot be placed

    @property
    def length(self) -> int:
        return sum(b.length for b in self.blocks)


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
    before = float(episode.blocks[-1].columns["time"][-1]) if episode.blocks else None
    return bad_actions(block.columns["actions"], block.start) or bad_times(
        block.columns["time"], before
    )


def _valid_framing(data: bytes, off: int) -> tuple[int, int] | None:
    """``(kind, length)`` if an intact record starts at ``off``, else None."""
    if off + _RECORD.size > len(data):
        return None
    kind, length, crc = _RECORD.unpack_from(data, off)
    start = off + _RECORD.size
    limit = MAX_BLOCK_BYTES if kind == BLOCK else MAX_JSON_BYTES
    if kind not in KIND_NAMES or length > limit or start + length > len(data):
        return None
    # What the writer always writes; it keeps resync from taking zero bytes for a record.
    if kind == BLOCK:
        if length < _BLOCK.size:
            return None
        _start, n, n_ck, n_chunk = _BLOCK.unpack_from(data, start)
        if length != _BLOCK.size + n * _ROW_BYTES + n_ck * _CHECKPOINT.size + n_chunk:
            return None
    elif length < 2 or data[start] != ord("{") or data[start + length - 1] != ord("}"):
        return None
    if zlib.crc32(memoryview(data)[start : start + length]) != crc:
        return None
    return kind, length


def _resync(data: bytes, off: int) -> int | None:
    """The offset of the next intact record after ``off`` (``None`` if there is none).

    Cheap necessary conditions (a known kind byte, a length that fits and, for JSON records, a
    payload that starts with ``{``) select the candidates; the CRC decides.
    """
    arr = np.frombuffer(data, dtype=np.uint8)
    n = len(arr)
    last = n - _RECORD.size  # a record needs its header
    for lo in range(off + 1, last + 1, _SCAN_WINDOW):
        hi = min(lo + _SCAN_WINDOW, last + 1)
        window = arr[lo : min(hi + _RECORD.size + 1, n)].astype(np.int64)
        rel = np.arange(hi - lo)
        kind = window[rel]
        rel = rel[(kind >= SESSION) & (kind <= CLOSE)]
        length = window[rel + 1] | window[rel + 2] << 8 | window[rel + 3] << 16
        length |= window[rel + 4] << 24
        is_block = window[rel] == BLOCK
        room = n - (lo + rel) - _RECORD.size
        fits = length <= np.minimum(room, np.where(is_block, MAX_BLOCK_BYTES, MAX_JSON_BYTES))
        rel, length, is_block = rel[fits], length[fits], is_block[fits]
        brace = np.zeros(len(rel), dtype=bool)
        body = lo + rel[length > 0] + _RECORD.size
        brace[length > 0] = arr[body] == ord("{")
        for p in (lo + rel[is_block | brace]).tolist():
            if _valid_framing(data, p) is not None:
                return p
    return None


def _records(data: bytes, start: int) -> Iterator[tuple[int, int, bytes] | Skipped]:
    """Intact records ``(offset, kind, payload)`` from ``start``, and the stretches between."""
    off = start
    while off < len(data):
        framing = _valid_framing(data, off)
        if framing is not None:
            kind, length = framing
            body = off + _RECORD.size
            yield off, kind, data[body : body + length]
            off = body + length
            continue
        nxt = _resync(data, off)
        if nxt is None:
            yield Skipped(off, len(data) - off, "torn")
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
    """Parse a journal, keeping every intact record; discarded episodes are dropped.

    Damage in the middle is skipped (the reader resynchronises on the next record that passes its
    CRC) and listed in :attr:`JournalContents.skipped`, as are intact records that cannot be
    placed (a block of an episode whose begin record was lost, the frames of an episode after a
    lost block). Raises :class:`InvadersError` only if no session header can be found.
    """
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InvadersError(f"{path}: no such file") from None
    except OSError as exc:
        raise InvadersError(f"cannot read {path}: {exc.strerror}") from None
    skipped: list[Skipped] = []
    if not data.startswith(MAGIC):
        framing = _valid_framing(data, len(MAGIC))
        if framing is None or framing[0] != SESSION:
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

    for item in _records(data, len(MAGIC)):
        if isinstance(item, Skipped):
            if item.why == "torn" and _RECORD.size + _declared_length(data, item.offset) > (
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
                current.blocks.append(block)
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
    return JournalContents(header, episodes, closed, torn, skipped)


def _declared_length(data: bytes, off: int) -> int:
    if off + _RECORD.size > len(data):
        return 1 << 32  # not even a whole record header: torn
    return _RECORD.unpack_from(data, off)[1]
