"""What a session shows, as websocket messages to its page: the game's screen as palette indices,
a clip's as RGB, the texts as JSON, each sent only when it changed."""

from __future__ import annotations

import json
import time
import zlib
from typing import TYPE_CHECKING

import numpy as np

from collector.game import GameSession
from collector.importers.palette import ALE_RGB
from collector.judging import JudgeSession
from collector.web.protocol import FRAME_BLANK, FRAME_INDEXED, FRAME_RGB

if TYPE_CHECKING:
    from collector.web.connection import Connection

#: A game frame's colours are checked against those sent once in this many frames (Space
#: Invaders draws only ALE_RGB's, tests/test_import.py checks; a check costs a bincount).
PALETTE_CHECK_FRAMES = 60


class Screen:
    """Turns what a session shows into messages, sending each only when it changed."""

    def __init__(self, conn: Connection):
        self.conn = conn
        self.last_texts: object = None
        self.last_frame: object = None
        self.palette = np.zeros(256, dtype=bool)
        self.indices = np.zeros((210, 160), dtype=np.uint8)
        self.frames = 0  # game frames made (every PALETTE_CHECK_FRAMES-th checks its colours)
        self.check_every_frame = False  # a colour outside ALE_RGB was drawn

    def texts(self, session, state: str) -> None:
        """The screen's texts, JSON-encoded and sent only when they changed."""
        box = session.overlay()
        # Tuples: a copy of what is shown now (a session may change its lists in place).
        texts = (
            state,
            None if box is None else (box.title, tuple(box.lines), box.warn),
            tuple(session.panel_lines()),
            bool(getattr(session, "recording", False)),
        )
        if texts != self.last_texts:
            self.last_texts = texts
            keys = ("state", "overlay", "panel", "rec")
            self.conn.send(json.dumps({"t": "screen", **dict(zip(keys, texts, strict=True))}))

    def game_frame(self, session: GameSession, due: float) -> None:
        """The game's screen as ALE palette indices (a third of RGB's bytes). The colours Space
        Invaders draws (ALE_RGB) are sent once, with the first frame; a frame's colours are
        checked for any other once a second (and then every frame), its RGB sent when new."""
        key = (session.episode_starts, session.recorder.frames) if session.shows_game else None
        if key == self.last_frame:
            return
        self.last_frame = key
        if key is None:
            self.conn.send(bytes([FRAME_BLANK]), frame=False)
            return
        stepper = session.recorder.stepper
        stepper.screen_indices(self.indices)  # a restored start's first screen too
        flat = self.indices.ravel()
        if not self.frames:
            entries = [[register, *rgb] for register, rgb in ALE_RGB.items()]
            self.palette[list(ALE_RGB)] = True
            self.conn.send(json.dumps({"t": "palette", "entries": entries}))
        self.frames += 1
        if self.check_every_frame or self.frames % PALETTE_CHECK_FRAMES == 1:
            new = np.flatnonzero((np.bincount(flat, minlength=256) > 0) & ~self.palette)
            self.check_every_frame = self.check_every_frame or bool(new.size)
        else:
            new = ()
        if len(new):
            rgb = session.screen().reshape(-1, 3)
            entries = [[int(v), *map(int, rgb[int(np.argmax(flat == v))])] for v in new]
            self.palette[new] = True
            self.conn.send(json.dumps({"t": "palette", "entries": entries}))
        payload = bytes([FRAME_INDEXED]) + zlib.compress(flat.data, 1)
        if session.state == "playing":  # a played frame: its lateness is measured
            self.conn.send((payload, due, time.perf_counter()), frame=True)
        else:
            self.conn.send((payload, None, None), frame=True)

    def clip_frame(self, session: JudgeSession) -> None:
        """A clip's frame as RGB: the same bytes whether stored in the file or re-simulated."""
        showing = session.frame() is not None
        key = (session.index, session.replayed, session.shown) if showing else None
        if key == self.last_frame:
            return
        self.last_frame = key
        if key is None:
            self.conn.send(bytes([FRAME_BLANK]))
            return
        rgb = np.ascontiguousarray(session.frame())
        self.conn.send((bytes([FRAME_RGB]) + zlib.compress(rgb.data, 1), None, None), frame=True)
