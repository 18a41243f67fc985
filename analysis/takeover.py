"""``invaders rollout --from-human DATA --starts N --steps K`` (issue 37): any policy the rollout
command plays (a run, a hybrid, uniform, a scripted or cohort player) continues a person's game
for ``K`` agent steps from each of ``N`` recorded moments, into one recording of continuations.

The starts are :func:`collector.takeover.sample_starts` of ``DATA`` with ``--seed`` (so every
agent given the same data, ``N``, ``K`` and seed continues from the same moments), their states
:func:`collector.takeover.start_states` (one verified replay per episode). Continuation ``c``
(the ``c``-th start in file, episode and frame order) draws its actions from
:func:`analysis.rollout.episode_rng` ``(seed, c)``; a scripted player first watches the
person's game up to the start (it acts on each recorded step's RAM with that stream, and its
choices are dropped), so its own state and noise are where they would be had it played those
steps itself. docs/takeover.md says what is built and what is not.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np

from analysis.rollout import ScriptedAgent, episode_rng, safe_name
from collector.errors import InvadersError
from collector.recording import Recording, find_recordings
from collector.takeover import (
    Continuations,
    StartEnv,
    StartMoment,
    StartState,
    continuation_header,
    sample_starts,
    start_states,
)
from models.common import Progress
from models.policy import Policy, UniformPolicy, batched_probabilities, sample_actions

#: continuations a network policy plays at once, one batched policy call a step
#: (:func:`play_continuations`)
BATCH = 16


def takeover_file(out: Path, name: str) -> Path:
    """The recording of ``name``'s continuations under ``out``."""
    return Path(out) / f"{name}-takeover.h5"


def source_config(files: list[Path]):
    """The one game every source recording was played in, or one sentence."""
    configs = {}
    for f in files:
        with Recording(f) as rec:
            configs.setdefault(rec.env_config, f)
    if len(configs) != 1:
        a, b = list(configs.values())[:2]
        raise InvadersError(f"{a} and {b} were played in different games; give one game's data")
    return next(iter(configs))


def _check_game(policy, config) -> None:
    """A policy continues only the game it was trained in (the episode length aside: a
    continuation is K steps)."""
    own = getattr(policy, "env_config", None)
    if own is None:
        return
    same = dataclasses.replace(own, max_episode_frames=config.max_episode_frames)
    if same != config:
        raise InvadersError(
            f"{policy.name} was trained in another game than the recordings were played in "
            f"({own.to_json()} against {config.to_json()})"
        )


def already_played(path: Path, moments: list[StartMoment], seed: int, steps: int) -> bool:
    """Whether ``path`` holds exactly these continuations (a finished earlier run: resumed by
    keeping it); a file that holds others is refused."""
    with Recording(path) as rec:
        same = (
            rec.metadata.get("continuation_steps") == steps
            and rec.metadata.get("rollout_seed") == seed
            and len(rec) == len(moments)
            and all(
                (ep.attrs.get("start_episode"), ep.attrs.get("start_frame"), ep.seed)
                == (m.episode, m.frame, m.seed)
                and ep.attrs.get("start_sha256") == m.sha256
                and ep.attrs.get("start_file") == m.start(path.parent).file
                for ep, m in zip(rec, moments, strict=True)
            )
        )
    if not same:
        raise InvadersError(f"{path} exists and holds other continuations; --overwrite replaces it")
    return True


def _actor(policy, state: StartState, rng: np.random.Generator):
    """``act(obs, ram, lives)`` for one continuation."""
    if isinstance(policy, ScriptedAgent):
        policy.begin(0)
        for ram, lives in zip(state.history_ram, state.history_lives, strict=True):
            policy.act(0, ram, int(lives), rng)  # watching the person's game up to the start
        return lambda obs, ram, lives: policy.act(0, ram, lives, rng)

    def act(obs, ram, lives) -> int:
        probs = batched_probabilities([policy], [np.asarray(obs)[None]])[0]
        return int(sample_actions(probs, np.array([rng.random()]))[0])

    return act


