"""Import the CrowdPlay Atari dataset (Gerstgrasser et al., ICLR 2022) into recordings.

Published layout (Farama-Foundation/CrowdPlay, ``dataset/crowdplay_datasets/dataset.py``; the
release unpacks flat into one folder)::

    DIR/dataset.sqlite                 tables episodes(episode_id, environment_id),
                                       environments(environment_id, task_id),
                                       episodekeyworddata(episode_id, agent_id, key, value),
                                       environmentkeyworddata(environment_id, agent_id, key, value),
                                       users(user_id, permanent_user_id, task_id, environment_id,
                                       agent_id); ``value`` is a pickle (SQLAlchemy PickleType)
    DIR/<episode_id>.pickle[.gz|.bz2]  a pickled list of steps, each a dict keyed by agent
                                       (``game_0>player_0``): prev_obs[a]["image"] (the screen
                                       before the step), action[a]["game"], reward[a], done[a],
                                       info[a]["RAM"] (after the step), user_type[a] (1 human,
                                       2 AI), ...

How the data was made (``backend/crowdplay_backend``: ``environments.py``, ``env_factory.py``,
``multiagent_atari.py``, ``gym_wrappers.py``, ``EnvRunner.py``): every Space Invaders task runs
``MultiAgentAtariGame`` (multi-agent-ale-py) with ``repeat_action_probability=0`` (no sticky
actions), ``random_seed=1``, mode ``getAvailableModes(players)[0]``, one ``ale.act`` per step
(frame skip 1) at 60 steps a second, and ALE's *minimal* action set, so an action is an index
0-5 of NOOP, FIRE, RIGHT, LEFT, RIGHTFIRE, LEFTFIRE: the lab's own set. ``info[a]["RAM"]`` is
``ale.getRAM().tolist()`` after each step.

Nothing here unpickles with :mod:`pickle`'s own resolver: :class:`SafeUnpickler` (the pure-Python
unpickler, so its memo is a dict) admits only the globals the format uses, each replaced by a
checking stand-in: numpy arrays and scalars are rebuilt from their dtype, shape and bytes (plain
numeric dtypes, sizes bounded), ``OrderedDict`` becomes a dict, ``datetime`` values are rebuilt
from their fields. Any other global (``os.system``, ``builtins.eval``, ...) is refused in one
sentence before anything is called. Every read is bounded: the file by
:data:`MAX_TRAJECTORY_FILE_BYTES`, what it decompresses to by :data:`MAX_TRAJECTORY_BYTES`, one
item by :data:`MAX_PICKLE_ITEM_BYTES`, and the number of pickle operations by the bytes read
(so a small file that expands to a flood of tiny objects is refused early).
"""

from __future__ import annotations

import bz2
import collections
import contextlib
import datetime as dt
import gzip
import hashlib
import io
import itertools
import math
import os
import pickle
import re
import sqlite3
import struct
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from collector.env import ACTION_NAMES, RAM_SIZE, SCREEN_SHAPE
from collector.errors import InvadersError
from collector.importers.common import (
    INT16,
    ImportedEpisode,
    SourceEpisode,
    Trial,
    _already_imported,
    write_trial,
)
from collector.inputs import open_regular_file, read_regular_file
from collector.outputs import writable_folder
from collector.settings import check_number
from collector.text import is_player_name, plural
from collector.writer import remove_orphan_tmp

DATASET = "CrowdPlay Atari"
DATABASE = "dataset.sqlite"
DEFAULT_AGENT = "game_0>player_0"
SOURCE = "human:crowdplay"
#: The recordings of steps an AI policy played (split off unless ``--humans-only``).
AI_SOURCE, AI_PLAYER = "agent:crowdplay-ai", "crowdplay-ai"
FRAME_RATE = 60.0
#: CrowdPlay's ``user_type`` values.
HUMAN, AI = 1, 2
#: The trajectory file names the release uses, in the order its loader tries them.
SUFFIXES = (".pickle", ".pickle.gz", ".pickle.bz2")
#: CrowdPlay's Space Invaders games (``dump_db.py``'s task definitions): one player, two
#: players, one player beside an AI.
GAMES = ("space_invaders", "space_invaders_2p", "space_invaders_ai")
#: ``task_id`` -> (game, task, recruitment source), from ``dump_db/dump_db.py``: what the
#: environment's keyword data says, used where an environment lacks it.
TASK_DEFINITIONS: dict[str, tuple[str, str, str]] = {
    "space_invaders_2p_competitive_email": ("space_invaders_2p", "competitive", "email"),
    "space_invaders_2p_competitive_mturk": ("space_invaders_2p", "competitive", "mturk"),
    "space_invaders_2p_cooperative_email": ("space_invaders_2p", "cooperative", "email"),
    "space_invaders_2p_cooperative_mturk": ("space_invaders_2p", "cooperative", "mturk"),
    "spaceinvaders_cooperative_socialmedia": ("space_invaders_2p", "cooperative", "socialmedia"),
    "space_invaders_ai_competitive_email": ("space_invaders_ai", "competitive", "email"),
    "space_invaders_ai_competitive_mturk": ("space_invaders_ai", "competitive", "mturk"),
    "space_invaders_ai_competitive_socialmedia": ("space_invaders_ai", "competitive",
                                                  "socialmedia"),
    "space_invaders_ai_cooperative_email": ("space_invaders_ai", "cooperative", "email"),
    "space_invaders_ai_cooperative_mturk": ("space_invaders_ai", "cooperative", "mturk"),
    "space_invaders_ai_cooperative_socialmedia": ("space_invaders_ai", "cooperative",
                                                  "socialmedia"),
    "space_invaders_email": ("space_invaders", "plain", "email"),
    "space_invaders_insideout": ("space_invaders", "insideout", "mturk"),
    "space_invaders_insideout_activetime": ("space_invaders", "insideout_incentives", "mturk"),
    "space_invaders_insideout_allincentives": ("space_invaders", "insideout_incentives", "mturk"),
    "space_invaders_insideout_bonusonly": ("space_invaders", "insideout_incentives", "mturk"),
    "space_invaders_insideout_email": ("space_invaders", "insideout", "email"),
    "space_invaders_insideout_socialmedia": ("space_invaders", "insideout", "socialmedia"),
    "space_invaders_insideout_stricter": ("space_invaders", "insideout", "mturk"),
    "space_invaders_insideout_taskrequirement": ("space_invaders", "insideout_incentives", "mturk"),
    "space_invaders_insideout_timeonly": ("space_invaders", "insideout_incentives", "mturk"),
    "space_invaders_left": ("space_invaders", "left", "mturk"),
    "space_invaders_left_stricter": ("space_invaders", "left", "mturk"),
    "space_invaders_mturk": ("space_invaders", "plain", "mturk"),
    "space_invaders_outsidein": ("space_invaders", "outsidein", "mturk"),
    "space_invaders_outsidein_stricter": ("space_invaders", "outsidein", "mturk"),
    "space_invaders_right": ("space_invaders", "right", "mturk"),
    "space_invaders_right_stricter": ("space_invaders", "right", "mturk"),
    "space_invaders_rowbyrow": ("space_invaders", "rowbyrow", "mturk"),
    "space_invaders_rowbyrow_socialmedia": ("space_invaders", "rowbyrow", "socialmedia"),
    "space_invaders_rowbyrow_stricter": ("space_invaders", "rowbyrow", "mturk"),
    "space_invaders_socialmedia": ("space_invaders", "plain", "socialmedia"),
}  # fmt: skip

