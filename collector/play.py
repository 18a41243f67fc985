"""``invaders play``: the pygame window in which a person plays and every episode is recorded.

One loop runs at the emulator's 60 frames per second in every screen (name entry, start, game,
pause, game over, summary). Keys come from KEYDOWN/KEYUP events, kept as a held-keys bitmask,
so posted events drive it exactly like a keyboard (the tests do that). Disk writes and
compression happen on the recorder's journal thread; the loop only copies each frame.
"""

from __future__ import annotations

import datetime as _dt
import re
import secrets
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from collector.display import ACCENT, DIM, TEXT, WARN, GameWindow, pygame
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
    FrameStepper,
)
from collector.errors import InvadersError
from collector.recorder import EpisodeRecorder, Pacer
from collector.recording import RecordingWriter
from collector.schema import make_header

#: Bits of the recorded ``keys`` bitmask (the physical keys held on the frame).
KEY_LEFT, KEY_RIGHT, KEY_A, KEY_D, KEY_SPACE = 1, 2, 4, 8, 16
KEY_BITS = {
    pygame.K_LEFT: KEY_LEFT,
    pygame.K_RIGHT: KEY_RIGHT,
    pygame.K_a: KEY_A,
    pygame.K_d: KEY_D,
    pygame.K_SPACE: KEY_SPACE,
}
FPS = FRAME_RATE  # the pacer's target
#: Below this share of the target rate the game visibly runs in slow motion.
SLOW_FRACTION = 0.95
#: Frames of the speed test before a session (one second at 60 frames/s).
SELF_TEST_FRAMES = 60
SPEED_TEST_WARM_UP = 5  # untimed frames first: the first draws fill caches
#: How long the HUD keeps warning after the game ran slow.
SLOW_WARNING_S = 5.0
CONTROLS = [
    "Arrows or A / D: move",
    "Space: fire (hold with a move)",
    "P: pause   R: restart game",
    "Esc: end the session",
]
_REC = (230, 80, 80)
_REC_TEXT = {
    "playing": ("REC  recording", _REC),
    "paused": ("REC  paused", _REC),
    "game_over": ("episode saved", ACCENT),
}
_PLAYER_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,39}$")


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


def check_player_name(name: str) -> str:
    name = name.strip()
    if not _PLAYER_NAME.match(name):
        raise InvadersError(
            f"player name {name!r} must be 1-40 letters, digits, '_', '.' or '-' "
            "(it names a folder), starting with a letter or digit"
        )
    return name


class NameEntry:
    """A name typed on a name screen (the play window's player, the judge window's judge):
    letters, digits, ``_ . -``, checked by :func:`check_player_name` when Enter submits it."""

    def __init__(self) -> None:
        self.buffer = ""
        self.error = ""

    def key(self, key: int, char: str) -> str | None:
        """Handle one KEYDOWN; returns the checked name when Enter submits a valid one."""
        if key in (pygame.K_RETURN, pygame.K_KP_ENTER):
            try:
                return check_player_name(self.buffer)
            except InvadersError:
                self.error = "Use letters, digits, _ . or -"
        elif key == pygame.K_BACKSPACE:
            self.buffer = self.buffer[:-1]
        elif char and (char.isalnum() or char in "_.-"):
            if len(self.buffer) < 40:
                self.buffer += char
                self.error = ""
            else:
                self.error = "At most 40 characters"
        elif char == " ":
            self.error = "No spaces: use _ . or -"
        elif char and char.isprintable():
            self.error = f"{char!r} cannot be in a name: letters, digits, _ . or -"
        return None

    def lines(self, label: str = "Name") -> list[str]:
        return [f"{label}: {self.buffer}_", self.error or "then press Enter"]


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

    def lines(self) -> list[str]:
        if not self.episodes:
            return ["No episode was recorded; no file was written."]
        scores = ", ".join(str(e.score) for e in self.episodes)
        n = len(self.episodes)
        out = [f"{n} episode{'s' if n != 1 else ''} recorded", f"Scores: {scores}"]
        if not self.episodes[-1].complete:
            out.append(f"(episode {self.episodes[-1].index + 1} was stopped before game over)")
        out.append(f"Saved to {self.path}")
        return out


