"""Save what a participant and a researcher see, without a display (SDL dummy driver).

    python -m tests.screenshots docs/

writes play-name.png, play-start.png, play-game.png, play-game-over.png, play-slow.png,
replay-show.png, judge.png and judge-answer.png. The images are the window's own pixels, exactly
as a participant sees them. play-slow.png is a machine that cannot keep up, made by slowing each
loop iteration down.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import pygame

from collector.env import EnvConfig
from collector.judge import JudgeWindow
from collector.play import PlaySession
from collector.playback import Playback
from collector.recording import Recording
from collector.scripted import record_scripted

from .play_driver import Driver, at_frame, in_state, key


def save_screenshots(out_dir: str | Path) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    shots: list[Path] = []

    def shoot(name: str):
        def action(s) -> None:
            path = out / name
            s.window.save(str(path))
            shots.append(path)

        return action

    with tempfile.TemporaryDirectory() as tmp:
        keys_down = [key(pygame.K_RIGHT), key(pygame.K_SPACE)]
        PlaySession(
            player=None,
            out_dir=tmp,
            fps=None,
            on_tick=Driver(
                # the hint about the refused space stays while more is typed
                (in_state("name"), [key(k) for k in (pygame.K_p, pygame.K_SPACE, pygame.K_0)]),
                (in_state("name", 3), shoot("play-name.png")),
                (in_state("name", 4), [key(pygame.K_ESCAPE)]),
            ),
        ).run()
        session = PlaySession(
            player="P01",
            out_dir=tmp,
            seed=3,
            fps=None,
            episodes=2,
            config=EnvConfig(max_episode_frames=1500),
            on_tick=Driver(
                (in_state("start", 2), shoot("play-start.png")),
                (in_state("start", 3), [key(pygame.K_RETURN)]),
                (at_frame(150), keys_down),
                (at_frame(260), [key(pygame.K_RIGHT, False), key(pygame.K_LEFT)]),
                (at_frame(420), shoot("play-game.png")),
                (in_state("game_over", 2), shoot("play-game-over.png")),
                (in_state("game_over", 3), [key(pygame.K_ESCAPE)]),
                (in_state("summary", 2), [key(pygame.K_SPACE)]),
            ),
        )
        summary = session.run()

        def slow_machine(driver):
            def tick(s):
                if s.state == "playing":
                    time.sleep(0.03)  # about 33 frames/s at most
                driver(s)

            return tick

        PlaySession(
            player="P01",
            out_dir=tmp,
            seed=3,
            fps=60,
            self_test_frames=0,
            on_tick=slow_machine(
                Driver(
                    (in_state("start"), [key(pygame.K_RETURN)]),
                    (in_state("paused", 2), shoot("play-slow.png")),
                    (in_state("paused", 3), [key(pygame.K_ESCAPE)]),
                    (in_state("summary", 2), [key(pygame.K_SPACE)]),
                )
            ),
        ).run()
        with Recording(summary.path) as rec:
            Playback(
                rec,
                fps=None,
                on_tick=Driver(
                    (lambda p: p.frame == 400, [key(pygame.K_SPACE)]),
                    (lambda p: p.paused, lambda p: None),
                    (
                        lambda p: p.shown == 410,
                        lambda p: (
                            pygame.display.get_surface() and _save(out / "replay-show.png", shots)
                        ),
                    ),
                    (lambda p: p.shown == 411, [key(pygame.K_ESCAPE)]),
                ),
            ).run()
        # The judge window: the play session above as the human side, a scripted player's as
        # the agent side.
        agent = Path(tmp) / "agent.h5"
        record_scripted("shield_shoot", str(agent), episodes=1, epsilon=0.05, seed=3)
        JudgeWindow(
            human=[str(summary.path)],
            agent=[str(agent)],
            out=Path(tmp) / "answers.jsonl",
            judge="J01",
            clips=2,
            clip_seconds=5,
            seed=1,
            fps=None,
            ready_min_s=0.0,
            on_tick=Driver(
                (lambda j: j.state == "ready", [key(pygame.K_RETURN)]),
                (lambda j: j.state == "playing" and j.shown == 200, shoot("judge.png")),
                (lambda j: j.state == "answer", [key(pygame.K_h)]),
                (lambda j: j.state == "answer" and j.answer, shoot("judge-answer.png")),
                (lambda j: j.state == "answer", [key(pygame.K_ESCAPE)]),
                (lambda j: j.state == "summary", [key(pygame.K_SPACE)]),
            ),
        ).run()
    return shots


def _save(path: Path, shots: list[Path]) -> None:
    pygame.image.save(pygame.display.get_surface(), str(path))
    shots.append(path)


if __name__ == "__main__":
    for p in save_screenshots(sys.argv[1] if len(sys.argv) > 1 else "docs"):
        print(p)