# --------------------------------------------------------------------------------------------
# Bounds: what the release's largest inputs need, with room; anything larger is refused
# --------------------------------------------------------------------------------------------
#: ``dataset.sqlite`` is read whole (the release's is tens of MB).
MAX_DATABASE_BYTES = 1 << 30
#: A trajectory file as stored, and what it decompresses to: a step holds a 100,800-byte
#: screen, so 4 GiB is about 11 minutes of one game at 60 steps a second.
MAX_TRAJECTORY_FILE_BYTES = 4 << 30
MAX_TRAJECTORY_BYTES = 4 << 30
#: One pickled keyword value (a number, a string, a date).
MAX_KEYWORD_BYTES = 1 << 16
#: The most one pickle read may ask for (a frame of pickle data, or one bytes object).
MAX_PICKLE_ITEM_BYTES = 16 << 20
#: The most bytes one numpy array may hold, and its most dimensions and longest side.
MAX_ARRAY_BYTES = 1 << 20
MAX_ARRAY_DIMS = 4
MAX_ARRAY_SIDE = 1 << 20
#: A pickle may run this many operations, plus one per this many bytes it has read: CrowdPlay's
#: steps hold hundreds of bytes per operation, a flood of tiny objects holds one or two.
PICKLE_OPS_BASE = 1_000_000
PICKLE_BYTES_PER_OP = 16
#: The most steps one trajectory may hold (about 4.6 hours at 60 steps a second).
MAX_STEPS = 1_000_000
#: Reading the database may take this long before it is refused as damaged.
DATABASE_SECONDS = 30.0
#: Keyword values kept as attributes: strings up to this long.
MAX_ATTR_TEXT = 1000

_EPISODE_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_\-]{0,127}")
_AGENT = re.compile(r"game_\d{1,3}>player_\d{1,3}")
_NUMERIC_DTYPES = {
    "b1", "i1", "u1", "i2", "u2", "i4", "u4", "i8", "u8", "f2", "f4", "f8",
    "?", "b", "B", "h", "H", "i", "I", "l", "L", "q", "Q", "e", "f", "d",
    "bool", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64",
    "float16", "float32", "float64",
}  # fmt: skip


# --------------------------------------------------------------------------------------------
# The restricted unpickler
# --------------------------------------------------------------------------------------------
class _Refused(Exception):
    """A pickle asked for something outside the allowed set (a global, a persistent id)."""


class _Bad(Exception):
    """A stand-in's arguments are not what CrowdPlay's pickles hold."""


class _NdarrayClass:
    """What ``numpy.ndarray`` resolves to: a marker, never called."""


_NDARRAY = _NdarrayClass()


class _Dtype:
    """A dtype named by a plain numeric type string; ``__setstate__`` takes its byte order."""

    def __init__(self, spec: object, align: object = False, copy: object = True):
        if not isinstance(spec, str) or spec not in _NUMERIC_DTYPES:
            raise _Bad(f"a numpy dtype {_describe(spec)} that is not a plain number type")
        self.spec, self.order = spec, "="

    def __setstate__(self, state: object) -> None:
        # numpy's state: (version, byteorder, subarray, names, fields, elsize, alignment, flags)
        if not isinstance(state, tuple) or len(state) < 2 or state[1] not in ("<", ">", "|", "="):
            raise _Bad("a numpy dtype whose state is not a plain number type's")
        if len(state) >= 5 and any(s is not None for s in state[2:5]):
            raise _Bad("a structured or sub-array numpy dtype")
        self.order = state[1]

    def resolve(self) -> np.dtype:
        base = np.dtype(self.spec)
        return base if self.order in ("|", "=") else base.newbyteorder(self.order)


def _dtype_of(value: object) -> np.dtype:
    if not isinstance(value, _Dtype):
        raise _Bad(f"a numpy array whose dtype is {_describe(value)}")
    return value.resolve()


def _shape_of(value: object) -> tuple[int, ...]:
    if not isinstance(value, tuple) or len(value) > MAX_ARRAY_DIMS:
        raise _Bad(f"a numpy array of shape {_describe(value)}")
    for side in value:
        if type(side) is not int or not 0 <= side <= MAX_ARRAY_SIDE:
            raise _Bad(f"a numpy array with a side of {_describe(side)}")
    return value


def _array_from(data: object, dtype: np.dtype, shape: tuple[int, ...], fortran: bool) -> np.ndarray:
    if not isinstance(data, bytes | bytearray):
        raise _Bad(f"a numpy array whose data is {_describe(data)}, not bytes")
    size = math.prod(shape) * dtype.itemsize
    if size > MAX_ARRAY_BYTES:
        raise _Bad(f"a numpy array of {size:,} bytes, more than {MAX_ARRAY_BYTES:,}")
    if len(data) != size:
        raise _Bad(
            f"a numpy array of shape {shape} whose data holds {len(data):,} bytes, not {size:,}"
        )
    return np.frombuffer(bytes(data), dtype).reshape(shape, order="F" if fortran else "C")


