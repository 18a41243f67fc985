"""Reading recordings (format version 1; docs/recording-format.md documents every field).

:class:`Recording` reads a finished file and hides h5py: episodes, metadata, per-frame arrays,
and agent-step views. Everything read is checked at the boundary: an episode is opened only once
every per-frame dataset has the schema's dtype and shape, all their lengths agree with the
episode's ``length``, and no dataset claims more data than the episode's frame limit or the
file's stored bytes allow (so a damaged size never makes numpy allocate it). Any h5py/HDF5 error
becomes one :class:`InvadersError` sentence naming the file and the object.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from collector.env_config import (
    ACTION_NAMES,
    RAM_SIZE,
    SCREEN_SHAPE,
    EnvConfig,
    check_recordable,
    rom_md5,
    shaped_rewards,
)
from collector.errors import InvadersError
from collector.schema import (
    _SOURCE,
    CHUNK_FRAMES,
    COLUMNS,
    FORMAT_NAME,
    METADATA_DIGEST,
    RESET_FRAME,
    SCHEMA_VERSION,
    ContinuationStart,
    continuation_start,
    metadata_digest,
)
from collector.text import PLAYER_NAME_RULE, is_player_name

EPISODES = "episodes"
#: Errors h5py raises for a damaged file (HDF5 reports most damage as OSError, some as
#: RuntimeError, bad metadata types as the others).
H5_ERRORS = (OSError, RuntimeError, KeyError, ValueError, TypeError, IndexError, AttributeError)
#: gzip cannot expand data more than ~1,032 times; a dataset claiming more bytes than this many
#: times its stored size (plus slack for tiny datasets) holds sizes its storage cannot back.
MAX_EXPANSION = 1100
_SLACK_BYTES = 1 << 16
_HASH_BYTES = 16


def episode_name(index: int) -> str:
    return f"{index:03d}"


def h5_error(path: os.PathLike | str, what: str, exc: BaseException) -> InvadersError:
    """One sentence for an h5py/HDF5 failure while reading ``what`` of ``path``."""
    detail = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return InvadersError(f"{path} is damaged: {what} cannot be read ({detail})")


# --------------------------------------------------------------------------------------------
# Agent-step views of frame-level data
# --------------------------------------------------------------------------------------------
def agent_step_rewards(
    rewards: np.ndarray, lives: np.ndarray, reset_lives: int, config: EnvConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Group per-frame rewards into agent steps of ``frame_skip`` frames.

    Args:
        rewards: raw game reward per frame, shape ``(N,)``.
        lives: lives after each frame, shape ``(N,)``, or ``None`` where unknown (imported
            frames-only episodes: their shaped reward has no life-loss term).
        reset_lives: lives right after reset.
    Returns:
        ``(raw, shaped)``, each shape ``(ceil(N / frame_skip),)``: the game reward summed
        over each step and the thesis B.1 shaped reward of each step (:func:`shaped_rewards`).
    """
    k = config.frame_skip  # equal to decision_interval in the project's own recordings
    if lives is None:
        lives = np.full(len(rewards), reset_lives, dtype=np.int64)
    n = len(rewards)
    starts = np.arange(0, n, k)
    raw = np.add.reduceat(np.asarray(rewards, dtype=np.int64), starts) if n else np.zeros(0)
    ends = np.minimum(starts + k, n) - 1
    lives_after = np.asarray(lives, dtype=np.int64)[ends] if n else np.zeros(0, np.int64)
    lives_before = np.concatenate([[reset_lives], lives_after[:-1]]) if n else lives_after
    return raw.astype(np.int64), shaped_rewards(raw, lives_before - lives_after, config)


# --------------------------------------------------------------------------------------------
# Checks of per-frame values, shared by the reader and the journal's reader (recover)
# --------------------------------------------------------------------------------------------
def bad_actions(actions: np.ndarray, first_frame: int = 0) -> str | None:
    """What is wrong with a run of recorded actions (``first_frame`` numbers its first), or None."""
    bad = np.flatnonzero(np.asarray(actions) >= len(ACTION_NAMES))
    if not bad.size:
        return None
    i = int(bad[0])
    return (
        f"frame {first_frame + i} holds action {actions[i]}, outside the "
        f"{len(ACTION_NAMES)}-action set"
    )


