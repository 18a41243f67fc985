"""``invaders play``: a person plays in a pygame window and every episode is recorded.

:class:`PlaySession` is :class:`collector.game.GameSession` (the session's screens, game loop
and recording, with no window) in the window of ``collector.display``: its loop reads the
window's keys (``collector.display.key_code`` maps pygame's keys to ``KeyboardEvent.code``),
steps the session, draws it and paces it, and a speed test before the session plays that same
loop. pygame is imported when the window opens.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable

from collector.errors import InvadersError
from collector.game import REC_LINES, SLOW_FRACTION, GameSession, SessionSummary
from collector.screens import ACCENT, DIM, KeyInput, Overlay, PanelLine
from collector.settings import check_number

#: The speed test before a session plays the game loop itself (see ``PlaySession``): first
#: ``SPEED_TEST_WARM_UP`` untimed frames (the first draws fill the text and surface caches, the
#: journal thread writes its first blocks), then ``SELF_TEST_FRAMES`` timed ones, whose mean
#: rate is the loop's steady-state rate. Three seconds: one second of a shared machine's load was
#: a lucky draw (it passed, then the game ran at 40-47 frames/s); three put the estimate within
#: 0.98-1.18 of the following game's rate, and five did no better (benchmarks/RESULTS.md).
SPEED_TEST_WARM_UP = 30  # half a second
SELF_TEST_FRAMES = 180  # three seconds at 60 frames/s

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
        check_number(scale, "--scale", minimum=1, maximum=8)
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
        w.panel(panel_colours(self.panel_lines()))
        if self.recording:
            w.record_dot(int(time.perf_counter() * 2) % 2 == 0)
        if (box := self.overlay()) is not None:
            w.overlay(box.title, box.lines, warn=box.warn)
        w.flip()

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
        rec = lines.index(REC_LINES["playing"])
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
