"""Recording format version 1: the names and types that are the public contract.

docs/recording-format.md documents every field; this module is where the code gets them from.
"""

from __future__ import annotations

import datetime as _dt
import functools
import hashlib
import re
from dataclasses import dataclass
from importlib import metadata

import numpy as np

from collector.env_config import RAM_SIZE, EnvConfig, rom_md5
from collector.errors import InvadersError
from collector.text import check_player_name

FORMAT_NAME = "invaders-lab recording"
SCHEMA_VERSION = 1
#: Minor version, stored as ``schema_minor`` by writers of minor features (absent means 0).
#: 1 adds imported frames-only episodes (``replayable``, ``first_mismatch``, ``reset_frame``;
#: no ``ram``/``lives``/``reset_ram``); every 1.0 file is a valid 1.1 file. 2 adds
#: ``metadata_sha256`` to the file's and every episode's attributes; readers check it where it
#: is, and older files (without it) read as before.
SCHEMA_MINOR = 2
#: Minor 3 adds continuation episodes (issue 37, docs/takeover.md): an episode that begins at a
#: recorded moment of another file's episode instead of at reset, named by its
#: :data:`START_ATTRS`. Only files that hold continuations are stamped 3 (every other file stays
#: 1.2, a 1.2 file is a valid 1.3 file); a reader older than 1.3 reads such an episode, but its
#: replay diverges right after reset instead of restoring the start.
CONTINUATION_MINOR = 3
#: The attribute holding the SHA-256 of its group's other attributes (schema 1.2). The frames
#: and columns have their own checks (screen hashes, replay); this one makes a changed seed,
#: score, config or name in the metadata an error instead of a silently different recording.
METADATA_DIGEST = "metadata_sha256"
#: Frames per HDF5 chunk of ``frames`` and per journal block: 32 frames = 0.53 s at 60 fps, so a
#: killed session loses less than a second.
CHUNK_FRAMES = 32
#: A screen-hash checkpoint every this many frames (plus the reset screen and the last frame).
CHECKPOINT_EVERY = 60
#: zlib/gzip level for ``frames`` (level 4: ~1.1 KB/frame at ~1,400 frames/s on one core).
FRAME_COMPRESSION_LEVEL = 4
#: Frame index that stands for the screen right after reset in ``checkpoint_frames``.
RESET_FRAME = -1
#: Game seeds are integers in ``[0, MAX_SEED)`` (what gymnasium accepts and HDF5 stores).
MAX_SEED = 2**63


def check_seed(seed: object, what: str = "seed") -> int:
    """``seed`` as an int, or one sentence saying why it cannot be a game seed."""
    if not isinstance(seed, int | np.integer) or isinstance(seed, bool) or not 0 <= seed < MAX_SEED:
        raise InvadersError(f"the {what} must be an integer from 0 to 2^63 - 1, not {seed!r}")
    return int(seed)


#: Per-frame datasets of an episode other than ``frames``: name -> (dtype, trailing shape).
COLUMNS: dict[str, tuple[np.dtype, tuple[int, ...]]] = {
    "actions": (np.dtype("u1"), ()),
    "keys": (np.dtype("u1"), ()),
    "rewards": (np.dtype("<i2"), ()),
    "lives": (np.dtype("u1"), ()),
    "frame_number": (np.dtype("<i4"), ()),
    "time": (np.dtype("<f8"), ()),
    "ram": (np.dtype("u1"), (RAM_SIZE,)),
}

_SOURCE = re.compile(r"^(human(:[\w.\-]+)?|scripted:[\w.\-]+|agent:[\w.\-/]+)$")


@functools.cache
def package_version(name: str) -> str:
    """An installed package's version, read once a process (~1.5 ms each: the server opens a
    file on a worker's loop as each participant's first game begins; what this process runs
    does not change while it runs)."""
    return metadata.version(name)


def invaders_version() -> str:
    try:
        return package_version("invaders-lab")
    except metadata.PackageNotFoundError:
        return "unknown"


