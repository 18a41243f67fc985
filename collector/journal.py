"""The append-only journal that makes recording crash-safe.

While a session records, everything goes to ``<file>.h5.journal``: a magic line, then records
``kind (u8) | length (u32) | crc32 (u32) | payload``. Frames are compressed on a writer thread
into exactly the bytes of an HDF5 gzip chunk, so turning a journal into the final ``.h5`` (at the
end of a session, or by ``invaders recover`` after a crash) is a copy, not a recompression.

A SIGKILL loses only what had not yet been handed to the OS: the block of frames being filled
(< ``CHUNK_FRAMES`` frames) and any block still on the writer queue. Reading stops at the first
truncated or corrupt record, so a torn last write costs that record only.
"""

from __future__ import annotations

import json
import os
import queue
import struct
import threading
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from collector.env import SCREEN_SHAPE
from collector.errors import InvadersError
from collector.schema import CHUNK_FRAMES, COLUMNS, FRAME_COMPRESSION_LEVEL

MAGIC = b"INVADERS-JOURNAL 1\n"
SESSION, BEGIN, BLOCK, END, DISCARD, CLOSE = 1, 2, 3, 4, 5, 6
_RECORD = struct.Struct("<BII")
_BLOCK = struct.Struct("<IIII")  # start frame, n frames, n checkpoints, compressed frame bytes
_CHECKPOINT = struct.Struct("<i16s")
#: fsync at most this often (SIGKILL needs none; power loss does).
FSYNC_INTERVAL_S = 1.0


def journal_path(recording_path: str | os.PathLike) -> Path:
    return Path(f"{os.fspath(recording_path)}.journal")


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
    chunk = b""
    if frames is not None:
        if n < CHUNK_FRAMES:  # HDF5 stores edge chunks full size
            padded = np.zeros((CHUNK_FRAMES, *SCREEN_SHAPE), dtype=np.uint8)
            padded[:n] = frames[:n]
            frames = padded
        chunk = zlib.compress(np.ascontiguousarray(frames).data, FRAME_COMPRESSION_LEVEL)
    parts = [_BLOCK.pack(start, n, len(checkpoints), len(chunk))]
    for name, (dtype, _shape) in COLUMNS.items():
        parts.append(np.ascontiguousarray(columns[name][:n], dtype=dtype).tobytes())
    parts.extend(_CHECKPOINT.pack(i, h) for i, h in checkpoints)
    parts.append(chunk)
    return b"".join(parts)


def decode_block(payload: bytes) -> Block:
    start, n, n_ck, n_chunk = _BLOCK.unpack_from(payload, 0)
    off = _BLOCK.size
    columns = {}
    for name, (dtype, shape) in COLUMNS.items():
        count = n * int(np.prod(shape, dtype=np.int64))
        arr = np.frombuffer(payload, dtype=dtype, count=count, offset=off).reshape((n, *shape))
        columns[name] = arr
        off += count * dtype.itemsize
    checkpoints = []
    for _ in range(n_ck):
        i, h = _CHECKPOINT.unpack_from(payload, off)
        checkpoints.append((i, h))
        off += _CHECKPOINT.size
    chunk = payload[off : off + n_chunk]
    if len(chunk) != n_chunk or off + n_chunk != len(payload):
        raise ValueError("block payload has the wrong size")
    return Block(start, columns, checkpoints, chunk)


class JournalWriter:
    """Appends records to a journal from a background thread, so the caller never waits on disk.

    ``put_*`` calls return at once; a bounded queue applies back-pressure only if the disk cannot
    keep up. A write error is raised (as :class:`InvadersError`) by the next call.
    """

    def __init__(self, path: Path, header: dict[str, object]):
        self.path = path
        try:
            self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
        except FileExistsError:
            raise InvadersError(
                f"{path} exists: an earlier session was interrupted; run 'invaders recover' on it"
            ) from None
        except OSError as exc:
            raise InvadersError(f"cannot create {path}: {exc.strerror}") from None
        self._queue: queue.Queue = queue.Queue(maxsize=32)
        self._error: BaseException | None = None
        self._last_fsync = 0.0
        self._write(MAGIC)
        self._write_record(SESSION, json.dumps(header).encode())
        self._fsync()
        self._thread = threading.Thread(target=self._run, name="journal-writer", daemon=True)
        self._thread.start()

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
        """Write the CLOSE record, drain the queue, fsync and close the file."""
        self._put((CLOSE, b"{}", None))
        self._put(None)
        self._thread.join()
        os.close(self._fd)
        self._raise_if_failed()

    def abandon(self) -> None:
        """Stop without a CLOSE record (what a crash leaves, minus the lost tail)."""
        self._put(None)
        self._thread.join()
        os.close(self._fd)

    def _put(self, item) -> None:
        self._raise_if_failed()
        self._queue.put(item)

    def _raise_if_failed(self) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            msg = getattr(err, "strerror", None) or str(err)
            raise InvadersError(f"writing the journal {self.path} failed: {msg}") from None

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


@dataclass
class JournalEpisode:
    index: int
    seed: int
    begin: dict[str, object]
    blocks: list[Block] = field(default_factory=list)
    end: dict[str, object] | None = None  # None: the session stopped mid-episode

    @property
    def length(self) -> int:
        return sum(b.length for b in self.blocks)


@dataclass
class JournalContents:
    header: dict[str, object]
    episodes: list[JournalEpisode]
    closed: bool  # the session ended cleanly (CLOSE record present)
    damaged_bytes: int  # bytes after the last intact record (a torn write)


def read_journal(path: Path) -> JournalContents:
    """Parse a journal, keeping every intact record; discarded episodes are dropped."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InvadersError(f"{path}: no such file") from None
    except OSError as exc:
        raise InvadersError(f"cannot read {path}: {exc.strerror}") from None
    if not data.startswith(MAGIC):
        raise InvadersError(f"{path} is not an invaders recording journal")
    off = len(MAGIC)
    header: dict[str, object] | None = None
    episodes: list[JournalEpisode] = []
    current: JournalEpisode | None = None
    closed = False
    while off + _RECORD.size <= len(data):
        kind, length, crc = _RECORD.unpack_from(data, off)
        start = off + _RECORD.size
        payload = data[start : start + length]
        if len(payload) != length or zlib.crc32(payload) != crc:
            break
        try:
            if kind == BLOCK:
                if current is None:
                    break
                block = decode_block(payload)
                if block.start != current.length:
                    break
                current.blocks.append(block)
            else:
                info = json.loads(payload)
                if kind == SESSION:
                    header = info
                elif kind == BEGIN:
                    current = JournalEpisode(int(info["index"]), int(info["seed"]), info)
                    episodes.append(current)
                elif kind == END and current is not None:
                    current.end = info
                    current = None
                elif kind == DISCARD and current is not None:
                    episodes.pop()
                    current = None
                elif kind == CLOSE:
                    closed = True
                else:
                    break
        except (ValueError, KeyError, TypeError):
            break
        off = start + length
    if header is None:
        raise InvadersError(f"{path} is too damaged to recover: its session header is missing")
    return JournalContents(header, episodes, closed, len(data) - off)
