"""The judging session of ``invaders judge`` and ``invaders serve``, with no window.

A judge watches short clips cut from random points of episodes of human recordings and of agent
recordings (``collector.clip_draw``), half of each, and says for each whether a person or an
agent played it (H or A) and how sure they are (1 guess, 2 fairly sure, 3 sure). Nothing shown
tells where a clip comes from. A clip can be replayed once; P pauses; Esc stops (the session
resumes later where it stopped).

:class:`JudgeSession` is that session as a state machine (name, then for each clip: ready,
playing, answer; then the summary) driven by :class:`collector.screens.KeyInput`. Two front ends
drive it, one loop iteration per frame: :class:`collector.judge.JudgeWindow`, the pygame window,
and ``collector.web``, the browser page. Clips of recordings without frames are re-simulated
from seed and actions (:class:`ClipFrames`, the replay path); the answers go to the study's
answers file (``collector.answers``). This module imports no pygame.
"""

from __future__ import annotations

import datetime as _dt
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from collector.answers import MATCHED_KEYS, AnswerLog
from collector.clip_draw import (
    FLAG_NAMES,
    Clip,
    MatchedStart,
    draw_clips,
    draw_matched,
    judge_order,
    matched_clips,
    study_header,
)
from collector.env_config import FRAME_RATE as FPS
from collector.errors import InvadersError
from collector.recorder import Pacer
from collector.recording import Recording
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

#: Frames re-simulated per loop iteration while a clip of a frames-less recording is sought
#: (about 40 ms of emulation: a key still answers at once).
SEEK_FRAMES_PER_TICK = 200
#: The ready screen's shortest wait before a clip starts, the same for every clip, so that how
#: long a clip takes to prepare (re-simulated or read) is not a clue to its source.
READY_MIN_S = 1.5
#: The ready screen's last wait is slept, not polled at frame ticks (longer than one), so that
#: the clip starts at the wait's end to the millisecond.
READY_SLEEP_S = 0.03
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


