"""``invaders play``: a person plays and every episode is recorded.

:class:`GameSession` is the game session itself, with no window: its screens (name entry,
start, game, pause, game over, summary) as a state machine driven by :class:`KeyInput`, the
held keys latched at every decision frame, the recorder, the pacer and the episodes' book-keeping.
Two front ends drive it, one loop iteration per emulator frame at 60 frames per second:
:class:`PlaySession`, the pygame window of ``invaders play``, and ``collector.web``, the browser
page of ``invaders serve``. So a game played in a browser is recorded by exactly the code that
records one played at the lab's keyboard.

Keys are named by the browser's ``KeyboardEvent.code`` (``"ArrowLeft"``, ``"KeyA"``,
``"Enter"``; the window maps pygame's keys to these: ``collector.display.key_code``), and come
as presses and releases, kept as a held-keys bitmask. Disk writes and compression happen on the
recorder's journal thread; the loop only copies each frame. This module imports no pygame (the
window imports it when it opens).
"""

from __future__ import annotations

import datetime as _dt
import secrets
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from collector.env import (
    ACTION_NAMES,
    FIRE,
    FRAME_RATE,
    LEFT,
    LEFTFIRE,
    NOOP,
    RIGHT,
    RIGHTFIRE,
    EnvConfig,
)
from collector.errors import InvadersError
from collector.recorder import EpisodeRecorder, Pacer
from collector.recording import RecordingWriter
from collector.schema import make_header
from collector.text import check_player_name

#: Bits of the recorded ``keys`` bitmask (the physical keys held on the frame).
KEY_LEFT, KEY_RIGHT, KEY_A, KEY_D, KEY_SPACE = 1, 2, 4, 8, 16
#: The game keys, by ``KeyboardEvent.code``.
KEY_BITS = {
    "ArrowLeft": KEY_LEFT,
    "ArrowRight": KEY_RIGHT,
    "KeyA": KEY_A,
    "KeyD": KEY_D,
    "Space": KEY_SPACE,
}
ENTER_KEYS = ("Enter", "NumpadEnter")
FPS = FRAME_RATE  # the pacer's target
#: Below this share of the target rate the game visibly runs in slow motion.
SLOW_FRACTION = 0.95
#: The speed test before a session plays the game loop itself (see ``PlaySession``): first
#: ``SPEED_TEST_WARM_UP`` untimed frames (the first draws fill the text and surface caches, the
#: journal thread writes its first blocks), then ``SELF_TEST_FRAMES`` timed ones, whose mean
#: rate is the loop's steady-state rate. Three seconds: one second of a shared machine's load was
#: a lucky draw (it passed, then the game ran at 40-47 frames/s); three put the estimate within
#: 0.98-1.18 of the following game's rate, and five did no better (benchmarks/RESULTS.md).
SPEED_TEST_WARM_UP = 30  # half a second
SELF_TEST_FRAMES = 180  # three seconds at 60 frames/s
#: How long the HUD keeps warning after the game ran slow.
SLOW_WARNING_S = 5.0
CONTROLS = [
    "Arrows or A / D: move",
    "Space: fire (hold with a move)",
    "P: pause   R: restart game",
    "Esc: end the session",
]
#: Colour names of the panel's lines (each front end has its own colours for them).
TEXT, DIM, ACCENT, WARN, REC = "text", "dim", "accent", "warn", "rec"
_REC_TEXT: dict[str, tuple[str, int, str]] = {
    "playing": ("REC  recording", 28, REC),
    "paused": ("REC  paused", 28, REC),
    "game_over": ("episode saved", 28, ACCENT),
}

PanelLine = tuple[str, int, str]  # text, font size in pixels, colour name


class KeyInput(NamedTuple):
    """One key press or release: ``code`` as ``KeyboardEvent.code`` names it, ``char`` the
    character it typed (``""`` for none)."""

    code: str
    down: bool = True
    char: str = ""


@dataclass(frozen=True)
class Overlay:
    """The box over the game area: a title and lines (``warn``: the title is a warning)."""

    title: str
    lines: list[str]
    warn: bool = False


