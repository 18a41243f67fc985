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
from dataclasses import dataclass

import numpy as np

from collector.errors import InvadersError
from collector.settings import Settings, add_flags, option

#: The minimal Space Invaders action set, in ALE's order; index = the recorded action.
ACTION_NAMES: tuple[str, ...] = ("NOOP", "FIRE", "RIGHT", "LEFT", "RIGHTFIRE", "LEFTFIRE")
NOOP, FIRE, RIGHT, LEFT, RIGHTFIRE, LEFTFIRE = range(6)
SCREEN_SHAPE = (210, 160, 3)
#: emulator frames per second of game time (the NTSC Atari 2600): real-time play, replay and
#: clips run at it, and a recording's nominal ``time`` is ``frame / FRAME_RATE``
FRAME_RATE = 60.0
RAM_SIZE = 128


@dataclass(frozen=True)
class EnvConfig(Settings):
    """Everything that decides what the game and the agent's view are. Stored in every recording.

    Defaults follow thesis appendix B.1. Four fields are flags of the commands that play
    (:func:`add_env_options`); a bad value of any is one sentence (:mod:`collector.settings`).
    """

    env_id: str = option("ALE/SpaceInvaders-v5", "the ALE environment", nonempty=True, flag=False)
    repeat_action_probability: float = option(
        0.0,
        "sticky-action probability: the chance that the emulator repeats the previous action "
        "instead",
        minimum=0.0,
        below=1.0,
        flag="--sticky",
        metavar="P",
    )
    frame_skip: int = option(
        4, "emulator frames per agent step (the agent's action repeat)", minimum=1, maximum=64,
        flag=False,
    )  # fmt: skip
    #: A person's action may change only on frames ``t`` with ``t % decision_interval == 0``.
    decision_interval: int = option(
        4, "frames between action changes", minimum=1, maximum=64, flag="--decision-interval"
    )
    screen_size: int = option(84, "the agent view's side", minimum=1, maximum=1024, flag=False)
    grayscale: bool = option(True, "a grey agent view", flag=False)
    frame_stack: int = option(4, "agent frames stacked", minimum=1, maximum=64, flag=False)
    #: No-op starts (Machado et al. 2018; gymnasium's ``AtariPreprocessing(noop_max=)``): each
    #: episode begins with 1..noop_max NOOP frames after reset, a count drawn from its seed (see
    #: :func:`noop_start_frames`), so seeds give different games and replays stay exact. 0: none.
    noop_max: int = option(
        0,
        "no-op starts: each episode begins with 1..N NOOP frames, a count drawn from its seed "
        "(with sticky actions off, the seed changes nothing else)",
        minimum=0,
        maximum=100_000,
        flag="--noop-max",
    )
    #: Shaped reward for an agent step in which the game gave any positive reward (an alien hit).
    alien_reward: float = option(
        1.0, "shaped reward of a step that hits", minimum=-1e6, maximum=1e6, flag=False
    )
    #: Shaped reward for each life lost.
    life_loss_reward: float = option(
        -5.0, "shaped reward of a life lost", minimum=-1e6, maximum=1e6, flag=False
    )
    #: Emulator frames after which an episode is truncated (ALE v5 default: 30 min at 60 fps;
    #: at most ten hours).
    max_episode_frames: int = option(
        108_000,
        "truncate episodes after N frames",
        minimum=1,
        maximum=2_160_000,
        flag="--max-frames",
    )

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> EnvConfig:
        """Parse the JSON written by :meth:`to_json`; unknown or ill-typed fields are an error
        (``the env_config: frame_skip ...``, named as :mod:`collector.settings` names it)."""
        try:
            data = json.loads(text)
        except (json.JSONDecodeError, TypeError) as exc:
            raise InvadersError(f"the env_config is not valid JSON ({exc})") from None
        if not isinstance(data, dict):
            raise InvadersError("the env_config is not a JSON object")
        return cls.from_saved(data, "the env_config")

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


#: the fields of :class:`EnvConfig` that are flags (``--sticky``, ``--decision-interval``,
#: ``--max-frames``, ``--noop-max``), in the order they are listed
ENV_FLAGS = ("repeat_action_probability", "decision_interval", "max_episode_frames", "noop_max")


def add_env_options(p, suppress: bool = False) -> None:
    """The environment flags of a command that plays. With ``suppress``, a flag not given
    stays out of the namespace (so ``--resume`` can refuse one that is)."""
    add_flags(
        p,
        EnvConfig,
        "environment (recorded in the file or checkpoint)",
        only=ENV_FLAGS,
        suppress=suppress,
    )


def env_config_from(args, base: EnvConfig | None = None) -> EnvConfig:
    """``base`` (default: thesis B.1) with the environment flags given in ``args``."""
    return EnvConfig.from_flags(args, base or EnvConfig())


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
