"""What every importer of a public human dataset shares: the action mapping, the replay check,
and writing one recording per source trial (format 1.1, README "Public human datasets").

Both sources log one row per emulator frame with the screen *shown* on that row (the frame before
the row's action). So for a source episode of ``R`` rows, the recording holds ``R - 1`` frames:
``reset_frame`` is row 0's screen, and frame ``i`` (row ``i``'s action, reward) is followed by row
``i + 1``'s screen. The last row's action is dropped: no screen shows what it did.

Each episode is re-simulated in ale-py from a reset (Space Invaders' reset does not depend on
the seed with sticky actions off, so the missing seed does not matter; a test checks it) with
the mapped actions, comparing every screen and reward. If all match, the episode is a verified
recording with the emulator's RAM, lives and frame numbers; if not, it is kept frames-only
(``replayable = False``, ``first_mismatch`` = the first differing frame, -1 for the reset screen).
"""

from __future__ import annotations

import contextlib
import os
import shlex
import struct
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from collector.env import (
    ACTION_NAMES,
    RAM_SIZE,
    SCREEN_SHAPE,
    EnvConfig,
    FrameStepper,
    screen_hash,
)
from collector.errors import InvadersError
from collector.journal import encode_frames_chunk
from collector.outputs import writable_folder
from collector.recording import EpisodeData, Recording, write_recording
from collector.schema import CHECKPOINT_EVERY, CHUNK_FRAMES, RESET_FRAME, SCHEMA_MINOR, make_header
from collector.writer import remove_orphan_tmp

#: ALE's full action set, in ALE's order: the index both datasets log.
FULL_ACTION_NAMES: tuple[str, ...] = (
    "NOOP", "FIRE", "UP", "RIGHT", "LEFT", "DOWN", "UPRIGHT", "UPLEFT", "DOWNRIGHT",
    "DOWNLEFT", "UPFIRE", "RIGHTFIRE", "LEFTFIRE", "DOWNFIRE", "UPRIGHTFIRE", "UPLEFTFIRE",
    "DOWNRIGHTFIRE", "DOWNLEFTFIRE",
)  # fmt: skip


def _minimal(name: str) -> int:
    """Space Invaders reads only left, right and fire: drop UP/DOWN from a full action's name."""
    fire = "FIRE" in name
    move = "RIGHT" if "RIGHT" in name else ("LEFT" if "LEFT" in name else "")
    return ACTION_NAMES.index((move + ("FIRE" if fire else "")) or "NOOP")


#: Full (18) action index -> Space Invaders action (6). A test checks that both drive the
#: emulator identically.
FULL_TO_MINIMAL = np.array([_minimal(n) for n in FULL_ACTION_NAMES], dtype=np.uint8)

#: The env config of every imported recording: one row per emulator frame and a person free to
#: change action on any frame (``decision_interval=1``); the agent still steps 4 frames.
IMPORT_CONFIG = EnvConfig(decision_interval=1)


def map_actions(full: np.ndarray, where: Callable[[int], str]) -> np.ndarray:
    """Map full-set actions ``(N,)`` to the 6 Space Invaders actions; ``where(i)`` names row i."""
    full = np.asarray(full)
    bad = np.flatnonzero((full < 0) | (full >= len(FULL_ACTION_NAMES)))
    if bad.size:
        raise InvadersError(
            f"{where(int(bad[0]))}: action {full[bad[0]]} is outside ALE's 18-action set"
        )
    return FULL_TO_MINIMAL[full]


# --------------------------------------------------------------------------------------------
# The boundary: every byte and number a source gives is checked here before it is used
# --------------------------------------------------------------------------------------------
#: The most one source file or archive member may hold, by kind (the release's largest are far
#: smaller: a screen's PNG is a few KB, a trial's text a few MB). A larger one is refused
#: before it is read, so no input makes an import hold more than about these many bytes.
MAX_PNG_BYTES = 1 << 20
MAX_TEXT_BYTES = 64 << 20
MAX_ARCHIVE_BYTES = 4 << 30  # a trial's .tar.bz2 (read as a stream, never held whole)
#: The most PNG bytes of one trial held at once (Atari-HEAD reads a trial's archive in one pass).
MAX_TRIAL_PNG_BYTES = 512 << 20
#: Value ranges of the integer fields, as the recording stores them.
INT16 = (-(2**15), 2**15 - 1)
INT32 = (-(2**31), 2**31 - 1)
FRAME_IDS = (0, 2**31 - 1)


def check_range(
    values: np.ndarray, lo: float, hi: float, what: str, where: Callable[[int], str]
) -> None:
    """One sentence naming the row of the first value of ``values`` outside ``[lo, hi]``."""
    arr = np.asarray(values)
    bad = np.flatnonzero(~((arr >= lo) & (arr <= hi)))  # NaN is outside too
    if bad.size:
        i = int(bad[0])
        raise InvadersError(f"{where(i)}: {what} {arr[i]} is outside {lo:g} to {hi:g}")


