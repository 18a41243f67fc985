"""The pygame window shared by play sessions and recording playback.

The game is drawn at an integer scale with nearest-neighbour scaling (crisp pixels) and a side
panel (the HUD) on its right. Nothing here steps the game or touches files.
"""

from __future__ import annotations

import os
import sys

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import numpy as np
import pygame

from collector.env_config import SCREEN_SHAPE
from collector.errors import InvadersError
from collector.screens import KeyInput
from collector.settings import check_number

PANEL_WIDTH = 280
BACKGROUND = (12, 12, 20)
TEXT = (230, 230, 230)
DIM = (140, 140, 150)
ACCENT = (120, 220, 120)
WARN = (255, 170, 40)
RECORD_RED = (230, 40, 40)
#: The RGB of each colour name a session's panel uses (``collector.screens``' names).
COLOURS = {"text": TEXT, "dim": DIM, "accent": ACCENT, "warn": WARN, "rec": (230, 80, 80)}

#: pygame's keys by the ``KeyboardEvent.code`` that names them in a session (``collector.screens``).
KEY_CODES = {
    pygame.K_LEFT: "ArrowLeft",
    pygame.K_RIGHT: "ArrowRight",
    pygame.K_UP: "ArrowUp",
    pygame.K_DOWN: "ArrowDown",
    pygame.K_SPACE: "Space",
    pygame.K_RETURN: "Enter",
    pygame.K_KP_ENTER: "NumpadEnter",
    pygame.K_ESCAPE: "Escape",
    pygame.K_BACKSPACE: "Backspace",
    **{getattr(pygame, f"K_{c}"): f"Key{c.upper()}" for c in "abcdefghijklmnopqrstuvwxyz"},
    **{getattr(pygame, f"K_{d}"): f"Digit{d}" for d in "0123456789"},
    **{getattr(pygame, f"K_KP{d}"): f"Numpad{d}" for d in "0123456789"},
}


def key_code(key: int) -> str:
    """The ``KeyboardEvent.code`` name of a pygame key (``""`` for one a session ignores)."""
    return KEY_CODES.get(key, "")


def key_input(event: pygame.event.Event):
    """A KEYDOWN or KEYUP as a session's :class:`KeyInput` (else None)."""
    if event.type not in (pygame.KEYDOWN, pygame.KEYUP):
        return None
    char = getattr(event, "unicode", "") if event.type == pygame.KEYDOWN else ""
    return KeyInput(key_code(event.key), event.type == pygame.KEYDOWN, char)


def window_keys(on_quit) -> list:
    """The key presses and releases waiting in the window's queue, as a session's
    :class:`KeyInput`; a closed window calls ``on_quit()``."""
    keys = []
    for event in pygame.event.get():
        if event.type == pygame.QUIT:
            on_quit()
        elif (key := key_input(event)) is not None:
            keys.append(key)
    return keys


def panel_colours(lines: list[tuple[str, int, str]]) -> list[tuple[str, int, tuple[int, int, int]]]:
    """A session's panel lines with their colour names as RGB."""
    return [(text, size, COLOURS[colour]) for text, size, colour in lines]


#: SDL drivers that draw nowhere: a person would face an invisible game.
INVISIBLE_DRIVERS = ("offscreen", "dummy")


def _refuse(why: str) -> None:
    raise InvadersError(
        f"there is no display for the game window ({why}); run on a desktop, or under "
        "Xvfb (xvfb-run invaders ...)"
    )


def _check_display_is_set() -> None:
    """On Linux, without DISPLAY or WAYLAND_DISPLAY, refuse before SDL prints its own noise."""
    if os.environ.get("SDL_VIDEODRIVER") or not sys.platform.startswith("linux"):
        return
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        _refuse("DISPLAY is not set")


def _check_visible_driver() -> None:
    """Refuse a window nobody can see, unless the driver was asked for by name (the tests and
    screenshots set ``SDL_VIDEODRIVER=dummy``). Without a usable display SDL falls back to its
    ``offscreen`` driver silently."""
    driver = pygame.display.get_driver()
    if driver in INVISIBLE_DRIVERS and os.environ.get("SDL_VIDEODRIVER", "") != driver:
        pygame.display.quit()
        display = os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
        _refuse(f"the display {display} cannot be opened" if display else "DISPLAY is not set")


