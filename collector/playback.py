"""``invaders replay FILE --show``: watch a recording in the play window, at 60 fps.

Frames come from the file; a ``--no-frames`` file is re-simulated from its seed and actions on
the fly. Controls: Space or P pause, Right arrow steps one frame while paused (each press one
frame), 1/2/3/4 set the speed to x0.5/x1/x2/x8, N and B jump to the next / previous episode, Esc
or Q quits. Nothing is drawn over the game: the pause shows in the side panel.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from collector.display import ACCENT, DIM, TEXT, WARN, GameWindow, pygame
from collector.env import ACTION_NAMES, FRAME_RATE
from collector.recording import Episode, Recording
from collector.replay import EpisodeFrames
from collector.screens import KEY_A, KEY_D, KEY_LEFT, KEY_RIGHT, KEY_SPACE

SPEEDS = {pygame.K_1: 0.5, pygame.K_2: 1.0, pygame.K_3: 2.0, pygame.K_4: 8.0}
FPS = FRAME_RATE  # x1 speed
#: How long a note (such as "no next episode") stays in the panel.
NOTE_S = 3.0


class Playback:
    """The playback loop; ``on_tick`` is called every iteration (tests post events from it)."""

    def __init__(
        self,
        rec: Recording,
        *,
        episode: int = 0,
        scale: int = 4,
        speed: float = 1.0,
        fps: float | None = FPS,
        on_tick: Callable[[Playback], None] | None = None,
    ):
        self.rec = rec
        self.episode_pos = [e.index for e in rec.episodes].index(rec.episode(episode).index)
        self.scale, self.speed, self.fps, self.on_tick = scale, speed, fps, on_tick
        self.frame = 0
        self.paused = False
        self.running = True
        self.shown = 0  # frames drawn (for tests)
        self.steps_pending = 0  # Right presses while paused not yet shown, one frame each
        self.note = ""  # a short message in the panel, e.g. why N did nothing
        self.note_until = 0.0

    @property
    def episode(self) -> Episode:
        return self.rec.episodes[self.episode_pos]

    def run(self) -> None:
        from collector.recorder import Pacer

        window = GameWindow(self.scale, f"Replay - {self.rec.path.name}")
        frames = EpisodeFrames(self.episode)
        score = np.cumsum(self.episode.rewards, dtype=np.int64)
        pacer = Pacer(FPS * self.speed)
        try:
            while self.running:
                if self.on_tick is not None:
                    self.on_tick(self)
                before = (self.episode_pos, self.speed)
                self._events()
                if (self.episode_pos, self.speed) != before:
                    if self.episode_pos != before[0]:
                        frames.close()
                        frames = EpisodeFrames(self.episode)
                        score = np.cumsum(self.episode.rewards, dtype=np.int64)
                        self.frame = 0
                        self.steps_pending = 0
                    pacer = Pacer(FPS * self.speed)
                if not self.running:
                    break
                n = self.episode.length
                if n:
                    window.draw_frame(frames[min(self.frame, n - 1)])
                else:
                    window.clear()
                window.panel(self._panel(score))
                window.flip()
                self.shown += 1
                step = self.paused and self.steps_pending > 0
                if step:
                    self.steps_pending -= 1
                if (not self.paused or step) and self.frame < n - 1:
                    self.frame += 1
                if self.fps is not None:
                    pacer.wait()
        finally:
            frames.close()
            window.close()

    def _events(self) -> None:
        for event in pygame.event.get():
            if event.type == pygame.QUIT:
                self.running = False
            elif event.type == pygame.KEYDOWN:
                k = event.key
                if k in (pygame.K_ESCAPE, pygame.K_q):
                    self.running = False
                elif k in (pygame.K_SPACE, pygame.K_p):
                    self.paused = not self.paused
                    self.steps_pending = 0
                elif k == pygame.K_RIGHT:
                    if self.paused:
                        self.steps_pending += 1
                    else:
                        self._say("Right steps while paused (Space pauses)")
                elif k in SPEEDS:
                    self.speed = SPEEDS[k]
                elif k == pygame.K_n:
                    if self.episode_pos < len(self.rec) - 1:
                        self.episode_pos += 1
                    else:
                        self._say(self._no_more("next"))
                elif k == pygame.K_b:
                    if self.episode_pos > 0:
                        self.episode_pos -= 1
                    else:
                        self._say(self._no_more("previous"))

    def _no_more(self, which: str) -> str:
        n = len(self.rec)
        if n == 1:
            return "This file has only one episode"
        return f"No {which} episode ({self.episode_pos + 1} of {n})"

    def _say(self, note: str) -> None:
        self.note, self.note_until = note, time.perf_counter() + NOTE_S

    def _panel(self, score: np.ndarray) -> list[tuple[str, int, tuple[int, int, int]]]:
        ep = self.episode
        i = min(self.frame, max(ep.length - 1, 0))
        t = float(ep.time[i]) if ep.length else 0.0
        keys = int(ep.keys[i]) if ep.length else 0
        note = self.note if time.perf_counter() < self.note_until else ""
        return [
            ("REPLAY   PAUSED" if self.paused else "REPLAY", 36, WARN if self.paused else ACCENT),
            (self.rec.path.name, 22, DIM),
            (f"{self.rec.source}  player {self.rec.player}", 22, DIM),
            ("", 16, TEXT),
            (f"Episode  {ep.name}  ({self.episode_pos + 1} of {len(self.rec)})", 28, TEXT),
            (f"Frame  {i + 1} / {ep.length}", 28, TEXT),
            (f"Time  {int(t) // 60:02d}:{t % 60:05.2f}", 28, TEXT),
            (f"Score  {int(score[i]) if ep.length else 0}", 36, TEXT),
            (f"Lives  {_lives_text(ep, i)}", 28, TEXT),
            (f"Action  {ACTION_NAMES[int(ep.actions[i])] if ep.length else '-'}", 28, TEXT),
            (f"Keys  {_keys_text(keys)}", 22, DIM),
            (f"Speed  x{self.speed:g}{'  (paused)' if self.paused else ''}", 28, TEXT),
            (note, 22, WARN) if note else ("", 22, TEXT),
            ("", 8, TEXT),
            ("Space/P: pause   Right: step", 22, DIM),
            ("1 2 3 4: speed x0.5 x1 x2 x8", 22, DIM),
            ("N / B: next / previous episode", 22, DIM),
            ("Esc: quit", 22, DIM),
        ]


def _keys_text(bits: int) -> str:
    names = [
        (KEY_LEFT, "Left"),
        (KEY_RIGHT, "Right"),
        (KEY_A, "A"),
        (KEY_D, "D"),
        (KEY_SPACE, "Space"),
    ]
    held = [n for bit, n in names if bits & bit]
    return " ".join(held) if held else "-"


def _lives_text(ep, i: int) -> str:
    """Lives after frame ``i``; frames-only imports do not know them."""
    lives = ep.lives
    if lives is None:
        return "?"
    return str(int(lives[i]) if ep.length else ep.reset_lives)
