"""Scripted "baseline" players (thesis 3.2) with dataset noise (3.3).

They act on the agent's timescale (one decision per ``decision_interval`` frames) and are
recorded through exactly the same code as a person (``source = scripted:<name>``).

The thesis's automata count steps from the start of each life. These steer by the ship's x
position in RAM instead, which gives the same behaviour without noise and keeps the ship on its
track when epsilon-noise actions push it off (so the noise stays noise, not drift).
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from collector.env import ACTION_NAMES, FIRE, LEFT, NOOP, RIGHT, EnvConfig
from collector.errors import InvadersError
from collector.recorder import EpisodeRecorder, Pacer
from collector.recording import RecordingWriter
from collector.schema import check_seed, make_header

#: RAM address of the player's ship x position (35 at spawn, 35..117).
RAM_PLAYER_X = 28
#: Ship x at which the ship sits under the middle shield.
MIDDLE_SHIELD_X = 75
#: How far left of the shield ``shield_shoot`` steps out to fire.
SHOOT_OFFSET = 12


class ScriptedPolicy:
    """A hard-coded player. ``act`` is called once per agent step."""

    name = "scripted"

    def reset(self) -> None:
        """Start of an episode."""

    def act(self, ram: np.ndarray, lives: int, rng: np.random.Generator) -> int:
        raise NotImplementedError


class RandomPolicy(ScriptedPolicy):
    name = "random"

    def act(self, ram, lives, rng):
        return int(rng.integers(len(ACTION_NAMES)))


class MoveToShield(ScriptedPolicy):
    """Move right until under the middle shield, then stay there without shooting (thesis 3.2)."""

    name = "move_to_shield"

    def act(self, ram, lives, rng):
        x = int(ram[RAM_PLAYER_X])
        if x < MIDDLE_SHIELD_X:
            return RIGHT
        if x > MIDDLE_SHIELD_X + 1:
            return LEFT
        return NOOP


class ShieldShoot(ScriptedPolicy):
    """Move to the middle shield; then forever: step left out of its cover, fire, and move back
    right under it (thesis 3.2). Starts over after each life lost."""

    name = "shield_shoot"

    def reset(self) -> None:
        self.phase = "approach"
        self.lives = None

    def act(self, ram, lives, rng):
        x = int(ram[RAM_PLAYER_X])
        if self.lives is not None and lives < self.lives:
            self.phase = "approach"
        self.lives = lives
        if self.phase == "approach":
            if x < MIDDLE_SHIELD_X:
                return RIGHT
            self.phase = "out"
        if self.phase == "out":
            if x > MIDDLE_SHIELD_X - SHOOT_OFFSET:
                return LEFT
            self.phase = "fire"
        if self.phase == "fire":
            self.phase = "back"
            return FIRE
        if x < MIDDLE_SHIELD_X:
            return RIGHT
        self.phase = "out"
        return LEFT


POLICIES: dict[str, Callable[[], ScriptedPolicy]] = {
    p.name: p for p in (MoveToShield, ShieldShoot, RandomPolicy)
}


class EpsilonNoise(ScriptedPolicy):
    """With probability ``epsilon`` take a uniformly random action instead (thesis 3.3).

    The wrapped policy still sees every step, so its state machine runs on regardless.
    """

    def __init__(self, policy: ScriptedPolicy, epsilon: float):
        if not 0.0 <= epsilon <= 1.0:
            raise InvadersError(f"epsilon must be between 0 and 1, not {epsilon}")
        self.policy, self.epsilon = policy, epsilon
        self.name = policy.name

    def reset(self) -> None:
        self.policy.reset()

    def act(self, ram, lives, rng):
        action = self.policy.act(ram, lives, rng)
        if self.epsilon and rng.random() < self.epsilon:
            return int(rng.integers(len(ACTION_NAMES)))
        return action


def make_policy(name: str, epsilon: float = 0.0) -> ScriptedPolicy:
    try:
        policy = POLICIES[name]()
    except KeyError:
        raise InvadersError(
            f"unknown scripted policy {name!r}; choose one of {', '.join(POLICIES)}"
        ) from None
    return EpsilonNoise(policy, epsilon)


@dataclass(frozen=True)
class ScriptedEpisode:
    index: int
    seed: int
    score: int
    frames: int
    terminated: bool


NOMINAL_FPS = 60.0


def record_scripted(
    policy_name: str,
    out: str,
    *,
    episodes: int,
    epsilon: float = 0.0,
    seed: int = 0,
    config: EnvConfig | None = None,
    store_frames: bool = True,
    overwrite: bool = False,
    fps: float | None = None,
    on_episode: Callable[[ScriptedEpisode], None] | None = None,
) -> list[ScriptedEpisode]:
    """Play ``episodes`` episodes with a scripted policy and record them to ``out``.

    Episode ``i`` uses game seed ``seed + i`` and noise RNG ``default_rng([seed, i])``, so any
    episode can be reproduced alone. ``fps`` paces the game like a person playing (``time`` is
    then wall-clock); unpaced, ``time`` is the nominal ``frame / 60``.
    """
    if episodes < 1:
        raise InvadersError(f"--episodes must be at least 1, not {episodes}")
    if fps is not None and fps <= 0:
        raise InvadersError(f"--fps must be positive, not {fps}")
    check_seed(seed, "--seed")
    check_seed(seed + episodes - 1, "last episode's seed (--seed + --episodes - 1)")
    config = config or EnvConfig()
    policy = make_policy(policy_name, epsilon)
    header = make_header(config, f"scripted:{policy.name}", player=policy.name)
    header["epsilon"] = float(epsilon)
    header["base_seed"] = int(seed)
    done: list[ScriptedEpisode] = []
    writer = RecordingWriter(out, header, store_frames=store_frames, overwrite=overwrite)
    recorder = EpisodeRecorder(writer)
    try:
        with writer:
            for i in range(episodes):
                ep_seed = seed + i
                rng = np.random.default_rng([seed, i])
                policy.reset()
                index = recorder.begin(ep_seed)
                stepper = recorder.stepper
                pacer = Pacer(fps) if fps else None
                action, terminated, truncated = NOOP, False, False
                while not (terminated or truncated):
                    if stepper.at_decision:
                        action = policy.act(stepper.ram, stepper.lives, rng)
                    t = (pacer.due - pacer.start) if pacer else recorder.frames / NOMINAL_FPS
                    _, terminated, truncated = recorder.step(action, 0, t)
                    if pacer:
                        pacer.wait()
                recorder.end(terminated, truncated)
                result = ScriptedEpisode(
                    index, ep_seed, recorder.score, recorder.frames, terminated
                )
                done.append(result)
                if on_episode:
                    on_episode(result)
    finally:
        recorder.close()
    return done


def print_episode(result: ScriptedEpisode) -> None:
    end = "game over" if result.terminated else "truncated"
    print(
        f"episode {result.index:03d}  seed {result.seed}  score {result.score}  "
        f"{result.frames} frames  {end}",
        file=sys.stderr,
        flush=True,
    )
