"""What a session and its front ends exchange, with no window and no emulator.

A session (:class:`collector.game.GameSession`, :class:`collector.judging.JudgeSession`) takes
:class:`KeyInput` events and shows an :class:`Overlay` box and :data:`PanelLine` lines whose
colours are names (:data:`TEXT`, ...); each front end (the pygame window, ``collector.display``;
the browser page, ``collector.web``) maps those to its own keys and colours. Keys are named by
the browser's ``KeyboardEvent.code`` (``"ArrowLeft"``, ``"KeyA"``, ``"Enter"``). The name
screen's typing (:class:`NameEntry`) is here too: the player's and the judge's are the same.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

from collector.errors import InvadersError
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
#: Colour names of the panel's lines (each front end has its own colours for them).
TEXT, DIM, ACCENT, WARN, REC = "text", "dim", "accent", "warn", "rec"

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
