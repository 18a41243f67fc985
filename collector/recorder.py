"""Glue between the frame stepper and the writer: what play, scripted players and replay share."""

from __future__ import annotations

import time

from collector.env import EnvConfig, FrameStepper
from collector.recording import RecordingWriter
from collector.schema import CHECKPOINT_EVERY


class EpisodeRecorder:
    """Steps a :class:`FrameStepper` and records every frame into a :class:`RecordingWriter`."""

    def __init__(self, writer: RecordingWriter, config: EnvConfig | None = None):
        self.writer = writer
        self.stepper = FrameStepper(config or writer.config)
        self.frames = 0
        self.score = 0

    def begin(self, seed: int, **attrs: object) -> int:
        """Reset the game with ``seed`` and open an episode; returns its index in the file."""
        s = self.stepper
        s.reset(seed)
        self.frames = 0
        self.score = 0
        return self.writer.begin_episode(seed, s.lives, s.ram, s.screen(), **attrs)

    def step(self, requested_action: int, keys: int, time_s: float) -> tuple[int, bool, bool]:
        """One frame: apply the action (on decision frames), record it. Returns
        ``(game_reward, terminated, truncated)``."""
        s = self.stepper
        reward, terminated, truncated = s.step(requested_action)
        # The screen costs a copy; fetch it only when the writer keeps it (frames or a checkpoint).
        wants = self.writer.store_frames or self.frames % CHECKPOINT_EVERY == CHECKPOINT_EVERY - 1
        screen = s.screen() if wants else None
        self.writer.add_frame(
            s.action, keys, reward, s.lives, s.frame_number, s.ram, time_s, screen
        )
        self.frames += 1
        self.score += reward
        return reward, terminated, truncated

    def end(self, terminated: bool, truncated: bool, **attrs: object) -> None:
        """Close the episode; extra ``attrs`` are stored with it."""
        self.writer.end_episode(terminated, truncated, self.stepper.screen(), **attrs)

    def close(self) -> None:
        self.stepper.close()


class Pacer:
    """Deadline pacing on a monotonic clock: frame ``i`` is due at ``start + i / fps``.

    Unlike ``pygame.time.Clock.tick`` (whole milliseconds, ~4% fast at 60 Hz) it keeps the exact
    rate on average. A frame whose work ends more than ``LATE_TOLERANCE_S`` after its deadline
    counts as *late* (on a display it would miss its slot); one more than a whole period behind
    restarts the schedule from now instead of rushing to catch up.
    """

    LATE_TOLERANCE_S = 0.002

    def __init__(self, fps: float):
        self.period = 1.0 / fps
        self.start = time.perf_counter()
        self.due = self.start
        self.late_frames = 0

    def wait(self) -> None:
        """Sleep until the next frame is due."""
        self.due += self.period
        now = time.perf_counter()
        behind = now - self.due
        if behind > self.LATE_TOLERANCE_S:
            self.late_frames += 1
            if behind > self.period:
                self.due = now
            return
        remaining = self.due - now
        if remaining > 0.002:
            time.sleep(remaining - 0.001)
        while time.perf_counter() < self.due:
            pass
