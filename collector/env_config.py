"""The environment's settings and the facts a recording needs about the game, without the
emulator: :class:`EnvConfig` (thesis B.1), the action set, the frame rate, the shaped reward's
formula, the no-op start count and the screen hash. Reading the recording format imports only
this; :mod:`collector.env` (which re-exports it) builds the environments themselves.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from collector.errors import InvadersError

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
    #: No-op starts (Machado et al. 2018; gymnasium's ``AtariPreprocessing(noop_max=)``): each
    #: episode begins with 1..noop_max NOOP frames after reset, a count drawn from its seed (see
    #: :func:`noop_start_frames`), so seeds give different games and replays stay exact. 0: none.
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
        import ale_py  # the emulator's registry, only when a ROM is named
        import gymnasium as gym

        gym.register_envs(ale_py)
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


#: mixed into the no-op count's generator, so its stream is not a copy of another seeded by the
#: same episode seed
_NOOP_STREAM = 0x6E6F6F70


def noop_start_frames(seed: int, noop_max: int) -> int:
    """NOOP frames the episode of ``seed`` begins with: 0 if ``noop_max`` is 0, else one of
    1..``noop_max`` (as gymnasium's ``AtariPreprocessing``), drawn from a generator seeded by
    the seed alone, so that recording, replay and the agent view all start the same game."""
    if noop_max <= 0:
        return 0
    return int(np.random.default_rng([int(seed), _NOOP_STREAM]).integers(1, noop_max + 1))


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


@functools.cache
def rom_md5(game: str = "space_invaders") -> str:
    """md5 of the ROM file that ale-py loads for ``game``."""
    from ale_py import roms

    with open(roms.get_rom_path(game), "rb") as f:
        return hashlib.md5(f.read()).hexdigest()


def screen_hash(screen: np.ndarray) -> bytes:
    """16-byte blake2b digest of an RGB screen ``(210, 160, 3)`` uint8 (the replay checkpoints)."""
    return hashlib.blake2b(np.ascontiguousarray(screen).data, digest_size=16).digest()
