"""Headless, seeded replay: re-simulate a recording from seed + actions + env config and check
it against what was recorded (every frame's reward, lives, frame number and RAM; the screen at
each hash checkpoint; optionally every stored frame)."""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import ale_py
import numpy as np

from collector.env import FrameStepper, screen_hash
from collector.errors import InvadersError
from collector.recording import Episode, FrameRecord, Recording, RecordingWriter
from collector.schema import CHUNK_FRAMES, RESET_FRAME, ContinuationStart


@dataclass(frozen=True)
class Divergence:
    """The first frame at which a replay differs from the recording (-1: right after reset)."""

    frame: int
    what: str

    def __str__(self) -> str:
        where = "right after reset" if self.frame == RESET_FRAME else f"at frame {self.frame}"
        return f"diverged {where}: {self.what}"


@dataclass(frozen=True)
class ReplayResult:
    episode: Episode
    frames: int  # frames re-simulated
    checkpoints: int  # screen hashes compared
    divergence: Divergence | None
    seconds: float
    #: ``(first, last)`` frame ranges whose stored frames could not be read (``check_frames``)
    unreadable: tuple[tuple[int, int], ...] = ()

    @property
    def ok(self) -> bool:
        return self.divergence is None and not self.unreadable

    def describe(self) -> str:
        """What went wrong, in one line (empty if nothing did)."""
        parts = [str(self.divergence)] if self.divergence is not None else []
        parts += [f"stored frames {a}-{b} are unreadable" for a, b in self.unreadable]
        return "; ".join(parts)


FrameCallback = Callable[[int, FrameStepper], None]


def replay_episode(
    episode: Episode,
    stepper: FrameStepper | None = None,
    *,
    check_frames: bool = False,
    on_frame: FrameCallback | None = None,
    frames: int | None = None,
) -> ReplayResult:
    """Re-simulate one episode and compare it with the recording.

    A continuation episode (issue 37: its attributes name a start, :data:`START_ATTRS`) begins
    where its source recording's episode is at that frame: the source is replayed up to it,
    verified, and the continuation's own frames from there (:func:`restore_start`).

    Args:
        episode: the recorded episode.
        stepper: a stepper for the recording's env config (made if not given; pass one to
            reuse it across episodes).
        check_frames: also compare every stored RGB frame with the re-simulated screen.
        on_frame: called after each re-simulated frame as ``on_frame(i, stepper)``.
        frames: re-simulate and compare only the first ``frames`` frames (a continuation's
            start); the ending is then not compared. None: the whole episode.
    """
    reason = episode.frames_only_reason()
    if reason is not None:
        raise InvadersError(reason)
    if frames is not None and not 0 <= frames <= episode.length:
        raise InvadersError(
            f"{episode.recording.path} episode {episode.name} has {episode.length} frames, "
            f"so it has no frame {frames}"
        )
    t0 = time.perf_counter()
    rec = episode.recording
    cfg = rec.env_config
    own = stepper is None
    stepper = stepper or FrameStepper(cfg)
    try:
        actions = episode.actions
        n = len(actions) if frames is None else frames
        actions = actions[:n]
        k = cfg.decision_interval
        latched = actions[np.arange(n) - np.arange(n) % k] if n else actions
        off_beat = np.flatnonzero(actions != latched)
        wanted = dict(episode.checkpoints)
        stored = episode.frames if (check_frames and episode.has_frames) else None

        ram = np.empty((n, 128), dtype=np.uint8)
        rewards = np.empty(n, dtype=np.int64)
        lives = np.empty(n, dtype=np.int64)
        frame_number = np.empty(n, dtype=np.int64)
        mismatched_screens: list[int] = []
        unreadable: list[tuple[int, int]] = []
        begin(episode, stepper)
        first: Divergence | None = None
        if not np.array_equal(stepper.ram, episode.reset_ram):
            first = Divergence(RESET_FRAME, _ram_difference(episode.reset_ram, stepper.ram))
        elif RESET_FRAME in wanted and screen_hash(stepper.screen()) != wanted[RESET_FRAME]:
            first = Divergence(RESET_FRAME, "the screen differs from the recorded hash")
        ended_at = n
        terminated = truncated = False
        step, ale = stepper.step, stepper.ale
        batch = None
        for i in range(n if first is None else 0):
            rewards[i], terminated, truncated = step(int(actions[i]))
            ram[i] = stepper.ram
            lives[i] = stepper.lives
            frame_number[i] = ale.getEpisodeFrameNumber()
            if i in wanted and screen_hash(stepper.screen()) != wanted[i]:
                mismatched_screens.append(i)
            if stored is not None:
                if i % CHUNK_FRAMES == 0:
                    try:
                        batch = stored[i : i + CHUNK_FRAMES]
                    except InvadersError:  # report the chunk and check the rest
                        batch = None
                        unreadable.append((i, min(i + CHUNK_FRAMES, n) - 1))
                if batch is not None and not np.array_equal(
                    batch[i % CHUNK_FRAMES], stepper.screen()
                ):
                    mismatched_screens.append(i)
            if on_frame is not None:
                on_frame(i, stepper)
            if (terminated or truncated) and i < n - 1:
                ended_at = i + 1
                break
        if first is None:
            first = _first_difference(
                episode,
                off_beat,
                rewards,
                lives,
                frame_number,
                ram,
                mismatched_screens,
                ended_at,
                n,
            )
        if frames is not None:  # a prefix: its ending is not the episode's
            return ReplayResult(episode, ended_at, len(wanted), first, time.perf_counter() - t0)
        recorded_end = (episode.terminated, episode.truncated)
        replayed_end = (bool(terminated), bool(truncated))
        if first is None and episode.complete and n and replayed_end != recorded_end:
            first = Divergence(
                n - 1,
                f"the ending differs (terminated, truncated: recorded "
                f"{recorded_end}, replayed {replayed_end})",
            )
        if first is None and ended_at == n and (why := episode.derived_mismatch()) is not None:
            first = Divergence(n - 1, why)
        return ReplayResult(
            episode, ended_at, len(wanted), first, time.perf_counter() - t0, tuple(unreadable)
        )
    finally:
        if own:
            stepper.close()


