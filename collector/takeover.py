"""Takeover (issue 37): start states from recorded games, and continuations played from them.

A *start* is a recorded moment: agent step ``j`` of an episode (frame ``j * frame_skip``, the
state after that many frames since reset). :func:`sample_starts` draws them, seeded, from
recordings (a person's, usually); :func:`start_states` brings the emulator to each by one
verified replay of its episode (:func:`collector.replay.replay_episode`: RAM, rewards and lives
on every frame, the screen at each hash checkpoint) and clones it there with ALE's
``cloneState(include_rng=True)``: with the emulator's random state in the clone, a restored
state steps exactly as the replay did, sticky actions included (measured: without it, sticky
actions diverge within a few frames). A recording that does not verify up to its last start is
refused in one sentence.

A *continuation* is ``K`` agent steps played by any policy from a start, recorded as an episode
through the one recording writer (:class:`ContinuationRecording`) with the start in its
attributes (:data:`collector.schema.START_ATTRS`); ``replay --verify`` verifies it by replaying
the source up to the start, verified, then the continuation's own actions
(:func:`collector.replay.restore_start`). :class:`Continuations` plays them in the agent env;
which policy acts is the caller's (``analysis/takeover.py``). No torch here.

The agent's observation is a stack of its last steps' frames (and the objects view a history of
as many steps), so a continuation does not start cold at the start: the agent env is restored
:data:`WARMUP_STEPS` agent steps earlier and steps the person's own actions up to the start,
which fills the stack with what the agent would have seen had it watched. Starts therefore lie
at least ``WARMUP_STEPS + 1`` steps into an episode.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

from collector.env import EnvConfig, FrameStepper, make_agent_env
from collector.errors import InvadersError
from collector.objects import HISTORY, RAM_ALIENS_LEFT
from collector.recorder import FrameRecording
from collector.recording import Episode, Recording, RecordingWriter
from collector.replay import file_sha256, replay_episode
from collector.schema import CONTINUATION_MINOR, ContinuationStart, make_header

#: Agent steps of the person's own play replayed in the agent env before a start (the frame
#: stack's depth; the objects view's history is as deep).
WARMUP_STEPS = max(EnvConfig().frame_stack, HISTORY)
#: How starts are drawn: ``uniform`` over all agent steps of all episodes, or stratified by game
#: ``phase``: equal numbers from each quarter of the wave by aliens left (RAM byte 17).
SAMPLINGS = ("uniform", "phase")
#: The phases: aliens left 36-28, 27-19, 18-10, 9-0 (a new wave starts at 36 again).
PHASES = 4


def game_phase(ram: np.ndarray) -> np.ndarray:
    """The phase (0-3, by quarters of aliens killed in the wave) of each RAM row."""
    killed = 36 - np.minimum(np.asarray(ram)[..., RAM_ALIENS_LEFT].astype(np.int64), 36)
    return np.minimum(killed // 9, PHASES - 1)


@dataclass(frozen=True)
class StartMoment:
    """Agent step ``step`` (frame ``frame``) of episode ``episode`` (its index in the file, game
    seed ``seed``) of the recording ``file`` with SHA-256 ``sha256``; ``phase``: its game phase."""

    file: Path
    sha256: str
    episode: int
    seed: int
    step: int
    frame: int
    phase: int

    def start(self, out_dir: Path) -> ContinuationStart:
        """The continuation attributes naming this start, for a file in ``out_dir`` (the source
        named relative to it, so a folder holding both can move)."""
        name = os.path.relpath(Path(self.file).resolve(), Path(out_dir).resolve())
        return ContinuationStart(name, self.sha256, self.episode, self.frame)


def _candidates(ep: Episode, steps: int) -> np.ndarray:
    """The agent steps of ``ep`` a start may lie at: past the warm-up, ``steps`` before its end."""
    last = ep.length // ep.recording.env_config.frame_skip - steps
    return np.arange(WARMUP_STEPS + 1, last + 1, dtype=np.int64)


def sample_starts(
    files: Sequence[str | os.PathLike],
    n: int,
    *,
    steps: int,
    seed: int,
    sampling: str = "uniform",
) -> list[StartMoment]:
    """``n`` distinct start moments from the replayable episodes of ``files``, each at least
    ``steps`` agent steps before its episode's end, drawn with ``np.random.default_rng(seed)``;
    sorted by file, episode and frame (so one replay pass per episode gives all its starts).

    ``sampling``: ``uniform`` (every eligible agent step of every episode equally likely, so a
    long game gives more starts) or ``phase`` (the ``n`` split as evenly as the eligible steps
    allow over the :data:`PHASES` game phases, uniform within each). Frames-only (imported)
    episodes cannot be replayed and are passed over."""
    if sampling not in SAMPLINGS:
        raise InvadersError(f"the sampling {sampling!r} is not one of {', '.join(SAMPLINGS)}")
    for value, what in ((n, "--starts"), (steps, "--steps")):
        if not isinstance(value, int | np.integer) or isinstance(value, bool) or value < 1:
            raise InvadersError(f"{what} must be a whole number of at least 1, not {value!r}")
    pool: list[tuple[Path, str, int, int, int, np.ndarray, np.ndarray]] = []
    for f in files:
        path = Path(f)
        digest = file_sha256(path)
        with Recording(path) as rec:
            k = rec.env_config.frame_skip
            for ep in rec:
                if not ep.replayable:
                    continue
                at = _candidates(ep, steps)
                if not at.size:
                    continue
                phase = game_phase(ep.ram[at * k - 1])  # the RAM at each candidate start
                pool.append((path, digest, ep.index, ep.seed, k, at, phase))
    total = sum(len(p[5]) for p in pool)
    if total < n:
        raise InvadersError(
            f"the recordings hold {total} agent steps a start of {steps} steps can begin at "
            f"(past the first {WARMUP_STEPS + 1} and {steps} before the end), fewer than "
            f"--starts {n}"
        )
    rng = np.random.default_rng(seed)
    owner = np.concatenate([np.full(len(p[5]), i) for i, p in enumerate(pool)])
    at = np.concatenate([p[5] for p in pool])
    phase = np.concatenate([p[6] for p in pool])
    if sampling == "uniform":
        chosen = rng.choice(total, size=n, replace=False)
    else:
        chosen = _stratified(rng, phase, n)
    moments = []
    for c in sorted(chosen.tolist(), key=lambda c: (int(owner[c]), int(at[c]))):
        path, digest, index, ep_seed, k, _, _ = pool[int(owner[c])]
        step = int(at[c])
        moments.append(StartMoment(path, digest, index, ep_seed, step, step * k, int(phase[c])))
    return moments


def start_at(file: str | os.PathLike, episode: int, step: int) -> StartMoment:
    """The start moment at agent step ``step`` of episode ``episode`` of ``file``, chosen rather
    than sampled (``invaders view --at``); one sentence for a frames-only episode, or a step
    earlier than ``WARMUP_STEPS + 1`` or without a step of the recording after it."""
    path = Path(file)
    digest = file_sha256(path)
    with Recording(path) as rec:
        ep = rec.episode(episode)
        reason = ep.frames_only_reason()
        if reason is not None:
            raise InvadersError(f"{path}: {reason}")
        k = rec.env_config.frame_skip
        last = ep.length // k - 1  # the person still takes a step from there
        if not WARMUP_STEPS + 1 <= step <= last:
            raise InvadersError(
                f"{path} episode {ep.name} has starts at agent steps {WARMUP_STEPS + 1} to "
                f"{last}, not {step}"
            )
        phase = int(game_phase(ep.ram[step * k - 1]))
        return StartMoment(path, digest, ep.index, ep.seed, step, step * k, phase)


def _stratified(rng: np.random.Generator, phase: np.ndarray, n: int) -> np.ndarray:
    """``n`` indices of ``phase``: as even a split over the phases present as their sizes
    allow (a phase with too few gives all it has, the rest go to the others), uniform within."""
    members = [np.flatnonzero(phase == p) for p in range(PHASES)]
    share = np.zeros(PHASES, dtype=np.int64)
    left = n
    while left:
        open_ = [p for p in range(PHASES) if share[p] < len(members[p])]
        each, extra = divmod(left, len(open_))
        for i, p in enumerate(open_):
            share[p] += min(each + (i < extra), len(members[p]) - share[p])
        left = n - int(share.sum())
    return np.concatenate(
        [rng.choice(members[p], size=int(share[p]), replace=False) for p in range(PHASES)]
    )


@dataclass
class StartState:
    """The emulator at a start moment, from a verified replay: ``warmup_state``, cloned
    :data:`WARMUP_STEPS` agent steps before the start, and ``warmup_actions``, the person's
    actions of those steps (an ALE state holds no screen, so a start is reached by stepping
    from there: the screen at the start is then the recorded one too); ``ram``/``lives`` as
    recorded at the start; and the RAM and lives at each of the episode's agent steps before
    it (``history_ram`` ``(step, 128)``, ``history_lives``), which a scripted player watches to
    be where the person was."""

    moment: StartMoment
    warmup_state: object  # ale_py.ALEState
    warmup_actions: np.ndarray
    ram: np.ndarray
    lives: int
    history_ram: np.ndarray
    history_lives: np.ndarray

    def restore(self, stepper: FrameStepper) -> None:
        """Put ``stepper`` at this start (its decision clock and screen included)."""
        k = stepper.config.frame_skip
        stepper.ale.restoreState(self.warmup_state)
        stepper.t = self.moment.frame - len(self.warmup_actions) * k
        for a in np.repeat(self.warmup_actions, k):
            stepper.step(int(a))
        if not np.array_equal(stepper.ram, self.ram):
            raise InvadersError(
                f"{self.moment.file} episode {self.moment.episode}: the restored state differs "
                f"from the recorded one at frame {self.moment.frame}"
            )


def start_states(moments: Sequence[StartMoment]) -> list[StartState]:
    """The emulator state at each of ``moments`` (sorted as :func:`sample_starts` gives them),
    by one verified replay of each episode up to its last start; a recording that has changed
    since it was sampled, or does not verify up to a start, is refused in one sentence."""
    out: list[StartState] = []
    by_episode: dict[tuple[Path, int], list[StartMoment]] = {}
    for m in moments:
        by_episode.setdefault((Path(m.file), m.episode), []).append(m)
    steppers: dict[EnvConfig, FrameStepper] = {}  # one emulator per game, for every episode
    try:
        for (path, index), group in by_episode.items():
            if file_sha256(path) != group[0].sha256:
                raise InvadersError(f"{path} has changed since its starts were drawn")
            with Recording(path) as rec:
                cfg = rec.env_config
                stepper = steppers.get(cfg) or steppers.setdefault(cfg, FrameStepper(cfg))
                out += _episode_states(rec.episode(index), group, stepper)
    finally:
        for stepper in steppers.values():
            stepper.close()
    return out


def _episode_states(
    ep: Episode, moments: list[StartMoment], stepper: FrameStepper
) -> list[StartState]:
    cfg = ep.recording.env_config
    k = cfg.frame_skip
    warm = WARMUP_STEPS * k
    clone_at = {m.frame - warm for m in moments}
    clones: dict[int, object] = {}

    def on_frame(i: int, stepper: FrameStepper) -> None:
        if i + 1 in clone_at:
            clones[i + 1] = stepper.ale.cloneState(include_rng=True)

    last = max(m.frame for m in moments)
    result = replay_episode(ep, stepper, frames=last, on_frame=on_frame)
    if not result.ok:
        raise InvadersError(
            f"{ep.recording.path} episode {ep.name} does not verify up to frame {last}, so it "
            f"gives no start states: it {result.divergence}"
        )
    actions, ram, lives = ep.actions, ep.ram, ep.lives
    rams = np.concatenate([ep.reset_ram[None], ram[k - 1 :: k]])  # at each agent step
    step_lives = np.concatenate([[ep.reset_lives], lives[k - 1 :: k]])
    return [
        StartState(
            m,
            clones[m.frame - warm],
            actions[m.frame - warm : m.frame : k].astype(np.int64),
            ram[m.frame - 1].copy(),
            int(lives[m.frame - 1]),
            rams[: m.step].copy(),
            step_lives[: m.step].astype(np.int64),
        )
        for m in moments
    ]


class ContinuationRecording(FrameRecording):
    """Records the frames of a continuation, and only those, into a :class:`RecordingWriter`:
    it wraps the base env beneath the agent's preprocessing (as its base
    :class:`collector.recorder.FrameRecording` does) and records from :meth:`begin` on, so the
    reset and the warm-up before a start are not recorded."""

    def reset(self, **kwargs):
        if self.open:
            self.writer.discard_episode()
            self.open = False
        return self.env.reset(**kwargs)

    def begin(self, seed: int, attrs: dict[str, object]) -> None:
        self.ale.getRAM(self.ram)
        self.writer.begin_episode(
            seed, self.ale.lives(), self.ram, self.ale.getScreenRGB(), **attrs
        )
        self.frames, self.open = 0, True

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.open:
            self.record_frame(action, reward, obs, terminated, truncated)
        return obs, reward, terminated, truncated, info

    def end(self) -> None:
        """Close a continuation that played its steps without the game ending (recorded as
        neither terminated nor truncated: the replay's game has not ended there either)."""
        if self.open:
            self.writer.end_episode(False, False, self.ale.getScreenRGB())
            self.open = False


#: What acts in a continuation: ``act(obs, ram, lives) -> action`` once per agent step.
Act = Callable[[np.ndarray, np.ndarray, int], int]


def continuation_header(config: EnvConfig, name: str, seed: int, steps: int) -> dict:
    """The root attributes of a file of continuations (schema 1.3)."""
    header = make_header(config, f"agent:{name}", name)
    header["schema_minor"] = CONTINUATION_MINOR
    header["rollout_seed"] = int(seed)
    header["continuation_steps"] = int(steps)
    return header


class Continuations:
    """One agent env (``observation``: ``pixels`` or ``objects``) recording continuations into
    ``path``; use as a context manager (a failure leaves no file)."""

    def __init__(
        self,
        config: EnvConfig,
        path: Path,
        header: dict,
        *,
        observation: str = "pixels",
        store_frames: bool = False,
        overwrite: bool = False,
    ):
        self.path = Path(path)
        self.writer = RecordingWriter(path, header, store_frames=store_frames, overwrite=overwrite)
        self.recorder: ContinuationRecording | None = None

        def wrap(env: gym.Env) -> gym.Env:
            self.recorder = ContinuationRecording(env, self.writer)
            return self.recorder

        try:
            self.env = make_agent_env(config, frame_wrapper=wrap, observation=observation)
        except BaseException:
            self.writer.discard()
            raise
        self.ale = self.env.unwrapped.ale
        self.was_reset = False

    def play(self, start: StartState, act: Act, steps: int) -> int:
        """Play ``steps`` agent steps (fewer if the game ends) from ``start``, choosing each by
        ``act``; returns the agent steps played."""
        m = start.moment
        if not self.was_reset:  # builds the wrappers' state; the warm-up then replaces all of
            self.env.reset(seed=int(m.seed))  # it (the stack, the objects' history, the lives)
            self.was_reset = True
        self.ale.restoreState(start.warmup_state)
        obs = None
        for a in start.warmup_actions:
            obs, *_ = self.env.step(int(a))
        ram = self.ale.getRAM()
        if obs is None or not np.array_equal(ram, start.ram):
            raise InvadersError(
                f"{m.file} episode {m.episode}: the agent env is not at the recorded state at "
                f"frame {m.frame} after its warm-up"
            )
        self.recorder.begin(m.seed, m.start(self.path.parent).attrs())
        played = 0
        lives = int(self.ale.lives())
        while played < steps:
            obs, _r, terminated, truncated, _ = self.env.step(int(act(obs, ram, lives)))
            played += 1
            ram, lives = self.ale.getRAM(), int(self.ale.lives())
            if terminated or truncated:
                break
        self.recorder.end()
        return played

    def __enter__(self) -> Continuations:
        return self

    def __exit__(self, kind, *_exc) -> None:
        self.env.close()
        if kind is None:
            self.writer.close()
        else:
            self.writer.discard()


@dataclass(frozen=True)
class NextSteps:
    """``steps`` agent steps of one episode from a start (the person's own next steps, or a
    continuation): each step's action, and over them the game points scored and the lives lost
    (lives at the start minus lives after the last step)."""

    actions: np.ndarray  # int64 (steps,)
    score: int
    lives_lost: int


def recorded_next_steps(ep: Episode, moment: StartMoment, steps: int) -> NextSteps:
    """The person's own next ``steps`` agent steps from ``moment`` in its recorded episode
    ``ep``: frames ``moment.frame .. moment.frame + steps * frame_skip - 1`` (a start lies at
    least ``steps`` before its episode's end, :func:`sample_starts`)."""
    k = ep.recording.env_config.frame_skip
    f, n = moment.frame, steps * k
    if f + n > ep.length:
        raise InvadersError(f"{ep.where} ends before {steps} agent steps after frame {f}")
    lives = ep.lives
    return NextSteps(
        ep.actions[f : f + n : k].astype(np.int64),
        int(ep.rewards[f : f + n].sum()),
        int(lives[f - 1]) - int(lives[f + n - 1]),
    )


def continuation_steps(ep: Episode) -> NextSteps:
    """A recorded continuation's :class:`NextSteps` (fewer steps where its game ended)."""
    lives = ep.lives
    end = int(lives[-1]) if len(lives) else ep.reset_lives
    return NextSteps(ep.agent_view().actions.astype(np.int64), int(ep.score), ep.reset_lives - end)


class StartEnv:
    """One agent env (no recording; ``observation``: ``pixels`` or ``objects``) that a start is
    entered in as a continuation enters it (:meth:`Continuations.play`: the warm-up stepped from
    the state cloned before it), for playing or re-simulating steps from starts."""

    def __init__(self, config: EnvConfig, observation: str = "pixels"):
        self.env = make_agent_env(config, observation=observation)
        self.ale = self.env.unwrapped.ale
        self.was_reset = False

    def enter(self, start: StartState) -> np.ndarray:
        """Put the env at ``start``; returns the observation there."""
        if not self.was_reset:  # builds the wrappers' state; the warm-up replaces all of it
            self.env.reset(seed=int(start.moment.seed))
            self.was_reset = True
        self.ale.restoreState(start.warmup_state)
        obs = None
        for a in start.warmup_actions:
            obs, *_ = self.env.step(int(a))
        if obs is None or not np.array_equal(self.ale.getRAM(), start.ram):
            m = start.moment
            raise InvadersError(
                f"{m.file} episode {m.episode}: the agent env is not at the recorded state at "
                f"frame {m.frame} after its warm-up"
            )
        return obs

    def close(self) -> None:
        self.env.close()


class StartView(StartEnv):
    """The pixels agent view (the newest 84x84 frame of each observation) of actions played
    from start states, re-simulated in one pixels agent env: what a policy that reads objects
    (whose continuations saw no frames) would have been shown, for the clip features."""

    def __init__(self, config: EnvConfig):
        super().__init__(config, "pixels")

    def newest(self, start: StartState, actions: np.ndarray) -> np.ndarray:
        """uint8 ``(len(actions), 84, 84)``: the newest frame of the observation each of
        ``actions`` is played on, from ``start`` (its warm-up first, as a continuation plays)."""
        obs = self.enter(start)
        frames = []
        for a in np.asarray(actions, dtype=np.int64):
            frames.append(np.asarray(obs)[-1])
            obs, _r, terminated, truncated, _ = self.env.step(int(a))
            if terminated or truncated:
                break
        shape = self.env.observation_space.shape[1:]
        return np.array(frames, dtype=np.uint8).reshape(len(frames), *shape)