def make_header(config: EnvConfig, source: str, player: str) -> dict[str, object]:
    """Root attributes of a new recording.

    Args:
        source: ``human``, ``human:<dataset>`` (imported), ``scripted:<policy>`` or
            ``agent:<name>``.
        player: who played: a participant id, or the policy/agent name.
    """
    if not _SOURCE.match(source):
        raise InvadersError(
            f"source {source!r} must be 'human', 'human:<dataset>', 'scripted:<policy>' or "
            "'agent:<name>'"
        )
    player = check_player_name(player)  # the rule the reader applies to every file
    now = _dt.datetime.now(_dt.UTC).replace(microsecond=0)
    return {
        "format": FORMAT_NAME,
        "schema_version": SCHEMA_VERSION,
        "schema_minor": SCHEMA_MINOR,
        "env_config": config.to_json(),
        "ale_py_version": package_version("ale-py"),
        "gymnasium_version": package_version("gymnasium"),
        "rom_md5": rom_md5(config.game),
        "player": player,
        "created": now.isoformat(),
        "source": source,
        "invaders_version": invaders_version(),
    }


def metadata_digest(attrs) -> str:
    """SHA-256 (hex) of an HDF5 attribute set's keys and values, ``METADATA_DIGEST`` left out.

    ``attrs`` is an ``h5py`` ``AttributeManager`` (or a mapping of the values it reads back):
    writers stamp the digest of what they wrote as read back, so writer and reader hash the same
    values. Each value counts with its type: a string by its UTF-8 text, anything else by its
    numpy dtype, shape and bytes."""
    h = hashlib.sha256()
    for key in sorted(k for k in attrs if k != METADATA_DIGEST):
        value = attrs[key]
        h.update(key.encode("utf-8", "surrogatepass") + b"\0")
        if isinstance(value, str):
            h.update(b"str\0" + value.encode("utf-8", "surrogatepass"))
        elif isinstance(value, bytes):
            h.update(b"bytes\0" + value)
        else:
            arr = np.asarray(value)
            h.update(f"{arr.dtype.str}{arr.shape}\0".encode())
            if arr.dtype.kind == "O":  # variable-length strings in an array
                h.update("\0".join(str(v) for v in arr.ravel()).encode("utf-8", "surrogatepass"))
            else:
                h.update(arr.tobytes())
        h.update(b"\0\0")
    return h.hexdigest()


def stamp_metadata(attrs) -> None:
    """Store ``metadata_digest(attrs)`` in ``attrs``: last, after every other attribute."""
    attrs[METADATA_DIGEST] = metadata_digest(attrs)


#: A continuation episode's attributes (schema 1.3), name -> (type, meaning): all four or none.
START_ATTRS: dict[str, tuple[type, str]] = {
    "start_file": (str, "the source recording, relative to the continuation's folder"),
    "start_sha256": (str, "the SHA-256 of the source file's bytes when the continuation began"),
    "start_episode": (int, "the source episode's index in its file"),
    "start_frame": (
        int,
        "frames of the source episode played before the start (whole agent steps)",
    ),
}


@dataclass(frozen=True)
class ContinuationStart:
    """Where a continuation episode begins: frame ``frame`` (frames played since reset) of
    episode ``episode`` of the recording ``file`` whose bytes had SHA-256 ``sha256``."""

    file: str
    sha256: str
    episode: int
    frame: int

    def attrs(self) -> dict[str, object]:
        return {
            "start_file": self.file,
            "start_sha256": self.sha256,
            "start_episode": int(self.episode),
            "start_frame": int(self.frame),
        }


def continuation_start(attrs, where: str) -> ContinuationStart | None:
    """The start named by an episode's attributes (None: an episode that begins at reset), or
    one sentence saying why the attributes do not name one."""
    present = [k for k in START_ATTRS if k in attrs]
    if not present:
        return None
    if len(present) != len(START_ATTRS):
        missing = ", ".join(k for k in START_ATTRS if k not in attrs)
        raise InvadersError(f"{where} names a continuation start but lacks {missing}")
    values = {}
    for key, (kind, _meaning) in START_ATTRS.items():
        value = attrs[key]
        if kind is int:
            ok = isinstance(value, int | np.integer) and not isinstance(value, bool) and value >= 0
            value = int(value) if ok else value
        else:
            ok = isinstance(value, str) and value != ""
        if not ok:
            raise InvadersError(f"{where} has {key} = {value!r:.60}, not a valid {kind.__name__}")
        values[key] = value
    if not re.fullmatch(r"[0-9a-f]{64}", values["start_sha256"]):
        raise InvadersError(f"{where} has a start_sha256 that is not a SHA-256 digest")
    return ContinuationStart(
        values["start_file"], values["start_sha256"], values["start_episode"], values["start_frame"]
    )
