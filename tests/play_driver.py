"""Drive the real play loop with posted pygame events, from its per-iteration hook."""

from __future__ import annotations

from collections.abc import Callable

import pygame

Condition = Callable[[object], bool]


def key(k: int, down: bool = True) -> pygame.event.Event:
    kind = pygame.KEYDOWN if down else pygame.KEYUP
    char = "\r" if k == pygame.K_RETURN else (chr(k) if down and 32 <= k < 127 else "")
    return pygame.event.Event(kind, key=k, unicode=char)


def at_frame(f: int, episode: int | None = None) -> Condition:
    """True just before frame ``f`` of the current episode is stepped."""

    def cond(s) -> bool:
        return (
            s.state == "playing"
            and s.recorder.frames == f
            and (episode is None or s.episode_index == episode)
        )

    return cond


def in_state(state: str, ticks: int = 1) -> Condition:
    """True on the ``ticks``-th iteration spent in ``state``."""
    seen = {"n": 0}

    def cond(s) -> bool:
        if s.state != state:
            return False
        seen["n"] += 1
        return seen["n"] >= ticks

    return cond


class Driver:
    """A script of ``(condition, action)``; each action is a list of events to post, or a
    callable run with the session. Steps fire in order, each once."""

    def __init__(self, *steps, limit: int = 20_000):
        self.steps = list(steps)
        self.ticks = 0
        self.limit = limit

    def __call__(self, session) -> None:
        self.ticks += 1
        if self.ticks > self.limit:  # a broken script must not hang the suite
            pygame.event.post(pygame.event.Event(pygame.QUIT))
            raise AssertionError(f"script stuck at step {self.steps[:1]} in {session.state}")
        while self.steps and self.steps[0][0](session):
            _, action = self.steps.pop(0)
            if callable(action):
                action(session)
            else:
                for event in action:
                    pygame.event.post(event)
