"""Writing recordings: :class:`RecordingWriter` takes one :class:`FrameRecord` per emulator frame.

Frames go to an append-only journal (:mod:`collector.journal`) on a background thread, and the
session's ``.h5`` is built from that journal when the session closes
(:func:`collector.recovery.finalise`: a temporary file renamed into place). Each block of
``CHUNK_FRAMES`` frames is checked against the schema's columns once, when it is handed to the
journal, so a value that does not fit its column is an error, never silently wrapped.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from collector.env import ACTION_NAMES, SCREEN_SHAPE, EnvConfig, check_recordable, screen_hash
from collector.errors import InvadersError
from collector.journal import BEGIN, DISCARD, END, JournalWriter, journal_path
from collector.outputs import check_target, writable_folder
from collector.recovery import finalise, remove_orphan_tmp
from collector.schema import CHECKPOINT_EVERY, CHUNK_FRAMES, COLUMNS, check_seed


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
        writable_folder(self.path.parent)
        self.header = dict(header)
        _check_attrs(self.header, "the recording header")
        self.config = check_recordable(
            EnvConfig.from_json(str(header["env_config"])), str(self.path)
        )
        self.store_frames = store_frames
        self.header["has_frames"] = store_frames
        remove_orphan_tmp(self.path)
        self._journal = JournalWriter(journal_path(self.path), self.header)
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
        self._journal.put_json(BEGIN, begin)
        return self._episode_index

    def add_frame(self, frame: FrameRecord) -> None:
        """Record one emulator frame (its ``screen`` may be None unless :attr:`wants_screen`)."""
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
        if i + 1 == CHUNK_FRAMES:
            self._flush_block()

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
        self._journal.put_json(
            END,
            {
                **attrs,
                "terminated": bool(terminated),
                "truncated": bool(truncated),
                "complete": True,
            },
        )
        self._open = False
        self._episode_index += 1

    def discard_episode(self) -> None:
        """Drop the open episode (a restarted game); its index is reused by the next one."""
        if not self._open:
            raise RuntimeError("discard_episode without begin_episode")
        self._journal.put_json(DISCARD, {"index": self._episode_index})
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
        self._closed = True
        try:
            if self._open:
                _check_attrs(attrs, "the episode attributes")
                self._flush_block()
                end = {"terminated": False, "truncated": True, "complete": False}
                self._journal.put_json(END, {**attrs, **end})
                self._open = False
                self._episode_index += 1
            self._journal.close()
            # The journal stays locked until the file is in place, so no recover races this.
            finalise(journal_path(self.path), self.path, overwrite=True, how="clean")
        finally:
            self._journal.release()
        return self.path

    def abandon(self) -> None:
        """Stop writing and leave the journal as a crash would (for tests and fatal errors)."""
        if not self._closed:
            self._closed = True
            self._journal.abandon()

    def discard(self) -> None:
        """Stop writing and delete the journal: the session leaves nothing on disk."""
        self.abandon()
        journal_path(self.path).unlink(missing_ok=True)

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
        self._journal.put_block(self._block_start, cols, self._checkpoints, frames)
        self._new_buffers()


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
