"""The agent's observations derived from stored RGB frames, through the agent env's own wrappers.

Episodes that cannot be re-simulated (imported from another emulator, started from a saved
state, frames-only) still have their screens. :class:`StoredFramesEnv` serves those screens as
if it were the emulator (one frame per ``step``, the ``ale`` calls AtariPreprocessing makes), and
:func:`frames_agent_observations` puts :func:`collector.env.wrap_agent_view` over it: the same
max-of-two, resize and stack code that an agent sees, never a second copy of it.

The one step the emulator does itself is the grayscale conversion: ALE's
``getScreenGrayscale`` gives the luminance of each pixel's palette colour,
``round(0.2989 R + 0.5870 G + 0.1140 B)`` in single precision (ALE's palette code).
:func:`palette_luminance` computes the same from RGB; a test checks it against ALE pixel for
pixel, and that frames-derived observations are byte-identical to the emulator's on the
project's own recordings.

Alignment: ``frames[i]`` is the screen after emulator frame ``i`` and ``reset_frame`` the screen
before frame 0. Agent step ``j`` covers frames ``j*frame_skip ... j*frame_skip + frame_skip - 1``
whatever the source's wall-clock rate (60 Hz for AGC and the project's sessions, 20 Hz
semi-frame-by-frame for Atari-HEAD: both record one row per emulator frame).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from collector.env import ACTION_NAMES, SCREEN_SHAPE, EnvConfig, wrap_agent_view
from collector.errors import InvadersError

_WEIGHTS = np.array([0.2989, 0.5870, 0.1140], dtype=np.float32)
#: Frames read from the store at a time (one HDF5 chunk of ``frames``).
_READ_FRAMES = 32


def palette_luminance(rgb: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """ALE's grayscale of an RGB screen: uint8 ``(210, 160)`` from uint8 ``(210, 160, 3)``."""
    c = rgb.astype(np.float32)
    # The sum in ALE's order, in float32, so that halves round as ALE rounds them.
    y = np.rint(c[..., 0] * _WEIGHTS[0] + c[..., 1] * _WEIGHTS[1] + c[..., 2] * _WEIGHTS[2])
    if out is None:
        return y.astype(np.uint8)
    out[...] = y
    return out


class _StoredScreens:
    """The part of ``ale_py.ALEInterface`` that AtariPreprocessing calls, over stored frames."""

    def __init__(self, env: StoredFramesEnv):
        self._env = env

    def getScreenGrayscale(self, out: np.ndarray) -> None:
        palette_luminance(self._env.current, out)

    def getScreenRGB(self, out: np.ndarray) -> None:
        out[...] = self._env.current

    def lives(self) -> int:
        return self._env.lives_now


class StoredFramesEnv(gym.Env):
    """A one-frame-per-step env that replays stored screens instead of emulating.

    Args:
        reset_frame: the screen before the first frame, uint8 ``(210, 160, 3)``.
        frames: the screen after each frame, ``(N, 210, 160, 3)`` (an array or a lazy sequence).
        lives: lives after each frame ``(N,)``, or ``None`` where the source does not know them.
        reset_lives: lives at reset.

    ``step`` ignores its action (the frames already show what the player did) and ends the
    episode (``truncated``) after the last stored frame.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium's convention)

    def __init__(
        self,
        reset_frame: np.ndarray,
        frames: Sequence[np.ndarray] | np.ndarray,
        lives: np.ndarray | None = None,
        reset_lives: int = 3,
    ):
        reset_frame = np.asarray(reset_frame)
        if reset_frame.shape != SCREEN_SHAPE or reset_frame.dtype != np.uint8:
            raise InvadersError(
                f"the reset frame has shape {reset_frame.shape} {reset_frame.dtype}, "
                f"not {SCREEN_SHAPE} uint8"
            )
        self.observation_space = gym.spaces.Box(0, 255, SCREEN_SHAPE, dtype=np.uint8)
        self.action_space = gym.spaces.Discrete(len(ACTION_NAMES))
        self._frameskip = 1  # AtariPreprocessing checks the base env does not skip frames
        self.ale = _StoredScreens(self)
        self._reset_frame = reset_frame
        self._frames = frames
        self._lives = lives
        self._reset_lives = int(reset_lives)
        self._t = 0
        self._chunk_start = -1
        self._chunk: np.ndarray | None = None
        self.lives_now = self._reset_lives

    @property
    def current(self) -> np.ndarray:
        """The screen after the last ``step`` (the reset frame before the first)."""
        if self._t == 0:
            return self._reset_frame
        i = self._t - 1
        start = i - i % _READ_FRAMES
        if start != self._chunk_start:
            self._chunk = np.asarray(self._frames[start : start + _READ_FRAMES])
            self._chunk_start = start
        return self._chunk[i - start]

    def _info(self) -> dict[str, Any]:
        return {"lives": self.lives_now, "frame_number": self._t}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._t = 0
        self.lives_now = self._reset_lives
        return self._reset_frame, self._info()

    def step(self, action):
        if self._t >= len(self._frames):
            raise InvadersError("stepped past the last stored frame")
        self._t += 1
        if self._lives is not None:
            self.lives_now = int(self._lives[self._t - 1])
        return self.current, 0.0, False, self._t >= len(self._frames), self._info()


def frames_agent_observations(
    reset_frame: np.ndarray,
    frames: Sequence[np.ndarray] | np.ndarray,
    config: EnvConfig,
    *,
    final: bool = False,
) -> Iterator[np.ndarray]:
    """The observation before each agent step, from stored frames.

    Args:
        reset_frame: uint8 ``(210, 160, 3)``, the screen before frame 0.
        frames: ``(N, 210, 160, 3)`` uint8, the screen after each frame.
        config: the env config whose preprocessing to apply.
    Yields:
        uint8 ``(frame_stack, 84, 84)``, ``ceil(N / frame_skip)`` of them (the observation before
        step ``j`` has seen frames up to ``j * frame_skip - 1``); with ``final``, one more: the
        observation after the last step.
    """
    n = len(frames)
    env = wrap_agent_view(StoredFramesEnv(reset_frame, frames), config)
    try:
        obs, _ = env.reset()
        steps = -(-n // config.frame_skip)
        for j in range(steps):
            yield obs
            if j < steps - 1 or final:
                obs, *_ = env.step(0)
        if final:
            yield obs
    finally:
        env.close()