class _Array:
    """What ``_reconstruct(ndarray, (0,), b"b")`` gives; ``__setstate__`` fills ``array``."""

    array: np.ndarray | None = None

    def __setstate__(self, state: object) -> None:
        # ndarray's state: (version, shape, dtype, is_fortran, raw bytes)
        if not isinstance(state, tuple) or len(state) != 5 or state[0] != 1:
            raise _Bad("a numpy array whose state is not (1, shape, dtype, fortran, data)")
        if self.array is not None:
            raise _Bad("a numpy array given its state twice")
        _, shape, dtype, fortran, data = state
        self.array = _array_from(data, _dtype_of(dtype), _shape_of(shape), bool(fortran))


def _reconstruct(cls: object, shape: object, typecode: object) -> _Array:
    if cls is not _NDARRAY:
        raise _Bad(f"numpy's _reconstruct of {_describe(cls)}, not of an ndarray")
    return _Array()


def _frombuffer(buf: object, dtype: object, shape: object, order: object = "C") -> np.ndarray:
    """numpy's protocol-5 path: the array's bytes in-band."""
    if isinstance(buf, pickle.PickleBuffer):
        buf = bytes(buf.raw())
    return _array_from(buf, _dtype_of(dtype), _shape_of(shape), order == "F")


def _scalar(dtype: object, data: object = None) -> object:
    """A numpy scalar (``numpy.core.multiarray.scalar``), as the Python number it holds."""
    kind = _dtype_of(dtype)
    if not isinstance(data, bytes) or len(data) != kind.itemsize:
        raise _Bad(f"a numpy scalar whose data is {_describe(data)}")
    return np.frombuffer(data, kind)[0].item()


def _ordered_dict(*args: object) -> dict:
    if args:
        raise _Bad("an OrderedDict built from arguments")
    return {}


def _timedelta(*args: object) -> dt.timedelta:
    if len(args) > 3 or any(type(a) is not int or abs(a) > 10**9 for a in args):
        raise _Bad("a timedelta whose fields are not three small integers")
    try:
        return dt.timedelta(*args)
    except OverflowError:
        raise _Bad("a timedelta out of range") from None


def _from_state(kind: type, size: int) -> Callable[..., object]:
    def build(state: object = None, tz: object = None) -> object:
        if not isinstance(state, bytes) or len(state) != size:
            raise _Bad(f"a {kind.__name__} whose state is not {size} bytes")
        if tz is not None and not isinstance(tz, dt.timezone):
            raise _Bad(f"a {kind.__name__} with a time zone of {_describe(tz)}")
        try:
            return kind(state) if tz is None else kind(state, tz)
        except (TypeError, ValueError):
            raise _Bad(f"a {kind.__name__} out of range") from None

    return build


def _timezone(offset: object, name: object = None) -> dt.timezone:
    if not isinstance(offset, dt.timedelta) or not isinstance(name, str | None):
        raise _Bad("a time zone whose offset is not a timedelta")
    try:
        return dt.timezone(offset) if name is None else dt.timezone(offset, name[:64])
    except ValueError:
        raise _Bad("a time zone out of range") from None


def _codecs_encode(text: object, encoding: object = "utf-8") -> bytes:
    """How protocols 0-2 store bytes: ``_codecs.encode(str, "latin1")``."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise _Bad("an _codecs.encode that is not bytes stored as latin-1 text")
    return text.encode("latin-1")


#: (module, name) -> the stand-in that rebuilds it. numpy 1 names its modules numpy.core.*,
#: numpy 2 numpy._core.*; CrowdPlay's release was written by numpy 1.
ALLOWED_GLOBALS: dict[tuple[str, str], object] = {
    ("numpy", "ndarray"): _NDARRAY,
    ("numpy", "dtype"): _Dtype,
    ("collections", "OrderedDict"): _ordered_dict,
    ("datetime", "timedelta"): _timedelta,
    ("datetime", "datetime"): _from_state(dt.datetime, 10),
    ("datetime", "date"): _from_state(dt.date, 4),
    ("datetime", "time"): _from_state(dt.time, 6),
    ("datetime", "timezone"): _timezone,
    ("_codecs", "encode"): _codecs_encode,
}
for _core in ("numpy.core", "numpy._core"):
    ALLOWED_GLOBALS[(f"{_core}.multiarray", "_reconstruct")] = _reconstruct
    ALLOWED_GLOBALS[(f"{_core}.multiarray", "scalar")] = _scalar
    ALLOWED_GLOBALS[(f"{_core}.numeric", "_frombuffer")] = _frombuffer


class _BoundedStream:
    """A file-like view of ``raw`` for the unpickler: every read bounded, every byte counted,
    a short read an error (the file was cut), a decompressor's error one sentence."""

    def __init__(self, raw, where: str, limit: int):
        self.raw, self.where, self.limit, self.count = raw, where, limit, 0

    def _take(self, data: bytes) -> bytes:
        self.count += len(data)
        if self.count > self.limit:
            raise InvadersError(
                f"{self.where} holds more than {self.limit:,} bytes of pickle data, more than a "
                "trajectory of its kind can"
            )
        return data

    def _failed(self, exc: BaseException) -> InvadersError:
        return InvadersError(
            f"{self.where} is not a readable compressed file ({_short_reason(exc)})"
        )

    def read(self, n: int = -1) -> bytes:
        if not 0 <= n <= MAX_PICKLE_ITEM_BYTES:
            raise _Bad(f"a pickle item of {n:,} bytes, more than {MAX_PICKLE_ITEM_BYTES:,}")
        try:
            data = self.raw.read(n)
            while len(data) < n:  # a stream may return less than asked before its end
                more = self.raw.read(n - len(data))
                if not more:
                    raise InvadersError(f"{self.where} is cut short: its pickle data ends mid-way")
                data += more
        except (OSError, EOFError, ValueError, zlib.error) as exc:
            raise self._failed(exc) from None
        return self._take(data)

    def readline(self) -> bytes:
        try:
            line = self.raw.readline(MAX_PICKLE_ITEM_BYTES + 1)
        except (OSError, EOFError, ValueError, zlib.error) as exc:
            raise self._failed(exc) from None
        if len(line) > MAX_PICKLE_ITEM_BYTES:
            raise _Bad(f"a pickle text line longer than {MAX_PICKLE_ITEM_BYTES:,} bytes")
        return self._take(line)