class GameWindow:
    """A window showing a 210x160 RGB game frame at ``scale`` plus a text panel.

    Args:
        scale: integer zoom of the game area (4 gives 640x840).
        caption: window title.
    """

    def __init__(self, scale: int = 4, caption: str = "Space Invaders"):
        check_number(scale, "--scale", minimum=1, maximum=8)
        _check_display_is_set()
        try:
            pygame.display.init()
            pygame.font.init()
        except pygame.error as exc:
            raise InvadersError(
                f"cannot open a window ({exc}); run on a desktop, or under Xvfb"
            ) from None
        _check_visible_driver()
        self.scale = scale
        h, w, _ = SCREEN_SHAPE
        self.game_size = (w * scale, h * scale)
        height = max(self.game_size[1], 420)
        try:
            self.surface = pygame.display.set_mode((self.game_size[0] + PANEL_WIDTH, height))
        except pygame.error as exc:
            raise InvadersError(f"cannot open a window ({exc})") from None
        pygame.display.set_caption(caption)
        self._frame = pygame.Surface((w, h))
        self._game_area = self.surface.subsurface((0, 0, *self.game_size))
        self._fonts = {size: pygame.font.Font(None, size) for size in (22, 28, 36, 56)}
        self._text_cache: dict[tuple[str, int, tuple[int, int, int]], pygame.Surface] = {}
        self._drawn_text: list[str] = []
        #: The lines of text on the screen now: those drawn before the last :meth:`flip`.
        self.shown_text: list[str] = []

    # -- drawing ------------------------------------------------------------------------------
    def draw_frame(self, rgb: np.ndarray) -> None:
        """Draw an RGB frame ``(210, 160, 3)`` uint8 into the game area."""
        pygame.surfarray.blit_array(self._frame, rgb.transpose(1, 0, 2))
        pygame.transform.scale(self._frame, self.game_size, self._game_area)

    def clear(self) -> None:
        self.surface.fill(BACKGROUND)

    def text(
        self,
        text: str,
        pos: tuple[int, int],
        size: int = 28,
        colour: tuple[int, int, int] = TEXT,
        centre: bool = False,
    ) -> int:
        """Draw one line; returns the y below it. Rendered lines are cached."""
        key = (text, size, colour)
        surf = self._text_cache.get(key)
        if surf is None:
            if len(self._text_cache) > 512:
                self._text_cache.clear()
            surf = self._fonts[size].render(text, True, colour)
            self._text_cache[key] = surf
        x, y = pos
        if centre:
            x -= surf.get_width() // 2
        self.surface.blit(surf, (x, y))
        self._drawn_text.append(text)
        return y + surf.get_height() + 4

    def panel(self, lines: list[tuple[str, int, tuple[int, int, int]]]) -> None:
        """Draw the side panel: ``(text, size, colour)`` lines from the top."""
        x0 = self.game_size[0]
        pygame.draw.rect(self.surface, BACKGROUND, (x0, 0, PANEL_WIDTH, self.surface.get_height()))
        y = 16
        for text, size, colour in lines:
            y = self.text(text, (x0 + 18, y), size, colour) if text else y + size // 2

    def record_dot(self, on: bool) -> None:
        """The recording indicator in the panel's top-right corner."""
        x = self.game_size[0] + PANEL_WIDTH - 26
        colour = RECORD_RED if on else (90, 30, 30)
        pygame.draw.circle(self.surface, colour, (x, 26), 9)

    def overlay(self, title: str, lines: list[str], title_colour=ACCENT, warn=False) -> None:
        """A dimmed box over the game area with a title and lines of text (``warn``: the title
        in the warning colour). Text too wide for the game area is set in a smaller font."""
        w, h = self.game_size
        shade = pygame.Surface((w, h), pygame.SRCALPHA)
        shade.fill((0, 0, 0, 185))
        self._game_area.blit(shade, (0, 0))
        y = h // 2 - (60 + 30 * len(lines)) // 2
        colour = WARN if warn else title_colour
        y = self.text(title, (w // 2, y), self._fitting(title, (56, 36, 28)), colour, centre=True)
        y += 12
        sizes = (28, 22) if self.scale >= 3 else (22,)
        for line in lines:
            y = self.text(line, (w // 2, y), self._fitting(line, sizes), TEXT, centre=True)

    def _fitting(self, text: str, sizes: tuple[int, ...]) -> int:
        """The first of ``sizes`` in which ``text`` fits the game area's width with a margin."""
        for size in sizes:
            if self._fonts[size].size(text)[0] <= self.game_size[0] - 12:
                return size
        return sizes[-1]

    def flip(self) -> None:
        pygame.display.flip()
        self.shown_text, self._drawn_text = self._drawn_text, []

    def save(self, path: str) -> None:
        """Save what the window shows as a PNG (works with the dummy video driver too)."""
        pygame.image.save(self.surface, path)

    def close(self) -> None:
        pygame.display.quit()