def parse_int(text: str, lo: int, hi: int, what: str, where: str) -> int:
    """``text`` as an integer in ``[lo, hi]``, or one sentence naming ``where``."""
    try:
        value = int(text)
    except ValueError:
        raise InvadersError(f"{where}: {what} {text[:40]!r} is not an integer") from None
    if not lo <= value <= hi:
        raise InvadersError(f"{where}: {what} {text[:40]} is outside {lo} to {hi}")
    return value


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def check_png_header(data: bytes, where: str) -> None:
    """Refuse, from its header alone (before any pixel is decoded), a PNG that is not an Atari
    screen: 160 x 210 pixels of 8-bit samples."""
    if len(data) < 33 or data[:8] != _PNG_SIGNATURE or data[12:16] != b"IHDR":
        raise InvadersError(f"{where} is not a readable PNG image")
    width, height, depth, colour = struct.unpack(">IIBB", data[16:26])
    if (height, width) != SCREEN_SHAPE[:2]:
        raise InvadersError(f"{where} is {width}x{height}, not an Atari screen 160x210")
    if depth != 8 or colour not in (0, 2, 3, 4, 6):
        raise InvadersError(f"{where} is not an 8-bit colour PNG (bit depth {depth})")


def decode_png(data: bytes, where: str) -> np.ndarray:
    """A PNG's pixels as uint8 RGB ``(210, 160, 3)`` (lossless), or one clear error."""
    check_png_header(data, where)
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    except cv2.error:
        img = None
    if img is None:
        raise InvadersError(f"{where} is not a readable PNG image")
    if img.shape != SCREEN_SHAPE:
        raise InvadersError(
            f"{where} is {img.shape[1]}x{img.shape[0]}, not an Atari screen 160x210"
        )
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def encode_png(rgb: np.ndarray) -> bytes:
    """uint8 RGB ``(H, W, 3)`` as PNG bytes (for writing fixtures in a source's layout)."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise InvadersError("cannot encode a PNG")
    return buf.tobytes()


@dataclass
class SourceEpisode:
    """One episode as a source logs it: ``R`` rows, one per emulator frame.

    ``screen(r)`` returns the RGB screen shown on row ``r`` (before its action). ``columns`` are
    extra per-row arrays kept as they are (first ``R - 1`` rows); ``ragged`` maps a name to
    ``(values (M, ...), offsets (R + 1,))``: row ``r`` owns ``values[offsets[r]:offsets[r+1]]``.
    """

    name: str
    full_actions: np.ndarray  # int (R,): ALE full-set index per row
    rewards: np.ndarray  # int (R,): game reward of each row's frame
    frame_ids: np.ndarray  # int (R,): the source's frame number of each row
    times: np.ndarray  # float (R,): seconds since the episode's first row
    terminated: bool
    screen: Callable[[int], np.ndarray]
    where: Callable[[int], str]  # names the file and line of row r, for error messages
    attrs: dict[str, object] = field(default_factory=dict)
    columns: dict[str, np.ndarray] = field(default_factory=dict)
    ragged: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    #: more attributes, known once every screen has been read (e.g. what a palette map did)
    finish: Callable[[], dict[str, object]] | None = None
    #: ``full_actions`` already hold the 6 Space Invaders actions (a source logging ALE's
    #: minimal set, as CrowdPlay does), so they are range-checked, not mapped
    minimal_actions: bool = False
    #: uint8 ``(R, 128)``: the emulator RAM the source logged after each row's action; when
    #: given, the replay check compares it too, and a frames-only episode keeps it (``source_ram``)
    ram: np.ndarray | None = None
    #: False where the source's game cannot be re-simulated at all (e.g. a two-player game, or
    #: an episode that starts mid-game): the episode comes in frames-only, no emulation tried
    simulate: bool = True

    def __len__(self) -> int:
        return len(self.full_actions)


@dataclass(frozen=True)
class Trial:
    """One source trial -> one recording file."""

    name: str  # output file stem
    player: str
    attrs: dict[str, object]  # root attributes: dataset, version, source ids
    episodes: Callable[[], Iterator[SourceEpisode]]


@dataclass
class ImportedEpisode:
    frames: int
    replayable: bool
    first_mismatch: int | None
    off_step_share: float
    #: what differed first: "reset screen", "screen", "reward", "ram" or "ended early"
    mismatch: str | None = None


# --------------------------------------------------------------------------------------------
# One episode: re-simulate it while reading its screens
# --------------------------------------------------------------------------------------------
def import_episode(
    index: int, src: SourceEpisode, stepper: FrameStepper, config: EnvConfig
) -> tuple[EpisodeData, ImportedEpisode]:
    """``src`` as episode ``index`` of a recording, checked against the emulator on the way."""
    rows = len(src)
    if rows < 2:
        raise InvadersError(f"{src.where(0)}: an episode needs at least two rows, it has {rows}")
    n = rows - 1
    if src.minimal_actions:
        actions = np.asarray(src.full_actions[:n])
        check_range(actions, 0, len(ACTION_NAMES) - 1, "action", src.where)
        actions = actions.astype(np.uint8)
    else:
        actions = map_actions(src.full_actions[:n], src.where)
    rewards = np.asarray(src.rewards[:n], dtype=np.int64)
    check_range(rewards, *INT16, "reward", src.where)

    reset = src.screen(0)
    stepper.reset(0)
    matching = src.simulate and np.array_equal(stepper.screen(), reset)
    first_mismatch: int | None = None if matching or not src.simulate else RESET_FRAME
    mismatch = None if matching or not src.simulate else "reset screen"
    reset_ram = stepper.ram.copy()
    reset_lives = stepper.lives
    ram = np.empty((n, RAM_SIZE), np.uint8)
    lives = np.empty(n, np.uint8)
    frame_number = np.empty(n, np.int32)

    chunks: list[tuple[int, bytes]] = []
    checkpoints = [(RESET_FRAME, screen_hash(reset))]
    block = np.empty((CHUNK_FRAMES, *SCREEN_SHAPE), np.uint8)
    game_over = False
    for i in range(n):
        screen = src.screen(i + 1)
        block[i % CHUNK_FRAMES] = screen
        if i % CHECKPOINT_EVERY == CHECKPOINT_EVERY - 1 or i == n - 1:
            checkpoints.append((i, screen_hash(screen)))
        if matching:
            reward, terminated, truncated = stepper.step(int(actions[i]))
            ram[i], lives[i], frame_number[i] = stepper.ram, stepper.lives, stepper.frame_number
            ended_early = (terminated or truncated) and i < n - 1
            game_over = bool(terminated)
            if reward != rewards[i] or ended_early or not np.array_equal(stepper.screen(), screen):
                matching, first_mismatch = False, i
                mismatch = (
                    "reward" if reward != rewards[i] else "ended early" if ended_early else "screen"
                )
            elif src.ram is not None and not np.array_equal(stepper.ram, src.ram[i]):
                matching, first_mismatch, mismatch = False, i, "ram"
        if i % CHUNK_FRAMES == CHUNK_FRAMES - 1 or i == n - 1:
            start = i - i % CHUNK_FRAMES
            chunks.append((start, encode_frames_chunk(block[: i + 1 - start])))

    columns: dict[str, np.ndarray] = {
        "actions": actions.astype(np.uint8),
        "keys": np.zeros(n, np.uint8),
        "rewards": rewards.astype(np.int16),
        "time": np.asarray(src.times[:n], dtype=np.float64),
    }
    if matching:
        columns.update(ram=ram, lives=lives, frame_number=frame_number)
    else:
        # No emulator state exists for these frames: store the source's frame numbers only.
        columns["frame_number"] = np.asarray(src.frame_ids[:n], dtype=np.int32)
        reset_lives = 3  # every Space Invaders game starts with 3 lives
        if src.ram is not None:  # the source's own RAM: what is known of the game's state
            columns["source_ram"] = np.asarray(src.ram[:n], dtype=np.uint8)
    columns["source_actions"] = np.asarray(src.full_actions[:n], dtype=np.uint8)
    columns["source_frame_ids"] = np.asarray(src.frame_ids[:n], dtype=np.int64)
    for name, values in src.columns.items():
        columns[name] = np.asarray(values[:n])
    for name, (values, offsets) in src.ragged.items():
        columns[name] = np.asarray(values[: offsets[n]])
        columns[f"{name}_offsets"] = np.asarray(offsets[: n + 1], dtype=np.int64)

    k = config.frame_skip
    step_first = actions[np.arange(n) - np.arange(n) % k]
    #: Share of frames whose action differs from their agent step's first frame (the action an
    #: agent-step dataset keeps): what the 4-frame agent view loses of a 60 Hz player.
    off_step = float(np.mean(actions != step_first))
    attrs: dict[str, object] = dict(src.attrs)
    if src.finish is not None:
        attrs.update(src.finish())
    attrs.update(
        seed=0,  # no seed was released; ALE's Space Invaders reset ignores it
        reset_lives=int(reset_lives),
        # The source's terminal flag belongs to its last row, whose frame is not stored; a
        # verified episode ends as the emulator says it does after its last stored frame.
        terminated=game_over if matching else bool(src.terminated),
        source_terminal=bool(src.terminated),
        truncated=False,
        complete=True,
        replayable=bool(matching),
    )
    if first_mismatch is not None:
        attrs["first_mismatch"] = int(first_mismatch)
    if mismatch is not None:
        attrs["mismatch"] = mismatch
    attrs["source_rows"] = rows
    attrs["off_step_action_share"] = off_step
    data = EpisodeData(
        index=index,
        columns=columns,
        checkpoints=checkpoints,
        attrs=attrs,
        frame_chunks=chunks,
        reset_ram=reset_ram if matching else None,
        reset_frame=reset,
    )
    return data, ImportedEpisode(n, bool(matching), first_mismatch, off_step, mismatch)


# --------------------------------------------------------------------------------------------
# One trial -> one file, through the recording writer
# --------------------------------------------------------------------------------------------
def write_trial(trial: Trial, out: Path, source: str) -> list[ImportedEpisode]:
    """Import ``trial`` into the recording ``out`` (:func:`collector.writer.write_recording`:
    built in memory, written to a temporary name, checked, then renamed)."""
    header = make_header(IMPORT_CONFIG, source, trial.player)
    header.update(trial.attrs)
    header["schema_minor"] = SCHEMA_MINOR
    header["has_frames"] = True
    header["import_command"] = shlex.join(["invaders", *sys.argv[1:]])
    results: list[ImportedEpisode] = []

    def episodes() -> Iterator[EpisodeData]:
        for i, src in enumerate(trial.episodes()):
            data, result = import_episode(i, src, stepper, IMPORT_CONFIG)
            results.append(result)
            yield data

    stepper = FrameStepper(IMPORT_CONFIG)
    try:
        write_recording(out, header, episodes(), how="import")
    finally:
        stepper.close()
    return results


def _already_imported(out: Path) -> bool:
    try:
        with Recording(out) as rec:
            return rec.metadata.get("finalised") == "import"
    except InvadersError:
        return False


def run_import(
    trials: list[Trial], out_dir: str | os.PathLike, source: str, *, overwrite: bool = False
) -> dict[str, int]:
    """Import every trial into ``out_dir/<trial>.h5`` with progress; returns the counts.

    Restartable per trial: a trial whose file exists and reads back is skipped (``overwrite``
    re-imports it); an interrupted trial leaves nothing behind.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InvadersError(f"--out {out} exists and is not a folder")
    created = not out.exists()
    writable_folder(out)
    try:
        return _import_all(trials, out, source, overwrite)
    except BaseException:
        if created:  # a refused import leaves no empty folder behind
            with contextlib.suppress(OSError):
                out.rmdir()
        raise


