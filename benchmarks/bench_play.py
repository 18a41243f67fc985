"""The play loop's cost per frame with recording on, against the 60 fps frame budget.

    python benchmarks/bench_play.py [--minutes 10] [--paced-seconds 30]

1. Unthrottled: a simulated player (random key presses and releases, Enter after each game
   over) plays ``--minutes`` of game time (60 frames per second of play) through the real
   ``PlaySession`` loop: events, emulator step, recording with frames, and drawing (SDL dummy
   video driver). Reports the loop iteration time while playing (median, p99, max) as a share of
   the 16.7 ms budget, the iterations that went over budget (frames a real session would drop),
   and the file size per minute of play.
2. Paced: ``--paced-seconds`` of real-time play at 60 fps. Reports the achieved frame rate and
   the pacer's late frames.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

import numpy as np

from collector.display import pygame
from collector.game import FPS
from collector.play import PlaySession
from collector.recording import Recording

BUDGET_S = 1.0 / FPS
MOVE_KEYS = [pygame.K_LEFT, pygame.K_RIGHT, pygame.K_a, pygame.K_d, pygame.K_SPACE]


class SimulatedPlayer:
    """Presses and releases random keys every few frames; starts the next game after game over;
    ends the session once ``frames`` frames have been played. Times every loop iteration."""

    def __init__(self, frames: int, seed: int = 0):
        self.target = frames
        self.rng = np.random.default_rng(seed)
        self.played = 0
        self.held: set[int] = set()
        self.next_change = 0
        self.last = None
        self.costs: list[float] = []
        self.ended = False
        self.finalise_s = 0.0

    def __call__(self, s: PlaySession) -> None:
        now = time.perf_counter()
        if self.last is not None and self.last[1] == "playing":
            if s.state == "summary":  # the Esc iteration: it finalises the file
                self.finalise_s = now - self.last[0]
            else:
                self.costs.append(now - self.last[0])
        self.last = (now, s.state)
        post = pygame.event.post
        if s.state == "start" or (s.state == "game_over" and not self.ended):
            post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_RETURN, unicode="\r"))
        elif s.state == "summary":
            post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_SPACE, unicode=" "))
        elif s.state == "playing":
            self.played += 1
            if self.played >= self.target and not self.ended:
                self.ended = True
                post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_ESCAPE, unicode=""))
            elif self.played >= self.next_change:
                k = int(self.rng.choice(MOVE_KEYS))
                kind = pygame.KEYUP if k in self.held else pygame.KEYDOWN
                (self.held.discard if k in self.held else self.held.add)(k)
                post(pygame.event.Event(kind, key=k, unicode=""))
                self.next_change = self.played + int(self.rng.integers(2, 30))


def unthrottled(minutes: float) -> None:
    frames = int(minutes * 60 * FPS)
    with tempfile.TemporaryDirectory() as tmp:
        player = SimulatedPlayer(frames)
        t0 = time.perf_counter()
        summary = PlaySession(player="bench", out_dir=tmp, seed=0, fps=None, on_tick=player).run()
        wall = time.perf_counter() - t0
        costs = np.array(player.costs)
        with Recording(summary.path) as rec:
            recorded = int(rec.lengths.sum())
            games = len(rec)
        size = summary.path.stat().st_size
    over = int((costs > BUDGET_S).sum())
    print(
        f"unthrottled: {recorded} frames ({recorded / FPS / 60:.1f} min of play, {games} games)"
        f" in {wall:.0f} s\n"
    )
    print("| measure | value |\n|---|---|")
    for name, q in (("median", 50), ("p99", 99), ("p99.9", 99.9)):
        v = float(np.percentile(costs, q))
        print(f"| loop time per frame, {name} | {v * 1e3:.2f} ms ({v / BUDGET_S:.1%} of 16.7 ms) |")
    print(f"| loop time per frame, max | {costs.max() * 1e3:.2f} ms |")
    print(f"| frames over the 16.7 ms budget (would be dropped) | {over} of {len(costs)} |")
    print(
        f"| ending the session (Esc: finalise the .h5 from the journal) | "
        f"{player.finalise_s * 1e3:.0f} ms |"
    )
    print(
        f"| file size per minute of play (with frames) | {size / (recorded / FPS / 60) / 1e6:.2f}"
        " MB |"
    )


def paced(seconds: float) -> None:
    player = SimulatedPlayer(int(seconds * FPS), seed=1)
    with tempfile.TemporaryDirectory() as tmp:
        session = PlaySession(player="bench", out_dir=tmp, seed=0, on_tick=player)
        t0 = time.perf_counter()
        summary = session.run()
        with Recording(summary.path) as rec:
            ep = rec[0]
            rate = (ep.length - 1) / (ep.time[-1] - ep.time[0])
            intervals = np.diff(ep.time)
    del t0
    print(f"\npaced: {ep.length} frames of real-time play\n")
    print("| measure | value |\n|---|---|")
    print(f"| achieved emulator rate (from recorded timestamps) | {rate:.3f} frames/s |")
    print(
        f"| frame interval, median / p99 / max | {np.median(intervals) * 1e3:.2f} / "
        f"{np.percentile(intervals, 99) * 1e3:.2f} / {intervals.max() * 1e3:.2f} ms |"
    )
    print(f"| late (dropped) frames counted by the pacer | {summary.late_frames} |")
    tick = clock_tick_rate()
    print(
        f"| baseline: `pygame.time.Clock.tick(60)` over 5 s | {tick:.2f} frames/s "
        f"({tick / 60 - 1:+.1%}) |"
    )


def clock_tick_rate(seconds: float = 5.0) -> float:
    """Baseline: the frame rate ``pygame.time.Clock.tick(60)`` actually gives."""
    pygame.init()
    clock = pygame.time.Clock()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        clock.tick(60)
        n += 1
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--paced-seconds", type=float, default=30.0)
    args = ap.parse_args()
    unthrottled(args.minutes)
    if args.paced_seconds > 0:
        paced(args.paced_seconds)


if __name__ == "__main__":
    main()