# -- the clips' frames ---------------------------------------------------------------------------
class ClipFrames:
    """The frames of one clip, in order: read from the file, or re-simulated from the episode's
    seed (the fast-forward to ``start`` runs a slice per loop iteration: :meth:`prepare`). A
    re-simulated clip keeps its frames as they are first shown, so a replay starts at once,
    as a stored clip's does.

    A re-simulated clip's emulator is reset to the episode's seed when the clip is opened (a
    seeded reset reloads the game: the longest single step of a seek, a third of a second on
    a busy machine), so that it happens before the clip's ready screen is up, not behind it.

    A matched clip (issue 37) is prepared whole on a worker thread, whatever its source: an
    agent's continuation begins where its source is at the start, one verified replay of the
    source episode (``collector.replay.restore_start``), which could hold the loop for seconds
    where the person's clip of the same start reads stored frames at once; a screen that stops
    answering keys before one kind of clip would tell the judge what comes. :meth:`prepare`
    says when it is done (and raises what stopped it)."""

    def __init__(self, clip: Clip):
        self.clip = clip
        self._opening: np.ndarray | None = None  # a stored continuation's start screen
        self._cache: list[np.ndarray] = []
        self._worker: threading.Thread | None = None
        self._failure: BaseException | None = None
        self._opened = False  # the recording and its frames are open (close them)
        if clip.matched_start is None:
            self._open()
            return
        self._worker = threading.Thread(target=self._prepare_all, name="clip", daemon=True)
        self._worker.start()

    def _open(self) -> None:
        self._recording = Recording(self.clip.file)
        try:
            self._recording.check_rom()
            episode = self._recording.episode(self.clip.episode)
            self._frames = EpisodeFrames(episode)
            self.simulated = not self._frames.episode.has_frames
            self._ready_to = -1  # the frame the simulation has reached (re-simulated clips)
            if self.simulated:
                if self.clip.start < 0:  # it opens on the screen its episode begins from:
                    # EpisodeFrames' frame -1, right after its begin (a continuation's: its
                    # source replayed to the start); frame 0 begins again from the replay's
                    # cached state (no second replay), and frames then run forward
                    self._opening = self._frames[-1].copy()
                self._frames[0]  # the reset, and the episode's first frame
                self._ready_to = 0
            elif self.clip.start < 0:  # stored frames hold no start screen: the replay's own
                self._opening = _start_screen(episode)
        except BaseException:
            if hasattr(self, "_frames"):
                self._frames.close()
            self._recording.close()
            raise
        self._opened = True

    def _prepare_all(self) -> None:
        """The worker thread's: open, seek to the clip and make its first frame."""
        try:
            self._open()
            if self.simulated and self._ready_to < self.clip.start - 1:
                self._frames[self.clip.start - 1]
                self._ready_to = self.clip.start - 1
            self[0]
        except BaseException as exc:  # raised again by prepare(), on the session's thread
            self._failure = exc

    def prepare(self) -> bool:
        """Advance towards the clip's first frame; True once it can play."""
        if self._worker is not None:
            if self._worker.is_alive():
                return False
            self._worker = None
            if self._failure is not None:
                raise self._failure
        if not self.simulated or self._ready_to >= self.clip.start - 1:
            return True
        target = min(self.clip.start - 1, self._ready_to + SEEK_FRAMES_PER_TICK)
        self._frames[target]
        self._ready_to = target
        return self._ready_to >= self.clip.start - 1

    def __getitem__(self, i: int) -> np.ndarray:
        """Frame ``i`` of the clip (0-based)."""
        at = self.clip.start + i  # the episode's frame (-1: the screen it begins from)
        if at < 0:
            return self._opening
        if not self.simulated:
            return self._frames[at]
        first = max(self.clip.start, 0)
        while len(self._cache) <= at - first:  # in order, on first showing
            # a copy: the re-simulated screen is a buffer that the next frame reuses
            self._cache.append(self._frames[first + len(self._cache)].copy())
        return self._cache[at - first]

    def close(self) -> None:
        if self._worker is not None:
            self._worker.join()  # it holds the files until it is done
            self._worker = None
        if self._opened:
            self._opened = False
            self._frames.close()
            self._recording.close()


def _start_screen(episode) -> np.ndarray:
    """The screen ``episode`` begins from (a continuation's: its start), as its replay begins."""
    from collector.env import FrameStepper
    from collector.replay import begin

    stepper = FrameStepper(episode.recording.env_config)
    try:
        begin(episode, stepper)
        return stepper.screen().copy()
    finally:
        stepper.close()


