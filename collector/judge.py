"""``invaders judge``: a blind human-or-agent test in the play window.

A judge watches short clips (``--clip-seconds``, default 15 s of game, at the game's 60 frames
per second) cut from random points of episodes of human recordings and of agent recordings
(any recording source), half of each, and says for each whether a person or an agent played it
(H or A) and how sure they are (1 guess, 2 fairly sure, 3 sure). The panel beside the game shows
nothing of where a clip comes from. A clip can be replayed once; P pauses; Esc stops (the
session resumes later where it stopped).

The clips of a study are drawn from ``--seed`` alone, so every judge of one answers file sees
the same clips; each judge sees them in an order shuffled by the seed and their id. Clips of
recordings without frames are re-simulated from seed and actions (:class:`EpisodeFrames`, the
replay path).

The answers file is JSON lines: a ``study`` line first (what the clips are drawn from), then
one line per clip shown and one per answer, each appended with a single write and fsync'd, so a
crash loses at most the answer being typed. A clip is marked shown when it starts to play:
after a crash or Esc the judge does not see it again (a judge never sees a clip twice).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import threading
import time
import zlib
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from collector.env_config import FRAME_RATE as FPS
from collector.errors import InvadersError
from collector.inputs import read_regular_file
from collector.outputs import reason, write_text
from collector.recorder import Pacer
from collector.recording import Recording, find_recordings
from collector.replay import EpisodeFrames
from collector.screens import (
    ACCENT,
    DIM,
    ENTER_KEYS,
    TEXT,
    WARN,
    KeyInput,
    NameEntry,
    Overlay,
    PanelLine,
)
from collector.text import check_player_name, plural

FORMAT = "invaders-judgements"
FORMAT_VERSION = 1
#: An answers file is a few hundred bytes per clip judged; anything larger is not one.
MAX_ANSWERS_BYTES = 64 << 20
ANSWERS = ("human", "agent")
CONFIDENCES = (1, 2, 3)
#: Frames re-simulated per loop iteration while a clip of a frames-less recording is sought
#: (about 40 ms of emulation: a key still answers at once).
SEEK_FRAMES_PER_TICK = 200
#: The ready screen's shortest wait before a clip starts, the same for every clip, so that how
#: long a clip takes to prepare (re-simulated or read) is not a clue to its source.
READY_MIN_S = 1.5
#: by ``KeyboardEvent.code`` (the window maps pygame's keys to these)
CONFIDENCE_KEYS = {
    "Digit1": 1,
    "Digit2": 2,
    "Digit3": 3,
    "Numpad1": 1,
    "Numpad2": 2,
    "Numpad3": 3,
}
KEYS_HELP = [
    "H: human   A: agent",
    "then 1 / 2 / 3: how sure",
    "(1 guess, 3 sure)",
    "R: replay once   P: pause",
    "Esc: stop (resume later)",
]


@dataclass(frozen=True)
class Clip:
    """One clip: ``frames`` frames of an episode from frame ``start``."""

    file: str  # absolute path of the recording
    episode: int
    start: int
    frames: int
    truth: str  # "human" or "agent": which list it was given in
    source: str  # the recording's source, e.g. "human" or "agent:a2c"

    @property
    def key(self) -> tuple[str, int, int, int]:
        return (self.file, self.episode, self.start, self.frames)


# -- drawing the clips ----------------------------------------------------------------------------
def _segments(paths: list[Path], truth: str, frames: int, rng) -> dict[str, list[Clip]]:
    """Non-overlapping clips of every episode at least ``frames`` long, by source: each
    episode is cut into whole clips from a random offset. Frames-only imported episodes are
    left out unless their screens were mapped to ALE's colours with no pixel left unknown
    (``palette_unknown_pixels`` 0, an AGC import): another emulator's palette would be a clue
    to their source."""
    by_source: dict[str, list[Clip]] = {}
    for path in paths:
        with Recording(path) as rec:
            rec.check_rom()
            for ep in rec:
                whole = ep.length // frames
                in_ale_colours = ep.replayable or ep.attrs.get("palette_unknown_pixels") == 0
                if whole == 0 or not in_ale_colours:
                    continue
                offset = int(rng.integers(0, ep.length - whole * frames + 1))
                starts = offset + frames * np.arange(whole)
                by_source.setdefault(rec.source, []).extend(
                    Clip(str(path), ep.index, int(s), frames, truth, rec.source) for s in starts
                )
    return by_source


def _take(by_source: dict[str, list[Clip]], n: int, rng) -> list[Clip]:
    """``n`` clips, spread evenly over the sources (round robin over shuffled pools)."""
    pools = []
    for source in sorted(by_source):
        pool = list(by_source[source])
        rng.shuffle(pool)
        pools.append(pool)
    out: list[Clip] = []
    while len(out) < n and any(pools):
        for pool in pools:
            if pool and len(out) < n:
                out.append(pool.pop())
    return out


def recording_files(paths: list[str]) -> list[Path]:
    files: list[Path] = []
    for p in paths:
        found, _journals = find_recordings(p)
        files.extend(found)
    return sorted({f.resolve() for f in files})


#: What draw_clips' sentences call the study's settings: the command line's flags (``invaders
#: serve`` passes its study file's keys, ``judging.clips`` and so on).
FLAG_NAMES = {"clips": "--clips", "clip_seconds": "--clip-seconds", "human": "--human",
              "agent": "--agent"}  # fmt: skip


def draw_clips(
    human: list[str], agent: list[str], *, clips: int, clip_frames: int, seed: int,
    names: dict[str, str] = FLAG_NAMES,
) -> list[Clip]:  # fmt: skip
    """The study's clips: ``clips / 2`` from the human recordings and as many from the agent
    recordings, from random points of random episodes, spread evenly over each side's
    sources. A function of the recordings and ``seed`` only. ``names``: what the sentences
    call the settings (:data:`FLAG_NAMES`)."""
    if clips < 2 or clips % 2:
        raise InvadersError(f"{names['clips']} must be an even number of at least 2, not {clips}")
    if clip_frames < 1:
        raise InvadersError(f"{names['clip_seconds']} must be more than 0")
    files = {"human": recording_files(human), "agent": recording_files(agent)}
    both = sorted(set(files["human"]) & set(files["agent"]))
    if both:
        raise InvadersError(f"{both[0]} is given both as {names['human']} and as {names['agent']}")
    rng = np.random.default_rng(seed)
    chosen = []
    for truth, paths in files.items():
        pools = _segments(paths, truth, clip_frames, rng)
        available = sum(len(p) for p in pools.values())
        if available < clips // 2:
            raise InvadersError(
                f"the {truth} recordings hold {available} clips of {clip_frames / FPS:g} s "
                f"(in replayable episodes at least that long); ask for fewer {names['clips']} (now "
                f"{clips}, half {truth}) or a shorter {names['clip_seconds']}"
            )
        chosen += _take(pools, clips // 2, rng)
    return chosen


def judge_order(clips: list[Clip], seed: int, judge: str) -> list[Clip]:
    """The study's clips in this judge's order: shuffled by the seed and the judge id."""
    rng = np.random.default_rng([seed, zlib.crc32(judge.encode())])
    return [clips[i] for i in rng.permutation(len(clips))]


# -- the answers file -----------------------------------------------------------------------------
def _study_header(human, agent, clips: int, clip_frames: int, seed: int) -> dict:
    def described(paths):
        out = []
        for f in recording_files(paths):
            with Recording(f) as rec:
                out.append({"file": str(f), "lengths": [int(x) for x in rec.lengths]})
        return out

    return {
        "kind": "study",
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "seed": int(seed),
        "clips": int(clips),
        "clip_frames": int(clip_frames),
        "human": described(human),
        "agent": described(agent),
    }


def _check_study(study: dict, where: str) -> None:
    """Validate the study line's fields (types and ranges, as :func:`_study_header` writes
    them) where they are given: a report needs only the records, so a bare study line reads."""

    def count(value, lo: int) -> bool:
        return type(value) is int and lo <= value < 2**63

    def recordings(value) -> bool:
        return isinstance(value, list) and all(
            isinstance(r, dict)
            and isinstance(r.get("file"), str)
            and isinstance(r.get("lengths"), list)
            and all(count(n, 0) for n in r["lengths"])
            for r in value
        )

    for key, check in (
        ("seed", lambda v: count(v, 0)),
        ("clips", lambda v: count(v, 0)),
        ("clip_frames", lambda v: count(v, 1)),
        ("human", recordings),
        ("agent", recordings),
    ):
        if key in study and not check(study[key]):
            raise InvadersError(f"{where} is not a valid study record ({key})")


def _check_answer(rec: dict, where: str) -> dict:
    """Validate one ``shown`` or ``answer`` record (types and ranges)."""

    def integer(value) -> bool:  # JSON true/false are not numbers here
        return isinstance(value, int) and not isinstance(value, bool)

    try:
        if not isinstance(rec["judge"], str):
            raise ValueError("judge")
        check_player_name(rec["judge"])
        for k in ("episode", "start", "frames", "clip"):
            if not integer(rec[k]) or not 0 <= rec[k] < 2**63:
                raise ValueError(k)
        if not isinstance(rec["file"], str) or rec["truth"] not in ANSWERS:
            raise ValueError("file")
        if not isinstance(rec["source"], str):
            raise ValueError("source")
        if rec["kind"] == "answer":
            if rec["answer"] not in ANSWERS:
                raise ValueError("answer")
            if not integer(rec["confidence"]) or rec["confidence"] not in CONFIDENCES:
                raise ValueError("confidence")
            t = rec["response_s"]
            if not (integer(t) or isinstance(t, float)) or not 0 <= t < 1e6:
                raise ValueError("response_s")
    except (KeyError, ValueError, TypeError, InvadersError) as exc:
        raise InvadersError(f"{where} is not a valid judgement record ({exc})") from None
    return rec


@dataclass
class AnswersFile:
    """The contents of an answers file: its study line and its records, in order."""

    path: Path
    study: dict
    records: list[dict]
    torn_bytes: int  # bytes of a last line cut short by a crash (not a record)

    def answers(self) -> list[dict]:
        return [r for r in self.records if r["kind"] == "answer"]

    def shown(self, judge: str) -> set[tuple[str, int, int, int]]:
        return {
            (r["file"], r["episode"], r["start"], r["frames"])
            for r in self.records
            if r["judge"] == judge
        }


def read_answers(path: str | os.PathLike) -> AnswersFile:
    """Read and validate an answers file. A last line without its newline is what a crash
    mid-write leaves: it is not a record and is reported in ``torn_bytes``."""
    path = Path(path)
    if not path.is_file():
        raise InvadersError(f"{path} is not a file" if path.exists() else f"{path}: no such file")
    data = read_regular_file(path, MAX_ANSWERS_BYTES)
    complete, _, torn = data.rpartition(b"\n")
    if not complete and not data.endswith(b"\n"):
        complete, torn = b"", data
    lines = complete.split(b"\n") if complete else []
    if not lines:
        raise InvadersError(f"{path} is not an invaders answers file (it is empty)")
    records = []
    for number, line in enumerate(lines, 1):
        try:
            rec = json.loads(line)
            if not isinstance(rec, dict):
                raise ValueError
        except (ValueError, RecursionError):  # RecursionError: arrays nested thousands deep
            raise InvadersError(f"{path} line {number} is not a JSON record") from None
        records.append(rec)
    study = records[0]
    if study.get("kind") != "study" or study.get("format") != FORMAT:
        raise InvadersError(f"{path} is not an invaders answers file")
    if type(study.get("version")) is not int or study["version"] != FORMAT_VERSION:
        raise InvadersError(
            f"{path} has answers format version {study.get('version')!r:.40}; this invaders "
            f"reads version {FORMAT_VERSION}"
        )
    _check_study(study, f"{path} line 1")
    body = []
    for number, rec in enumerate(records[1:], 2):
        if rec.get("kind") not in ("shown", "answer"):
            raise InvadersError(f"{path} line {number} is not a judgement record")
        body.append(_check_answer(rec, f"{path} line {number}"))
    return AnswersFile(path, study, body, len(torn))


class AnswerLog:
    """Appends records to an answers file, each as one write followed by fsync (one at a time:
    the judges of a server append from their own threads)."""

    def __init__(self, path: Path, study: dict):
        self.path = path
        self._lock = threading.Lock()
        if path.exists():
            existing = read_answers(path)
            theirs = {k: v for k, v in existing.study.items() if k != "created"}
            if theirs != study:
                raise InvadersError(
                    f"{path} holds a study of other clips (other recordings, --seed, --clips or "
                    "--clip-seconds); give another --out to start a new study"
                )
            self.contents = existing
            if existing.torn_bytes:  # a crash cut the last line short: it was never saved
                with open(path, "r+b") as fh:
                    fh.truncate(path.stat().st_size - existing.torn_bytes)
        else:
            if path.parent and not path.parent.is_dir():
                raise InvadersError(f"{path.parent} is not a folder")
            created = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
            write_text(path, json.dumps({**study, "created": created}) + "\n")
            self.contents = AnswersFile(path, study, [], 0)
        self._fd = os.open(path, os.O_WRONLY | os.O_APPEND)

    def append(self, record: dict) -> None:
        """Append ``record`` as one line. A write the disk refuses part-way is cut back off, so
        the next judge's line never follows half a line (which would damage the file)."""
        line = (json.dumps(record) + "\n").encode()
        with self._lock:
            size = os.fstat(self._fd).st_size
            try:
                view = memoryview(line)
                while view:
                    view = view[os.write(self._fd, view) :]
                os.fsync(self._fd)
            except OSError as exc:
                with contextlib.suppress(OSError):
                    os.ftruncate(self._fd, size)
                why = reason(exc)
                raise InvadersError(f"cannot save an answer to {self.path}: {why}") from None
            self.contents.records.append(record)

    def close(self) -> None:
        with self._lock:
            if self._fd >= 0:
                os.close(self._fd)
                self._fd = -1


