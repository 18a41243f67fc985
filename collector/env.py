"""The one Space Invaders environment that every part of the project steps (thesis B.1).

Three views of the same emulator, all built from :func:`make_env`:

* :func:`make_env` - the base env, one emulator frame per step (``frameskip=1``).
* :func:`make_agent_env` - the agent's MDP: ``AtariPreprocessing(frame_skip=4, 84x84, grayscale)``
  + a 4-frame stack (uint8 ``(4, 84, 84)``) + the shaped reward.
* :class:`FrameStepper` - a person's view: one frame at a time, but the action may change only
  every ``decision_interval`` frames, so a recording is a trajectory of the agent's MDP.

:func:`make_vector_env` builds ``ale_py``'s native vector env with settings under which its
observations are byte-identical to :func:`make_agent_env` (tests prove it), for fast training;
:func:`make_agent_vector_env` adds the same shaped reward and Gymnasium's episode statistics, so
its rewards are the agent env's too.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import ale_py
import gymnasium as gym
import numpy as np
from gymnasium.vector import VectorWrapper
from gymnasium.wrappers import AtariPreprocessing, FrameStackObservation
from gymnasium.wrappers.vector import RecordEpisodeStatistics

from collector.errors import InvadersError

gym.register_envs(ale_py)
# ALE prints a banner on every ROM load; keep the CLI's output to what it says itself.
ale_py.ALEInterface.setLoggerMode(ale_py.LoggerMode.Error)

#: The minimal Space Invaders action set, in ALE's order; index = the recorded action.
ACTION_NAMES: tuple[str, ...] = ("NOOP", "FIRE", "RIGHT", "LEFT", "RIGHTFIRE", "LEFTFIRE")
NOOP, FIRE, RIGHT, LEFT, RIGHTFIRE, LEFTFIRE = range(6)
SCREEN_SHAPE = (210, 160, 3)
#: emulator frames per second of game time (the NTSC Atari 2600): real-time play, replay and
#: clips run at it, and a recording's nominal ``time`` is ``frame / FRAME_RATE``
FRAME_RATE = 60.0
RAM_SIZE = 128


_KIND_WORDS = {bool: "true or false", float: "a finite number", int: "an integer", str: "text"}
#: field -> (type, lowest, highest) for :class:`EnvConfig` (None: any value of the type).
_FIELD_RANGES: dict[str, tuple[type, Any, Any]] = {
    "env_id": (str, None, None),
    "repeat_action_probability": (float, 0.0, 1.0),
    "frame_skip": (int, 1, 64),
    "decision_interval": (int, 1, 64),
    "screen_size": (int, 1, 1024),
    "grayscale": (bool, None, None),
    "frame_stack": (int, 1, 64),
    "noop_max": (int, 0, 100_000),
    "alien_reward": (float, -1e6, 1e6),
    "life_loss_reward": (float, -1e6, 1e6),
    # ten hours at 60 frames/s; ALE v5's default is 30 minutes
    "max_episode_frames": (int, 1, 2_160_000),
}


@dataclass(frozen=True)
class EnvConfig:
    """Everything that decides what the game and the agent's view are. Stored in every recording.

    Defaults follow thesis appendix B.1.
    """

    env_id: str = "ALE/SpaceInvaders-v5"
    #: Sticky actions: chance that the emulator repeats the previous action instead.
    repeat_action_probability: float = 0.0
    #: Emulator frames per agent step (the agent's action repeat).
    frame_skip: int = 4
    #: A person's action may change only on frames ``t`` with ``t % decision_interval == 0``.
    decision_interval: int = 4
    screen_size: int = 84
    grayscale: bool = True
    frame_stack: int = 4
    #: Random no-op steps at reset. 0 keeps replays exact and matches the vector env.
    noop_max: int = 0
    #: Shaped reward for an agent step in which the game gave any positive reward (an alien hit).
    alien_reward: float = 1.0
    #: Shaped reward for each life lost.
    life_loss_reward: float = -5.0
    #: Emulator frames after which an episode is truncated (ALE v5 default: 30 min at 60 fps).
    max_episode_frames: int = 108_000

    def __post_init__(self) -> None:
        # Every field is type- and range-checked: an env_config comes from files and flags.
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            kind, lo, hi = _FIELD_RANGES[f.name]
            if kind is bool:
                ok = isinstance(value, bool)
            elif kind is float:
                ok = isinstance(value, int | float) and not isinstance(value, bool)
                ok = ok and math.isfinite(value)
            else:
                ok = isinstance(value, kind) and not isinstance(value, bool)
            if not ok:
                raise InvadersError(
                    f"the env_config field {f.name} must be {_KIND_WORDS[kind]}, not {value!r}"
                )
            if kind is str and not value:
                raise InvadersError(f"the env_config field {f.name} must not be empty")
            if lo is not None and not lo <= value <= hi:
                raise InvadersError(
                    f"the env_config field {f.name} must be between {lo} and {hi}, not {value!r}"
                )
        if not self.repeat_action_probability < 1.0:
            raise InvadersError(
                f"repeat_action_probability must be in [0, 1), not {self.repeat_action_probability}"
            )

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> EnvConfig:
        """Parse the JSON written by :meth:`to_json`; unknown or ill-typed fields are an error."""
        try:
            data = json.loads(text)
        except (json.JSONDecodeError, TypeError) as exc:
            raise InvadersError(f"the env_config is not valid JSON ({exc})") from None
        if not isinstance(data, dict):
            raise InvadersError("the env_config is not a JSON object")
        known = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise InvadersError(
                f"the env_config has fields this version does not know: {', '.join(unknown)}"
            )
        return cls(**data)

    @property
    def game(self) -> str:
        """ALE's ROM name, e.g. ``space_invaders``."""
        try:
            return gym.spec(self.env_id).kwargs["game"]
        except gym.error.Error as exc:
            raise InvadersError(f"unknown environment id {self.env_id!r} ({exc})") from None

    @property
    def agent_obs_shape(self) -> tuple[int, int, int]:
        if not self.grayscale:
            raise InvadersError("only grayscale agent observations are supported")
        return (self.frame_stack, self.screen_size, self.screen_size)


