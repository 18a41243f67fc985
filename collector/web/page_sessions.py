"""The sessions a page plays: a game whose budget is the study's games left to its participant,
and judging that Esc pauses; both end on a screen that says what comes next. The same
:class:`collector.game.GameSession` and :class:`collector.judging.JudgeSession` as the pygame
windows, so every online game is the same verified recording as a local one."""

from __future__ import annotations

import threading
from typing import Any

from collector.game import GameSession
from collector.judging import JudgeSession
from collector.recording import RecordingWriter
from collector.screens import ENTER_KEYS, TEXT, KeyInput, Overlay, PanelLine
from collector.text import plural
from collector.web.recordings import games_played


class WebGameSession(GameSession):
    """A :class:`GameSession` whose file is created by :meth:`StudyServer.open_recording`.

    Its games are those the participant has left of the study's ``episodes``
    (:func:`games_played` counts the others: a reload or a return resumes the budget, and one
    with none left sees a screen saying so); the HUD counts the study's games, and the last
    screen says what comes next (``next_part``), not "close"."""

    def __init__(self, server: Any, *, next_part: str | None = None, **kwargs: Any):
        self.server = server
        self.next_part = next_part
        self.study_games: int | None = kwargs.get("episodes")
        self.games_before = 0
        self.budget_spent = False
        self.identified = False  # an id typed in its name screen ends it (see _key_name)
        super().__init__(**kwargs)
        if self.player is not None:
            self._take_budget()

    def _take_budget(self) -> None:
        if self.study_games is None:
            return
        self.games_before = games_played(self.out_dir, self.player)
        left = self.study_games - self.games_before
        if left > 0:
            self.max_episodes = left
        else:
            self.budget_spent = True
            self.state = "summary"  # any key goes on

    def _key_name(self, code: str, char: str) -> None:
        super()._key_name(code, char)
        if self.state == "start":
            # The id is typed: this session ends at once, having recorded nothing, and the page
            # goes on in a new one named ?participant=ID, which a proxy in front of several
            # servers sends to the id's own server (where its games are counted and a second
            # page of the id is refused), not this one (reached by the page's ?route= key).
            self.identified = True
            self.state = "done"

    def _go_on(self) -> str:
        if self.next_part:
            return f"Press any key to go on to {self.next_part}"
        return "Press any key to finish"

    def overlay(self) -> Overlay | None:
        if self.state != "summary":
            return super().overlay()
        if self.budget_spent:
            games = plural(self.study_games, "game")
            return Overlay("ALL GAMES PLAYED", [
                f"You have played the {games} of this study already.", "", self._go_on()
            ])  # fmt: skip
        return Overlay("END OF THE GAMES", [*self.summary.lines(self.show_paths), "",
                                            self._go_on()])  # fmt: skip

    def panel_lines(self) -> list[PanelLine]:
        lines = super().panel_lines()
        if not self.games_before:
            return lines
        if self.state in ("game_over", "summary"):
            game = len(self.summary.episodes)
        else:
            game = self.episode_index + 1
        shown = f"Game  {self.games_before + max(game, 1)} of {self.study_games}"
        if self.budget_spent:
            shown = f"Games played  {self.games_before} of {self.study_games}"
        return [(shown, 28, TEXT) if t.startswith("Game  ") else (t, s, c) for t, s, c in lines]

    def _open_writer(self) -> RecordingWriter:
        return self.server.open_recording(self)


class WebJudgeSession(JudgeSession):
    """A :class:`JudgeSession` in a page: Esc pauses judging, and the end screen says what
    comes next. (Its ready screen's timing is :class:`JudgeSession`'s: the wait counts from
    :meth:`JudgeSession.screen_shown`, called once the page was handed the screen.)"""

    #: what comes after judging (set by the server; None: the study ends)
    next_part: str | None = None
    #: the id typed in its name screen: it then ends, and the page goes on under ?participant=
    identified: str | None = None

    def handle(self, key: KeyInput) -> None:
        """As the window's, but Esc pauses judging in the page: on its screen Enter goes on
        with the clips left (any other key finishes)."""
        if self.state == "name" and key.code != "Escape":  # as a game's (WebGameSession)
            if (name := self.name_entry.key(key.code, key.char)) is not None:
                self.identified, self.state = name, "done"
            return
        summary = self.summary
        if self.state == "summary" and key.code in ENTER_KEYS and summary and summary.remaining:
            self._start_judge()
            return
        super().handle(key)

    def overlay(self) -> Overlay | None:
        if self.state != "summary":
            return super().overlay()
        s = self.summary
        lines = [f"{s.total_answered} of {s.clips} clips judged"]
        if s.stopped:
            lines.append(f"{plural(s.stopped, 'clip')} stopped before an answer (not shown again)")
        if s.total_answered:
            lines.append("Your answers are saved")
        if s.remaining:
            return Overlay("JUDGING PAUSED", [*lines, f"{plural(s.remaining, 'clip')} to go", "",
                                              "Enter: go on judging    Space: finish"])  # fmt: skip
        finish = f"go on to {self.next_part}" if self.next_part else "finish"
        return Overlay("ALL CLIPS JUDGED", [*lines, "", f"Press any key to {finish}"])


class JudgeClaims:
    """The judge ids judging in a page of this server now: one page each."""

    def __init__(self) -> None:
        self.judges: set[str] = set()
        self.lock = threading.Lock()

    def claim(self, judge: str) -> str | None:
        """Take ``judge`` for a page, or why not (from its session's thread)."""
        with self.lock:
            if judge in self.judges:
                return f"{judge} is judging in another page"
            self.judges.add(judge)
        return None

    def release(self, judge: str) -> None:
        with self.lock:
            self.judges.discard(judge)