# -- the clips' frames ---------------------------------------------------------------------------
class ClipFrames:
    """The frames of one clip, in order: read from the file, or re-simulated from the episode's
    seed (the fast-forward to ``start`` runs a slice per loop iteration: :meth:`prepare`). A
    re-simulated clip keeps its frames as they are first shown, so a replay starts at once,
    as a stored clip's does."""

    def __init__(self, clip: Clip):
        self.clip = clip
        self._recording = Recording(clip.file)
        try:
            self._recording.check_rom()
            self._frames = EpisodeFrames(self._recording.episode(clip.episode))
        except BaseException:
            self._recording.close()
            raise
        self._ready_to = -1  # the frame the simulation has reached (re-simulated clips)
        self.simulated = not self._frames.episode.has_frames
        self._cache: list[np.ndarray] = []

    def prepare(self) -> bool:
        """Advance towards the clip's first frame; True once it can play."""
        if not self.simulated or self._ready_to >= self.clip.start - 1:
            return True
        target = min(self.clip.start - 1, self._ready_to + SEEK_FRAMES_PER_TICK)
        self._frames[target]
        self._ready_to = target
        return self._ready_to >= self.clip.start - 1

    def __getitem__(self, i: int) -> np.ndarray:
        """Frame ``i`` of the clip (0-based)."""
        if not self.simulated:
            return self._frames[self.clip.start + i]
        while len(self._cache) <= i:  # in order, on first showing
            # a copy: the re-simulated screen is a buffer that the next frame reuses
            self._cache.append(self._frames[self.clip.start + len(self._cache)].copy())
        return self._cache[i]

    def close(self) -> None:
        self._frames.close()
        self._recording.close()


