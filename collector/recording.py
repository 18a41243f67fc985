"""Writing and reading recordings (format version 1; the README documents every field).

A session is written through :class:`RecordingWriter`: frames go to an append-only journal
(:mod:`collector.journal`) on a background thread, and the session's ``.h5`` is built from that
journal when the session closes (atomically: a temporary file renamed into place). If the
process dies, ``invaders recover FILE`` (:func:`recover`) builds the ``.h5`` from what the
journal holds: every finished episode and all but the last fraction of a second of the current
one.

:class:`Recording` reads a finished file and hides h5py: episodes, metadata, per-frame arrays,
and agent-step views.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from collector.env import (
    ACTION_NAMES,
    SCREEN_SHAPE,
    EnvConfig,
    make_agent_env,
    rom_md5,
    screen_hash,
    shaped_rewards,
)
from collector.errors import InvadersError
from collector.journal import (
    BEGIN,
    DISCARD,
    END,
    JournalContents,
    JournalEpisode,
    JournalWriter,
    journal_path,
    read_journal,
)
from collector.schema import (
    CHECKPOINT_EVERY,
    CHUNK_FRAMES,
    COLUMNS,
    FORMAT_NAME,
    FRAME_COMPRESSION_LEVEL,
    RESET_FRAME,
    SCHEMA_VERSION,
)

EPISODES = "episodes"


def episode_name(index: int) -> str:
    return f"{index:03d}"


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
# Writing
# --------------------------------------------------------------------------------------------
class RecordingWriter:
    """Records a session of episodes into one ``.h5`` file, crash-safely.

    Usage::

        with RecordingWriter(path, make_header(config, "scripted:random", "random")) as w:
            w.begin_episode(seed)
            w.add_frame(action, keys, reward, lives, frame_number, ram, t, screen)  # each frame
            w.end_episode(terminated, truncated, screen)

    Leaving the ``with`` block (normally, by Ctrl-C or by an exception) finalises the file; an
    episode still open then is kept and marked ``complete = False``.

    Args:
        path: the ``.h5`` to create. Its journal is ``path + ".journal"``.
        header: root attributes from :func:`collector.schema.make_header`.
        store_frames: keep RGB frames (else only what replay needs to rebuild them).
        overwrite: replace an existing ``path`` (only once the new file is complete).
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
        if self.path.exists() and not overwrite:
            raise InvadersError(f"{self.path} already exists; pass --overwrite to replace it")
        if self.path.is_dir():
            raise InvadersError(f"{self.path} is a folder, not a file name")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InvadersError(
                f"cannot create the folder {self.path.parent}: {exc.strerror}"
            ) from None
        self.header = dict(header)
        self.config = EnvConfig.from_json(str(header["env_config"]))
        self.store_frames = store_frames
        self.header["has_frames"] = store_frames
        self._journal = JournalWriter(journal_path(self.path), self.header)
        self._episode_index = 0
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

    def add_frame(
        self,
        action: int,
        keys: int,
        reward: int,
        lives: int,
        frame_number: int,
        ram: np.ndarray,
        time_s: float,
        screen: np.ndarray,
    ) -> None:
        """Record one emulator frame: the action applied, the held keys (bitmask), the game reward,
        and the lives, frame number, RAM ``(128,)`` and RGB screen ``(210, 160, 3)`` after it."""
        i = self._n - self._block_start
        cols = self._cols
        cols["actions"][i] = action
        cols["keys"][i] = keys
        cols["rewards"][i] = reward
        cols["lives"][i] = lives
        cols["frame_number"][i] = frame_number
        cols["time"][i] = time_s
        cols["ram"][i] = ram
        if self._frames is not None:
            self._frames[i] = screen
        if self._n % CHECKPOINT_EVERY == CHECKPOINT_EVERY - 1:
            self._checkpoints.append((self._n, screen_hash(screen)))
        self._n += 1
        self._score += reward
        if i + 1 == CHUNK_FRAMES:
            self._flush_block()

    def end_episode(
        self, terminated: bool, truncated: bool, final_screen: np.ndarray, **attrs: object
    ) -> None:
        """Close the episode (the journal thread fsyncs it at once). Extra ``attrs`` are stored."""
        if not self._open:
            raise RuntimeError("end_episode without begin_episode")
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
        if self._open:
            self._flush_block()
            end = {"terminated": False, "truncated": True, "complete": False}
            self._journal.put_json(END, {**attrs, **end})
            self._open = False
            self._episode_index += 1
        self._journal.close()
        finalise(journal_path(self.path), self.path, overwrite=True, how="clean")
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
            name: np.zeros((CHUNK_FRAMES, *shape), dtype=dtype)
            for name, (dtype, shape) in COLUMNS.items()
        }
        self._frames = (
            np.empty((CHUNK_FRAMES, *SCREEN_SHAPE), dtype=np.uint8) if self.store_frames else None
        )
        self._checkpoints: list[tuple[int, bytes]] = []

    def _flush_block(self) -> None:
        n = self._n - self._block_start
        if n == 0:
            return
        cols = {name: arr[:n] for name, arr in self._cols.items()}
        frames = None if self._frames is None else self._frames[:n]
        self._journal.put_block(self._block_start, cols, self._checkpoints, frames)
        self._new_buffers()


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
        f.attrs["episode_count"] = len(contents.episodes)