def bad_times(times: np.ndarray, before: float | None = None) -> str | None:
    """What is wrong with a run of recorded ``time`` values (``before``: the value just before
    the run), or None: they must be finite and never decrease."""
    arr = np.asarray(times, dtype=np.float64)
    if before is not None and arr.size:
        arr = np.concatenate([[before], arr])
    if arr.size and (not np.isfinite(arr).all() or (np.diff(arr) < 0).any()):
        return "'time' holds non-finite or decreasing values"
    return None


class FrameArray(Sequence):
    """Lazy read-only access to an episode's RGB frames, ``(N, 210, 160, 3)`` uint8.

    A chunk HDF5 cannot decode raises :class:`InvadersError` naming the episode and frames.
    """

    def __init__(self, dataset: h5py.Dataset, where: str):
        self._ds = dataset
        self._where = where

    def __len__(self) -> int:
        return self._ds.shape[0]

    @property
    def shape(self) -> tuple[int, ...]:
        return self._ds.shape

    def __getitem__(self, index):
        try:
            return self._ds[index]
        except H5_ERRORS as exc:
            if isinstance(index, slice):
                lo, hi, _ = index.indices(len(self))
                which = f"frames {lo}-{hi - 1}"
            else:
                which = f"frame {index}"
            detail = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise InvadersError(
                f"{self._where}: the stored {which} are unreadable ({detail})"
            ) from None

    def __iter__(self) -> Iterator[np.ndarray]:
        for start in range(0, len(self), CHUNK_FRAMES):
            yield from self[start : start + CHUNK_FRAMES]


@dataclass(frozen=True)
class AgentSteps:
    """An episode seen at the agent's timescale (``T = ceil(N / frame_skip)`` steps)."""

    actions: np.ndarray  # uint8 (T,): the action of each step
    raw_rewards: np.ndarray  # int64 (T,): game reward summed over the step
    rewards: np.ndarray  # float32 (T,): thesis B.1 shaped reward
    dones: np.ndarray  # bool (T,): True on the last step of a terminated episode


def _scalar(attrs, name: str, kinds: str, where: str):
    """Attribute ``name`` as a Python scalar whose numpy kind is one of ``kinds``."""
    if name not in attrs:
        raise InvadersError(f"{where} lacks the attribute {name!r}")
    value = attrs[name]
    arr = np.asarray(value)
    if arr.shape != () or arr.dtype.kind not in kinds:
        raise InvadersError(f"{where} attribute {name!r} is not a single {_KIND_WORDS[kinds]}")
    out = arr.item()
    if isinstance(out, float) and not math.isfinite(out):
        raise InvadersError(f"{where} attribute {name!r} is not finite")
    return out


#: What a frames-only episode (``replayable = False``) may lack.
_EMULATOR_STATE = ("ram", "lives", "reset_ram")
_KIND_WORDS = {"iu": "integer", "iub": "integer", "b": "boolean", "iuf": "number", "f": "number"}
_BOOL = "b"
_INT = "iu"