def _import_all(trials: list[Trial], out: Path, source: str, overwrite: bool) -> dict[str, int]:
    counts = {"trials": 0, "skipped": 0, "episodes": 0, "replayable": 0, "frames_only": 0}
    counts["frames"] = 0
    t0 = time.perf_counter()
    for k, trial in enumerate(trials, 1):
        path = out / f"{trial.name}.h5"
        remove_orphan_tmp(path)  # what an import killed mid-write left
        if path.exists():
            if not path.is_file():
                raise InvadersError(f"{path} exists and is not a regular file")
            if not overwrite and _already_imported(path):
                counts["skipped"] += 1
                print(f"[{k}/{len(trials)}] {path.name}: already imported, skipped", flush=True)
                continue
            if not overwrite:
                raise InvadersError(f"{path} exists and is not an import; pass --overwrite")
        results = write_trial(trial, path, source)
        counts["trials"] += 1
        counts["episodes"] += len(results)
        counts["replayable"] += sum(r.replayable for r in results)
        counts["frames_only"] += sum(not r.replayable for r in results)
        counts["frames"] += sum(r.frames for r in results)
        elapsed = time.perf_counter() - t0
        rate = counts["frames"] / elapsed if elapsed else 0.0
        done = counts["trials"]
        eta = elapsed / done * (len(trials) - k) if done else 0.0
        kinds = ", ".join(
            "replayable"
            if r.replayable
            else f"frames-only (first mismatch at frame {r.first_mismatch})"
            for r in results
        )
        print(
            f"[{k}/{len(trials)}] {path.name}: {sum(r.frames for r in results)} frames, "
            f"{kinds}  [{rate:,.0f} frames/s, ETA {eta:,.0f} s]",
            flush=True,
        )
    print(
        f"imported {counts['trials']} trials ({counts['skipped']} already there): "
        f"{counts['episodes']} episodes, {counts['replayable']} replayable, "
        f"{counts['frames_only']} frames-only, {counts['frames']} frames -> {out}"
    )
    return counts