class JudgingStudy:
    """A study's clips and its answers file: what every judge of it shares (the one judge of
    the window, or the judges of ``invaders serve``, each on their own thread).

    Args:
        human, agent: recording files or folders.
        out: the answers file (created, or resumed when it holds this study).
        clips: clips each judge sees (half human, half agent).
        clip_seconds: clip length in seconds of game (60 frames each).
        seed: draws the clips (and, with a judge's id, their order).
        names: what its sentences call these settings (see :func:`draw_clips`).
        matched: continuation files of ``invaders rollout --from-human``: a matched study
            (``human`` and ``agent`` then empty, ``clip_seconds`` unused: every clip is the
            start's screen and the continuations' ``K`` steps; see
            :func:`collector.clip_draw.draw_matched`).
        design: a matched study's ``unpaired`` (each judge sees the person's clip or an
            agent's of each start) or ``paired`` (both).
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
        matched: list[str] | None = None,
        design: str = "unpaired",
    ):
        self.seed = seed
        self.design = design
        self.starts: list[MatchedStart] | None = None
        if matched:
            if human or agent:
                raise InvadersError(
                    f"{names['human']} and {names['agent']} do not go with "
                    f"{names.get('matched', '--matched')}: the person's clips are cut from the "
                    "recordings its continuations start in"
                )
            clip_frames, self.starts = draw_matched(
                matched, clips=clips, design=design, seed=seed, names=names
            )
            # every clip of the study, once (the judges see their own share of it)
            self.clips = [s.person for s in self.starts]
            self.clips += [c for s in self.starts for c in s.agents]
            header = study_header([], [], clips, clip_frames, seed, matched, design)
        else:
            if not (clip_seconds > 0 and clip_seconds <= 600):
                raise InvadersError(
                    f"{names['clip_seconds']} must be in (0, 600], not {clip_seconds}"
                )
            clip_frames = round(clip_seconds * FPS)
            self.clips = draw_clips(
                human, agent, clips=clips, clip_frames=clip_frames, seed=seed, names=names
            )
            header = study_header(human, agent, clips, clip_frames, seed)
        self.log = AnswerLog(Path(out), header)

    def clips_for(self, judge: str) -> list[Clip]:
        """The clips this judge sees, in the study's order: all of them, or in a matched study
        the judge's own share (:func:`collector.clip_draw.matched_clips`)."""
        if self.starts is None:
            return self.clips
        return matched_clips(self.starts, self.design, self.seed, judge)

    def order(self, judge: str) -> list[Clip]:
        """This judge's clips not yet shown to them, in their order."""
        seen = self.log.contents.shown(judge)
        mine = judge_order(self.clips_for(judge), self.seed, judge)
        return [c for c in mine if c.key not in seen]

    def unfinished_judge(self) -> str | None:
        """The judge of the file's last record, if clips are left for them (who stopped)."""
        records = self.log.contents.records
        if not records:
            return None
        judge = records[-1]["judge"]
        return judge if self.order(judge) else None

    def close(self) -> None:
        self.log.close()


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

    Like :class:`collector.game.GameSession`, it has no window of its own: each loop iteration
    of a front end is :meth:`step`, drawing (:meth:`frame`, :meth:`overlay`,
    :meth:`panel_lines`), :meth:`screen_shown` once the judge can see it, then :meth:`pace`.
    :class:`collector.judge.JudgeWindow` is the pygame window of ``invaders judge``;
    ``invaders serve`` drives judges in browsers.

    The ready screen lasts the same whatever the clip's source: its shortest wait counts from
    when the front end showed it (:meth:`screen_shown`), not from the loop iteration that
    opened it (the step that saved the last answer, which may also open the clip's recording
    or emulator), the clip is sought and its first frame made during the wait, and the clip
    starts at the wait's end to the millisecond, not at the next frame tick. Only a seek
    longer than the whole wait lengthens it. :attr:`ready_since` and :attr:`started_at`
    record each ready screen's start and end (``time.perf_counter``).

    Args:
        human, agent, out, clips, clip_seconds, seed, matched, design: the study (see
            :class:`JudgingStudy`); or ``study``, one built already (it is then not closed with
            the session).
        judge: judge id; ``None`` asks for it on the name screen (offering the id of a judge
            who stopped with clips left, so that they go on with Enter).
        fps: frames per second; ``None`` runs unthrottled (tests).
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
        fps: float | None = FPS,
        ready_min_s: float | None = None,
        study: JudgingStudy | None = None,
        matched: list[str] | None = None,
        design: str = "unpaired",
        suggest: bool = True,
        claim: Callable[[str], str | None] | None = None,
        spin: bool = True,
        show_paths: bool = True,
    ):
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
                matched=matched,
                design=design,
            )
        self.study = study
        self.clips = study.clips  # until a judge starts (then the clips they see)
        self.seed = study.seed
        self.log = study.log
        self.fps, self.spin = fps, spin
        self.claim = claim
        self.show_paths = show_paths
        self.name_entry = NameEntry(study.unfinished_judge() if suggest else None)
        self.queue: list[Clip] = []
        self.index = 0  # position of the current clip in this judge's order
        self.current: Clip | None = None
        self.frames: ClipFrames | None = None
        self.upcoming: ClipFrames | None = None  # the next clip, sought while this one is judged
        self.ready_min_s = READY_MIN_S if ready_min_s is None else ready_min_s
        self.ready_since: float | None = None  # when the judge saw this ready screen
        self.started_at: float | None = None  # when the clip started (the ready screen ended)
        self.first_frame_made = False  # the clip's first frame is read or simulated already
        self.start_requested = False
        self.shown = 0  # frames of the current clip shown so far
        self.replayed = False
        self.answer: str | None = None
        self.answer_started = 0.0  # when the answer screen opened (for the response time)
        self.answered = 0
        self.state = "name"
        self.summary: JudgeSummary | None = None
        self.pacer = Pacer(self.fps or FPS, spin=spin)
        if self.judge is not None:
            refused = self.claim(self.judge) if self.claim is not None else None
            if refused:
                raise InvadersError(refused)
            self._start_judge()

    # -- the loop ---------------------------------------------------------------------------------
    def step(self, inputs: Iterable[KeyInput]) -> None:
        """This iteration's keys, then the clip's work: seek it, or show its next frame."""
        for key in inputs:
            if key.down:
                self.handle(key)
        if self.state == "ready":
            self._get_ready()
        elif self.state == "answer" and self.queue:
            # The next clip is opened and sought while this one is judged: from the iteration
            # after the answer screen went up, so that opening a re-simulated clip (an
            # emulator) does not hold this clip's last frame on screen longer than a stored
            # one's would.
            if self.upcoming is None:
                self.upcoming = ClipFrames(self.queue[0])
            else:
                self.upcoming.prepare()
        if self.state == "playing":
            self._play_frame()

    def pace(self) -> None:
        """Wait for the next frame's deadline; only clip frames keep the game's pace."""
        if self.fps is not None:
            if self.state != "playing":
                self.pacer = Pacer(self.fps, spin=self.spin)
            self.pacer.wait()

    def screen_shown(self) -> None:
        """The judge can see this iteration's screen now (the window flipped it, the page was
        handed it): the ready screen's shortest wait counts from here."""
        if self.state == "ready" and self.ready_since is None:
            self.ready_since = time.perf_counter()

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
        self.clips = self.study.clips_for(self.judge)  # a matched study's: this judge's share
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
        self.ready_since = self.started_at = None  # until the judge sees the ready screen
        self.first_frame_made = False
        self.state = "ready"

    def _get_ready(self) -> None:
        """The ready screen: seek the clip and make its first frame; it starts once asked
        for, sought, and shown for the same shortest time as every clip."""
        if self.ready_since is None:
            return  # neither seek nor count before the judge sees the screen
        if not self.frames.prepare():
            return
        if not self.first_frame_made:
            self.frames[0]  # read or simulated now, not as the clip starts
            self.first_frame_made = True
        if not self.start_requested:
            return
        left = self.ready_since + self.ready_min_s - time.perf_counter()
        if left > READY_SLEEP_S:
            return  # keys stay answered; a later iteration sleeps out the rest
        if left > 0:
            time.sleep(left)
        # From now on the clip counts as seen (a crash does not show it again).
        self.log.append(self._record("shown"))
        self.started_at = time.perf_counter()
        self.state = "playing"

    def _play_frame(self) -> None:
        self.shown += 1
        if self.shown >= self.current.frames:
            self.state = "answer"
            self.answer_started = time.perf_counter()  # the response time runs from here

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
        clip = asdict(c)
        if c.matched_start is None:  # a whole-game study's records are as they were
            for key in MATCHED_KEYS:
                del clip[key]
        if c.start_agents is None:  # only the person's clip of a matched start has them
            del clip["start_agents"]
        else:
            clip["start_agents"] = list(c.start_agents)  # as the file holds it
        return {
            "kind": kind,
            "judge": self.judge,
            "clip": self.index,
            **clip,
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