class Episode:
    """One episode of a :class:`Recording`. Arrays are read on first use and cached.

    Opening validates the episode's attributes and the dtype and shape of every dataset, without
    reading any per-frame data.
    """

    def __init__(self, recording: Recording, group: h5py.Group, name: str):
        self.recording = recording
        self._g = group
        self.name = name
        self.where = f"{recording.path} episode {name}"
        if not isinstance(group, h5py.Group):
            raise InvadersError(f"{self.where} is not an HDF5 group")
        if not name.isdigit():
            raise InvadersError(f"{recording.path} has an episode named {name!r}, not a number")
        self.index = int(name)
        a = group.attrs
        w = self.where
        self.seed = _scalar(a, "seed", _INT, w)
        self.score = _scalar(a, "score", _INT, w)
        self.shaped_score = float(_scalar(a, "shaped_score", "iuf", w))
        self.length = _scalar(a, "length", _INT, w)
        self.agent_steps = _scalar(a, "agent_steps", _INT, w)
        self.terminated = _scalar(a, "terminated", _BOOL + _INT, w) in (True, 1)
        self.truncated = _scalar(a, "truncated", _BOOL + _INT, w) in (True, 1)
        self.complete = _scalar(a, "complete", _BOOL + _INT, w) in (True, 1)
        self.reset_lives = _scalar(a, "reset_lives", _INT, w)
        self._init_frames_only(a)
        cfg = recording.env_config
        if not 0 <= self.seed < 2**63:
            raise InvadersError(f"{w} has seed {self.seed}, outside [0, 2^63)")
        if not 0 <= self.length <= cfg.max_episode_frames:
            raise InvadersError(
                f"{w} claims {self.length} frames; its env config allows at most "
                f"{cfg.max_episode_frames}"
            )
        if self.agent_steps != -(-self.length // cfg.frame_skip):
            raise InvadersError(
                f"{w} claims {self.agent_steps} agent steps for {self.length} frames"
            )
        if not 0 <= self.reset_lives <= 255:
            raise InvadersError(f"{w} has reset_lives {self.reset_lives}, outside 0-255")
        self.attrs = {k: _plain(v) for k, v in a.items()}
        _check_digest(a, w, required=recording.schema_minor >= 2)
        self._cache: dict[str, np.ndarray] = {}
        # A frames-only import (schema 1.1) has no emulator state: no ram, lives or reset_ram.
        optional = () if self.replayable else _EMULATOR_STATE
        for column, (dtype, shape) in COLUMNS.items():
            if column not in optional or column in group:
                self._check_dataset(column, dtype, (self.length, *shape))
        k = self._check_dataset("checkpoint_frames", np.dtype("<i4"), None).shape
        if len(k) != 1:
            raise InvadersError(f"{w}: 'checkpoint_frames' is not one-dimensional")
        self._check_dataset("checkpoint_hashes", np.dtype("u1"), (k[0], _HASH_BYTES))
        if "reset_ram" not in optional or "reset_ram" in group:
            self._check_dataset("reset_ram", np.dtype("u1"), (RAM_SIZE,))
        if "reset_frame" in group:
            self._check_dataset("reset_frame", np.dtype("u1"), SCREEN_SHAPE)
        if "frames" in group:
            self._check_dataset("frames", np.dtype("u1"), (self.length, *SCREEN_SHAPE))
        elif recording.has_frames:
            raise InvadersError(f"{w} has no 'frames' although the file says it stores frames")

    def __repr__(self) -> str:
        return f"<Episode {self.name} seed={self.seed} score={self.score} length={self.length}>"

    def _check_dataset(
        self, name: str, dtype: np.dtype, shape: tuple[int, ...] | None
    ) -> h5py.Dataset:
        """The dataset ``name`` after checking its dtype, shape and claimed size (no data read)."""
        try:
            ds = self._g.get(name)
            if ds is None:
                raise InvadersError(f"{self.where} has no {name!r}")
            if not isinstance(ds, h5py.Dataset):
                raise InvadersError(f"{self.where}: {name!r} is not a dataset")
            got_dtype, got_shape = ds.dtype, ds.shape
            if got_dtype.kind != dtype.kind or got_dtype.itemsize != dtype.itemsize:
                raise InvadersError(
                    f"{self.where}: {name!r} has dtype {got_dtype}, the schema says {dtype}"
                )
            if got_shape is None or (shape is not None and got_shape != shape):
                raise InvadersError(
                    f"{self.where}: {name!r} has shape {got_shape}, the schema says {shape}"
                )
            claimed = ds.size * got_dtype.itemsize
            if claimed > _SLACK_BYTES and claimed > MAX_EXPANSION * ds.id.get_storage_size():
                raise InvadersError(
                    f"{self.where}: {name!r} claims {claimed:,} bytes but the file stores only "
                    f"{ds.id.get_storage_size():,} for it"
                )
            return ds
        except H5_ERRORS as exc:
            raise h5_error(self.recording.path, f"episode {self.name} {name!r}", exc) from None

    def _array(self, name: str) -> np.ndarray:
        if name not in self._cache:
            try:
                arr = np.asarray(self._g[name][()])
            except H5_ERRORS as exc:
                raise h5_error(self.recording.path, f"episode {self.name} {name!r}", exc) from None
            arr.setflags(write=False)
            self._cache[name] = arr
        return self._cache[name]

    @property
    def actions(self) -> np.ndarray:
        """uint8 ``(N,)``: the action applied on each frame (validated against the action set)."""
        arr = self._array("actions")
        if (why := bad_actions(arr)) is not None:
            raise InvadersError(f"{self.where} {why}")
        return arr

    keys = property(lambda self: self._array("keys"), doc="uint8 ``(N,)`` held-keys bitmask.")

    @property
    def lives(self) -> np.ndarray | None:
        """uint8 ``(N,)`` lives after the frame; ``None`` in a frames-only episode without them."""
        if not self.replayable and "lives" not in self._g:
            return None
        return self._array("lives")

    frame_number = property(lambda self: self._array("frame_number"), doc="int32 ``(N,)``.")
    ram = property(lambda self: self._array("ram"), doc="uint8 ``(N, 128)`` RAM after the frame.")
    reset_ram = property(lambda self: self._array("reset_ram"), doc="uint8 ``(128,)``.")

    rewards = property(lambda self: self._array("rewards"), doc="int16 ``(N,)`` game reward.")

    @property
    def time(self) -> np.ndarray:
        """float64 ``(N,)`` seconds since the session started (finite, never decreasing)."""
        arr = self._array("time")
        if (why := bad_times(arr)) is not None:
            raise InvadersError(f"{self.where}: {why}")
        return arr

    @property
    def checkpoints(self) -> list[tuple[int, bytes]]:
        """``(frame index, 16-byte screen hash)``; index -1 is the screen right after reset."""
        frames = self._array("checkpoint_frames")
        hashes = self._array("checkpoint_hashes")
        if frames.size and (
            frames[0] != RESET_FRAME or (np.diff(frames) <= 0).any() or frames[-1] >= self.length
        ):
            raise InvadersError(
                f"{self.where}: 'checkpoint_frames' is not an increasing list of frames "
                f"from {RESET_FRAME} to {self.length - 1}"
            )
        return [(int(i), bytes(h)) for i, h in zip(frames, hashes, strict=True)]

    def check_values(self) -> None:
        """Read and check every per-frame value a reader checks (actions in the action set,
        finite and non-decreasing times, checkpoints in order): what a writer checks of a file
        it has just written, so that nothing it accepts is refused by a later read."""
        self.actions  # noqa: B018 - each property validates what it reads
        self.time  # noqa: B018
        self.checkpoints  # noqa: B018

    @property
    def has_frames(self) -> bool:
        return "frames" in self._g

    @property
    def has_ram(self) -> bool:
        """Whether the episode stores the emulator's RAM (a frames-only import does not)."""
        return "ram" in self._g and "reset_ram" in self._g

    @property
    def frames(self) -> FrameArray:
        if not self.has_frames:
            raise InvadersError(
                f"{self.recording.path} was recorded without frames; "
                "'invaders replay FILE --write-frames OUT' rebuilds them"
            )
        return FrameArray(self._g["frames"], self.where)

    def derived_mismatch(self) -> str | None:
        """What disagrees between ``score``/``shaped_score`` and the per-frame data, or None."""
        total = int(self.rewards.sum(dtype=np.int64))
        if total != self.score:
            return f"the recorded score {self.score} is not the sum of its rewards ({total})"
        _raw, shaped = agent_step_rewards(
            self.rewards, self.lives, self.reset_lives, self.recording.env_config
        )
        if not math.isclose(float(shaped.sum()), self.shaped_score, abs_tol=1e-3):
            return (
                f"the recorded shaped score {self.shaped_score:g} is not what its rewards and "
                f"lives give ({float(shaped.sum()):g})"
            )
        return None

    def agent_view(self) -> AgentSteps:
        """The episode at the agent's timescale (steps of ``frame_skip`` frames; a step's action
        is the one applied on its first frame), from the recorded per-frame data alone."""
        cfg = self.recording.env_config
        k = cfg.frame_skip
        raw, shaped = agent_step_rewards(self.rewards, self.lives, self.reset_lives, cfg)
        dones = np.zeros(len(raw), dtype=bool)
        if self.terminated and len(dones):
            dones[-1] = True
        return AgentSteps(self.actions[::k].copy(), raw, shaped, dones)

    def agent_observations(self, *, final: bool = False) -> Iterator[np.ndarray]:
        """Re-simulate the episode through :func:`make_agent_env` and yield the observation
        *before* each agent step: uint8 ``(frame_stack, 84, 84)``, ``agent_steps`` of them
        (with ``final``, then the observation after the last step).

        The observations come from the same code an agent sees, never a second preprocessing.
        Where the emulator cannot rebuild them (a frames-only episode, or actions that change
        inside an agent step), they are derived from the stored frames through the same
        wrappers (:mod:`collector.frames_view`).
        """
        cfg = self.recording.env_config
        if self.start is not None:
            raise InvadersError(
                f"{self.where} is a continuation (it begins at frame {self.start.frame} of "
                f"{self.start.file}); its agent view is not built yet (docs/takeover.md)"
            )
        emulatable = self.replayable and self.actions_held_per_step()
        if not emulatable and self.has_frames:
            from collector.frames_view import frames_agent_observations

            yield from frames_agent_observations(self.reset_frame(), self.frames, cfg, final=final)
            return
        if not emulatable:
            raise InvadersError(
                f"{self.recording.path} episode {self.name} changes action inside agent steps "
                f"of {cfg.frame_skip} frames and has no frames: no agent view exists"
                if self.replayable
                else f"{self.recording.path} episode {self.name} is frames-only without frames"
            )
        self.recording.check_rom()
        from collector.env import make_agent_env  # the emulator, only to re-simulate

        env = make_agent_env(cfg)
        try:
            obs, _ = env.reset(seed=self.seed)
            for a in self.agent_view().actions:
                yield obs
                obs, _r, term, trunc, _ = env.step(int(a))
                if term or trunc:
                    break
            if final:
                yield obs
        finally:
            env.close()

    @property
    def start(self) -> ContinuationStart | None:
        """Where a continuation episode (schema 1.3, docs/takeover.md) begins; None: at reset."""
        return continuation_start(self.attrs, self.where)

    # -- schema 1.1: imported, frames-only episodes (docs/recording-format.md, minor 1) ----------
    def _init_frames_only(self, a: h5py.AttributeManager) -> None:
        #: False for an episode that the emulator cannot re-simulate (its frames are the truth).
        self.replayable = True
        if "replayable" in a:
            self.replayable = _scalar(a, "replayable", _BOOL + _INT, self.where) in (True, 1)
        #: Frame of the first mismatch with the emulator (-1: the reset screen), or ``None``.
        self.first_mismatch = None
        if "first_mismatch" in a:
            self.first_mismatch = _scalar(a, "first_mismatch", _INT, self.where)

    def actions_held_per_step(self) -> bool:
        """Whether every agent step of ``frame_skip`` frames applies one action (so the agent env
        re-simulates the episode exactly)."""
        a, k = self.actions, self.recording.env_config.frame_skip
        i = np.arange(len(a))
        return bool(np.array_equal(a, a[i - i % k]))

    def reset_frame(self) -> np.ndarray:
        """uint8 ``(210, 160, 3)``: the screen before frame 0 (stored, or re-simulated)."""
        if "reset_frame" in self._g:
            return self._array("reset_frame")
        if not self.replayable:
            raise InvadersError(
                f"{self.recording.path} episode {self.name} is frames-only and has no reset frame"
            )
        from collector.env import FrameStepper

        if self.start is not None:  # its source replayed to the start: collector.replay's
            raise InvadersError(
                f"{self.where} is a continuation; its first screen is its start's "
                "(collector.replay.EpisodeFrames re-simulates it)"
            )
        stepper = FrameStepper(self.recording.env_config)
        try:
            stepper.reset(self.seed)
            return stepper.screen().copy()
        finally:
            stepper.close()

    def frames_only_reason(self) -> str | None:
        """One sentence on why the episode cannot be replayed, or ``None`` if it can."""
        if self.replayable:
            return None
        where = self.first_mismatch
        at = (
            "on the reset screen"
            if where == RESET_FRAME
            else ("at an unknown frame" if where is None else f"from frame {where}")
        )
        return (
            f"episode {self.name} is frames-only (imported from {self.recording.source}): "
            f"the emulator's screens differ from the stored ones {at}, so it is kept as frames "
            "without RAM and cannot be replayed"
        )


def _plain(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, bytes):
        return value.decode(errors="replace")
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def _check_digest(attrs, where: str, required: bool) -> None:
    """The metadata checksum of schema 1.2 (see :data:`collector.schema.METADATA_DIGEST`)."""
    if METADATA_DIGEST not in attrs:
        if required:
            raise InvadersError(
                f"{where} lacks its metadata checksum ({METADATA_DIGEST!r}), which its schema "
                "version 1.2 writes"
            )
        return
    if _text(attrs, METADATA_DIGEST, where) != metadata_digest(attrs):
        raise InvadersError(
            f"{where}: its metadata does not match its checksum ({METADATA_DIGEST}): an "
            "attribute was changed or damaged after the file was written"
        )


def _text(attrs, name: str, where: str) -> str:
    if name not in attrs:
        raise InvadersError(f"{where} lacks the attribute {name!r}")
    value = attrs[name]
    if isinstance(value, bytes):
        value = value.decode(errors="replace")
    if not isinstance(value, str):
        raise InvadersError(f"{where} attribute {name!r} is not text")
    return value


class Recording:
    """A finished recording file, read-only. Use as a context manager or call :meth:`close`.

    Attributes:
        path, env_config (:class:`EnvConfig`), source, player, created, schema_version,
        metadata (all root attributes), episodes (list of :class:`Episode`).

    Args:
        path: the file to open.
        shown_as: the name errors give the file (a temporary file is named as its recording).
    """

    def __init__(self, path: str | os.PathLike, *, shown_as: str | os.PathLike | None = None):
        self._file = _open_hdf5(Path(path), Path(shown_as) if shown_as else Path(path))
        self.path = Path(shown_as) if shown_as else Path(path)
        try:
            self._read_root()
        except InvadersError:
            self._file.close()
            raise
        except H5_ERRORS as exc:
            self._file.close()
            raise h5_error(self.path, "its metadata", exc) from None

    def _read_root(self) -> None:
        a = self._file.attrs
        fmt = a.get("format")
        if isinstance(fmt, bytes):
            fmt = fmt.decode(errors="replace")
        if fmt != FORMAT_NAME or EPISODES not in self._file:
            raise InvadersError(f"{self.path} is an HDF5 file but not an invaders recording")
        if not isinstance(self._file[EPISODES], h5py.Group):
            raise InvadersError(f"{self.path}: {EPISODES!r} is not an HDF5 group")
        where = str(self.path)
        version = _scalar(a, "schema_version", _INT, where) if "schema_version" in a else -1
        if version != SCHEMA_VERSION:
            raise InvadersError(
                f"{self.path} has schema version {version}; this invaders reads version "
                f"{SCHEMA_VERSION}"
            )
        self.metadata = {k: _plain(v) for k, v in a.items()}
        try:
            self.env_config = EnvConfig.from_json(_text(a, "env_config", where))
        except InvadersError as exc:
            raise InvadersError(f"{self.path}: {exc}") from None
        check_recordable(self.env_config, str(self.path))
        self.source = _text(a, "source", where)
        self.player = _text(a, "player", where)
        self.created = _text(a, "created", where)
        self.schema_version = version
        #: Minor version (absent: 0). 1 adds imported, frames-only episodes; 1.0 files are 1.1.
        self.schema_minor = _scalar(a, "schema_minor", _INT, where) if "schema_minor" in a else 0
        _check_digest(a, where, required=self.schema_minor >= 2)
        if not is_player_name(self.player):  # (after the checksum: a changed one is damage)
            raise InvadersError(
                f"{self.path} has the player {self.player[:80]!r}, which is not a player name: "
                f"a player name is {PLAYER_NAME_RULE}"
            )
        if "has_frames" in a:
            _scalar(a, "has_frames", _BOOL + _INT, where)
        if not _SOURCE.match(self.source):
            raise InvadersError(f"{self.path} has source {self.source!r}, not one the format names")
        groups = self._file[EPISODES]
        self.episodes = [Episode(self, groups[name], name) for name in sorted(groups)]
        if not self.has_frames and any(ep.has_frames for ep in self.episodes):
            raise InvadersError(f"{self.path} says it stores no frames but has some")
        if "episode_count" in a and _scalar(a, "episode_count", _INT, where) != len(self.episodes):
            raise InvadersError(
                f"{self.path} says it holds {a['episode_count']} episodes but has "
                f"{len(self.episodes)}"
            )

    def __len__(self) -> int:
        return len(self.episodes)

    def __iter__(self) -> Iterator[Episode]:
        return iter(self.episodes)

    def __getitem__(self, index: int) -> Episode:
        return self.episodes[index]

    def __repr__(self) -> str:
        return f"<Recording {self.path} source={self.source} episodes={len(self)}>"

    def episode(self, index: int) -> Episode:
        for ep in self.episodes:
            if ep.index == index:
                return ep
        raise InvadersError(f"{self.path} has no episode {index} (it has {len(self)})")

    @property
    def lengths(self) -> np.ndarray:
        """Frames per episode, int64 ``(E,)``."""
        return np.array([ep.length for ep in self.episodes], dtype=np.int64)

    @property
    def has_frames(self) -> bool:
        return bool(self.metadata.get("has_frames", True))

    def check_rom(self) -> None:
        """Raise unless the installed ROM is the one this recording was made with."""
        recorded = self.metadata.get("rom_md5")
        installed = rom_md5(self.env_config.game)
        if recorded != installed:
            raise InvadersError(
                f"{self.path} was recorded with ROM md5 {recorded}, but the installed "
                f"{self.env_config.game} ROM has md5 {installed}"
            )

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


def _open_hdf5(path: Path, shown: Path) -> h5py.File:
    if not path.exists():
        raise InvadersError(f"{shown}: no such file")
    if path.is_dir():
        raise InvadersError(f"{shown} is a folder, not a recording file")
    if path.name.endswith(".journal"):
        raise InvadersError(
            f"{shown} is the journal of an unfinished session; 'invaders recover {shown}' "
            "turns it into a recording"
        )
    if not path.is_file():
        raise InvadersError(f"{shown} is not a regular file")
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
    except OSError as exc:
        raise InvadersError(f"cannot read {shown}: {exc.strerror}") from None
    if head != b"\x89HDF\r\n\x1a\n" and not h5py.is_hdf5(path):
        raise InvadersError(f"{shown} is not an HDF5 file")
    try:
        return h5py.File(path, "r", locking=False)
    except H5_ERRORS as exc:
        raise InvadersError(
            f"{shown} is truncated or damaged (HDF5 cannot open it: {exc})"
        ) from None


def find_recordings(path: str | os.PathLike) -> tuple[list[Path], list[Path]]:
    """``(recordings, journals)`` at ``path``: a file, or every ``*.h5`` below a folder.

    Journals are unfinished sessions (``*.h5.journal``) that ``invaders recover`` can finish.
    """
    p = Path(path)
    if not p.exists():
        raise InvadersError(f"{p}: no such file or folder")
    if p.is_file():
        return ([], [p]) if p.name.endswith(".journal") else ([p], [])
    files = sorted(q for q in p.rglob("*.h5") if q.is_file() and not q.name.startswith("."))
    journals = sorted(p.rglob("*.h5.journal"))
    if not files and not journals:
        raise InvadersError(f"{p} holds no recordings (*.h5)")
    return files, journals


def inspect_row(ep: Episode) -> dict[str, object]:
    """One row of ``invaders inspect``: identifiers, scores and the agent-step action histogram."""
    counts = np.bincount(ep.agent_view().actions, minlength=len(ACTION_NAMES))
    status = "complete" if ep.complete else "interrupted"
    if ep.complete:
        status = "game over" if ep.terminated else ("truncated" if ep.truncated else "stopped")
    if not ep.replayable:
        status += ", frames-only"
    return {
        "file": str(ep.recording.path),
        "episode": ep.name,
        "source": ep.recording.source,
        "player": ep.recording.player,
        "seed": ep.seed,
        "score": ep.score,
        "shaped_score": ep.shaped_score,
        "length": ep.length,
        "agent_steps": ep.agent_steps,
        "status": status,
        "replayable": ep.replayable,
        "actions": {name: int(c) for name, c in zip(ACTION_NAMES, counts, strict=True)},
    }
