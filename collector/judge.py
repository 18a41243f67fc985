"""``invaders judge``: a blind human-or-agent test in the play window.

:class:`JudgeWindow` is :class:`collector.judging.JudgeSession` (the judging session itself,
with no window: the study's clips, its screens, the answers file) in the window of
``collector.display``: its loop reads the window's keys, steps the session, draws the clip, the
panel and the screen's box, tells the session its screen is shown, and paces it. pygame is
imported when the window opens.
"""

from __future__ import annotations

from collections.abc import Callable

from collector.env_config import FRAME_RATE
from collector.judging import JudgeSession, JudgeSummary
from collector.recorder import Pacer
from collector.settings import check_number

TickHook = Callable[["JudgeWindow"], None]


class JudgeWindow(JudgeSession):
    """``invaders judge``: a :class:`JudgeSession` in a pygame window.

    Args (besides :class:`JudgeSession`'s):
        scale: integer zoom of the game area.
        on_tick: called at the top of every loop iteration (tests post events from it).
    """

    def __init__(self, *, scale: int = 4, on_tick: TickHook | None = None, **session: object):
        # before the session creates the answers file
        check_number(scale, "--scale", minimum=1, maximum=8)
        super().__init__(**session)
        self.scale = scale
        self.on_tick = on_tick
        self.window = None

    def run(self) -> JudgeSummary:
        """The window, until the judge closes it."""
        from collector.display import GameWindow, window_keys

        self.window = GameWindow(self.scale, "Space Invaders - human or agent?")
        self.pacer = Pacer(self.fps or FRAME_RATE)
        try:
            while self.state != "done":
                if self.on_tick is not None:
                    self.on_tick(self)
                self.step(window_keys(self.request_stop))
                if self.state != "done":
                    self._draw()
                    self.screen_shown()
                self.pace()
        finally:
            self.close()
            self.window.close()
        return self._summary()

    def _draw(self) -> None:
        from collector.display import panel_colours

        w = self.window
        frame = self.frame()
        if frame is not None:
            w.draw_frame(frame)
        else:
            w.clear()
        w.panel(panel_colours(self.panel_lines()))
        if (box := self.overlay()) is not None:
            w.overlay(box.title, box.lines, warn=box.warn)
        w.flip()