def finalise(journal: Path, out: Path, *, overwrite: bool, how: str) -> JournalContents:
    """Build ``out`` from ``journal`` atomically, check it opens, then delete the journal."""
    if out.exists() and not overwrite:
        raise InvadersError(f"{out} already exists; pass --overwrite to replace it")
    contents = read_journal(journal)
    write_atomically(out, lambda tmp: write_hdf5(contents, tmp, how))
    journal.unlink()
    return contents


def write_atomically(out: Path, write: Callable[[Path], object]) -> None:
    """``write(tmp)`` a recording to a temporary sibling of ``out``, fsync it, check that it reads
    back, and rename it to ``out``; on any failure nothing is left behind."""
    tmp = out.with_name(f".{out.name}.tmp{os.getpid()}")
    try:
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        Recording(tmp).close()  # what we wrote must read back
        os.replace(tmp, out)
    except OSError as exc:
        raise InvadersError(f"cannot write {out}: {exc.strerror or exc}") from None
    finally:
        if tmp.exists():
            tmp.unlink()
    _fsync_dir(out.parent)


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def recover(path: str | os.PathLike, *, overwrite: bool = False) -> JournalContents:
    """Turn an interrupted session's journal into a valid recording.

    Args:
        path: the recording (``x.h5``) or its journal (``x.h5.journal``).
        overwrite: replace an existing ``x.h5``.
    Returns:
        What the journal held (episodes recovered, whether it had closed cleanly).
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
    if out.exists() and not overwrite and _already_finalised(journal, out):
        # Killed between renaming the finished file into place and deleting the journal.
        contents = read_journal(journal)
        journal.unlink()
        return contents
    return finalise(journal, out, overwrite=overwrite, how="recovered")


def _already_finalised(journal: Path, out: Path) -> bool:
    """True if ``out`` is the complete file built from ``journal`` (which had closed cleanly)."""
    try:
        contents = read_journal(journal)
        with Recording(out) as rec:
            lengths = list(rec.lengths)
    except InvadersError:
        return False
    return contents.closed and lengths == [ep.length for ep in contents.episodes]


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------
class FrameArray(Sequence):
    """Lazy read-only access to an episode's RGB frames, ``(N, 210, 160, 3)`` uint8."""

    def __init__(self, dataset: h5py.Dataset):
        self._ds = dataset

    def __len__(self) -> int:
        return self._ds.shape[0]

    @property
    def shape(self) -> tuple[int, ...]:
        return self._ds.shape

    def __getitem__(self, index):
        return self._ds[index]

    def __iter__(self) -> Iterator[np.ndarray]:
        for start in range(0, len(self), CHUNK_FRAMES):
            yield from self._ds[start : start + CHUNK_FRAMES]


@dataclass(frozen=True)
class AgentSteps:
    """An episode seen at the agent's timescale (``T = ceil(N / decision_interval)`` steps)."""

    actions: np.ndarray  # uint8 (T,): the action of each step
    raw_rewards: np.ndarray  # int64 (T,): game reward summed over the step
    rewards: np.ndarray  # float32 (T,): thesis B.1 shaped reward
    dones: np.ndarray  # bool (T,): True on the last step of a terminated episode