def check_recordable(config: EnvConfig, where: str) -> EnvConfig:
    """Refuse an env whose recordings would not be trajectories of the agent's MDP: a person's
    action may change only where an agent step begins, so the decision interval must be a
    whole number of agent steps (``frame_skip``, the project's own recordings: 4 and 4), or 1,
    the documented path of the imports (frame-by-frame actions of other recorders, whose
    agent view takes each step's first action). Checked where recordings are written and
    read."""
    k, d = config.frame_skip, config.decision_interval
    if d != 1 and d % k:
        raise InvadersError(
            f"{where}: a decision interval of {d} frames is not a whole number of agent steps "
            f"of {k} frames, so its episodes would not be trajectories of the agent's MDP"
        )
    return config


def make_env(config: EnvConfig, render_mode: str | None = None) -> gym.Env:
    """The base env: one emulator frame per ``step``, RGB ``(210, 160, 3)`` observations."""
    return gym.make(
        config.env_id,
        frameskip=1,
        repeat_action_probability=config.repeat_action_probability,
        full_action_space=False,
        max_num_frames_per_episode=config.max_episode_frames,
        render_mode=render_mode,
    )


def shaped_rewards(
    raw_rewards: np.ndarray, lives_lost: np.ndarray, config: EnvConfig
) -> np.ndarray:
    """Thesis B.1 reward for agent steps: ``alien_reward`` if the step's game reward is positive,
    plus ``life_loss_reward`` per life lost in the step.

    Args:
        raw_rewards: game reward summed over each agent step, shape ``(T,)``.
        lives_lost: lives lost during each agent step (>= 0), shape ``(T,)``.
    Returns:
        float32 shaped rewards, shape ``(T,)``.
    """
    raw = np.asarray(raw_rewards)
    lost = np.maximum(np.asarray(lives_lost), 0)
    return (config.alien_reward * (raw > 0) + config.life_loss_reward * lost).astype(np.float32)


