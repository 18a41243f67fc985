"""The game session of ``invaders play`` and ``invaders serve``, with no window.

:class:`GameSession` is a participant's session itself: its screens (name entry, start, game,
pause, game over, summary) as a state machine driven by :class:`collector.screens.KeyInput`, the
held keys latched at every decision frame, the recorder, the pacer and the episodes'
book-keeping. Two front ends drive it, one loop iteration per emulator frame at 60 frames per
second: :class:`collector.play.PlaySession`, the pygame window of ``invaders play``, and
``collector.web``, the browser page of ``invaders serve``. So a game played in a browser is
recorded by exactly the code that records one played at the lab's keyboard.

Keys come as presses and releases, kept as a held-keys bitmask (``collector.screens.KEY_BITS``).
Disk writes and compression happen on the recorder's journal thread; the loop only copies each
frame. This module imports no pygame.
"""

from __future__ import annotations

import datetime as _dt
import secrets
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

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
from collector.recorder import EpisodeRecorder, Pacer
from collector.recording import RecordingWriter
from collector.schema import make_header
from collector.screens import (
    ACCENT,
    DIM,
    ENTER_KEYS,
    KEY_A,
    KEY_BITS,
    KEY_D,
    KEY_LEFT,
    KEY_RIGHT,
    KEY_SPACE,
    REC,
    TEXT,
    WARN,
    KeyInput,
    NameEntry,
    Overlay,
    PanelLine,
)
from collector.settings import check_number
from collector.text import check_player_name

FPS = FRAME_RATE  # the pacer's target
#: Below this share of the target rate the game visibly runs in slow motion.
SLOW_FRACTION = 0.95
#: How long the HUD keeps warning after the game ran slow.
SLOW_WARNING_S = 5.0
CONTROLS = [
    "Arrows or A / D: move",
    "Space: fire (hold with a move)",
    "P: pause   R: restart game",
    "Esc: end the session",
]
REC_LINES: dict[str, tuple[str, int, str]] = {
    "playing": ("REC  recording", 28, REC),
    "paused": ("REC  paused", 28, REC),
    "game_over": ("episode saved", 28, ACCENT),
}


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
        if episodes is not None:
            check_number(episodes, "--episodes", minimum=1)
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
            self.recorder = self._new_recorder()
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

    def _new_recorder(self) -> EpisodeRecorder:
        """The session's recorder, made at its first game (a server's worker gives it a kept
        emulator: collector.web.workers)."""
        return EpisodeRecorder(self.writer)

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
                REC_LINES[self.state],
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