def _load_bytearray8(self: SafeUnpickler) -> None:
    (size,) = struct.unpack("<Q", self.read(8))
    if size > MAX_PICKLE_ITEM_BYTES:  # the pure-Python unpickler allocates it before reading
        raise _Bad(f"a pickle item of {size:,} bytes, more than {MAX_PICKLE_ITEM_BYTES:,}")
    self.append(bytearray(self.read(size)))


class SafeUnpickler(pickle._Unpickler):
    """Unpickles only what :data:`ALLOWED_GLOBALS` names, with bounded reads and operations.

    The pure-Python unpickler, not the C one: its memo is a dict, where the C unpickler sizes an
    array by the largest memo index a pickle names (one opcode could make it allocate GBs).
    """

    dispatch: ClassVar[dict] = dict(pickle._Unpickler.dispatch)
    dispatch[pickle.BYTEARRAY8[0]] = _load_bytearray8

    def __init__(self, stream: _BoundedStream):
        super().__init__(stream)
        self.stream = stream

    def load(self) -> object:
        """``pickle._Unpickler.load``, counting operations: past
        :data:`PICKLE_OPS_BASE` plus one per :data:`PICKLE_BYTES_PER_OP` bytes read, refused."""
        self._unframer = pickle._Unframer(self._file_read, self._file_readline)
        self.read = self._unframer.read
        self.readinto = self._unframer.readinto
        self.readline = self._unframer.readline
        self.metastack, self.stack = [], []
        self.append = self.stack.append
        self.proto = 0
        read, dispatch, stream = self.read, self.dispatch, self.stream
        ops, budget = 0, PICKLE_OPS_BASE
        try:
            while True:
                key = read(1)
                if not key:
                    raise EOFError
                dispatch[key[0]](self)
                ops += 1
                if ops > budget:
                    budget = PICKLE_OPS_BASE + stream.count // PICKLE_BYTES_PER_OP
                    if ops > budget:
                        raise _Bad(
                            f"more than {budget:,} pickle operations in {stream.count:,} "
                            "bytes, a flood of tiny objects no trajectory holds"
                        )
        except pickle._Stop as stop:
            return stop.value

    def find_class(self, module: str, name: str) -> object:
        try:
            return ALLOWED_GLOBALS[(module, name)]
        except (KeyError, TypeError):
            raise _Refused(f"{module}.{name}"[:120]) from None

    def persistent_load(self, pid: object) -> object:
        raise _Refused("a persistent object id")


def safe_load(raw, where: str, limit: int) -> object:
    """Unpickle the stream ``raw`` (a file as stored or a decompressor on it), or one sentence.

    ``where`` names the input in every message."""
    stream = _BoundedStream(raw, where, limit)
    try:
        return SafeUnpickler(stream).load()
    except _Refused as exc:
        raise InvadersError(
            f"{where} asks to call {exc}, which is outside what CrowdPlay's data holds "
            "(dicts, lists, numbers, strings, bytes, numpy arrays, dates): refused, nothing run"
        ) from None
    except _Bad as exc:
        raise InvadersError(f"{where} holds {exc}: not CrowdPlay's data") from None
    except InvadersError:
        raise
    except RecursionError:
        raise InvadersError(f"{where} is nested too deeply to be CrowdPlay's data") from None
    except MemoryError:
        raise InvadersError(f"{where} needs more memory than this machine has") from None
    except Exception as exc:  # only pickle's own machinery and the stand-ins above ran
        raise InvadersError(
            f"{where} is not a readable pickle ({type(exc).__name__}: {_short_reason(exc)})"
        ) from None


def safe_loads(data: bytes, where: str) -> object:
    return safe_load(io.BytesIO(data), where, len(data))


def _short_reason(exc: BaseException) -> str:
    try:
        text = str(exc).strip().splitlines()
    except Exception:  # a message that cannot be shown (a huge int)
        return type(exc).__name__
    return text[0][:200] if text else type(exc).__name__


def _describe(value: object) -> str:
    """A short description of a value from untrusted data (never its whole repr)."""
    if isinstance(value, bool) or value is None:
        return repr(value)
    if isinstance(value, int):
        return repr(value) if abs(value) < 10**18 else "a huge integer"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        return repr(value[:40])
    if isinstance(value, np.ndarray):
        return f"an array {value.dtype}{value.shape}"
    if isinstance(value, tuple | list):
        return f"a {type(value).__name__} of {len(value)}"
    return f"a {type(value).__name__}"


# --------------------------------------------------------------------------------------------
# The database
# --------------------------------------------------------------------------------------------
@dataclass
class Environment:
    environment_id: str
    task_id: str
    game: str
    task: str
    recruitment: str
    keywords: dict[str, dict[str, object]]  # agent_id (or "all") -> key -> value


@dataclass
class Episode:
    episode_id: str
    environment: Environment
    #: agent_id -> permanent_user_ids of the users who played it
    users: dict[str, list[str]]
    keyword_rows: list[tuple[str, str, bytes]]  # (agent_id, key, pickled value), unread


@dataclass
class Database:
    path: Path
    episodes: list[Episode]


def _connect(path: Path) -> sqlite3.Connection:
    """``path`` read through the bounded reader, opened as a read-only in-memory database."""
    data = read_regular_file(path, MAX_DATABASE_BYTES)
    if not data.startswith(b"SQLite format 3\x00"):
        raise InvadersError(f"{path} is not an SQLite database")
    conn = sqlite3.connect(":memory:")
    try:
        conn.deserialize(data)
        conn.execute("PRAGMA query_only = ON")
    except sqlite3.Error as exc:
        conn.close()
        raise InvadersError(f"{path} is not a readable SQLite database ({exc})") from None
    deadline = time.monotonic() + DATABASE_SECONDS
    # a damaged or crafted file cannot keep a query running: abort past the deadline
    conn.set_progress_handler(lambda: int(time.monotonic() > deadline), 10_000)
    return conn