class ShapedReward(gym.Wrapper):
    """Replaces the game reward by :func:`shaped_rewards`.

    The game's own reward for the step is kept in ``info["raw_reward"]``.
    """

    def __init__(self, env: gym.Env, config: EnvConfig):
        super().__init__(env)
        self._config = config
        self._lives = 0

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        self._lives = int(info["lives"])
        return obs, info

    def step(self, action):
        obs, raw, terminated, truncated, info = self.env.step(action)
        lives = int(info["lives"])
        shaped = shaped_rewards(np.array([raw]), np.array([self._lives - lives]), self._config)
        self._lives = lives
        info["raw_reward"] = float(raw)
        return obs, float(shaped[0]), terminated, truncated, info


def make_agent_env(
    config: EnvConfig,
    render_mode: str | None = None,
    frame_wrapper: Callable[[gym.Env], gym.Env] | None = None,
) -> gym.Env:
    """The agent's MDP: uint8 observations ``(frame_stack, 84, 84)``, shaped reward, 6 actions.

    ``frame_wrapper`` wraps the base env beneath the preprocessing, where it sees every emulator
    frame (``collector.recorder.FrameRecording`` records an agent's episodes that way).
    """
    base = make_env(config, render_mode)
    return wrap_agent_view(frame_wrapper(base) if frame_wrapper else base, config)


def wrap_agent_view(base: gym.Env, config: EnvConfig) -> gym.Env:
    """The agent's preprocessing, frame stack and shaped reward over a one-frame-per-step env.

    The one copy of the agent's preprocessing: :func:`make_agent_env` puts it over the emulator,
    :mod:`collector.frames_view` over stored RGB frames.
    """
    env = AtariPreprocessing(
        base,
        noop_max=config.noop_max,
        frame_skip=config.frame_skip,
        screen_size=config.screen_size,
        terminal_on_life_loss=False,
        grayscale_obs=config.grayscale,
        scale_obs=False,
    )
    env = FrameStackObservation(env, config.frame_stack, padding_type="zero")
    return ShapedReward(env, config)


def make_vector_env(
    config: EnvConfig, num_envs: int, **overrides: Any
) -> ale_py.vector_env.AtariVectorEnv:
    """ALE's native vector env with settings matching :func:`make_agent_env` byte for byte.

    Its rewards are raw game rewards (no clipping) and ``info["lives"]`` is given, so apply
    :func:`shaped_rewards` to them. Observations match the agent view only with sticky actions off
    (the vector env draws its sticky-action randomness from other streams).
    """
    kwargs: dict[str, Any] = dict(
        max_num_frames_per_episode=config.max_episode_frames,
        repeat_action_probability=config.repeat_action_probability,
        full_action_space=False,
        img_height=config.screen_size,
        img_width=config.screen_size,
        grayscale=config.grayscale,
        stack_num=config.frame_stack,
        frameskip=config.frame_skip,
        maxpool=True,
        noop_max=config.noop_max,
        episodic_life=False,
        reward_clipping=False,
        use_fire_reset=False,
    )
    kwargs.update(overrides)
    return ale_py.vector_env.AtariVectorEnv(config.game, num_envs, **kwargs)


class ShapedRewardVector(VectorWrapper):
    """:class:`ShapedReward` for a vector env with next-step autoreset: the same
    :func:`shaped_rewards`, and 0 on the step that only resets an ended episode.

    The game's own rewards are kept in ``info["raw_reward"]`` (float64 ``(N,)``).
    """

    def __init__(self, env, config: EnvConfig):
        super().__init__(env)
        self._config = config
        self._lives = np.zeros(self.num_envs, dtype=np.int64)
        self._resetting = np.zeros(self.num_envs, dtype=bool)

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        self._lives = np.asarray(info["lives"], dtype=np.int64)
        self._resetting[:] = False
        return obs, info

    def step(self, actions):
        obs, raw, terminated, truncated, info = self.env.step(actions)
        lives = np.asarray(info["lives"], dtype=np.int64)
        shaped = shaped_rewards(raw, self._lives - lives, self._config)
        shaped[self._resetting] = 0.0
        self._lives, self._resetting = lives, terminated | truncated
        info["raw_reward"] = np.asarray(raw, dtype=np.float64)
        return obs, shaped, terminated, truncated, info