class JudgingStudy:
    """A study's clips and its answers file: what every judge of it shares (the one judge of
    the window, or the judges of ``invaders serve``, each on their own thread).

    Args:
        human, agent: recording files or folders.
        out: the answers file (created, or resumed when it holds this study).
        clips: clips in the study (half human, half agent).
        clip_seconds: clip length in seconds of game (60 frames each).
        seed: draws the clips (and, with a judge's id, their order).
        names: what its sentences call these settings (see :func:`draw_clips`).
    """

    def __init__(
        self,
        *,
        human: list[str],
        agent: list[str],
        out: str | Path,
        clips: int = 20,
        clip_seconds: float = 15.0,
        seed: int = 0,
        names: dict[str, str] = FLAG_NAMES,
    ):
        if not (clip_seconds > 0 and clip_seconds <= 600):
            raise InvadersError(f"{names['clip_seconds']} must be in (0, 600], not {clip_seconds}")
        clip_frames = round(clip_seconds * FPS)
        self.clips = draw_clips(
            human, agent, clips=clips, clip_frames=clip_frames, seed=seed, names=names
        )
        self.seed = seed
        self.log = AnswerLog(Path(out), _study_header(human, agent, clips, clip_frames, seed))

    def order(self, judge: str) -> list[Clip]:
        """This judge's clips not yet shown to them, in their order."""
        seen = self.log.contents.shown(judge)
        return [c for c in judge_order(self.clips, self.seed, judge) if c.key not in seen]

    def unfinished_judge(self) -> str | None:
        """The judge of the file's last record, if clips are left for them (who stopped)."""
        records = self.log.contents.records
        if not records:
            return None
        judge = records[-1]["judge"]
        return judge if self.order(judge) else None

    def close(self) -> None:
        self.log.close()