def _rows(conn: sqlite3.Connection, path: Path, table: str, columns: list[str]) -> list[tuple]:
    """Every row of ``table``'s ``columns``: text columns as str (at most 255 characters, as
    CrowdPlay's schema says), ``value`` as bytes."""
    names = ", ".join(f'"{c}"' for c in columns)
    try:
        rows = conn.execute(f'SELECT {names} FROM "{table}"').fetchall()
    except sqlite3.Error as exc:
        why = "it took too long to read" if "interrupt" in str(exc) else str(exc)
        raise InvadersError(f"{path} is not CrowdPlay's dataset.sqlite: {table}: {why}") from None
    for row in rows:
        for name, value in zip(columns, row, strict=True):
            if name == "value":
                ok = isinstance(value, bytes) and len(value) <= MAX_KEYWORD_BYTES
                want = f"a pickle of at most {MAX_KEYWORD_BYTES:,} bytes"
            else:
                ok = isinstance(value, str) and 0 < len(value) <= 255
                want = "a text of 1 to 255 characters"
            if not ok:
                raise InvadersError(
                    f"{path}: {table}.{name} is {_describe(value)} in a row, not {want}"
                )
    return rows


def read_database(root: Path) -> Database:
    """The episodes of ``root/dataset.sqlite`` with their environments and users."""
    path = root / DATABASE
    if not path.exists():
        raise InvadersError(f"{root} is not a CrowdPlay dataset folder: it has no {DATABASE}")
    conn = _connect(path)
    try:
        envs = _rows(conn, path, "environments", ["environment_id", "task_id"])
        env_kw = _rows(conn, path, "environmentkeyworddata",
                       ["environment_id", "agent_id", "key", "value"])  # fmt: skip
        episodes = _rows(conn, path, "episodes", ["episode_id", "environment_id"])
        ep_kw = _rows(conn, path, "episodekeyworddata", ["episode_id", "agent_id", "key", "value"])
        users = _rows(conn, path, "users", ["user_id", "permanent_user_id", "task_id",
                                            "environment_id", "agent_id"])  # fmt: skip
    finally:
        conn.close()
    keywords: dict[str, dict[str, dict[str, object]]] = collections.defaultdict(
        lambda: collections.defaultdict(dict)
    )
    for env_id, agent_id, key, value in env_kw:
        if agent_id == "all" and key in ("game", "task", "source"):
            where = f"{path} environmentkeyworddata ({env_id}, {agent_id}, {key})"
            keywords[env_id][agent_id][key] = safe_loads(value, where)
    environments: dict[str, Environment] = {}
    for env_id, task_id in envs:
        kw = keywords.get(env_id, {}).get("all", {})
        game, task, recruitment = TASK_DEFINITIONS.get(task_id, ("", "", ""))
        values = [kw.get("game", game), kw.get("task", task), kw.get("source", recruitment)]
        for name, v in zip(("game", "task", "source"), values, strict=True):
            if not isinstance(v, str) or len(v) > 255:
                raise InvadersError(
                    f"{path}: environment {env_id}'s {name} is {_describe(v)}, not a text"
                )
        environments[env_id] = Environment(env_id, task_id, *values, keywords={})
    players: dict[tuple[str, str], list[str]] = collections.defaultdict(list)
    for _user, permanent, _task, env_id, agent_id in users:
        if permanent not in players[(env_id, agent_id)]:
            players[(env_id, agent_id)].append(permanent)
    kw_rows: dict[str, list[tuple[str, str, bytes]]] = collections.defaultdict(list)
    for ep_id, agent_id, key, value in ep_kw:
        kw_rows[ep_id].append((agent_id, key, value))
    out = []
    for ep_id, env_id in sorted(episodes):
        env = environments.get(env_id)
        if env is None:
            raise InvadersError(f"{path}: episode {ep_id[:80]} names environment "
                                f"{env_id[:80]}, which the environments table lacks")  # fmt: skip
        if not _EPISODE_ID.fullmatch(ep_id):
            raise InvadersError(
                f"{path}: episode id {ep_id[:80]!r} is not a file name (letters, digits, _ or -)"
            )
        agents = {a: p for (e, a), p in players.items() if e == env_id}
        out.append(Episode(ep_id, env, agents, kw_rows.get(ep_id, [])))
    return Database(path, out)


# --------------------------------------------------------------------------------------------
# One trajectory
# --------------------------------------------------------------------------------------------
@dataclass
class Trajectory:
    """One agent's view of a trajectory file: ``R`` steps."""

    path: Path
    agents: list[str]
    screens: list[np.ndarray]  # (210, 160, 3) uint8: the screen before each step
    actions: np.ndarray  # int64 (R,): index into the 6 actions
    rewards: np.ndarray  # int64 (R,)
    done: np.ndarray  # bool (R,)
    ram: np.ndarray  # uint8 (R, 128): after each step
    lives: np.ndarray | None  # int8 (R,): info["ale.lives"] after each step, where logged
    control: dict[str, np.ndarray]  # agent -> uint8 (R,) user_type (0 where none was given)


def find_trajectory(root: Path, episode_id: str) -> Path:
    for suffix in SUFFIXES:
        path = root / f"{episode_id}{suffix}"
        if os.path.lexists(path):
            return path
    raise InvadersError(
        f"{root} has no trajectory of episode {episode_id} ({episode_id}.pickle, .pickle.gz or "
        ".pickle.bz2)"
    )


def load_trajectory_file(path: Path) -> object:
    """The unpickled content of a trajectory file, through the bounded, restricted reader."""
    with open_regular_file(path, MAX_TRAJECTORY_FILE_BYTES) as fh:
        name = path.name
        try:
            if name.endswith(".gz"):
                raw = gzip.GzipFile(fileobj=fh, mode="rb")
            elif name.endswith(".bz2"):
                raw = bz2.BZ2File(fh, mode="rb")
            else:
                raw = fh
        except (OSError, ValueError) as exc:
            raise InvadersError(f"{path} is not a readable compressed file ({exc})") from None
        with raw:
            return safe_load(raw, str(path), MAX_TRAJECTORY_BYTES)


def _field(container: object, key: str, where: str, what: str) -> object:
    if not isinstance(container, dict):
        raise InvadersError(f"{where}: {what} is {_describe(container)}, not a dict")
    if key not in container:
        raise InvadersError(f"{where}: {what} has no {key!r}")
    return container[key]


def _int(value: object, where: str, what: str, lo: int, hi: int) -> int:
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if type(value) is bool:
        value = int(value)
    if type(value) is not int or not lo <= value <= hi:
        raise InvadersError(f"{where}: {what} is {_describe(value)}, not an integer {lo} to {hi}")
    return value