def make_agent_vector_env(config: EnvConfig, num_envs: int, history: int = 20) -> VectorWrapper:
    """:func:`make_vector_env` with the shaped reward of :func:`make_agent_env` (rewards float32
    ``(N,)``, the game's in ``info["raw_reward"]``) and Gymnasium's episode statistics.

    The returned wrapper's ``return_queue`` / ``length_queue`` hold the shaped return and the
    length (agent steps) of the last ``history`` episodes; ``game_scores`` is the
    ``return_queue`` of the game score under it.
    """
    base = make_vector_env(config, num_envs)
    base.metadata.setdefault("autoreset_mode", gym.vector.AutoresetMode.NEXT_STEP)
    game = RecordEpisodeStatistics(base, buffer_length=history, stats_key="game_episode")
    env = RecordEpisodeStatistics(
        ShapedRewardVector(game, config), buffer_length=history, stats_key="episode"
    )
    env.game_scores = game.return_queue
    return env


@functools.cache
def rom_md5(game: str = "space_invaders") -> str:
    """md5 of the ROM file that ale-py loads for ``game``."""
    from ale_py import roms

    with open(roms.get_rom_path(game), "rb") as f:
        return hashlib.md5(f.read()).hexdigest()


def screen_hash(screen: np.ndarray) -> bytes:
    """16-byte blake2b digest of an RGB screen ``(210, 160, 3)`` uint8 (the replay checkpoints)."""
    return hashlib.blake2b(np.ascontiguousarray(screen).data, digest_size=16).digest()


class FrameStepper:
    """Steps the base env one emulator frame at a time, as a person plays it.

    The action can change only on *decision frames* (``t % decision_interval == 0``, ``t`` counted
    from the episode's reset); in between, the last decision's action is repeated. So with
    ``decision_interval == frame_skip`` a frame-by-frame trajectory is exactly a trajectory of
    :func:`make_agent_env`'s MDP.

    Steps ALE directly (``ale.act``), which is what ``AtariEnv.step`` does for ``frameskip=1``
    minus building an observation and info dict each frame; replay runs near raw emulator speed.

    After :meth:`step`, ``ram`` holds the RAM and :meth:`screen` the RGB screen after that frame.
    """

    def __init__(self, config: EnvConfig):
        self.config = config
        self.env = make_env(config)
        self.ale = self.env.unwrapped.ale
        self._action_set = self.ale.getMinimalActionSet()
        if len(self._action_set) != len(ACTION_NAMES):
            raise InvadersError(
                f"{config.env_id} has {len(self._action_set)} actions, expected {len(ACTION_NAMES)}"
            )
        self.ram = np.zeros(RAM_SIZE, dtype=np.uint8)
        self._screen = np.zeros(SCREEN_SHAPE, dtype=np.uint8)
        self.t = 0
        self.action = NOOP
        self.lives = 0

    @property
    def at_decision(self) -> bool:
        """True when the next frame may take a new action."""
        return self.t % self.config.decision_interval == 0

    def reset(self, seed: int) -> None:
        self.env.reset(seed=int(seed))
        self.t = 0
        self.action = NOOP
        self.lives = self.ale.lives()
        self.ale.getRAM(self.ram)

    def step(self, requested_action: int) -> tuple[int, bool, bool]:
        """Advance one frame. ``requested_action`` takes effect only on a decision frame.

        Args:
            requested_action: index into :data:`ACTION_NAMES`.
        Returns:
            ``(game_reward, terminated, truncated)``; the applied action is ``self.action``.
        """
        if self.at_decision:
            if not 0 <= requested_action < len(self._action_set):
                raise InvadersError(
                    f"action {requested_action} is outside the {len(ACTION_NAMES)}-action set"
                )
            self.action = int(requested_action)
        reward = self.ale.act(self._action_set[self.action])
        self.t += 1
        self.lives = self.ale.lives()
        self.ale.getRAM(self.ram)
        return reward, self.ale.game_over(with_truncation=False), self.ale.game_truncated()

    @property
    def frame_number(self) -> int:
        """Frames since the episode's reset (ALE's episode frame number)."""
        return self.ale.getEpisodeFrameNumber()

    def screen(self) -> np.ndarray:
        """The current RGB screen ``(210, 160, 3)`` uint8, in a buffer reused by the next call."""
        self.ale.getScreenRGB(self._screen)
        return self._screen

    def close(self) -> None:
        self.env.close()
