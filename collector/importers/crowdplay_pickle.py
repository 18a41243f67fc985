"""The restricted unpickler for CrowdPlay's data: its trajectory files and its database's
keyword values (``PickleType``).

Nothing here unpickles with :mod:`pickle`'s own resolver: :class:`SafeUnpickler` (the pure-Python
unpickler, so its memo is a dict) admits only the globals the format uses, each replaced by a
checking stand-in: numpy arrays and scalars are rebuilt from their dtype, shape and bytes (plain
numeric dtypes, sizes bounded), ``OrderedDict`` becomes a dict, ``datetime`` values are rebuilt
from their fields. Any other global (``os.system``, ``builtins.eval``, ...) is refused in one
sentence before anything is called. Every read is bounded: what a file decompresses to by the
caller's limit, one item by :data:`MAX_PICKLE_ITEM_BYTES`, and the number of pickle operations
by the bytes read (so a small file that expands to a flood of tiny objects is refused early).
"""

from __future__ import annotations

import datetime as dt
import io
import math
import pickle
import struct
import zlib
from collections.abc import Callable
from typing import ClassVar

import numpy as np

from collector.errors import InvadersError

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
#: The dtypes a pickled array or scalar may have: plain numbers.
_NUMERIC_DTYPES = {
    "b1", "i1", "u1", "i2", "u2", "i4", "u4", "i8", "u8", "f2", "f4", "f8",
    "?", "b", "B", "h", "H", "i", "I", "l", "L", "q", "Q", "e", "f", "d",
    "bool", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64",
    "float16", "float32", "float64",
}  # fmt: skip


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
            raise _Bad(f"a numpy dtype {describe_value(spec)} that is not a plain number type")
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
        raise _Bad(f"a numpy array whose dtype is {describe_value(value)}")
    return value.resolve()


def _shape_of(value: object) -> tuple[int, ...]:
    if not isinstance(value, tuple) or len(value) > MAX_ARRAY_DIMS:
        raise _Bad(f"a numpy array of shape {describe_value(value)}")
    for side in value:
        if type(side) is not int or not 0 <= side <= MAX_ARRAY_SIDE:
            raise _Bad(f"a numpy array with a side of {describe_value(side)}")
    return value


def _array_from(data: object, dtype: np.dtype, shape: tuple[int, ...], fortran: bool) -> np.ndarray:
    if not isinstance(data, bytes | bytearray):
        raise _Bad(f"a numpy array whose data is {describe_value(data)}, not bytes")
    size = math.prod(shape) * dtype.itemsize
    if size > MAX_ARRAY_BYTES:
        raise _Bad(f"a numpy array of {size:,} bytes, more than {MAX_ARRAY_BYTES:,}")
    if len(data) != size:
        raise _Bad(
            f"a numpy array of shape {shape} whose data holds {len(data):,} bytes, not {size:,}"
        )
    return np.frombuffer(bytes(data), dtype).reshape(shape, order="F" if fortran else "C")


class PickledArray:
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


def _reconstruct(cls: object, shape: object, typecode: object) -> PickledArray:
    if cls is not _NDARRAY:
        raise _Bad(f"numpy's _reconstruct of {describe_value(cls)}, not of an ndarray")
    return PickledArray()


def _frombuffer(buf: object, dtype: object, shape: object, order: object = "C") -> np.ndarray:
    """numpy's protocol-5 path: the array's bytes in-band."""
    if isinstance(buf, pickle.PickleBuffer):
        buf = bytes(buf.raw())
    return _array_from(buf, _dtype_of(dtype), _shape_of(shape), order == "F")


def _scalar(dtype: object, data: object = None) -> object:
    """A numpy scalar (``numpy.core.multiarray.scalar``), as the Python number it holds."""
    kind = _dtype_of(dtype)
    if not isinstance(data, bytes) or len(data) != kind.itemsize:
        raise _Bad(f"a numpy scalar whose data is {describe_value(data)}")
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
            raise _Bad(f"a {kind.__name__} with a time zone of {describe_value(tz)}")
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


def describe_value(value: object) -> str:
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