def action_from_keys(bits: int) -> int:
    """The game action for a held-keys bitmask: both directions held means no move."""
    left = bool(bits & (KEY_LEFT | KEY_A))
    right = bool(bits & (KEY_RIGHT | KEY_D))
    fire = bool(bits & KEY_SPACE)
    if left and right:
        left = right = False
    if right:
        return RIGHTFIRE if fire else RIGHT
    if left:
        return LEFTFIRE if fire else LEFT
    return FIRE if fire else NOOP


class NameEntry:
    """A name typed on a name screen (the player's, the judge's): letters, digits, ``_ . -``,
    checked by :func:`check_player_name` when Enter submits it.

    ``suggested`` is offered as it stands (Enter takes it; typing replaces it): a judge who
    comes back to a study goes on under the id they had.

    A refused character (a space, a ``/``) is left out and the screen says why; that hint stays
    while more letters and digits are typed (a person typing ``John Smith`` would otherwise see
    it for the blink between the space and the ``S``), until they type one of the separators it
    suggests, press Backspace, or submit the name."""

    def __init__(self, suggested: str | None = None) -> None:
        self.buffer = suggested or ""
        self.suggested = suggested
        self.error = ""
        self._refused_char = False  # ``error`` is about a character that was left out

    def key(self, code: str, char: str) -> str | None:
        """Handle one key press; returns the checked name when Enter submits a valid one."""
        offered = self.suggested is not None and self.buffer == self.suggested
        if code in ENTER_KEYS:
            try:
                name = check_player_name(self.buffer)
            except InvadersError:
                self._say("Use letters, digits, _ . or -")
            else:
                self._say("")
                return name
        elif code == "Backspace":
            self.buffer = "" if offered else self.buffer[:-1]
            self.suggested = None
            self._say("")  # the person is correcting the name
        elif char and (char.isalnum() or char in "_.-"):
            if offered:
                self.buffer, self.suggested = "", None
            if len(self.buffer) < 40:
                self.buffer += char
                if not self._refused_char or char in "_.-":
                    self._say("")
            else:
                self._say("At most 40 characters")
        elif char == " ":
            self._say("No spaces: use _ . or -", refused_char=True)
        elif char and char.isprintable():
            self._say(f"{char!r} cannot be in a name: letters, digits, _ . or -", refused_char=True)
        return None

    def _say(self, error: str, refused_char: bool = False) -> None:
        self.error, self._refused_char = error, refused_char

    def lines(self, label: str = "Name") -> list[str]:
        if self.suggested is not None and self.buffer == self.suggested:
            prompt = "Enter: go on where you stopped (or type your id)"
        else:
            prompt = "then press Enter"
        return [f"{label}: {self.buffer}_", prompt, *([self.error] if self.error else [])]


@dataclass
class PlayedEpisode:
    index: int
    seed: int
    score: int
    frames: int
    complete: bool
    terminated: bool = False
    achieved_fps: float = 0.0


@dataclass
class SessionSummary:
    path: Path | None  # None when no episode was recorded
    player: str | None
    episodes: list[PlayedEpisode] = field(default_factory=list)
    late_frames: int = 0
    self_test_fps: float | None = None  # the loop's rate in the speed test before the session
    slowest_fps: float | None = None  # the lowest one-second rate while playing, when too slow

    def lines(self, show_path: bool = True) -> list[str]:
        """The summary's sentences (``show_path``: where the file is; a web page is told only
        that it is saved)."""
        if not self.episodes:
            return ["No episode was recorded; no file was written."]
        scores = ", ".join(str(e.score) for e in self.episodes)
        n = len(self.episodes)
        out = [f"{n} episode{'s' if n != 1 else ''} recorded", f"Scores: {scores}"]
        if not self.episodes[-1].complete:
            out.append(f"(episode {self.episodes[-1].index + 1} was stopped before game over)")
        out.append(f"Saved to {self.path}" if show_path else "Saved")
        return out


