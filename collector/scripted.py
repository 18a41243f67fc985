"""Scripted "baseline" players (thesis 3.2) with dataset noise (3.3).

They act on the agent's timescale (one decision per ``decision_interval`` frames) and are
recorded through exactly the same code as a person (``source = scripted:<name>``).

The thesis's automata count steps from the start of each life. These steer by the ship's x
position in RAM instead, which gives the same behaviour without noise and keeps the ship on its
track when epsilon-noise actions push it off (so the noise stays noise, not drift).
"""

from __future__ import annotations

import json
import sys
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from collector.env_config import (
    ACTION_NAMES,
    FIRE,
    FRAME_RATE,
    LEFT,
    LEFTFIRE,
    NOOP,
    RIGHT,
    RIGHTFIRE,
    EnvConfig,
)
from collector.errors import InvadersError
from collector.schema import check_seed, make_header
from collector.settings import Settings, check_number, option

#: RAM address of the player's ship x position (35 at spawn, 35..117).
RAM_PLAYER_X = 28
#: Ship x at which the ship sits under the middle shield.
MIDDLE_SHIELD_X = 75
#: How far left of the shield ``shield_shoot`` steps out to fire.
SHOOT_OFFSET = 12
#: Ship x under the centre of the left, middle and right shields (shield pixels 42-49, 74-81,
#: 106-113; the ship's x is 2-3 px left of its centre, as for ``MIDDLE_SHIELD_X``).
SHIELD_XS = (43, MIDDLE_SHIELD_X, 107)
#: The ship's track.
SHIP_X_RANGE = (35, 117)
#: The two alien shots: RAM bytes of their height (the shot's lower end is at screen row
#: ``2 * value + 11``; 246 when there is none) and of their x (screen column ``value - 2``),
#: found by matching RAM to the shots' pixels.
RAM_SHOT_Y = (81, 82)
RAM_SHOT_X = (83, 84)
#: A shot whose height byte is in this range is in the lower half of the screen (rows ~101-191),
#: where a player sees it coming at the ship.
SHOT_THREAT_Y = (45, 90)


def threat_offset(ram: np.ndarray, dodge_width: int) -> int | None:
    """Column offset (shot minus cannon) of the nearest alien shot coming down in the lower half
    within ``dodge_width`` pixels of the cannon, or ``None``: what a styled player dodges."""
    ship = int(ram[RAM_PLAYER_X]) + 2  # the cannon's column
    offsets = [
        int(ram[ax]) - 2 - ship
        for ay, ax in zip(RAM_SHOT_Y, RAM_SHOT_X, strict=True)
        if SHOT_THREAT_Y[0] <= int(ram[ay]) <= SHOT_THREAT_Y[1]
    ]
    near = [o for o in offsets if abs(o) <= dodge_width]
    return min(near, key=abs) if near else None


def dodge_direction(offset: int, x: int, x_range: tuple[int, int]) -> int:
    """The way (+1 right, -1 left) a styled player at ship x ``x`` steps to dodge a shot at
    ``offset``: away from it, turned back within 4 px of either end of its ``x_range``."""
    lo, hi = x_range
    away = -1 if offset > 0 else 1
    if (away < 0 and x <= lo + 4) or (away > 0 and x >= hi - 4):
        away = -away
    return away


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


def _rate(default: float, help: str):
    return option(default, help, minimum=0.0, maximum=1.0, flag=False)


def _steps(default: float, help: str):
    return option(default, help, minimum=1.0, flag=False)


def _count(default: float, help: str):
    return option(default, help, minimum=0, flag=False)


