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

import os
from collections.abc import Callable
from typing import Any

import ale_py
import gymnasium as gym
import numpy as np
from gymnasium.vector import VectorWrapper
from gymnasium.wrappers import AtariPreprocessing, FrameStackObservation
from gymnasium.wrappers.vector import RecordEpisodeStatistics

from collector.env_config import (  # noqa: F401 - re-exported: the one place for these
    ACTION_NAMES,
    FIRE,
    FRAME_RATE,
    LEFT,
    LEFTFIRE,
    NOOP,
    RAM_SIZE,
    RIGHT,
    RIGHTFIRE,
    SCREEN_SHAPE,
    EnvConfig,
    check_recordable,
    noop_start_frames,
    rom_md5,
    screen_hash,
    shaped_rewards,
)
from collector.errors import InvadersError
from collector.objects import OBJECT_KINDS, ObjectHistory, is_objects, kind_shape, step_vectors

gym.register_envs(ale_py)
# ALE prints a banner on every ROM load; keep the CLI's output to what it says itself.
ale_py.ALEInterface.setLoggerMode(ale_py.LoggerMode.Error)


def make_env(config: EnvConfig, render_mode: str | None = None, obs_type: str = "rgb") -> gym.Env:
    """The base env: one emulator frame per ``step``, RGB ``(210, 160, 3)`` observations
    (``obs_type="ram"``: the 128-byte RAM, which spares reading out the screen each frame).

    With ``config.noop_max`` > 0 every reset includes the episode's no-op start frames.
    """
    env = gym.make(
        config.env_id,
        obs_type=obs_type,
        frameskip=1,
        repeat_action_probability=config.repeat_action_probability,
        full_action_space=False,
        max_num_frames_per_episode=config.max_episode_frames,
        render_mode=render_mode,
    )
    return NoopStarts(env, config.noop_max) if config.noop_max else env


class NoopStarts(gym.Wrapper):
    """Every ``reset(seed=s)`` also plays :func:`noop_start_frames` (s) NOOP frames: the episode
    (and its recording, which starts after reset) begins there. It lies beneath every other
    wrapper and :class:`FrameStepper`, so all of them see the same start. With sticky actions
    off, Space Invaders' reset ignores the seed; no-op starts are what makes seeds differ."""

    def __init__(self, env: gym.Env, noop_max: int):
        super().__init__(env)
        self.noop_max = noop_max

    def reset(self, *, seed: int | None = None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        if seed is None:  # an unseeded reset: the env's own generator, as gymnasium does
            count = int(self.env.unwrapped.np_random.integers(1, self.noop_max + 1))
        else:
            count = noop_start_frames(seed, self.noop_max)
        for _ in range(count):
            obs, _, terminated, truncated, step_info = self.env.step(NOOP)
            info.update(step_info)
            if terminated or truncated:  # only with a huge noop_max: start over without them
                return self.env.reset(seed=seed, options=options)
        return obs, info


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
    observation: str = "pixels",
) -> gym.Env:
    """The agent's MDP: uint8 observations ``(frame_stack, 84, 84)``, shaped reward, 6 actions.

    ``frame_wrapper`` wraps the base env beneath the preprocessing, where it sees every emulator
    frame (``collector.recorder.FrameRecording`` records an agent's episodes that way).
    ``observation="objects"``: the same MDP seen as float32 object vectors read from RAM
    (:class:`ObjectObservation`, :mod:`collector.objects`) instead of pixels;
    ``"objects-action"``: those and the one-hot of the action stepped before.
    """
    check_observation(observation)
    if is_objects(observation):
        # Without a frame wrapper or a window nobody needs the screen: read the RAM only.
        plain = frame_wrapper is None and render_mode is None
        base = make_env(config, render_mode, obs_type="ram" if plain else "rgb")
        base = frame_wrapper(base) if frame_wrapper else base
        return ShapedReward(
            ObjectObservation(base, config, direct=plain, observation=observation), config
        )
    base = make_env(config, render_mode)
    return wrap_agent_view(frame_wrapper(base) if frame_wrapper else base, config)