TickHook = Callable[["JudgeSession"], None]


@dataclass
class JudgeSummary:
    path: Path
    judge: str | None
    answered: int  # answers given in this session
    total_answered: int  # by this judge in the file
    clips: int  # in the study
    remaining: int  # clips this judge has not been shown
    stopped: int = 0  # clips shown to this judge but never answered (stopped on screen)

    def lines(self, show_path: bool = True) -> list[str]:
        out = [
            f"{plural(self.answered, 'answer')} saved this session",
            f"{self.total_answered} of {self.clips} clips judged",
        ]
        if self.stopped:
            out.append(f"{plural(self.stopped, 'clip')} stopped before an answer (not shown again)")
        out.append(
            f"{plural(self.remaining, 'clip')} to go: run again to go on"
            if self.remaining
            else "No clips left to judge"
        )
        return [*out, f"Saved to {self.path}" if show_path else "Saved"]


class JudgeSession:
    """A judge's session: name screen, then for each clip: ready, play, answer.

    Like :class:`collector.play.GameSession`, it has no window of its own: each loop iteration
    of a front end is :meth:`step`, drawing (:meth:`frame`, :meth:`overlay`,
    :meth:`panel_lines`), then :meth:`pace`. :meth:`run` is the pygame window of
    ``invaders judge``; ``invaders serve`` drives judges in browsers.

    Args:
        human, agent, out, clips, clip_seconds, seed: the study (see :class:`JudgingStudy`);
            or ``study``, one built already (it is then not closed with the session).
        judge: judge id; ``None`` asks for it in the window (offering the id of a judge who
            stopped with clips left, so that they go on with Enter).
        fps: frames per second; ``None`` runs unthrottled (tests).
        on_tick: called at the top of every loop iteration (tests post events from it).
        ready_min_s: the ready screen's shortest wait (default :data:`READY_MIN_S`).
        suggest: offer the unfinished judge's id on the name screen.
        claim: called with a judge id before that judge starts; returns a sentence when the id
            may not judge now (the server: that judge has a session open already).
        spin: the pacer busy-waits the last millisecond (see :class:`collector.recorder.Pacer`).
        show_paths: the summary says where the answers file is (not to a web page).
    """

    def __init__(
        self,
        *,
        human: list[str] | None = None,
        agent: list[str] | None = None,
        out: str | Path | None = None,
        judge: str | None = None,
        clips: int = 20,
        clip_seconds: float = 15.0,
        seed: int = 0,
        scale: int = 4,
        fps: float | None = FPS,
        on_tick: TickHook | None = None,
        ready_min_s: float | None = None,
        study: JudgingStudy | None = None,
        suggest: bool = True,
        claim: Callable[[str], str | None] | None = None,
        spin: bool = True,
        show_paths: bool = True,
    ):
        if not 1 <= scale <= 8:
            raise InvadersError(f"--scale must be between 1 and 8, not {scale}")
        # checked before the answers file is created: a refused command leaves nothing behind
        self.judge = check_player_name(judge) if judge is not None else None
        self.owns_study = study is None
        if study is None:
            study = JudgingStudy(
                human=human or [],
                agent=agent or [],
                out=out,
                clips=clips,
                clip_seconds=clip_seconds,
                seed=seed,
            )
        self.study = study
        self.clips = study.clips
        self.seed = study.seed
        self.log = study.log
        self.scale, self.fps, self.on_tick, self.spin = scale, fps, on_tick, spin
        self.claim = claim
        self.show_paths = show_paths
        self.name_entry = NameEntry(study.unfinished_judge() if suggest else None)
        self.queue: list[Clip] = []
        self.index = 0  # position of the current clip in this judge's order
        self.current: Clip | None = None
        self.frames: ClipFrames | None = None
        self.upcoming: ClipFrames | None = None  # the next clip, sought while this one is judged
        self.ready_min_s = READY_MIN_S if ready_min_s is None else ready_min_s
        self.ready_since = 0.0
        self.start_requested = False
        self.shown = 0  # frames of the current clip shown so far
        self.replayed = False
        self.answer: str | None = None
        self.answer_started = 0.0  # when the answer screen opened (for the response time)
        self.answered = 0
        self.state = "name"
        self.window = None
        self.summary: JudgeSummary | None = None
        self.pacer = Pacer(self.fps or FPS, spin=spin)
        if self.judge is not None:
            refused = self.claim(self.judge) if self.claim is not None else None
            if refused:
                raise InvadersError(refused)
            self._start_judge()

    # -- the loop ---------------------------------------------------------------------------------
    def run(self) -> JudgeSummary:
        """The pygame window of ``invaders judge``, until the judge closes it."""
        from collector.display import GameWindow, window_keys

        self.window = GameWindow(self.scale, "Space Invaders - human or agent?")
        self.pacer = Pacer(self.fps or FPS)
        try:
            while self.state != "done":
                if self.on_tick is not None:
                    self.on_tick(self)
                self.step(window_keys(self.request_stop))
                if self.state != "done":
                    self._draw()
                self.pace()
        finally:
            self.close()
            self.window.close()
        return self._summary()

    def step(self, inputs: Iterable[KeyInput]) -> None:
        """This iteration's keys, then the clip's work: seek it, or show its next frame."""
        for key in inputs:
            if key.down:
                self.handle(key)
        if self.state == "ready":
            self._get_ready()
        elif self.state == "answer" and self.upcoming is not None:
            self.upcoming.prepare()  # the next clip is sought while this one is judged
        if self.state == "playing":
            self._play_frame()

    def pace(self) -> None:
        """Wait for the next frame's deadline; only clip frames keep the game's pace."""
        if self.fps is not None:
            if self.state != "playing":
                self.pacer = Pacer(self.fps, spin=self.spin)
            self.pacer.wait()

    def request_stop(self) -> None:
        """Quit at once (a closed window or tab); every answer given is saved already."""
        self.state = "done"

    def close(self) -> None:
        """Close the clips (and the answers file, when this session opened it)."""
        self._close_clip()
        self._close_upcoming()
        if self.owns_study:
            self.study.close()

    def _summary(self) -> JudgeSummary:
        records = [r for r in self.log.contents.records if self.judge and r["judge"] == self.judge]
        mine = {(r["file"], r["episode"], r["start"], r["frames"]) for r in records}
        answered = sum(1 for r in records if r["kind"] == "answer")
        remaining = sum(1 for c in self.clips if c.key not in mine)
        return JudgeSummary(
            self.log.path,
            self.judge,
            self.answered,
            answered,
            len(self.clips),
            remaining,
            stopped=len(mine) - answered,
        )

    # -- keys -------------------------------------------------------------------------------------
    def handle(self, key: KeyInput) -> None:
        """One key press, as the current screen takes it."""
        code = key.code
        if self.state == "summary":
            self.state = "done"
        elif code == "Escape":
            self._stop()
        elif self.state == "name":
            if (name := self.name_entry.key(code, key.char)) is not None:
                refused = self.claim(name) if self.claim is not None else None
                if refused:
                    self.name_entry.error = refused
                    return
                self.judge = name
                self._start_judge()
        elif self.state == "ready" and (code in ENTER_KEYS or code == "Space"):
            self.start_requested = True
        elif self.state == "playing" and code in ("KeyP", "Space"):
            self.state = "paused"
        elif self.state == "paused" and code in ("KeyP", "Space"):
            self.state = "playing"
        elif self.state == "answer":
            self._key_answer(code)

    def _key_answer(self, code: str) -> None:
        if code == "KeyH":
            self.answer = "human"
        elif code == "KeyA":
            self.answer = "agent"
        elif code == "KeyR" and not self.replayed:
            self.replayed = True
            self.shown = 0
            self.state = "playing"
        elif code in CONFIDENCE_KEYS and self.answer is not None:
            self._save_answer(CONFIDENCE_KEYS[code])

    # -- clips ------------------------------------------------------------------------------------
    def _start_judge(self) -> None:
        self.queue = self.study.order(self.judge)
        self.index = len(self.clips) - len(self.queue)
        self._next_clip()

    def _next_clip(self) -> None:
        self._close_clip()
        if not self.queue:
            self._stop()
            return
        self.current = self.queue.pop(0)
        self.index += 1
        self.frames = self.upcoming or ClipFrames(self.current)
        self.upcoming = None
        self.replayed = False
        self.answer = None
        self.shown = 0
        self.start_requested = False
        self.ready_since = time.perf_counter()
        self.state = "ready"

    def _get_ready(self) -> None:
        """The ready screen: seek the clip; it starts once asked for, sought, and shown for
        the same shortest time as every clip."""
        sought = self.frames.prepare()
        waited = time.perf_counter() - self.ready_since >= self.ready_min_s
        if sought and waited and self.start_requested:
            # From now on the clip counts as seen (a crash does not show it again).
            self.log.append(self._record("shown"))
            self.state = "playing"

    def _play_frame(self) -> None:
        self.shown += 1
        if self.shown >= self.current.frames:
            self.state = "answer"
            self.answer_started = time.perf_counter()  # the response time runs from here
            if self.upcoming is None and self.queue:
                self.upcoming = ClipFrames(self.queue[0])

    def _save_answer(self, confidence: int) -> None:
        record = self._record("answer")
        record.update(
            answer=self.answer,
            confidence=confidence,
            response_s=round(time.perf_counter() - self.answer_started, 3),
            replayed=self.replayed,
        )
        self.log.append(record)
        self.answered += 1
        self._next_clip()

    def _record(self, kind: str) -> dict:
        c = self.current
        return {
            "kind": kind,
            "judge": self.judge,
            "clip": self.index,
            **asdict(c),
            "time": _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds"),
        }

    def _close_clip(self) -> None:
        if self.frames is not None:
            self.frames.close()
            self.frames = None

    def _close_upcoming(self) -> None:
        if self.upcoming is not None:
            self.upcoming.close()
            self.upcoming = None

    def _stop(self) -> None:
        self._close_clip()
        self._close_upcoming()
        self.current = None
        self.summary = self._summary()
        self.state = "summary"

    # -- what the screen shows --------------------------------------------------------------------
    def frame(self) -> np.ndarray | None:
        """The clip frame on screen (RGB ``(210, 160, 3)``), or None for a blank game area."""
        if self.state in ("playing", "paused", "answer") and self.shown:
            return self.frames[min(self.shown, self.current.frames) - 1]
        return None

    def overlay(self) -> Overlay | None:
        """The box over the game area on this screen (none while a clip plays)."""
        if self.state == "name":
            return Overlay("Who is judging?", self.name_entry.lines("Judge"))
        if self.state == "ready":
            return Overlay(
                f"Clip {self.index} of {len(self.clips)}",
                [
                    f"{self.current.frames / FPS:g} seconds of a game:",
                    "did a person or an agent play it?",
                    "",
                    "Get ready..." if self.start_requested else "Press Enter to watch",
                ],
            )
        if self.state == "paused":
            return Overlay("PAUSED", ["P: resume    Esc: stop"])
        if self.state == "answer":
            said = {"human": "Human", "agent": "Agent", None: "?"}[self.answer]
            return Overlay(
                "Human or agent?",
                [
                    "H: human    A: agent",
                    f"Your answer: {said}",
                    "then how sure: 1 guess  2 fairly  3 sure" if self.answer else "",
                    "R: watch it again (once)" if not self.replayed else "(replayed)",
                ],
            )
        if self.state == "summary":
            lines = self.summary.lines(self.show_paths)
            return Overlay("THANK YOU", [*lines, "", "Press any key to close"])
        return None

    def _draw(self) -> None:
        from collector.display import panel_colours

        w = self.window
        frame = self.frame()
        if frame is not None:
            w.draw_frame(frame)
        else:
            w.clear()
        w.panel(panel_colours(self._panel_lines()))
        if (box := self.overlay()) is not None:
            w.overlay(box.title, box.lines, warn=box.warn)
        w.flip()

    def panel_lines(self) -> list[PanelLine]:
        """The panel beside the clip: nothing of where the clip comes from."""
        lines: list[PanelLine] = [
            ("HUMAN OR AGENT?", 36, ACCENT),
            ("", 16, TEXT),
            (f"Judge  {self.judge or '?'}", 28, TEXT),
        ]
        if self.current is not None:
            lines.append((f"Clip  {self.index} of {len(self.clips)}", 28, TEXT))
            if self.state in ("playing", "paused"):
                left = (self.current.frames - self.shown) / FPS
                lines.append((f"Clip time left  {left:4.1f} s", 28, TEXT))
            if self.state == "answer":
                lines.append(("Your answer?", 28, WARN))
        lines += [("", 24, TEXT)] + [(c, 22, DIM) for c in KEYS_HELP]
        return lines

    _panel_lines = panel_lines