def _screen(value: object, where: str) -> np.ndarray:
    arr = value.array if isinstance(value, _Array) else value
    if not isinstance(arr, np.ndarray) or arr.dtype != np.uint8 or arr.shape != SCREEN_SHAPE:
        raise InvadersError(
            f"{where}: the screen is {_describe(arr)}, not a 210x160x3 uint8 Atari screen"
        )
    return arr


def _ram(value: object, where: str) -> np.ndarray:
    if isinstance(value, _Array):
        value = value.array
    if isinstance(value, np.ndarray):
        if (
            value.shape == (RAM_SIZE,)
            and value.dtype.kind in "ui"
            and value.min(initial=0) >= 0
            and value.max(initial=0) <= 255
        ):
            return value.astype(np.uint8)
    elif (
        isinstance(value, list | tuple)
        and len(value) == RAM_SIZE
        and all(type(b) is int and 0 <= b <= 255 for b in value)
    ):
        return np.array(value, dtype=np.uint8)
    raise InvadersError(f"{where}: RAM is {_describe(value)}, not the emulator's 128 bytes")


def read_trajectory(path: Path, agent: str) -> Trajectory:
    """``agent``'s steps of the trajectory file ``path``, each field checked; one sentence for
    anything that is not CrowdPlay's layout."""
    steps = load_trajectory_file(path)
    if not isinstance(steps, list):
        raise InvadersError(f"{path} holds {_describe(steps)}, not CrowdPlay's list of steps")
    if not 1 <= len(steps) <= MAX_STEPS:
        raise InvadersError(f"{path} holds {len(steps):,} steps, not 1 to {MAX_STEPS:,}")
    first = _field(steps[0], "action", f"{path} step 0", "the step")
    if not isinstance(first, dict) or not first:
        raise InvadersError(f"{path} step 0: its actions are {_describe(first)}, not a dict")
    agents = [a for a in first if isinstance(a, str) and _AGENT.fullmatch(a)]
    if agent not in agents:
        raise _NoSuchAgent(", ".join(agents) or "none")
    n = len(steps)
    screens: list[np.ndarray] = []
    actions = np.empty(n, np.int64)
    rewards = np.empty(n, np.int64)
    done = np.empty(n, bool)
    ram = np.empty((n, RAM_SIZE), np.uint8)
    lives = np.empty(n, np.int8)
    has_lives = True
    control = {a: np.zeros(n, np.uint8) for a in agents}
    for i, step in enumerate(steps):
        where = f"{path} step {i}"
        obs = _field(_field(step, "prev_obs", where, "the step"), agent, where, "prev_obs")
        screens.append(_screen(_field(obs, "image", where, f"prev_obs[{agent!r}]"), where))
        act = _field(_field(step, "action", where, "the step"), agent, where, "action")
        if isinstance(act, dict):
            act = _field(act, "game", where, f"action[{agent!r}]")
        actions[i] = _int(act, where, "the action", -(2**31), 2**31 - 1)
        if not 0 <= actions[i] < len(ACTION_NAMES):
            raise InvadersError(
                f"{where}: action {actions[i]} has no counterpart in this environment's "
                f"{len(ACTION_NAMES)} Space Invaders actions (CrowdPlay logs indices 0-5 of "
                "ALE's minimal set)"
            )
        reward = _field(_field(step, "reward", where, "the step"), agent, where, "reward")
        rewards[i] = _int(reward, where, "the reward", *INT16)
        flag = _field(_field(step, "done", where, "the step"), agent, where, "done")
        done[i] = bool(_int(flag, where, "done", 0, 1))
        info = _field(_field(step, "info", where, "the step"), agent, where, "info")
        ram[i] = _ram(_field(info, "RAM", where, f"info[{agent!r}]"), where)
        if has_lives and isinstance(info, dict) and "ale.lives" in info:
            lives[i] = _int(info["ale.lives"], where, "ale.lives", -1, 127)
        else:
            has_lives = False
        types = step.get("user_type", {})
        if not isinstance(types, dict):
            raise InvadersError(f"{where}: user_type is {_describe(types)}, not a dict")
        for a in agents:
            kind = types.get(a)
            control[a][i] = 0 if kind is None else _int(kind, where, f"user_type of {a}", 0, 255)
    steps.clear()  # the screens are kept; everything else of the pickle can go
    return Trajectory(path, agents, screens, actions, rewards, done, ram,
                      lives if has_lives else None, control)  # fmt: skip


class _NoSuchAgent(Exception):
    pass


# --------------------------------------------------------------------------------------------
# Control: runs of human and AI steps
# --------------------------------------------------------------------------------------------
def control_runs(types: np.ndarray) -> list[tuple[int, int, int]]:
    """``(kind, start, stop)`` for each maximal run of one ``user_type`` (1 human, 2 AI, other:
    nobody), in order."""
    kinds = np.where(np.isin(types, (HUMAN, AI)), types, 0)
    cuts = [0, *(np.flatnonzero(kinds[1:] != kinds[:-1]) + 1).tolist(), len(kinds)]
    return [(int(kinds[a]), a, b) for a, b in itertools.pairwise(cuts)]


def describe_control(types: np.ndarray) -> str:
    kinds = set(np.unique(types).tolist())
    if kinds == {HUMAN}:
        return "human"
    if kinds == {AI}:
        return "AI"
    if kinds <= {0} or not kinds & {HUMAN, AI}:
        return "none"
    return "mixed"


def _source_episode(
    traj: Trajectory, start: int, stop: int, kind: int, two_player: bool, index: int
) -> SourceEpisode | None:
    """Steps ``start .. stop - 1`` as one source episode (``None`` if they make no frame).

    The screen after the run's last step is the next step's ``prev_obs``, so a run followed by
    another keeps all its actions; the trajectory's last step has no screen after it and its
    action is dropped, as the other importers drop their last row's."""
    rows = np.arange(start, min(stop + 1, len(traj.actions)))
    if len(rows) < 2:
        return None
    if two_player:
        reason = "a two-player game: the lab's emulator runs one player"
    elif start > 0:
        reason = f"it starts at step {start}, mid-game, where no emulator state was saved"
    else:
        reason = ""
    attrs: dict[str, object] = {
        "source_first_step": int(start),
        "control": "human" if kind == HUMAN else "AI",
    }
    if reason:
        attrs["unverified_reason"] = reason
    columns = {} if traj.lives is None else {"source_lives": traj.lives[rows]}
    return SourceEpisode(
        name=f"{traj.path.name}#{index}",
        full_actions=traj.actions[rows],
        rewards=traj.rewards[rows],
        frame_ids=rows.astype(np.int64),
        times=(rows - start) / FRAME_RATE,
        terminated=bool(traj.done[rows[-1]]),
        screen=lambda r, rows=rows: traj.screens[rows[r]],
        where=lambda r, rows=rows: f"{traj.path} step {rows[r]}",
        attrs=attrs,
        columns=columns,
        minimal_actions=True,
        ram=traj.ram[rows],
        simulate=not reason,
    )