@dataclass(frozen=True)
class Style(Settings):
    """How one synthetic participant plays. Times are in agent steps (4 frames, 1/15 s).

    Not from the thesis: a stand-in for its participants until real data is imported. Each field
    is one habit a person might have; :class:`StyledPlayer` combines them.
    """

    x_range: tuple[int, int] = option(SHIP_X_RANGE, "the part of the track they use", flag=False)
    shield_bias: float = _rate(0.3, "share of new targets that are a shield's cover")
    dwell: float = _steps(40.0, "mean steps spent at a target before picking another")
    roam: int = _count(82, "how far a new target may be from where the ship is")
    deadband: int = _count(2, "how close to the target counts as there")
    reaction: int = _count(0, "steps between seeing the ship's position and steering by it")
    fire_period: float = _steps(8.0, "mean steps between shots")
    fire_regularity: float = _rate(0.5, "0: shots at random times, 1: a metronome")
    move_fire: float = _rate(0.3, "share of shots taken on the move (RIGHTFIRE / LEFTFIRE)")
    hold: float = _rate(0.0, "chance of keeping the last action instead of deciding anew")
    lapse: float = _rate(0.0, "per-step chance of a lapse of attention (hands off: NOOP)")
    lapse_steps: float = _steps(10.0, "mean length of a lapse")
    respawn_wait: float = _count(0.0, "mean steps of hesitation after losing a life")
    epsilon: float = _rate(0.0, "chance of a random action (thesis 3.3)")
    dodge: float = _rate(
        0.0, "per-step chance of stepping away from an alien shot coming down at them"
    )
    dodge_width: int = _count(16, "how near (pixels, either side) a shot must be to count")

    def check(self) -> None:
        lo, hi = self.x_range
        if not SHIP_X_RANGE[0] <= lo < hi <= SHIP_X_RANGE[1]:
            raise InvadersError(f"x_range {self.x_range} must lie within {SHIP_X_RANGE}")

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)


class StyledPlayer(ScriptedPolicy):
    """A player with a :class:`Style`: it walks between targets on the track (often a shield's
    cover), fires in its own rhythm, steers by where it saw the ship ``reaction`` steps ago (so it
    overshoots), keeps keys held, has lapses and hesitates after losing a life."""

    name = "styled"

    def __init__(self, style: Style):
        self.style = style
        self.reset()

    def reset(self) -> None:
        # what the player saw: (ship x, nearest threatening shot's offset or None), delayed
        self.seen: deque[tuple[int, int | None]] = deque(maxlen=self.style.reaction + 1)
        self.target: int | None = None
        self.lives: int | None = None
        self.previous = NOOP
        self.wait = 0
        self.fire_in = 0

    def _steps(self, mean: float, rng: np.random.Generator) -> int:
        """A geometric number of steps >= 1 with this mean."""
        return int(rng.geometric(1.0 / max(mean, 1.0)))

    def _new_target(self, x: int, rng: np.random.Generator) -> int:
        st = self.style
        lo, hi = st.x_range
        shields = [s for s in SHIELD_XS if lo <= s <= hi]
        if shields and rng.random() < st.shield_bias:
            return int(rng.choice(shields))
        return int(rng.integers(max(lo, x - st.roam), min(hi, x + st.roam) + 1))

    def _fire_due(self, rng: np.random.Generator) -> bool:
        st = self.style
        self.fire_in -= 1
        if self.fire_in > 0:
            return False
        jitter = rng.exponential(st.fire_period)
        regular = st.fire_regularity * st.fire_period
        self.fire_in = max(1, round(regular + (1 - st.fire_regularity) * jitter))
        return True

    def act(self, ram, lives, rng):
        st = self.style
        self.seen.append((int(ram[RAM_PLAYER_X]), self._threat(ram)))
        if self.lives is not None and lives < self.lives:
            self.wait = int(rng.poisson(st.respawn_wait)) if st.respawn_wait else 0
            self.target = None
        self.lives = lives
        if self.wait > 0:
            self.wait -= 1
            action = NOOP
        elif st.lapse and rng.random() < st.lapse:
            self.wait = self._steps(st.lapse_steps, rng) - 1
            action = NOOP
        elif st.hold and rng.random() < st.hold:
            action = self.previous
        else:
            action = self._decide(rng)
        self.previous = action
        return action

    def _threat(self, ram: np.ndarray) -> int | None:
        """Column offset (shot minus ship centre) of the nearest alien shot coming down within
        ``dodge_width`` of the ship, or ``None``."""
        if not self.style.dodge:
            return None
        return threat_offset(ram, self.style.dodge_width)

    def _decide(self, rng: np.random.Generator) -> int:
        st = self.style
        x, threat = self.seen[0]  # what the player saw ``reaction`` steps ago
        if threat is not None and rng.random() < st.dodge:
            away = dodge_direction(threat, x, st.x_range)
            self.target = None  # pick a new spot once out of the way
            return RIGHT if away > 0 else LEFT
        if self.target is None:
            self.target = self._new_target(x, rng)
        offset = self.target - x
        if abs(offset) <= st.deadband:
            move = 0
            if rng.random() < 1.0 / st.dwell:
                self.target = self._new_target(x, rng)
        else:
            move = 1 if offset > 0 else -1
        fire = self._fire_due(rng)
        if fire and move and rng.random() < st.move_fire:
            return RIGHTFIRE if move > 0 else LEFTFIRE
        if fire:
            return FIRE
        return {1: RIGHT, -1: LEFT, 0: NOOP}[move]