class Episode:
    """One episode of a :class:`Recording`. Arrays are read on first use and cached."""

    def __init__(self, recording: Recording, group: h5py.Group):
        self.recording = recording
        self._g = group
        self.name = group.name.rsplit("/", 1)[-1]
        self.index = int(self.name)
        a = group.attrs
        self._init_frames_only(a)
        self.seed = int(a["seed"])
        self.score = int(a["score"])
        self.shaped_score = float(a["shaped_score"])
        self.length = int(a["length"])
        self.agent_steps = int(a["agent_steps"])
        self.terminated = bool(a["terminated"])
        self.truncated = bool(a["truncated"])
        self.complete = bool(a["complete"])
        self.reset_lives = int(a["reset_lives"])
        self.attrs = {k: _plain(v) for k, v in a.items()}
        self._cache: dict[str, np.ndarray] = {}

    def __repr__(self) -> str:
        return f"<Episode {self.name} seed={self.seed} score={self.score} length={self.length}>"

    def _array(self, name: str) -> np.ndarray:
        if name not in self._cache:
            try:
                arr = self._g[name][()]
            except KeyError:
                raise InvadersError(
                    f"{self.recording.path} episode {self.name} has no {name!r}"
                ) from None
            except OSError as exc:
                raise InvadersError(
                    f"{self.recording.path} episode {self.name}: {name!r} is unreadable ({exc})"
                ) from None
            arr.setflags(write=False)
            self._cache[name] = arr
        return self._cache[name]

    @property
    def actions(self) -> np.ndarray:
        """uint8 ``(N,)``: the action applied on each frame (validated against the action set)."""
        arr = self._array("actions")
        bad = np.flatnonzero(arr >= len(ACTION_NAMES))
        if bad.size:
            raise InvadersError(
                f"{self.recording.path} episode {self.name} frame {bad[0]} holds action "
                f"{arr[bad[0]]}, outside the {len(ACTION_NAMES)}-action set"
            )
        return arr

    keys = property(lambda self: self._array("keys"), doc="uint8 ``(N,)`` held-keys bitmask.")
    rewards = property(lambda self: self._array("rewards"), doc="int16 ``(N,)`` game reward.")

    @property
    def lives(self) -> np.ndarray | None:
        """uint8 ``(N,)`` lives after the frame; ``None`` in a frames-only episode without them."""
        if not self.replayable and "lives" not in self._g:
            return None
        return self._array("lives")

    frame_number = property(lambda self: self._array("frame_number"), doc="int32 ``(N,)``.")
    ram = property(lambda self: self._array("ram"), doc="uint8 ``(N, 128)`` RAM after the frame.")
    time = property(lambda self: self._array("time"), doc="float64 ``(N,)`` s since the start.")
    reset_ram = property(lambda self: self._array("reset_ram"), doc="uint8 ``(128,)``.")

    @property
    def checkpoints(self) -> list[tuple[int, bytes]]:
        """``(frame index, 16-byte screen hash)``; index -1 is the screen right after reset."""
        frames = self._array("checkpoint_frames")
        hashes = self._array("checkpoint_hashes")
        return [(int(i), bytes(h)) for i, h in zip(frames, hashes, strict=True)]

    @property
    def has_frames(self) -> bool:
        return "frames" in self._g

    @property
    def frames(self) -> FrameArray:
        if not self.has_frames:
            raise InvadersError(
                f"{self.recording.path} was recorded without frames; "
                "'invaders replay FILE --write-frames OUT' rebuilds them"
            )
        return FrameArray(self._g["frames"])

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

    # -- schema 1.1: imported, frames-only episodes (README "Recording format", minor 1) ----------
    def _init_frames_only(self, a: h5py.AttributeManager) -> None:
        #: False for an episode that the emulator cannot re-simulate (its frames are the truth).
        self.replayable = bool(a.get("replayable", True))
        #: Frame of the first mismatch with the emulator (-1: the reset screen), or ``None``.
        mismatch = a.get("first_mismatch")
        self.first_mismatch = None if mismatch is None else int(mismatch)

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
        return value.decode()
    return value


class Recording:
    """A finished recording file, read-only. Use as a context manager or call :meth:`close`.

    Attributes:
        path, env_config (:class:`EnvConfig`), source, player, created, schema_version,
        metadata (all root attributes), episodes (list of :class:`Episode`).
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._file = _open_hdf5(self.path)
        try:
            a = self._file.attrs
            if a.get("format") != FORMAT_NAME or EPISODES not in self._file:
                raise InvadersError(f"{self.path} is an HDF5 file but not an invaders recording")
            version = int(a.get("schema_version", -1))
            #: Minor version (absent: 0). 1 adds imported, frames-only episodes; 1.0 files are 1.1.
            self.schema_minor = int(a.get("schema_minor", 0))
            if version != SCHEMA_VERSION:
                raise InvadersError(
                    f"{self.path} has schema version {version}; this invaders reads version "
                    f"{SCHEMA_VERSION}"
                )
            self.metadata = {k: _plain(v) for k, v in a.items()}
            self.env_config = EnvConfig.from_json(str(self.metadata["env_config"]))
            self.source = str(self.metadata["source"])
            self.player = str(self.metadata["player"])
            self.created = str(self.metadata["created"])
            self.schema_version = version
            groups = self._file[EPISODES]
            self.episodes = [Episode(self, groups[name]) for name in sorted(groups)]
        except InvadersError:
            self._file.close()
            raise
        except (KeyError, ValueError, OSError) as exc:
            self._file.close()
            raise InvadersError(f"{self.path} is a damaged recording ({exc})") from None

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


def _open_hdf5(path: Path) -> h5py.File:
    if not path.exists():
        raise InvadersError(f"{path}: no such file")
    if path.is_dir():
        raise InvadersError(f"{path} is a folder, not a recording file")
    if path.name.endswith(".journal"):
        raise InvadersError(
            f"{path} is the journal of an unfinished session; 'invaders recover {path}' "
            "turns it into a recording"
        )
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
    except OSError as exc:
        raise InvadersError(f"cannot read {path}: {exc.strerror}") from None
    if head != b"\x89HDF\r\n\x1a\n" and not h5py.is_hdf5(path):
        raise InvadersError(f"{path} is not an HDF5 file")
    try:
        return h5py.File(path, "r", locking=False)
    except OSError as exc:
        raise InvadersError(
            f"{path} is truncated or damaged (HDF5 cannot open it: {exc})"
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


def episode_summary(ep: Episode) -> dict[str, object]:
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