# --------------------------------------------------------------------------------------------
# Selecting episodes and naming their recordings
# --------------------------------------------------------------------------------------------
def player_name(permanent_id: str) -> str:
    """The lab's player name for a CrowdPlay ``permanent_user_id`` (a 40-hex-digit hash in the
    release): ``cp-`` and its first 37 characters, or of its SHA-256 where it is not a name."""
    if is_player_name(f"cp-{permanent_id}"):
        return f"cp-{permanent_id}"
    if re.fullmatch(r"[0-9a-f]+", permanent_id):
        return f"cp-{permanent_id[:37]}"
    return f"cp-{hashlib.sha256(permanent_id.encode('utf-8', 'surrogatepass')).hexdigest()[:37]}"


def _attr_value(value: object) -> object | None:
    """A keyword value as an HDF5 attribute, or ``None`` for what is not kept."""
    if isinstance(value, bool):
        return value
    if isinstance(value, int):
        return value if -(2**63) <= value < 2**63 else None
    if isinstance(value, float):
        return value
    if isinstance(value, dt.timedelta):
        return value.total_seconds()
    if isinstance(value, dt.date | dt.time):
        return value.isoformat()
    if isinstance(value, str):
        return value[:MAX_ATTR_TEXT]
    return None


def _attr_key(key: str) -> str:
    return "crowdplay_" + re.sub(r"[^a-z0-9]+", "_", key.lower()).strip("_")[:60]


@dataclass
class Options:
    games: tuple[str, ...] = ("space_invaders",)
    tasks: tuple[str, ...] = ()
    sources: tuple[str, ...] = ()
    agent: str = DEFAULT_AGENT
    humans_only: bool = False
    limit: int | None = None
    overwrite: bool = False


def check_options(opts: Options) -> None:
    bad = [g for g in opts.games if g not in GAMES]
    if bad:
        raise InvadersError(
            f"--game {bad[0]!r} is not one of CrowdPlay's Space Invaders games "
            f"({', '.join(GAMES)}); this lab models Space Invaders only"
        )
    if not _AGENT.fullmatch(opts.agent):
        raise InvadersError(
            f"--agent {opts.agent[:40]!r} is not a CrowdPlay agent such as {DEFAULT_AGENT}"
        )
    if opts.limit is not None:
        check_number(opts.limit, "--limit", minimum=1)


def select(db: Database, opts: Options) -> tuple[list[Episode], collections.Counter]:
    """The episodes the options ask for, in episode-id order, and how many each filter left out."""
    left_out: collections.Counter = collections.Counter()
    chosen = []
    for ep in db.episodes:
        env = ep.environment
        if env.game not in opts.games:
            left_out["another game"] += 1
        elif opts.tasks and env.task not in opts.tasks:
            left_out["another task"] += 1
        elif opts.sources and env.recruitment not in opts.sources:
            left_out["another recruitment source"] += 1
        else:
            chosen.append(ep)
    if opts.limit is not None:
        left_out["past --limit"] += max(0, len(chosen) - opts.limit)
        chosen = chosen[: opts.limit]
    return chosen, left_out


def _stem(ep: Episode, agent: str, ai: bool) -> str:
    stem = f"crowdplay_{ep.episode_id}"
    if agent != DEFAULT_AGENT:
        stem += "_" + agent.replace(">", "_")
    return stem + ("_ai" if ai else "")


# --------------------------------------------------------------------------------------------
# The import
# --------------------------------------------------------------------------------------------
@dataclass
class Tally:
    episodes: int = 0  # CrowdPlay episodes read
    already: int = 0  # skipped: already imported
    files: int = 0
    recorded: int = 0  # recording episodes written
    verified: int = 0
    frames: int = 0
    unverified: collections.Counter = field(default_factory=collections.Counter)
    skipped: collections.Counter = field(default_factory=collections.Counter)
    dropped_steps: collections.Counter = field(default_factory=collections.Counter)


def _unverified_reason(attrs: dict[str, object], result: ImportedEpisode) -> str:
    if attrs.get("unverified_reason"):
        return str(attrs["unverified_reason"]).split(":")[0].split(",")[0]
    what = {
        "reset screen": "the reset screen differs",
        "screen": "a screen differs",
        "reward": "a reward differs",
        "ram": "the RAM differs",
        "ended early": "the game ended early",
    }.get(result.mismatch or "", "differs")
    return f"{what} from the emulator's"


def _episode_attrs(ep: Episode, agent: str) -> dict[str, object]:
    out: dict[str, object] = {}
    for agent_id, key, blob in ep.keyword_rows:
        if agent_id not in (agent, "all"):
            continue
        where = f"episodekeyworddata ({ep.episode_id}, {agent_id[:40]}, {key[:40]})"
        value = _attr_value(safe_loads(blob, where))
        if value is not None:
            out[_attr_key(key) if agent_id == agent else _attr_key(f"all {key}")] = value
    return out