class GameSession:
    """A participant's session without a window: screens, game loop and recording.

    Each loop iteration of a front end is :meth:`step` (the keys of the iteration, then one
    emulator frame while a game is on), then drawing :meth:`overlay` and :meth:`panel_lines`,
    then :meth:`pace` (the wait for the next frame's deadline).

    Args:
        player: participant id; ``None`` asks for it on the name screen.
        out_dir: the session file is ``out_dir/<player>/<UTC timestamp>.h5``.
        seed: episode ``i`` uses ``seed + i``; ``None`` draws a random base seed.
        episodes: end the session after this many episodes (``None``: until Esc).
        fps: emulator frames per second; ``None`` runs unthrottled (tests, benchmarks).
        allow_slow: do not pause when play runs slow (each episode still stores its rate).
        begin_attrs: stored with every episode from its start, so that a recovered journal
            keeps them too (the browser's client and user agent).
        episode_attrs: called when an episode ends; what it returns is stored with the episode
            (the browser's round-trip times).
        spin: the pacer busy-waits the last millisecond before a deadline (exact for one window;
            a server with many sessions sleeps instead).
        show_paths: the summary screen says where the file is (not to a web page).

    A game that cannot hold its rate runs in slow motion (nothing is dropped: every frame is
    played and recorded), which a person plays differently. So during play the HUD says when
    the last second ran slow, the first time that happens the game pauses so that the player can
    end the session, and each episode stores the frame rate it achieved (``achieved_fps``).
    """

    def __init__(
        self,
        *,
        player: str | None = None,
        out_dir: str | Path = "recordings",
        seed: int | None = None,
        episodes: int | None = None,
        store_frames: bool = True,
        config: EnvConfig | None = None,
        fps: float | None = FPS,
        allow_slow: bool = False,
        begin_attrs: dict[str, object] | None = None,
        episode_attrs: Callable[[], dict[str, object]] | None = None,
        spin: bool = True,
        show_paths: bool = True,
    ):
        if episodes is not None and episodes < 1:
            raise InvadersError(f"--episodes must be at least 1, not {episodes}")
        self.player = check_player_name(player) if player is not None else None
        self.out_dir = Path(out_dir)
        self.base_seed = int(seed) if seed is not None else secrets.randbelow(2**31)
        self.max_episodes = episodes
        self.store_frames = store_frames
        self.config = config or EnvConfig()
        self.fps = fps
        self.allow_slow = allow_slow
        self.begin_attrs = dict(begin_attrs or {})
        self.extra_episode_attrs = episode_attrs
        self.spin = spin
        self.show_paths = show_paths
        self.state = "name" if self.player is None else "start"
        self.name_entry = NameEntry()
        self.held = 0  # keys held now (bitmask)
        self.tapped = 0  # keys pressed since the last decision frame
        self.stop_requested = False
        self.writer: RecordingWriter | None = None
        self.recorder: EpisodeRecorder | None = None
        self.summary = SessionSummary(None, self.player)
        self.episode_index = 0  # index of the current episode in the file
        self.episode_starts = 0  # games begun, restarts included
        self.episode_start = 0.0
        self.paused_at = 0.0
        self.paused_s = 0.0
        self.pause_reason = ""  # "slow" when the game paused itself because it ran slow
        self.frame_times: deque[float] = deque(maxlen=int(fps or FPS))  # last second's frames
        self.slow_fps = 0.0  # the last second's rate, when it was too slow
        self.last_slow_at = -1e9
        self.slow_paused = False  # the game has paused once for running slow
        self.episode_late = 0
        self.pacer = self._new_pacer()

    # -- one loop iteration -----------------------------------------------------------------
    def step(self, inputs: Iterable[KeyInput]) -> None:
        """This iteration's keys, then one emulator frame if a game is on. A game (re)started
        or resumed by these keys steps from the next iteration, so that its first frame sees
        every key already held."""
        was_playing, starts = self.state == "playing", self.episode_starts
        for key in inputs:
            self.handle(key)
        if self.stop_requested:
            self.end_session()
            return
        if was_playing and self.state == "playing" and starts == self.episode_starts:
            self._play_frame()

    def pace(self) -> None:
        """Wait for the next frame's deadline (unthrottled: return at once); count the frame
        late when the work missed it, and check the last second's rate while playing."""
        if self.fps is None:
            return
        late = self.pacer.late_frames
        self.pacer.wait()
        if self.state == "playing" and self.pacer.late_frames > late:
            self.episode_late += 1
            self.summary.late_frames += 1
        if self.state == "playing":
            self._check_rate()

    def request_stop(self) -> None:
        """End the session at the next :meth:`step` and quit (a signal, a closed window or tab)."""
        self.stop_requested = True

    def restart_clock(self) -> None:
        """Start the pacer's schedule from now (after anything that is not a frame)."""
        self.pacer = self._new_pacer()

    def _new_pacer(self) -> Pacer:
        return Pacer(self.fps or FPS, spin=self.spin)

    def _check_rate(self) -> None:
        """After a played frame: measure the last second's rate; if it is too slow, say so in
        the HUD, and the first time pause the game so that the player can end the session."""
        now = time.perf_counter()
        times = self.frame_times
        times.append(now)
        if len(times) < times.maxlen:
            return
        rate = (len(times) - 1) / (times[-1] - times[0])
        if rate >= SLOW_FRACTION * float(self.fps):
            return
        self.slow_fps, self.last_slow_at = rate, now
        slowest = self.summary.slowest_fps
        self.summary.slowest_fps = rate if slowest is None else min(slowest, rate)
        times.clear()  # the next warning is about the next second
        if not (self.slow_paused or self.allow_slow):
            self.slow_paused = True
            self._pause("slow")

    def _episode_fps(self) -> float:
        """Frames per second of wall time the current episode achieved, pauses left out."""
        played_s = time.perf_counter() - self.episode_start - self.paused_s
        return round(self.recorder.frames / played_s, 2) if played_s > 0 else 0.0

    # -- keys -------------------------------------------------------------------------------
    def handle(self, key: KeyInput) -> None:
        """One key press or release, as the current screen takes it."""
        bit = KEY_BITS.get(key.code, 0)
        if not key.down:
            self.held &= ~bit
            return
        self.held |= bit
        self.tapped |= bit
        handlers = {
            "name": self._key_name,
            "start": self._key_start,
            "playing": self._key_playing,
            "paused": self._key_paused,
            "game_over": self._key_game_over,
            "summary": self._key_summary,
            "done": lambda code, char: None,
        }
        handlers[self.state](key.code, key.char)

    def _key_name(self, code: str, char: str) -> None:
        if code == "Escape":
            self.stop_requested = True
        elif (name := self.name_entry.key(code, char)) is not None:
            self.player = name
            self.summary.player = self.player
            self.state = "start"

    def _key_start(self, code: str, char: str) -> None:
        if code in ENTER_KEYS:
            self._begin_episode()
        elif code == "Escape":
            self.stop_requested = True

    def _pause(self, reason: str = "") -> None:
        self.state = "paused"
        self.pause_reason = reason
        self.paused_at = time.perf_counter()

    def _key_playing(self, code: str, char: str) -> None:
        if code == "KeyP":
            self._pause()
        elif code == "KeyR":
            self._restart_episode()
        elif code == "Escape":
            self.end_session()

    def _key_paused(self, code: str, char: str) -> None:
        if code == "KeyP" or (self.pause_reason and code in ENTER_KEYS):
            self.state = "playing"
            self.paused_s += time.perf_counter() - self.paused_at
            self.restart_clock()  # a pause is not a late frame
            self.frame_times.clear()
        elif code == "KeyR":
            self._restart_episode()
        elif code == "Escape":
            self.end_session()

    def _key_game_over(self, code: str, char: str) -> None:
        if code in ENTER_KEYS:
            if self._episodes_left():
                self._begin_episode()
            else:
                self.end_session()
        elif code == "Escape":
            self.end_session()

    def _key_summary(self, code: str, char: str) -> None:
        self.state = "done"

    # -- episodes ---------------------------------------------------------------------------
    def _episodes_left(self) -> bool:
        return self.max_episodes is None or self.episode_index < self.max_episodes

    def _begin_episode(self) -> None:
        if self.writer is None:
            self.writer = self._open_writer()
            self.recorder = EpisodeRecorder(self.writer)
            self.summary.path = self.writer.path
        self.recorder.begin(self.base_seed + self.episode_index, **self.begin_attrs)
        self.episode_starts += 1
        self.tapped = 0  # keys still held carry over into the new game
        self.episode_late = 0
        self.paused_s = 0.0
        self.frame_times.clear()
        self.state = "playing"
        self.episode_start = time.perf_counter()
        self.restart_clock()

    def _restart_episode(self) -> None:
        """R: the current episode is discarded and the same game (same seed) starts again."""
        self.writer.discard_episode()
        self._begin_episode()

    def _open_writer(self) -> RecordingWriter:
        stamp = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H-%M-%SZ")
        folder = self.out_dir / self.player
        path = folder / f"{stamp}.h5"
        n = 1
        while path.exists() or Path(f"{path}.journal").exists():
            n += 1
            path = folder / f"{stamp}-{n}.h5"
        header = make_header(self.config, "human", self.player)
        header["base_seed"] = self.base_seed
        return RecordingWriter(path, header, store_frames=self.store_frames)

    def _play_frame(self) -> None:
        rec = self.recorder
        if rec.stepper.at_decision:
            requested = action_from_keys(self.held | self.tapped)
            self.tapped = 0  # a tap shorter than the decision interval still counts once
        else:
            requested = NOOP  # ignored between decision frames
        t = time.perf_counter() - self.episode_start
        _, terminated, truncated = rec.step(requested, self.held, t)
        if terminated or truncated:
            self._finish_episode(terminated, truncated)

    def _finish_episode(self, terminated: bool, truncated: bool) -> None:
        rec = self.recorder
        attrs = self._episode_attrs()
        rec.end(terminated, truncated, **attrs)
        self._note_episode(True, terminated, attrs["achieved_fps"])
        self.episode_index += 1
        self.state = "game_over"

    def _episode_attrs(self) -> dict[str, object]:
        """What the file keeps about how the current episode was played."""
        attrs: dict[str, object] = {
            "late_frames": self.episode_late,
            "paused_s": self.paused_s,
            "achieved_fps": self._episode_fps(),
            "target_fps": float(self.fps) if self.fps is not None else 0.0,
        }
        if self.extra_episode_attrs is not None:
            attrs.update(self.extra_episode_attrs())
        return attrs

    def _note_episode(self, complete: bool, terminated: bool, achieved_fps: float) -> None:
        """Add the current episode to the session summary."""
        rec = self.recorder
        self.summary.episodes.append(
            PlayedEpisode(
                self.episode_index,
                self.base_seed + self.episode_index,
                rec.score,
                rec.frames,
                complete,
                terminated,
                achieved_fps,
            )
        )

    def end_session(self) -> None:
        """Finalise the file (an episode in progress is kept, marked incomplete), then show the
        summary; after a stop request (a signal, a closed window or tab), quit at once."""
        if self.writer is not None and not self.writer.closed:
            attrs: dict[str, object] = {}
            if self.state == "paused":
                self.paused_s += time.perf_counter() - self.paused_at
            if self.state in ("playing", "paused") and self.recorder.frames > 0:
                attrs = self._episode_attrs()
                self._note_episode(False, False, attrs["achieved_fps"])
            elif self.state in ("playing", "paused"):
                self.writer.discard_episode()  # not a single frame played
            if self.summary.episodes:
                self.writer.close(**attrs)
            else:
                self.writer.discard()
                self.summary.path = None
            self.recorder.close()
        self.state = "done" if self.stop_requested else "summary"

    def close(self) -> None:
        """Finalise the file if the session did not end by itself (an error in a front end)."""
        if self.writer is not None and not self.writer.closed:
            self.stop_requested = True
            self.end_session()

    # -- what the screen shows --------------------------------------------------------------
    @property
    def shows_game(self) -> bool:
        """Whether the game area shows the game (else it is blank under the overlay)."""
        return self.state in ("playing", "paused", "game_over")

    def screen(self):
        """The game's current RGB screen ``(210, 160, 3)`` (while :attr:`shows_game`)."""
        return self.recorder.stepper.screen()

    @property
    def recording(self) -> bool:
        """Whether the recording indicator is on (it blinks)."""
        return self.state in ("playing", "paused")

    def overlay(self) -> Overlay | None:
        """The box over the game area on this screen (none while a game is played)."""
        if self.state == "name":
            return Overlay("Who is playing?", self.name_entry.lines())
        if self.state == "start":
            return Overlay("SPACE INVADERS", [*CONTROLS, "", "Press Enter to start"])
        if self.state == "paused" and self.pause_reason == "slow":
            return Overlay(
                "RUNNING SLOW",
                [
                    f"This machine played {self.slow_fps:.0f} frames/s, not {self.fps:g}:",
                    "the game ran in slow motion.",
                    "",
                    "Esc: end session    P: go on anyway",
                ],
                warn=True,
            )
        if self.state == "paused":
            return Overlay("PAUSED", ["P: resume    R: restart    Esc: end session"])
        if self.state == "game_over":
            last = self.summary.episodes[-1]
            more = self._episodes_left()
            return Overlay(
                "GAME OVER" if last.terminated else "TIME UP",
                [
                    f"Score {last.score}",
                    "",
                    "Enter: next game    Esc: end session" if more else "Enter: finish",
                ],
            )
        if self.state == "summary":
            lines = self.summary.lines(self.show_paths)
            return Overlay("SESSION OVER", [*lines, "", "Press any key to close"])
        return None

    def panel_lines(self) -> list[PanelLine]:
        """The HUD beside the game: ``(text, size, colour name)`` lines from the top."""
        lines: list[PanelLine] = [
            ("SPACE INVADERS", 36, ACCENT),
            ("", 16, TEXT),
            (f"Player  {self.player or '?'}", 28, TEXT),
        ]
        total = f" of {self.max_episodes}" if self.max_episodes else ""
        if self.state in ("game_over", "summary"):
            game = len(self.summary.episodes)  # the last game played, stopped ones included
        else:
            game = self.episode_index + 1
        lines.append((f"Game  {max(game, 1)}{total}", 28, TEXT))
        if self.recorder is not None and self.state in ("playing", "paused", "game_over"):
            rec = self.recorder
            elapsed = rec.frames / FPS
            lines += [
                ("", 16, TEXT),
                (f"Score  {rec.score}", 36, TEXT),
                (f"Lives  {rec.stepper.lives}", 28, TEXT),
                (f"Game time  {int(elapsed) // 60:02d}:{int(elapsed) % 60:02d}", 28, TEXT),
                ("", 16, TEXT),
                _REC_TEXT[self.state],
                (f"Action  {ACTION_NAMES[rec.stepper.action]}", 22, DIM),
            ]
        # Only beside the game: the pause screen says it itself, and after the game it is stale.
        if self.state == "playing" and time.perf_counter() - self.last_slow_at < SLOW_WARNING_S:
            lines.append((f"! running slow: {self.slow_fps:.0f} fps", 28, WARN))
            lines.append(("  the game is in slow motion", 22, WARN))
        if self.summary.episodes:
            best = max(e.score for e in self.summary.episodes)
            lines += [
                ("", 16, TEXT),
                (f"Games played  {len(self.summary.episodes)}", 22, DIM),
                (f"Best score  {best}", 22, DIM),
            ]
        lines += [("", 24, TEXT)] + [(c, 22, DIM) for c in CONTROLS]
        return lines


