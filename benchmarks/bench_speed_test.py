"""Does ``invaders play``'s speed test predict the game that follows it? (issue 35)

    DISPLAY=:N python benchmarks/bench_speed_test.py [--scale 5] [--trials 8] [--game-seconds 5]
        [--durations 1,3]

Each trial runs, back to back in one window, the speed test (the game loop on a throwaway game,
as ``invaders play`` runs it) timed for each of ``--durations`` seconds: 1 s with 5 untimed
frames first (the length of the test before issue 35), the others after
``SPEED_TEST_WARM_UP`` (3 s is what ``invaders play`` runs). Then the game itself for
``--game-seconds`` (recorded, paced at 60 frames/s, nobody pressing keys): the baseline.
Reports each test's rate as a ratio to the game's, its spread over the trials, and the trials
where a test passed (>= 57 frames/s) while the game then fell below 57 (what the tester of
issue 35 met). Without DISPLAY it uses SDL's dummy driver, which draws nowhere and is fast: use
a real X server (Xvfb, or a desktop) at a scale that makes the machine marginal.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

if not os.environ.get("DISPLAY"):
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

from collector.display import GameWindow, pygame
from collector.game import FPS, SLOW_FRACTION
from collector.play import SELF_TEST_FRAMES, SPEED_TEST_WARM_UP, PlaySession

PASS = SLOW_FRACTION * FPS


def speed_test(session: PlaySession, warm_up: int, frames: int) -> float:
    session.speed_test_warm_up, session.self_test_frames = warm_up, frames
    return session._measure_rate()


def game_rate(scale: int, seconds: float, seed: int) -> float:
    """Frames per second of a recorded game over its first ``seconds`` (the window reopened)."""
    frames = int(seconds * FPS)
    ticks: list[float] = []

    def tick(s: PlaySession) -> None:
        if s.state == "start":
            pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_RETURN, unicode=""))
        elif s.state == "playing" and s.recorder.frames <= frames:
            ticks.append(time.perf_counter())
        elif s.state == "playing":
            pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_ESCAPE, unicode=""))
        elif s.state == "summary":
            pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_SPACE, unicode=" "))

    with tempfile.TemporaryDirectory() as tmp:
        PlaySession(
            player="bench", out_dir=tmp, seed=seed, fps=FPS, scale=scale, allow_slow=True,
            self_test_frames=0, on_tick=tick,
        ).run()  # fmt: skip
    return (len(ticks) - 1) / (ticks[-1] - ticks[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=int, default=5)
    ap.add_argument("--trials", type=int, default=8)
    ap.add_argument("--game-seconds", type=float, default=5.0)
    ap.add_argument(
        "--durations", default="1,3", help="timed seconds of each test, comma-separated"
    )
    args = ap.parse_args()
    tests = {}
    for d in (float(x) for x in args.durations.split(",")):
        now = " (now)" if round(d * FPS) == SELF_TEST_FRAMES else ""
        tests[f"{d:g} s test{now}"] = (5 if d == 1 else SPEED_TEST_WARM_UP, round(d * FPS))
    ratios: dict[str, list[float]] = {name: [] for name in tests}
    measured: dict[str, list[float]] = {name: [] for name in tests}
    false_passes = dict.fromkeys(tests, 0)
    slow_games = 0
    print(f"driver {os.environ.get('SDL_VIDEODRIVER') or 'x11'}, scale {args.scale}")
    for trial in range(args.trials):
        session = PlaySession(player="bench", fps=FPS, scale=args.scale)
        session.window = GameWindow(args.scale)
        rates = {name: speed_test(session, *how) for name, how in tests.items()}
        session.window.close()
        game = game_rate(args.scale, args.game_seconds, trial)
        slow_games += game < PASS
        for name, rate in rates.items():
            measured[name].append(rate)
            ratios[name].append(rate / game)
            false_passes[name] += rate >= PASS and game < PASS
        said = "  ".join(f"{name} {rate:5.1f}" for name, rate in rates.items())
        print(f"trial {trial}: {said}  game {game:5.1f}", flush=True)
    print(f"{slow_games} of {args.trials} games fell below {PASS:g} frames/s")
    for name, r in ratios.items():
        print(
            f"{name}: rate / game's rate median {statistics.median(r):.2f} "
            f"(range {min(r):.2f}-{max(r):.2f}); rate sd {statistics.pstdev(measured[name]):.1f}; "
            f"passed while the game was slow: {false_passes[name]} of {slow_games}"
        )


if __name__ == "__main__":
    main()