def _trials(
    ep: Episode, traj: Trajectory, opts: Options, tally: Tally, root: Path
) -> list[tuple[Trial, str]]:
    """The recordings one CrowdPlay episode makes: ``[(trial, source)]``, AI's first."""
    env, agent = ep.environment, opts.agent
    two_player = len(traj.agents) > 1 or env.game != "space_invaders"
    others = [a for a in traj.agents if a != agent]
    base: dict[str, object] = {
        "dataset": DATASET,
        "dataset_version": root.resolve().name,
        "source_path": str(traj.path),
        "source_episode_id": ep.episode_id,
        "source_environment_id": env.environment_id,
        "source_task_id": env.task_id,
        "game": env.game,
        "task": env.task,
        "recruitment_source": env.recruitment,
        "agent": agent,
        "agents_in_game": len(traj.agents),
        "control_of_agent": describe_control(traj.control[agent]),
        **_episode_attrs(ep, agent),
    }
    if others:
        base["other_agent"] = ";".join(others)
        base["other_agent_control"] = ";".join(describe_control(traj.control[a]) for a in others)
        other_ids = [p for a in others for p in ep.users.get(a, [])]
        if other_ids:
            base["other_player"] = ";".join(player_name(p) for p in other_ids)
    runs = {HUMAN: [], AI: []}
    for kind, a, b in control_runs(traj.control[agent]):
        if kind == 0 or (kind == AI and opts.humans_only):
            tally.dropped_steps["nobody in control" if kind == 0 else "AI control"] += b - a
            continue
        src = _source_episode(traj, a, b, kind, two_player, len(runs[kind]))
        if src is None:
            tally.dropped_steps["runs too short for a frame"] += b - a
        else:
            runs[kind].append(src)
    out = []
    if runs[AI]:
        attrs = dict(base, control="AI")
        trial = Trial(_stem(ep, agent, True), AI_PLAYER, attrs, lambda s=runs[AI]: iter(s))
        out.append((trial, AI_SOURCE))
    if runs[HUMAN]:
        ids = ep.users.get(agent, [])
        if len(ids) != 1:
            why = "no user" if not ids else f"{len(ids)} different users"
            tally.skipped[f"human steps but {why} recorded for the agent"] += 1
        else:
            attrs = dict(base, control="human", player_permanent_id=ids[0])
            trial = Trial(_stem(ep, agent, False), player_name(ids[0]), attrs,
                          lambda s=runs[HUMAN]: iter(s))  # fmt: skip
            out.append((trial, SOURCE))
    if not runs[HUMAN] and not runs[AI]:
        tally.skipped["never under human control"] += 1
    return out


def _done(path: Path, overwrite: bool) -> bool:
    """Whether ``path`` is already an import to keep (refusing what is not a recording)."""
    remove_orphan_tmp(path)
    if not path.exists():
        return False
    if not path.is_file():
        raise InvadersError(f"{path} exists and is not a regular file")
    if overwrite:
        return False
    if not _already_imported(path):
        raise InvadersError(f"{path} exists and is not an import; pass --overwrite")
    return True


def import_dataset(root: str | os.PathLike, out_dir: str | os.PathLike, opts: Options) -> Tally:
    """Import the episodes ``opts`` selects from the CrowdPlay folder ``root`` into
    ``out_dir/<name>.h5``, one recording per episode and kind of control; returns the tally.

    Restartable per episode; the database and the selection are read in full before anything
    is written, and a refused episode leaves no file (nor an empty folder it made) behind."""
    root, out = Path(root), Path(out_dir)
    check_options(opts)
    if not root.is_dir():
        raise InvadersError(f"{root}: no such folder (expected the unpacked CrowdPlay dataset)")
    db = read_database(root)
    chosen, left_out = select(db, opts)
    if not chosen:
        raise InvadersError(
            f"{db.path} holds no episodes of {', '.join(opts.games)} that the options select"
        )
    paths = {ep.episode_id: find_trajectory(root, ep.episode_id) for ep in chosen}
    if out.exists() and not out.is_dir():
        raise InvadersError(f"--out {out} exists and is not a folder")
    created = not out.exists()
    writable_folder(out)
    try:
        return _import_all(chosen, paths, out, root, opts, left_out)
    except BaseException:
        if created:
            with contextlib.suppress(OSError):
                out.rmdir()
        raise


def _import_all(chosen, paths, out: Path, root: Path, opts: Options, left_out) -> Tally:
    tally = Tally()
    t0 = time.perf_counter()
    for k, ep in enumerate(chosen, 1):
        head = f"[{k}/{len(chosen)}] {ep.episode_id}"
        human = out / f"{_stem(ep, opts.agent, False)}.h5"
        if _done(human, opts.overwrite):
            tally.already += 1
            print(f"{head}: already imported, skipped", flush=True)
            continue
        try:
            traj = read_trajectory(paths[ep.episode_id], opts.agent)
        except _NoSuchAgent as exc:
            tally.skipped[f"no agent {opts.agent} in the game"] += 1
            print(f"{head}: no agent {opts.agent} (it has {exc}), skipped", flush=True)
            continue
        tally.episodes += 1
        trials = _trials(ep, traj, opts, tally, root)
        if not trials:
            print(f"{head}: nothing to import for {opts.agent}, skipped", flush=True)
        for trial, source in trials:
            path = out / f"{trial.name}.h5"
            if _done(path, opts.overwrite):
                continue
            results = write_trial(trial, path, source)
            tally.files += 1
            tally.recorded += len(results)
            tally.frames += sum(r.frames for r in results)
            kinds = []
            for src, r in zip(trial.episodes(), results, strict=True):
                if r.replayable:
                    tally.verified += 1
                    kinds.append("verified")
                else:
                    why = _unverified_reason(src.attrs, r)
                    tally.unverified[why] += 1
                    kinds.append(f"unverified ({why})")
            rate = tally.frames / max(time.perf_counter() - t0, 1e-9)
            print(f"{head} -> {path.name}: {sum(r.frames for r in results)} frames, "
                  f"{', '.join(kinds)}  [{rate:,.0f} frames/s]", flush=True)  # fmt: skip
        del traj
    _report(tally, left_out, out)
    return tally


def _report(tally: Tally, left_out: collections.Counter, out: Path) -> None:
    def reasons(counter: collections.Counter) -> str:
        return "; ".join(f"{n} {why}" for why, n in counter.most_common() if n)

    unverified = sum(tally.unverified.values())
    line = (
        f"imported {plural(tally.episodes, 'CrowdPlay episode')} ({tally.already} already "
        f"there) into {plural(tally.files, 'file')}: {plural(tally.recorded, 'episode')}, "
        f"{tally.verified} verified, {unverified} unverified"
    )
    if unverified:
        line += f" ({reasons(tally.unverified)})"
    print(f"{line}, {plural(tally.frames, 'frame')} -> {out}")
    if sum(tally.skipped.values()):
        print(f"skipped: {reasons(tally.skipped)}")
    if sum(tally.dropped_steps.values()):
        print(f"steps not imported: {reasons(tally.dropped_steps)}")
    if sum(left_out.values()):
        print(f"not selected: {reasons(left_out)}")