TickHook = Callable[["PlaySession"], None]


class PlaySession(GameSession):
    """``invaders play``: a :class:`GameSession` in a pygame window.

    Args (besides :class:`GameSession`'s):
        scale: integer zoom of the game area.
        on_tick: called at the top of every loop iteration (tests post events from it).
        allow_slow: also go on when the speed test before the session finds that the loop
            cannot hold ``fps`` (else :class:`InvadersError`).
        self_test_frames: timed frames of that speed test (0: none); only when ``fps`` is set.
        speed_test_warm_up: untimed frames before them.
        announce: print a line once the session is ready for signals and keys (the CLI).

    The session starts with a speed test that plays the game loop itself (:meth:`_iterate`,
    on a throwaway game recorded into a temporary folder): a machine that cannot hold the rate
    is refused before anything is recorded, and told which smaller ``--scale`` held it.
    """

    def __init__(
        self,
        *,
        scale: int = 4,
        on_tick: TickHook | None = None,
        self_test_frames: int = SELF_TEST_FRAMES,
        speed_test_warm_up: int = SPEED_TEST_WARM_UP,
        announce: bool = False,
        **session: object,
    ):
        if not 1 <= scale <= 8:
            raise InvadersError(f"--scale must be between 1 and 8, not {scale}")
        super().__init__(**session)
        self.scale = scale
        self.on_tick = on_tick
        self.self_test_frames = self_test_frames
        self.speed_test_warm_up = speed_test_warm_up
        self.announce = announce
        self.window = None

    # -- the loop ---------------------------------------------------------------------------
    def run(self) -> SessionSummary:
        """Open the window and run until the session ends; the file is finalised on return."""
        from collector.display import GameWindow, window_keys

        self.window = GameWindow(self.scale, "Space Invaders - recording session")
        restore = self._install_signal_handlers()
        try:
            if self.fps is not None and self.self_test_frames > 0:
                self._speed_test()
            self.restart_clock()
            if self.announce:
                print("the window is open: Esc there, or Ctrl-C here, ends the session", flush=True)
            while self.state != "done":
                if self.on_tick is not None:
                    self.on_tick(self)
                self._iterate(window_keys(self.request_stop))
        except KeyboardInterrupt:  # only if it arrived before our handler was installed
            self.request_stop()
            self.end_session()
        finally:
            self.close()
            restore()
            self.window.close()
        return self.summary

    def _iterate(self, keys: Iterable[KeyInput]) -> None:
        """One iteration of the game loop: the keys and a frame, drawing, pacing. The speed
        test runs this same body, so that it measures what the game will do."""
        self.step(keys)
        if self.state == "done":
            return
        self._draw()
        self.pace()

    def _speed_test(self) -> None:
        """Play the game loop on a throwaway game for a moment and refuse (unless
        ``allow_slow``) if it cannot hold the target rate, saying which smaller ``--scale``
        did."""
        target = float(self.fps)
        rate = self._measure_rate()
        if rate is None:  # the session was stopped meanwhile
            return
        self.summary.self_test_fps = rate
        if rate >= SLOW_FRACTION * target:
            return
        if not self.allow_slow:
            raise InvadersError(
                f"this machine held only {rate:.1f} of {target:g} frames/s in a speed test of "
                f"the game loop, so the game would run in slow motion; {self._smaller_scale()}"
                ", or pass --allow-slow to record anyway"
            )
        print(
            f"warning: the game loop held only {rate:.1f} of {target:g} frames/s in the speed "
            "test; recording anyway (--allow-slow); each episode stores its achieved rate",
            file=sys.stderr,
        )

    def _smaller_scale(self) -> str:
        """Speed tests at each smaller scale: the advice for the refusal's sentence."""
        from collector.display import GameWindow

        target = float(self.fps)
        for scale in range(self.scale - 1, 0, -1):
            self.window.close()
            self.window = GameWindow(scale, "Space Invaders - recording session")
            rate = self._measure_rate()
            if rate is not None and rate >= SLOW_FRACTION * target:
                return f"--scale {scale} held {rate:.1f} frames/s here (or close other programs)"
        if self.scale == 1:
            return "close other programs"
        return "no smaller --scale held it either: close other programs"

    def _measure_rate(self) -> float | None:
        """The steady-state frames per second of the game loop (:meth:`_iterate`: a recorded
        frame, the game's drawing, pacing) on a throwaway game in this window: the mean over
        ``self_test_frames`` after ``speed_test_warm_up`` untimed ones. ``None`` when the session
        was stopped meanwhile (a signal, or the window closed: that stays queued for the loop)."""
        import tempfile

        from collector.display import pygame

        state, self.state = self.state, "speed_test"
        warm_up = self.speed_test_warm_up
        with tempfile.TemporaryDirectory(prefix="invaders-speed-test-") as tmp:
            trial = _SpeedTrial(self, tmp)
            try:
                for i in range(warm_up + self.self_test_frames):
                    if i == warm_up:
                        start = time.perf_counter()
                    if self.on_tick is not None:
                        self.on_tick(self)
                    if self.stop_requested or pygame.event.peek(pygame.QUIT):
                        return None
                    if trial.state != "playing":  # a short game (--max-frames) ended
                        trial._begin_episode()
                    pygame.event.pump()  # keys pressed meanwhile stay queued for the first screen
                    trial._iterate(())
                return self.self_test_frames / (time.perf_counter() - start)
            finally:
                trial.discard()
                self.state = state

    def _install_signal_handlers(self) -> Callable[[], None]:
        """SIGINT (Ctrl-C) and SIGTERM end the session at the next frame, cleanly."""
        if threading.current_thread() is not threading.main_thread():
            return lambda: None
        previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

        def request_stop(signum, frame):
            self.request_stop()

        for s in previous:
            signal.signal(s, request_stop)

        def restore() -> None:
            for s, handler in previous.items():
                signal.signal(s, handler)

        return restore

    # -- drawing ----------------------------------------------------------------------------
    def _draw(self) -> None:
        from collector.display import panel_colours

        w = self.window
        if self.shows_game:
            w.draw_frame(self.screen())
        else:
            w.clear()
        w.panel(panel_colours(self._panel_lines()))
        if self.recording:
            w.record_dot(int(time.perf_counter() * 2) % 2 == 0)
        if (box := self.overlay()) is not None:
            w.overlay(box.title, box.lines, warn=box.warn)
        w.flip()

    def _panel_lines(self) -> list[PanelLine]:
        return self.panel_lines()

    def overlay(self) -> Overlay | None:
        """The session's screens; the slow-game pause also names the command-line remedies
        (a browser participant has none: ``collector.web`` shows :class:`GameSession`'s)."""
        box = super().overlay()
        if box is None or not (self.state == "paused" and self.pause_reason == "slow"):
            return box
        lines = [*box.lines[:-1], *self._slow_remedies(), box.lines[-1]]
        return Overlay(box.title, lines, warn=True)

    def _slow_remedies(self) -> list[str]:
        """What to run next time, in plain words (short lines: they fit a ``--scale 2`` box)."""
        smaller = 2 if self.scale > 2 else self.scale - 1
        if smaller >= 1:
            faster = [
                "To play at full speed, end the session,",
                "close other programs, or start again",
                "in a smaller window:",
                f"invaders play --scale {smaller}",
            ]
        else:
            faster = ["To play at full speed, end the session", "and close other programs."]
        return [*faster, "To record anyway, without this pause:", "invaders play --allow-slow", ""]