#: The agent's observation kinds: the thesis's pixels (the default), or objects from RAM (alone,
#: or with the previous action: docs/objects.md).
OBSERVATIONS = ("pixels", *OBJECT_KINDS)


def check_observation(observation: str) -> None:
    """Refuses an observation kind other than :data:`OBSERVATIONS` in one sentence."""
    if observation not in OBSERVATIONS:
        raise InvadersError(
            f"the observation {observation!r} is not one of {', '.join(OBSERVATIONS)}"
        )


def observation_shape(config: EnvConfig, observation: str = "pixels") -> tuple[int, ...]:
    """One agent observation's shape: ``config.agent_obs_shape`` (uint8 pixels) or
    :func:`collector.objects.kind_shape` (float32 objects, with or without the action)."""
    check_observation(observation)
    return kind_shape(observation) if is_objects(observation) else config.agent_obs_shape


class ObjectObservation(gym.Wrapper):
    """The agent's step over a one-frame-per-step env, seen as objects read from RAM.

    A step plays ``frame_skip`` frames with one action under ``AtariPreprocessing``'s rules
    (rewards summed, stopping at the frame that ends the episode), so episodes, rewards and
    ``info`` are the pixel agent env's; the observation is
    :class:`collector.objects.ObjectHistory` of the RAM after the step's last frame (for
    ``observation="objects-action"`` with the one-hot of the action it stepped; zeros after a
    reset).
    """

    def __init__(
        self, env: gym.Env, config: EnvConfig, direct: bool = False, observation: str = "objects"
    ):
        super().__init__(env)
        self.observation_space = gym.spaces.Box(0.0, 1.0, kind_shape(observation), dtype=np.float32)
        self._frame_skip = config.frame_skip
        #: step the emulator itself: only where no wrapper beneath needs to see each frame
        self._direct = direct
        self._action_set = env.unwrapped._action_set
        self._ale = env.unwrapped.ale
        #: the RAM after the last frame played
        self.ram = np.zeros(RAM_SIZE, dtype=np.uint8)
        self._history = ObjectHistory(observation=observation)

    def reset(self, **kwargs: Any):
        _, info = self.env.reset(**kwargs)
        self._ale.getRAM(self.ram)
        return self._history.reset(self.ram), info

    def step(self, action):
        total, terminated, truncated, info = self.play(action)
        return self._history.push(self.ram, int(action)), total, terminated, truncated, info

    def play(self, action) -> tuple[float, bool, bool, dict[str, Any]]:
        """The step's frames without the observation: ``(game reward, terminated, truncated,
        info)``, the RAM after the last frame left in :attr:`ram` (:class:`ObjectVectorEnv`
        computes the vectors of all its envs at once)."""
        if self._direct:
            return self._play_emulator(action)
        total, terminated, truncated, info = 0.0, False, False, {}
        for _ in range(self._frame_skip):
            _, reward, terminated, truncated, info = self.env.step(action)
            total += reward
            if terminated or truncated:
                break
        self._ale.getRAM(self.ram)
        return total, terminated, truncated, info

    def _play_emulator(self, action) -> tuple[float, bool, bool, dict[str, Any]]:
        """:meth:`play` straight on the emulator: what ``AtariEnv.step`` does for each frame
        (``frameskip=1``), minus reading its observation and building its info per frame."""
        ale, total = self._ale, 0.0
        button = self._action_set[action]
        for _ in range(self._frame_skip):
            total += ale.act(button, 1.0)
            terminated = ale.game_over(with_truncation=False)
            truncated = ale.game_truncated()
            if terminated or truncated:
                break
        ale.getRAM(self.ram)
        info = {
            "lives": ale.lives(),
            "episode_frame_number": ale.getEpisodeFrameNumber(),
            "frame_number": ale.getFrameNumber(),
        }
        return total, terminated, truncated, info