def begin(episode: Episode, stepper: FrameStepper) -> None:
    """Put ``stepper`` where ``episode`` begins: reset with its seed, or a continuation's start
    (:func:`restore_start`)."""
    start = episode.start
    if start is None:
        stepper.reset(episode.seed)
    else:
        restore_start(start, episode, stepper)


def source_path(continuation: Path, start: ContinuationStart) -> Path:
    """The source recording a continuation in the file ``continuation`` names (a relative name
    is relative to that file's folder)."""
    named = Path(start.file)
    return named if named.is_absolute() else Path(continuation).parent / named


def file_sha256(path: Path) -> str:
    """SHA-256 (hex) of a file's bytes, read in 1 MiB pieces."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while piece := f.read(1 << 20):
            h.update(piece)
    return h.hexdigest()


#: SHA-256 of files already hashed, by (path, inode, size, mtime): a file that changes is hashed
#: again, and 200 continuations of one large source hash it once.
_digests: dict[tuple, str] = {}
#: The last source episode whose starts were verified: (path, sha256, episode) -> frame ->
#: (the state one agent step before that start, the source's actions of that step).
_verified_starts: dict[tuple, dict[int, tuple[object, np.ndarray]]] = {}


def _digest(path: Path) -> str:
    st = path.stat()
    key = (str(path.resolve()), st.st_ino, st.st_size, st.st_mtime_ns)
    digest = _digests.get(key)
    if digest is None:  # a local, not a second look-up: judges' threads share this cache
        digest = file_sha256(path)
        _digests.clear()
        _digests[key] = digest
    return digest


def restore_start(start: ContinuationStart, episode: Episode, stepper: FrameStepper) -> None:
    """Bring ``stepper`` to a continuation episode's start by replaying its source recording's
    episode up to the start frame, verified (RAM, rewards and lives on every frame, the screen
    at each hash checkpoint); or one sentence saying why not: the source is missing, has
    changed since (its SHA-256), is of another game, or does not verify up to the start.

    One verified pass of a source episode serves every continuation of ``episode``'s file that
    starts in it: the pass goes to the last of their starts and clones the emulator (with its
    random state) one agent step before each; a start is then that clone and the source's own
    step (an ALE state holds no screen: the step draws it), RAM checked against the source."""
    where = f"{episode.recording.path} episode {episode.name}"
    source = source_path(episode.recording.path, start)
    if not source.is_file():
        raise InvadersError(f"{where} continues {source}, which is missing")
    digest = _digest(source)
    if digest != start.sha256:
        raise InvadersError(
            f"{where} continues {source}, which has changed since it was played (SHA-256 "
            f"{digest[:12]}..., the start names {start.sha256[:12]}...)"
        )
    cfg = stepper.config
    with Recording(source) as src:
        if src.env_config != cfg:
            raise InvadersError(f"{where} continues {source}, which was played in another game")
        origin = src.episode(start.episode)
        if origin.seed != episode.seed or start.frame % cfg.decision_interval:
            raise InvadersError(
                f"{where} names a start (seed {episode.seed}, frame {start.frame}) that is not "
                f"a decision frame of {source} episode {start.episode} (seed {origin.seed})"
            )
        k = cfg.frame_skip
        key = (str(source.resolve()), digest, start.episode)
        states = _verified_starts.get(key, {})
        if start.frame not in states:
            frames = {start.frame} | _sibling_starts(episode, source, start)
            states, failure = _verify_states(origin, stepper, frames)
            if start.frame not in states:
                raise InvadersError(
                    f"{where} continues {source} episode {start.episode}, which does not verify "
                    f"up to frame {start.frame}: it {failure}"
                )
            _verified_starts.clear()  # one source episode at a time: bounded memory
            _verified_starts[key] = states
        before, actions = states[start.frame]
        expected = origin.ram[start.frame - 1] if start.frame else origin.reset_ram
    if before is None:  # a start at reset
        begin(origin, stepper)
    else:
        stepper.ale.restoreState(before)
        stepper.t = start.frame - k
        for a in actions:
            stepper.step(int(a))
    if not np.array_equal(stepper.ram, expected):
        raise InvadersError(f"{where}: the restored start differs from {source} there")


def _sibling_starts(episode: Episode, source: Path, start: ContinuationStart) -> set[int]:
    """The start frames of the continuations in ``episode``'s file that start in the same
    source episode (to clone them all in one pass)."""
    frames = set()
    for ep in episode.recording:
        other = ep.start
        if (
            other is not None
            and (other.episode, other.sha256) == (start.episode, start.sha256)
            and source_path(episode.recording.path, other) == source
        ):
            frames.add(other.frame)
    return frames


def _verify_states(
    origin: Episode, stepper: FrameStepper, frames: set[int]
) -> tuple[dict[int, tuple[object, np.ndarray]], Divergence | None]:
    """One verified replay of ``origin`` to the last of ``frames``: for each start frame that
    verifies (every frame before it), the state one agent step before it and that step's
    actions (None for a start at reset, or less than a step after it: replayed from reset);
    and the divergence that stopped the others (None: none did)."""
    k = stepper.config.frame_skip
    before = {f - k for f in frames if f >= k}
    clones: dict[int, object] = {}

    def clone(i: int, s: FrameStepper) -> None:
        if i + 1 in before:
            clones[i + 1] = s.ale.cloneState(include_rng=True)

    last = max(frames)
    result = replay_episode(origin, stepper, frames=last, on_frame=clone)
    good = last if result.divergence is None else result.divergence.frame
    actions = origin.actions
    states = {}
    for f in frames:
        if f <= good:
            states[f] = (clones[f - k], actions[f - k : f].copy()) if f >= k else (None, None)
    return states, result.divergence


def _ram_difference(recorded: np.ndarray, replayed: np.ndarray) -> str:
    addr = int(np.flatnonzero(recorded != replayed)[0])
    return f"RAM differs (address {addr}: recorded {recorded[addr]}, replayed {replayed[addr]})"


def _first_difference(
    ep: Episode,
    off_beat: np.ndarray,
    rewards: np.ndarray,
    lives: np.ndarray,
    frame_number: np.ndarray,
    ram: np.ndarray,
    screens: list[int],
    ended_at: int,
    compared: int,
) -> Divergence | None:
    """The earliest of all per-frame differences, with what differed."""
    m = ended_at
    candidates: list[Divergence] = []
    if off_beat.size:
        i = int(off_beat[0])
        candidates.append(
            Divergence(i, f"the action changes off a decision frame (recorded {ep.actions[i]})")
        )
    for name, recorded, replayed in (
        ("game reward", ep.rewards[:m], rewards[:m]),
        ("lives", ep.lives[:m], lives[:m]),
        ("frame number", ep.frame_number[:m], frame_number[:m]),
    ):
        bad = np.flatnonzero(recorded != replayed)
        if bad.size:
            i = int(bad[0])
            candidates.append(
                Divergence(i, f"{name} differs (recorded {recorded[i]}, replayed {replayed[i]})")
            )
    bad_rows = np.flatnonzero((ep.ram[:m] != ram[:m]).any(axis=1))
    if bad_rows.size:
        i = int(bad_rows[0])
        candidates.append(Divergence(i, _ram_difference(ep.ram[i], ram[i])))
    if screens:
        candidates.append(Divergence(screens[0], "the screen differs from the recording"))
    if ended_at < compared:
        candidates.append(
            Divergence(
                ended_at - 1,
                f"the game ended after {ended_at} frames; the recording has {compared}",
            )
        )
    return min(candidates, key=lambda d: d.frame) if candidates else None


def version_warnings(rec: Recording) -> list[str]:
    """Why a replay might diverge, other than a changed recording."""
    out = []
    if rec.metadata.get("ale_py_version") != ale_py.__version__:
        out.append(
            f"{rec.path} was recorded with ale-py {rec.metadata.get('ale_py_version')}; "
            f"this is {ale_py.__version__}, so emulation may differ"
        )
    return out


def write_frames(rec: Recording, out: str, *, overwrite: bool = False) -> list[ReplayResult]:
    """Re-simulate ``rec`` and write a copy of it with RGB frames (for ``--no-frames`` files).

    Everything but ``frames`` is copied from the recording; the re-simulation is verified as it
    goes, and nothing is written if it diverges.
    """
    rec.check_rom()
    if any(ep.start is not None for ep in rec):
        raise InvadersError(
            f"{rec.path} holds continuations, whose frames --write-frames does not rebuild yet; "
            "play them again with --frames"
        )
    header = {
        k: v
        for k, v in rec.metadata.items()
        if k not in ("has_frames", "finalised", "episode_count")
    }
    header["frames_rebuilt_from"] = str(rec.path)
    writer = RecordingWriter(out, header, store_frames=True, overwrite=overwrite)
    stepper = FrameStepper(rec.env_config)
    results = []
    try:
        for ep in rec:
            writer.begin_episode(
                ep.seed,
                ep.reset_lives,
                ep.reset_ram,
                _reset_screen(stepper, ep.seed),
                **_extra_attrs(ep),
            )
            keys, times = ep.keys, ep.time

            def record(i: int, s: FrameStepper, keys=keys, times=times, ep=ep) -> None:
                writer.add_frame(
                    FrameRecord(
                        action=int(ep.actions[i]),
                        keys=int(keys[i]),
                        reward=int(ep.rewards[i]),
                        lives=s.lives,
                        frame_number=s.frame_number,
                        ram=s.ram,
                        time=float(times[i]),
                        screen=s.screen(),
                    )
                )

            result = replay_episode(ep, stepper, on_frame=record)
            results.append(result)
            if not result.ok:
                raise InvadersError(f"episode {ep.name} {result.divergence}; no file was written")
            if ep.complete:
                writer.end_episode(ep.terminated, ep.truncated, stepper.screen())
            else:
                writer.close()  # an interrupted episode stays marked as such
                return results
        writer.close()
        return results
    except BaseException:
        writer.discard()
        raise
    finally:
        stepper.close()


def _reset_screen(stepper: FrameStepper, seed: int) -> np.ndarray:
    stepper.reset(seed)
    return stepper.screen()


def _extra_attrs(ep: Episode) -> dict[str, object]:
    derived = {
        "seed",
        "reset_lives",
        "score",
        "shaped_score",
        "length",
        "agent_steps",
        "terminated",
        "truncated",
        "complete",
    }
    return {k: v for k, v in ep.attrs.items() if k not in derived}


class EpisodeFrames:
    """Frame ``i`` of an episode, from the file or re-simulated in order (cached per chunk)."""

    def __init__(self, episode: Episode):
        self.episode = episode
        self._chunk_start = -1
        self._chunk: np.ndarray | None = None
        self._stepper: FrameStepper | None = None
        self._sim_at = -1
        if not episode.has_frames:
            self._stepper = FrameStepper(episode.recording.env_config)

    def __getitem__(self, i: int) -> np.ndarray:
        if self._stepper is None:
            start = i - i % CHUNK_FRAMES
            if start != self._chunk_start:
                self._chunk = self.episode.frames[start : start + CHUNK_FRAMES]
                self._chunk_start = start
            return self._chunk[i - start]
        if i < self._sim_at or self._sim_at < 0:  # going back: start over from the seed
            begin(self.episode, self._stepper)
            self._sim_at = -1
        actions = self.episode.actions
        while self._sim_at < i:
            self._sim_at += 1
            self._stepper.step(int(actions[self._sim_at]))
        return self._stepper.screen()

    def close(self) -> None:
        if self._stepper is not None:
            self._stepper.close()