TickHook = Callable[["PlaySession"], None]


class PlaySession:
    """A participant's session: screens, game loop and recording.

    Args:
        player: participant id; ``None`` asks for it in the window.
        out_dir: the session file is ``out_dir/<player>/<UTC timestamp>.h5``.
        seed: episode ``i`` uses ``seed + i``; ``None`` draws a random base seed.
        episodes: end the session after this many episodes (``None``: until Esc).
        fps: emulator frames per second; ``None`` runs unthrottled (tests, benchmarks).
        on_tick: called at the top of every loop iteration (tests post events from it).
        allow_slow: go on when the speed test before the session finds that the loop cannot
            hold ``fps`` (else :class:`InvadersError`), and do not pause when play runs slow.
        self_test_frames: frames of that speed test (0: none); only when ``fps`` is set.
        announce: print a line once the session is ready for signals and keys (the CLI).

    A game that cannot hold its rate runs in slow motion (nothing is dropped: every frame is
    played and recorded), which a person plays differently. So a session starts with a short
    speed test of the real loop; during play the HUD says when the last second ran slow, the
    first time that happens the game pauses so that the player can end the session, and each
    episode stores the frame rate it achieved (``achieved_fps``).
    """

    def __init__(
        self,
        *,
        player: str | None = None,
        out_dir: str | Path = "recordings",
        seed: int | None = None,
        scale: int = 4,
        episodes: int | None = None,
        store_frames: bool = True,
        config: EnvConfig | None = None,
        fps: float | None = FPS,
        on_tick: TickHook | None = None,
        allow_slow: bool = False,
        self_test_frames: int = SELF_TEST_FRAMES,
        announce: bool = False,
    ):
        if episodes is not None and episodes < 1:
            raise InvadersError(f"--episodes must be at least 1, not {episodes}")
        if not 1 <= scale <= 8:
            raise InvadersError(f"--scale must be between 1 and 8, not {scale}")
        self.player = check_player_name(player) if player is not None else None
        self.out_dir = Path(out_dir)
        self.base_seed = int(seed) if seed is not None else secrets.randbelow(2**31)
        self.max_episodes = episodes
        self.store_frames = store_frames
        self.config = config or EnvConfig()
        self.fps = fps
        self.on_tick = on_tick
        self.allow_slow = allow_slow
        self.self_test_frames = self_test_frames
        self.announce = announce
        self.scale = scale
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
        self.pacer: Pacer | None = None
        self.window: GameWindow | None = None

    # -- the loop -------------------------------------------------------------------------------
    def run(self) -> SessionSummary:
        """Open the window and run until the session ends; the file is finalised on return."""
        self.window = GameWindow(self.scale, "Space Invaders - recording session")
        restore = self._install_signal_handlers()
        try:
            if self.fps is not None and self.self_test_frames > 0:
                self._speed_test()
            self.pacer = Pacer(self.fps or FPS)
            if self.announce:
                print("the window is open: Esc there, or Ctrl-C here, ends the session", flush=True)
            while self.state != "done":
                if self.on_tick is not None:
                    self.on_tick(self)
                was_playing, starts = self.state == "playing", self.episode_starts
                for event in pygame.event.get():
                    self._handle(event)
                if self.stop_requested:
                    self._end_session()
                    break
                # A game (re)started or resumed by this iteration's keys steps from the next one,
                # so that its first frame sees every key already held.
                if was_playing and self.state == "playing" and starts == self.episode_starts:
                    self._play_frame()
                self._draw()
                if self.fps is not None:
                    late = self.pacer.late_frames
                    self.pacer.wait()
                    if self.state == "playing" and self.pacer.late_frames > late:
                        self.episode_late += 1
                        self.summary.late_frames += 1
                    if self.state == "playing":
                        self._check_rate()
        except KeyboardInterrupt:  # only if it arrived before our handler was installed
            self._end_session()
        finally:
            if self.writer is not None and not self.writer.closed:
                self._end_session()
            restore()
            self.window.close()
        return self.summary

    def _speed_test(self) -> None:
        """Run the loop's per-frame work (step, draw, pace) on a throwaway game for a moment and
        refuse (unless ``allow_slow``) if it cannot hold the target rate."""
        target = float(self.fps)
        state, self.state = self.state, "speed_test"
        stepper = FrameStepper(self.config)
        try:
            stepper.reset(0)
            warm_up = SPEED_TEST_WARM_UP
            for i in range(warm_up + self.self_test_frames):
                if i == warm_up:  # the first frames fill caches (text, surfaces): not timed
                    pacer = Pacer(target)
                    start = time.perf_counter()
                if self.on_tick is not None:
                    self.on_tick(self)
                pygame.event.pump()  # keys pressed meanwhile stay queued for the first screen
                stepper.step(NOOP)
                self.window.draw_frame(stepper.screen())
                self.window.panel(self._panel_lines())
                self.window.overlay("One moment", ["Checking that this machine keeps up..."])
                self.window.flip()
                if i >= warm_up:
                    pacer.wait()
            rate = self.self_test_frames / (time.perf_counter() - start)
        finally:
            stepper.close()
            self.state = state
        self.summary.self_test_fps = rate
        if rate >= SLOW_FRACTION * target:
            return
        if not self.allow_slow:
            raise InvadersError(
                f"this machine held only {rate:.1f} of {target:g} frames/s in a speed test of "
                "the game loop, so the game would run in slow motion; close other programs or "
                "use a smaller --scale, or pass --allow-slow to record anyway"
            )
        print(
            f"warning: the game loop held only {rate:.1f} of {target:g} frames/s in the speed "
            "test; recording anyway (--allow-slow); each episode stores its achieved rate",
            file=sys.stderr,
        )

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

    def _install_signal_handlers(self) -> Callable[[], None]:
        """SIGINT (Ctrl-C) and SIGTERM end the session at the next frame, cleanly."""
        if threading.current_thread() is not threading.main_thread():
            return lambda: None
        previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

        def request_stop(signum, frame):
            self.stop_requested = True

        for s in previous:
            signal.signal(s, request_stop)

        def restore() -> None:
            for s, handler in previous.items():
                signal.signal(s, handler)

        return restore

    # -- events ---------------------------------------------------------------------------------
    def _handle(self, event: pygame.event.Event) -> None:
        if event.type == pygame.QUIT:
            self.stop_requested = True
            return
        if event.type == pygame.KEYUP and event.key in KEY_BITS:
            self.held &= ~KEY_BITS[event.key]
            return
        if event.type != pygame.KEYDOWN:
            return
        key = event.key
        if key in KEY_BITS:
            self.held |= KEY_BITS[key]
            self.tapped |= KEY_BITS[key]
        handlers = {
            "name": self._key_name,
            "start": self._key_start,
            "playing": self._key_playing,
            "paused": self._key_paused,
            "game_over": self._key_game_over,
            "summary": self._key_summary,
        }
        handlers[self.state](key, getattr(event, "unicode", ""))

    def _key_name(self, key: int, char: str) -> None:
        if key == pygame.K_ESCAPE:
            self.stop_requested = True
        elif (name := self.name_entry.key(key, char)) is not None:
            self.player = name
            self.summary.player = self.player
            self.state = "start"

    def _key_start(self, key: int, char: str) -> None:
        if key in (pygame.K_RETURN, pygame.K_KP_ENTER):
            self._begin_episode()
        elif key == pygame.K_ESCAPE:
            self.stop_requested = True

    def _pause(self, reason: str = "") -> None:
        self.state = "paused"
        self.pause_reason = reason
        self.paused_at = time.perf_counter()

    def _key_playing(self, key: int, char: str) -> None:
        if key == pygame.K_p:
            self._pause()
        elif key == pygame.K_r:
            self._restart_episode()
        elif key == pygame.K_ESCAPE:
            self._end_session()

    def _key_paused(self, key: int, char: str) -> None:
        if key == pygame.K_p or (self.pause_reason and key in (pygame.K_RETURN, pygame.K_KP_ENTER)):
            self.state = "playing"
            self.paused_s += time.perf_counter() - self.paused_at
            self.pacer = Pacer(self.fps or FPS)  # a pause is not a late frame
            self.frame_times.clear()
        elif key == pygame.K_r:
            self._restart_episode()
        elif key == pygame.K_ESCAPE:
            self._end_session()

    def _key_game_over(self, key: int, char: str) -> None:
        if key in (pygame.K_RETURN, pygame.K_KP_ENTER):
            if self._episodes_left():
                self._begin_episode()
            else:
                self._end_session()
        elif key == pygame.K_ESCAPE:
            self._end_session()

    def _key_summary(self, key: int, char: str) -> None:
        self.state = "done"

    # -- episodes -------------------------------------------------------------------------------
    def _episodes_left(self) -> bool:
        return self.max_episodes is None or self.episode_index < self.max_episodes

    def _begin_episode(self) -> None:
        if self.writer is None:
            self.writer = self._open_writer()
            self.recorder = EpisodeRecorder(self.writer)
            self.summary.path = self.writer.path
        self.recorder.begin(self.base_seed + self.episode_index)
        self.episode_starts += 1
        self.tapped = 0  # keys still held carry over into the new game
        self.episode_late = 0
        self.paused_s = 0.0
        self.frame_times.clear()
        self.state = "playing"
        self.episode_start = time.perf_counter()
        self.pacer = Pacer(self.fps or FPS)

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
        return {
            "late_frames": self.episode_late,
            "paused_s": self.paused_s,
            "achieved_fps": self._episode_fps(),
            "target_fps": float(self.fps) if self.fps is not None else 0.0,
        }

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

    def _end_session(self) -> None:
        """Finalise the file (an episode in progress is kept, marked incomplete), then show the
        summary; after a signal or a closed window, quit at once."""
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

    # -- drawing --------------------------------------------------------------------------------
    def _draw(self) -> None:
        w = self.window
        if self.state in ("playing", "paused", "game_over"):
            w.draw_frame(self.recorder.stepper.screen())
        else:
            w.clear()
        w.panel(self._panel_lines())
        if self.state in ("playing", "paused"):
            w.record_dot(int(time.perf_counter() * 2) % 2 == 0)
        if self.state == "name":
            w.overlay("Who is playing?", self.name_entry.lines())
        elif self.state == "start":
            w.overlay("SPACE INVADERS", [*CONTROLS, "", "Press Enter to start"])
        elif self.state == "paused" and self.pause_reason == "slow":
            w.overlay(
                "RUNNING SLOW",
                [
                    f"This machine played {self.slow_fps:.0f} frames/s, not {self.fps:g}:",
                    "the game ran in slow motion.",
                    "",
                    "Esc: end session    P: go on anyway",
                ],
                title_colour=WARN,
            )
        elif self.state == "paused":
            w.overlay("PAUSED", ["P: resume    R: restart    Esc: end session"])
        elif self.state == "game_over":
            last = self.summary.episodes[-1]
            more = self._episodes_left()
            w.overlay(
                "GAME OVER" if last.terminated else "TIME UP",
                [
                    f"Score {last.score}",
                    "",
                    "Enter: next game    Esc: end session" if more else "Enter: finish",
                ],
            )
        elif self.state == "summary":
            w.overlay("SESSION OVER", [*self.summary.lines(), "", "Press any key to close"])
        w.flip()

    def _panel_lines(self) -> list[tuple[str, int, tuple[int, int, int]]]:
        lines: list[tuple[str, int, tuple[int, int, int]]] = [
            ("SPACE INVADERS", 36, ACCENT),
            ("", 16, TEXT),
            (f"Player  {self.player or '?'}", 28, TEXT),
        ]
        total = f" of {self.max_episodes}" if self.max_episodes else ""
        game = self.episode_index + (0 if self.state in ("game_over", "summary") else 1)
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
                (_REC_TEXT[self.state][0], 28, _REC_TEXT[self.state][1]),
                (f"Action  {ACTION_NAMES[rec.stepper.action]}", 22, DIM),
            ]
        if time.perf_counter() - self.last_slow_at < SLOW_WARNING_S:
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
