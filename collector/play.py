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
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from collector.display import ACCENT, DIM, TEXT, WARN, GameWindow, pygame
from collector.env import (
    ACTION_NAMES,
    FIRE,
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

#: Bits of the recorded ``keys`` bitmask (the physical keys held on the frame).
KEY_LEFT, KEY_RIGHT, KEY_A, KEY_D, KEY_SPACE = 1, 2, 4, 8, 16
KEY_BITS = {
    pygame.K_LEFT: KEY_LEFT,
    pygame.K_RIGHT: KEY_RIGHT,
    pygame.K_a: KEY_A,
    pygame.K_d: KEY_D,
    pygame.K_SPACE: KEY_SPACE,
}
FPS = 60.0
#: How long the HUD keeps warning after a late (dropped) frame.
DROP_WARNING_S = 5.0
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
        elif char and (char.isalnum() or char in "_.-") and len(self.buffer) < 40:
            self.buffer += char
            self.error = ""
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


@dataclass
class SessionSummary:
    path: Path | None  # None when no episode was recorded
    player: str | None
    episodes: list[PlayedEpisode] = field(default_factory=list)
    late_frames: int = 0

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
        self.last_drop_at = -1e9
        self.episode_late = 0
        self.pacer: Pacer | None = None
        self.window: GameWindow | None = None

    # -- the loop -------------------------------------------------------------------------------
    def run(self) -> SessionSummary:
        """Open the window and run until the session ends; the file is finalised on return."""
        self.window = GameWindow(self.scale, "Space Invaders - recording session")
        restore = self._install_signal_handlers()
        self.pacer = Pacer(self.fps or FPS)
        try:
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
                        self.last_drop_at = time.perf_counter()
        except KeyboardInterrupt:  # only if it arrived before our handler was installed
            self._end_session()
        finally:
            if self.writer is not None and not self.writer.closed:
                self._end_session()
            restore()
            self.window.close()
        return self.summary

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
        handler = getattr(self, f"_key_{self.state}")
        handler(key, getattr(event, "unicode", ""))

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

    def _key_playing(self, key: int, char: str) -> None:
        if key == pygame.K_p:
            self.state = "paused"
            self.paused_at = time.perf_counter()
        elif key == pygame.K_r:
            self._restart_episode()
        elif key == pygame.K_ESCAPE:
            self._end_session()

    def _key_paused(self, key: int, char: str) -> None:
        if key == pygame.K_p:
            self.state = "playing"
            self.paused_s += time.perf_counter() - self.paused_at
            self.pacer = Pacer(self.fps or FPS)  # a pause is not a dropped frame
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
        rec.end(terminated, truncated, late_frames=self.episode_late, paused_s=self.paused_s)
        self._note_episode(complete=True, terminated=terminated)
        self.episode_index += 1
        self.state = "game_over"

    def _note_episode(self, complete: bool, terminated: bool) -> None:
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
            )
        )

    def _end_session(self) -> None:
        """Finalise the file (an episode in progress is kept, marked incomplete), then show the
        summary; after a signal or a closed window, quit at once."""
        if self.writer is not None and not self.writer.closed:
            if self.state in ("playing", "paused") and self.recorder.frames > 0:
                self._note_episode(complete=False, terminated=False)
            elif self.state in ("playing", "paused"):
                self.writer.discard_episode()  # not a single frame played
            if self.summary.episodes:
                self.writer.close()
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
                (f"Time  {int(elapsed) // 60:02d}:{int(elapsed) % 60:02d}", 28, TEXT),
                ("", 16, TEXT),
                (_REC_TEXT[self.state][0], 28, _REC_TEXT[self.state][1]),
                (f"Action  {ACTION_NAMES[rec.stepper.action]}", 22, DIM),
            ]
        if time.perf_counter() - self.last_drop_at < DROP_WARNING_S:
            lines.append((f"! frames dropped: {self.summary.late_frames}", 28, WARN))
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
    if summary.late_frames:
        n = summary.late_frames
        print(
            f"warning: {n} frame{' was' if n == 1 else 's were'} late "
            "(the machine did not keep up with 60 frames/s)",
            file=sys.stderr,
        )