def wrap_agent_view(base: gym.Env, config: EnvConfig) -> gym.Env:
    """The agent's preprocessing, frame stack and shaped reward over a one-frame-per-step env.

    The one copy of the agent's preprocessing: :func:`make_agent_env` puts it over the emulator,
    :mod:`collector.frames_view` over stored RGB frames.
    """
    env = AtariPreprocessing(
        base,
        noop_max=0,  # the no-op starts are the base env's (make_env), derived from the seed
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
    and no no-op starts (the vector env draws its sticky actions and its no-op counts from its own
    streams, which suits training but not replay).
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


def make_agent_vector_env(
    config: EnvConfig, num_envs: int, history: int = 20, observation: str = "pixels"
) -> VectorWrapper:
    """:func:`make_vector_env` with the shaped reward of :func:`make_agent_env` (rewards float32
    ``(N,)``, the game's in ``info["raw_reward"]``) and Gymnasium's episode statistics.

    The returned wrapper's ``return_queue`` / ``length_queue`` hold the shaped return and the
    length (agent steps) of the last ``history`` episodes; ``game_scores`` is the
    ``return_queue`` of the game score under it. ``observation="objects"``: the same over
    :class:`ObjectVectorEnv` (ALE's native vector env gives no RAM), float32 observations;
    ``"objects-action"`` the same with the previous action.
    """
    check_observation(observation)
    if is_objects(observation):
        base = ObjectVectorEnv(config, num_envs, observation=observation)
    else:
        base = make_vector_env(config, num_envs)
    base.metadata.setdefault("autoreset_mode", gym.vector.AutoresetMode.NEXT_STEP)
    game = RecordEpisodeStatistics(base, buffer_length=history, stats_key="game_episode")
    env = RecordEpisodeStatistics(
        ShapedRewardVector(game, config), buffer_length=history, stats_key="episode"
    )
    env.game_scores = game.return_queue
    return env


class ObjectVectorEnv(gym.vector.VectorEnv):
    """``N`` object-observation agent envs stepped as one vector env, for training.

    Each env is :class:`ObjectObservation` over :func:`make_env` (RAM observations, no screen
    read out), so its episodes are :func:`make_agent_env`'s with ``observation="objects"``;
    rewards are the game's (put :class:`ShapedRewardVector` over it), ``info["lives"]`` is
    given, and an ended episode resets on the next step, ignoring that step's action (ALE's
    native vector env's rule). ``reset(seed=s)`` seeds env ``i`` with ``s + i``; later resets
    draw their no-op starts from each env's own generator. The envs step on a few threads:
    the emulator releases the GIL while it runs, so two cores step about twice as fast.
    ``observation="objects-action"``: each step's vector also holds the one-hot of the action
    the env stepped (zeros on a reset, whose action is ignored), as :class:`ObjectObservation`.
    """

    metadata = {"autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP}  # noqa: RUF012

    def __init__(
        self,
        config: EnvConfig,
        num_envs: int,
        threads: int | None = None,
        observation: str = "objects",
    ):
        from concurrent.futures import ThreadPoolExecutor

        if num_envs < 1:
            raise InvadersError(f"a vector env needs at least one env, not {num_envs}")
        self.num_envs = num_envs
        self.envs = [
            ObjectObservation(
                make_env(config, obs_type="ram"), config, direct=True, observation=observation
            )
            for _ in range(num_envs)
        ]
        self._observation = observation
        self.single_observation_space = self.envs[0].observation_space
        self.single_action_space = self.envs[0].action_space
        self.observation_space = gym.vector.utils.batch_space(
            self.single_observation_space, num_envs
        )
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self._obs = np.zeros((num_envs, *kind_shape(observation)), dtype=np.float32)
        self._lives = np.zeros(num_envs, dtype=np.int64)
        self._ended = np.zeros(num_envs, dtype=bool)
        workers = threads or min(num_envs, os.cpu_count() or 1)
        self._pool = ThreadPoolExecutor(workers) if workers > 1 else None

    def _map(self, fn, *args):
        if self._pool is None:
            return list(map(fn, *args))
        return list(self._pool.map(fn, *args))

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        def one(i: int):
            _, info = self.envs[i].reset(seed=None if seed is None else seed + i)
            self._lives[i] = info["lives"]

        self._map(one, range(self.num_envs))
        self._ended[:] = False
        self._obs[:] = 0.0
        restarted = np.ones(self.num_envs, dtype=bool)
        return self._observe(restarted, None), {"lives": self._lives.copy()}

    def step(self, actions):
        actions = np.asarray(actions)
        rewards = np.zeros(self.num_envs, dtype=np.float64)
        terminated = np.zeros(self.num_envs, dtype=bool)
        truncated = np.zeros(self.num_envs, dtype=bool)
        restarted = self._ended.copy()

        def one(i: int, action) -> None:
            if restarted[i]:
                _, info = self.envs[i].reset()
            else:
                rewards[i], terminated[i], truncated[i], info = self.envs[i].play(int(action))
            self._lives[i] = info["lives"]

        self._map(one, range(self.num_envs), actions)
        self._ended = terminated | truncated
        obs = self._observe(restarted, actions)
        return obs, rewards, terminated, truncated, {"lives": self._lives.copy()}

    def _observe(self, restarted: np.ndarray, actions: np.ndarray | None) -> np.ndarray:
        """Every env's observation after its RAM changed: one :func:`step_vectors` call for
        all of them, the history shifted as :class:`collector.objects.ObjectHistory` shifts it
        (an env that restarted begins from zeros, its previous action none)."""
        rams = np.stack([env.ram for env in self.envs])
        self._obs[restarted] = 0.0
        self._obs[:, :-1] = self._obs[:, 1:]
        stepped = np.full(self.num_envs, -1, np.int64)  # a restarted env's: none
        if actions is not None:
            stepped = np.where(restarted, -1, np.asarray(actions, dtype=np.int64))
        self._obs[:, -1] = step_vectors(rams, stepped, self._observation)
        return self._obs.copy()

    def close_extras(self, **kwargs: Any) -> None:
        if self._pool is not None:
            self._pool.shutdown()
        for env in self.envs:
            env.close()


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
        #: Asked first by :meth:`reset`: ``start_states(seed)`` is the game's start made
        #: elsewhere (a checked :class:`collector.start_states.StartState`: what ``reset(seed)``
        #: leaves, the emulator's generator included), restored instead of loading the ROM; or
        #: None: reset as usual. A server's worker sets it, so that no ROM loads on its loop.
        self.start_states: Callable[[int], Any] | None = None
        #: Called by :meth:`close` instead of closing the emulator (a worker's spares take it).
        self.keeper: Callable[[FrameStepper], None] | None = None
        self._start: Any = None  # the restored start, whose screen the emulator does not hold

    @property
    def at_decision(self) -> bool:
        """True when the next frame may take a new action."""
        return self.t % self.config.decision_interval == 0

    def reset(self, seed: int) -> None:
        start = None if self.start_states is None else self.start_states(int(seed))
        if start is None:
            self.env.reset(seed=int(seed))
        else:  # ~0.1 ms: the state reset(seed) leaves (what this emulator played is overwritten)
            if self.config.repeat_action_probability > 0:
                # A state leaves out the last action, which a sticky action repeats: a reset
                # (~7 ms, no ROM load) makes it NOOP, as after reset(seed)'s no-op starts.
                self.ale.reset_game()
            self.ale.restoreState(start.emulator)
        self._start = start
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
        if self.at_restored_start:  # a state restored leaves the emulator's frame buffer
            self._screen[...] = self._start.rgb
        else:
            self.ale.getScreenRGB(self._screen)
        return self._screen

    @property
    def at_restored_start(self) -> bool:
        """Whether the screen now is a restored start's (not in the emulator's frame buffer)."""
        return self.t == 0 and self._start is not None

    def screen_indices(self, out: np.ndarray) -> np.ndarray:
        """The current screen as ALE palette indices ``(210, 160)`` uint8, into ``out``."""
        if self.at_restored_start:
            out[...] = self._start.indices
        else:
            self.ale.getScreen(out)
        return out

    def close(self) -> None:
        if self.keeper is not None:
            self.keeper(self)
        else:
            self.env.close()