POLICIES: dict[str, Callable[[], ScriptedPolicy]] = {
    p.name: p for p in (MoveToShield, ShieldShoot, RandomPolicy)
}


class EpsilonNoise(ScriptedPolicy):
    """With probability ``epsilon`` take a uniformly random action instead (thesis 3.3).

    The wrapped policy still sees every step, so its state machine runs on regardless.
    """

    def __init__(self, policy: ScriptedPolicy, epsilon: float):
        check_number(epsilon, "epsilon", minimum=0.0, maximum=1.0, kind=float)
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
    then wall-clock); unpaced, ``time`` is the nominal ``frame / FRAME_RATE``.
    """
    config = config or EnvConfig()
    policy = make_policy(policy_name, epsilon)
    header = make_header(config, f"scripted:{policy.name}", player=policy.name)
    header["epsilon"] = float(epsilon)
    header["base_seed"] = int(seed)
    return record_policy(
        policy,
        out,
        header,
        episodes=episodes,
        seed=seed,
        store_frames=store_frames,
        overwrite=overwrite,
        fps=fps,
        on_episode=on_episode,
    )


def record_policy(
    policy: ScriptedPolicy,
    out: str,
    header: dict[str, object],
    *,
    episodes: int,
    seed: int = 0,
    rng_key: tuple[int, ...] = (),
    store_frames: bool = True,
    overwrite: bool = False,
    fps: float | None = None,
    on_episode: Callable[[ScriptedEpisode], None] | None = None,
) -> list[ScriptedEpisode]:
    """Record ``episodes`` episodes of ``policy`` into ``out`` with root attributes ``header``
    (from :func:`collector.schema.make_header`; its ``env_config`` is the game played).

    Episode ``i`` uses game seed ``seed + i`` and RNG ``default_rng([*rng_key, seed, i])``.
    """
    from collector.recorder import EpisodeRecorder, Pacer  # the emulator: when recording
    from collector.recording import RecordingWriter

    check_number(episodes, "--episodes", minimum=1)
    if fps is not None:
        check_number(fps, "--fps", above=0.0, kind=float)
    check_seed(seed, "--seed")
    check_seed(seed + episodes - 1, "last episode's seed (--seed + --episodes - 1)")
    done: list[ScriptedEpisode] = []
    writer = RecordingWriter(out, header, store_frames=store_frames, overwrite=overwrite)
    recorder = EpisodeRecorder(writer)
    try:
        with writer:
            for i in range(episodes):
                ep_seed = seed + i
                rng = np.random.default_rng([*rng_key, seed, i])
                policy.reset()
                index = recorder.begin(ep_seed)
                stepper = recorder.stepper
                pacer = Pacer(fps) if fps else None
                action, terminated, truncated = NOOP, False, False
                while not (terminated or truncated):
                    if stepper.at_decision:
                        action = policy.act(stepper.ram, stepper.lives, rng)
                    t = (pacer.due - pacer.start) if pacer else recorder.frames / FRAME_RATE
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