class _SpeedTrial(PlaySession):
    """The speed test's throwaway game: a session of its own, recorded into a temporary folder
    and discarded, played in the real session's window by the same loop body. It draws the
    game's HUD, saying what it is, and no recording indicator."""

    def __init__(self, session: PlaySession, out_dir: str):
        super().__init__(
            player="speed-test",
            out_dir=out_dir,
            seed=0,
            config=session.config,
            fps=session.fps,
            store_frames=session.store_frames,
            allow_slow=True,  # the test itself judges the rate
            spin=session.spin,
            scale=session.window.scale,
            self_test_frames=0,
        )
        self.window = session.window
        self._begin_episode()

    @property
    def recording(self) -> bool:
        return False

    def panel_lines(self) -> list[PanelLine]:
        # The game's HUD, line for line, so that the test draws as much text as the game.
        lines = super().panel_lines()
        lines[2] = ("Speed test: one moment", 28, ACCENT)
        rec = lines.index(_REC_TEXT["playing"])
        lines[rec] = ("not recorded", 28, DIM)
        return lines

    def discard(self) -> None:
        """Leave nothing: the throwaway recording is deleted."""
        self.writer.discard()
        self.recorder.close()


def print_summary(summary: SessionSummary) -> None:
    for line in summary.lines():
        print(line)
    if summary.slowest_fps is not None:
        print(
            f"warning: the game ran in slow motion at times (down to {summary.slowest_fps:.1f} "
            "frames/s); each episode's achieved rate is in 'invaders inspect'",
            file=sys.stderr,
        )
    if summary.late_frames:
        n = summary.late_frames
        print(
            f"warning: {n} frame{' was' if n == 1 else 's were'} late "
            "(the machine did not keep up with 60 frames/s)",
            file=sys.stderr,
        )