def takeover_plan(
    policy, data: str | Path, *, starts: int, steps: int, seed: int, sampling: str, name: str | None
):
    """``(config, moments, label)`` of ``policy``'s continuations of the recordings at ``data``:
    their one game (``policy``'s own, checked), the starts drawn, and the name its file takes;
    one sentence where ``data`` holds no finished recordings. The local and the cluster path
    both begin here, so they continue from the same starts."""
    files, _journals = find_recordings(data)
    if not files:
        raise InvadersError(f"{data} holds no finished recordings to take over from")
    config = source_config(files)
    _check_game(policy, config)
    moments = sample_starts(files, starts, steps=steps, seed=seed, sampling=sampling)
    return config, moments, safe_name(name or policy.name)


def takeover(
    policy: Policy | ScriptedAgent,
    data: str | Path,
    out: str | Path,
    *,
    starts: int,
    steps: int,
    seed: int = 0,
    sampling: str = "uniform",
    name: str | None = None,
    store_frames: bool = False,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Play ``policy``'s continuations (``steps`` agent steps from each of ``starts`` start
    moments of the recordings at ``data``) into one file under ``out``; returns it. A finished
    file of the same continuations is kept as it is (a resumed run); a failure or Ctrl-C leaves
    no file."""
    config, moments, label = takeover_plan(
        policy, data, starts=starts, steps=steps, seed=seed, sampling=sampling, name=name
    )
    return play_continuations(
        policy,
        moments,
        lambda: start_states(moments),
        takeover_file(Path(out), label),
        config,
        seed=seed,
        steps=steps,
        label=label,
        store_frames=store_frames,
        overwrite=overwrite,
        progress=progress,
    )


def play_continuations(
    policy: Policy | ScriptedAgent,
    moments: list[StartMoment],
    states: list[StartState] | Callable[[], list[StartState]],
    path: Path,
    config,
    *,
    seed: int,
    steps: int,
    label: str,
    streams: Callable[[int, StartMoment], np.random.Generator] | None = None,
    watch: Callable[[int, np.ndarray, int], None] | None = None,
    store_frames: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    batch: int = BATCH,
) -> Path:
    """:func:`takeover`'s playing part, for starts drawn once and shared by several policies
    (``invaders evaluate --matched``): ``policy``'s continuations of ``steps`` agent steps from
    ``moments`` into ``path``. ``states``: their :func:`collector.takeover.start_states`, or a
    function giving them (called only when the file must be played: a finished file of exactly
    these continuations is kept as it is). ``streams(c, moment)``: continuation ``c``'s action
    stream (default :func:`analysis.rollout.episode_rng` ``(seed, c)``; a test gives a scripted
    player its recording's own). ``watch(c, obs, action)``: called with each observation acted
    on and its action. A failure or Ctrl-C leaves no file.

    A network policy's continuations are first played ``batch`` at a time in plain agent envs
    in lockstep, one batched policy call a step (:func:`_planned_actions`: each continuation
    still draws from its own stream, one uniform a step, as :func:`_actor` does), then recorded
    one by one with those actions; the policy's cost is what a rollout's is, not one call per
    step. (As in :mod:`analysis.rollout`, a float32 probability can differ in its last bits
    between batch sizes, so an action could differ only where its uniform lies within ~1e-7 of
    a boundary of the cumulative distribution.)"""
    if path.exists() and not overwrite and already_played(path, moments, seed, steps):
        return path
    states = states() if callable(states) else states
    streams = streams or (lambda c, _moment: episode_rng(seed, c))
    header = continuation_header(config, label, seed, steps)
    observation = getattr(policy, "observation", "pixels")
    planned = None
    if not isinstance(policy, ScriptedAgent | UniformPolicy) and batch > 1:
        planned = _planned_actions(policy, states, streams, steps, config, batch)
    bar = Progress(len(states), unit="continuations") if progress else None
    with Continuations(
        config,
        path,
        header,
        observation=observation,
        store_frames=store_frames,
        overwrite=overwrite,
    ) as played:
        for c, state in enumerate(states):
            if planned is None:
                act = _actor(policy, state, streams(c, state.moment))
            else:
                act = _replaying(planned[c], state.moment)
            if watch is not None:
                act = _watched(act, c, watch)
            played.play(state, act, steps)
            if bar:
                bar.update(c + 1)
    if bar:
        bar.close()
    return path


def _planned_actions(policy, states, streams, steps: int, config, batch: int) -> list:
    """Each continuation's actions, played ``batch`` at a time in lockstep (see
    :func:`play_continuations`): int64 arrays, shorter where the game ended."""
    observation = getattr(policy, "observation", "pixels")
    envs = [StartEnv(config, observation) for _ in range(min(batch, len(states)))]
    planned: list = [None] * len(states)
    try:
        for first in range(0, len(states), len(envs)):
            group = range(first, min(first + len(envs), len(states)))
            env_of = {c: envs[c - first] for c in group}
            obs = {c: env_of[c].enter(states[c]) for c in group}
            rngs = {c: streams(c, states[c].moment) for c in group}
            acts: dict[int, list[int]] = {c: [] for c in group}
            live = list(group)
            while live:
                probs = batched_probabilities([policy], [np.stack([obs[c] for c in live])])[0]
                chosen = sample_actions(probs, np.array([rngs[c].random() for c in live]))
                still = []
                for c, a in zip(live, chosen.tolist(), strict=True):
                    acts[c].append(int(a))
                    obs[c], _r, terminated, truncated, _ = env_of[c].env.step(int(a))
                    if not (terminated or truncated) and len(acts[c]) < steps:
                        still.append(c)
                live = still
            for c in group:
                planned[c] = np.array(acts[c], dtype=np.int64)
    finally:
        for env in envs:
            env.close()
    return planned


def _replaying(actions: np.ndarray, moment: StartMoment):
    """``act`` that plays ``actions`` in order (a continuation planned by
    :func:`_planned_actions`); one sentence if the recording env asks for more."""
    queue = iter(actions.tolist())

    def act(obs, ram, lives) -> int:
        try:
            return next(queue)
        except StopIteration:
            raise InvadersError(
                f"{moment.file} episode {moment.episode}: the continuation from frame "
                f"{moment.frame} went on past where its batched play ended"
            ) from None

    return act


def _watched(act, c: int, watch):
    def watched(obs, ram, lives) -> int:
        action = act(obs, ram, lives)
        watch(c, obs, action)
        return action

    return watched


def cmd_takeover(args, spec, device, play=None) -> int:
    """``invaders rollout --from-human``: the rollout command's policy, continuing people.
    ``play``: what plays them in place of :func:`takeover`, with its arguments (``--cluster``:
    :func:`analysis.cluster_takeover.takeover_on_cluster`, chosen by the rollout command, so
    that this module does not import the cluster's, which imports it)."""
    from models.policy import build

    if args.starts is None or args.steps is None:
        raise InvadersError("--from-human needs --starts N and --steps K")
    if args.episodes_per_task is not None and not args.cluster:
        raise InvadersError(
            "--episodes-per-task splits the continuations into Ray tasks: give --cluster"
        )
    policy = build(spec, device)
    path = (play or takeover)(
        policy,
        args.from_human,
        args.out,
        starts=args.starts,
        steps=args.steps,
        seed=args.seed,
        sampling=args.sampling,
        name=args.name,
        store_frames=args.frames,
        overwrite=args.overwrite,
    )
    with Recording(path) as rec:
        scores = [ep.score for ep in rec]
        lengths = [ep.agent_steps for ep in rec]
    print(
        f"{path}: {len(scores)} continuations of {policy.name} from {args.from_human} "
        f"(up to {args.steps} agent steps each, {sum(lengths)} in all; mean score over them "
        f"{np.mean(scores):.1f})"
    )
    return 0
