"""Glue between the frame stepper and the writer: what play, scripted players and replay share."""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np

from collector.env import FRAME_RATE, RAM_SIZE, EnvConfig, FrameStepper
from collector.errors import InvadersError
from collector.recording import FrameRecord, RecordingWriter
from collector.schema import check_seed


class EpisodeRecorder:
    """Steps a :class:`FrameStepper` and records every frame into a :class:`RecordingWriter`."""

    def __init__(
        self,
        writer: RecordingWriter,
        config: EnvConfig | None = None,
        stepper: FrameStepper | None = None,
    ):
        self.writer = writer
        # A stepper given is one a server's worker kept (collector.start_states.SpareSteppers).
        self.stepper = stepper if stepper is not None else FrameStepper(config or writer.config)
        self.frames = 0
        self.score = 0

    def begin(self, seed: int, **attrs: object) -> int:
        """Reset the game with ``seed`` and open an episode; returns its index in the file."""
        s = self.stepper
        s.reset(check_seed(seed))
        self.frames = 0
        self.score = 0
        return self.writer.begin_episode(seed, s.lives, s.ram, s.screen(), **attrs)

    def step(self, requested_action: int, keys: int, time_s: float) -> tuple[int, bool, bool]:
        """One frame: apply the action (on decision frames), record it. Returns
        ``(game_reward, terminated, truncated)``."""
        s = self.stepper
        reward, terminated, truncated = s.step(requested_action)
        # The screen costs a copy; fetch it only when the writer keeps it (frames or a checkpoint).
        screen = s.screen() if self.writer.wants_screen else None
        self.writer.add_frame(
            FrameRecord(s.action, keys, reward, s.lives, s.frame_number, s.ram, time_s, screen)
        )
        self.frames += 1
        self.score += reward
        return reward, terminated, truncated

    def end(self, terminated: bool, truncated: bool, **attrs: object) -> None:
        """Close the episode; extra ``attrs`` are stored with it."""
        self.writer.end_episode(terminated, truncated, self.stepper.screen(), **attrs)

    def close(self) -> None:
        self.stepper.close()


class FrameRecording(gym.Wrapper):
    """Records every emulator frame that passes through it into a :class:`RecordingWriter`.

    It wraps the *base* env (one frame per step) beneath the agent's preprocessing
    (``make_agent_env(config, frame_wrapper=...)``), so an agent's episodes are written frame by
    frame in exactly the format of a person's. Every reset must give its seed; an episode
    abandoned by a new reset before it ended is discarded.
    """

    def __init__(self, env: gym.Env, writer: RecordingWriter):
        super().__init__(env)
        self.writer = writer
        self.ale = env.unwrapped.ale
        self.ram = np.zeros(RAM_SIZE, dtype=np.uint8)
        self.frames = 0
        self.open = False

    def reset(self, *, seed: int | None = None, options=None):
        if seed is None:
            raise InvadersError("a recorded episode needs an explicit reset seed")
        check_seed(seed)
        if self.open:
            self.writer.discard_episode()
        obs, info = self.env.reset(seed=seed, options=options)
        self.ale.getRAM(self.ram)
        self.writer.begin_episode(seed, self.ale.lives(), self.ram, obs)
        self.frames, self.open = 0, True
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.record_frame(action, reward, obs, terminated, truncated)
        return obs, reward, terminated, truncated, info

    def record_frame(self, action, reward, obs, terminated: bool, truncated: bool) -> None:
        """Write the frame just stepped; end the episode if the game ended in it."""
        self.ale.getRAM(self.ram)
        screen = obs if self.writer.wants_screen else None  # the base env's obs is the screen
        self.writer.add_frame(
            FrameRecord(
                action=int(action),
                keys=0,
                reward=int(reward),
                lives=self.ale.lives(),
                frame_number=self.ale.getEpisodeFrameNumber(),
                ram=self.ram,
                time=self.frames / FRAME_RATE,
                screen=screen,
            )
        )
        self.frames += 1
        if terminated or truncated:
            self.writer.end_episode(terminated, truncated, obs)
            self.open = False


class Pacer:
    """Deadline pacing on a monotonic clock: frame ``i`` is due at ``start + i / fps``.

    Unlike ``pygame.time.Clock.tick`` (whole milliseconds, ~4% fast at 60 Hz) it keeps the exact
    rate on average. A frame whose work ends more than ``LATE_TOLERANCE_S`` after its deadline
    counts as *late* (on a display it would miss its slot); one more than a whole period behind
    restarts the schedule from now instead of rushing to catch up. With ``spin`` it busy-waits
    the last millisecond (exact for one window); without, it only sleeps (a server pacing many
    sessions, whose spinning threads would take the CPU from each other).
    """

    LATE_TOLERANCE_S = 0.002

    def __init__(self, fps: float, spin: bool = True):
        self.period = 1.0 / fps
        self.start = time.perf_counter()
        self.due = self.start
        self.late_frames = 0
        self.spin = spin

    def advance(self) -> float:
        """Move to the next frame's deadline and return the seconds until it (0 for a late
        frame, which is counted; one more than a period behind restarts the schedule)."""
        self.due += self.period
        now = time.perf_counter()
        behind = now - self.due
        if behind > self.LATE_TOLERANCE_S:
            self.late_frames += 1
            if behind > self.period:
                self.due = now
            return 0.0
        return max(0.0, self.due - now)

    def wait(self) -> None:
        """Sleep until the next frame is due."""
        remaining = self.advance()
        if remaining == 0.0:
            return
        if not self.spin:
            if remaining > 0:
                time.sleep(remaining)
            return
        if remaining > 0.002:
            time.sleep(remaining - 0.001)
        while time.perf_counter() < self.due:
            pass
