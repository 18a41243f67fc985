"""``invaders evaluate``: the thesis's comparison table (appendix A, Table A.1) and the plots of
figures 5.5-5.10, from human recordings and trained agents.

For each agent (and each lambda of a hybrid sweep) it records ``episodes`` rollouts (see
:mod:`analysis.rollout`) and computes the chapter 4 statistics against the human data with the
functions of :mod:`analysis.statistics`, so every number in the table can be recomputed from the
saved rollout recordings. The human data itself is the reference row (compared with itself),
named after its source. A sweep reuses one A2C policy and one discriminator; only lambda
changes.

An evaluation is three steps, each its own unit:

* the **plan** (:class:`EvaluationPlan`, :func:`load_inputs`, :func:`open_results`): the
  arguments, checked; everything they name loaded and hashed before anything is written; the
  manifest ``evaluate.json`` written, or on ``--resume`` compared with what it recorded;
* the **row runner** (:class:`RowRunner`): plays (or reads back) each row's rollouts and turns
  episodes into a :class:`analysis.table.Row` with its bootstrap intervals and permutation
  tests;
* the **writers** (:mod:`analysis.table`): ``table.csv``, ``table.md`` and the plots.

Since a rollout is a function of the policy and the seed, and the intervals are seeded, a
resumed table equals an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import json
import math
import sys
import tempfile
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from analysis import statistics as st
from analysis.c2st import C2STConfig, c2st_behaviour, classifier_two_sample_test, players_of
from analysis.cluster import LocalRollouts, RolloutJob, check_lambda_batch
from analysis.judgements import JudgementReport, read_judgements
from analysis.matched import (
    MatchedResult,
    MatchedStarts,
    human_twin,
    matched_statistics,
    own_columns,
    play_matched,
    views_of,
    window_loglik,
)
from analysis.plan import (
    ALLOW_OTHER_ENV,
    DEFAULT_LAMBDA_BATCH,
    MANIFEST_VERSION,
    UNIFORM,
    EvaluationPlan,
    builtin_agent,
    check_lambdas,
    matched_numbers,
    parse_lambdas,
)
from analysis.rollout import (
    CohortSpec,
    MeasureSpec,
    RolloutOptions,
    ScriptedSpec,
    rollout_episode_order,
    safe_name,
)
from analysis.table import HUMAN_NULL, HUMAN_REFERENCE, Row, write_plots, write_table
from collector.env import EnvConfig
from collector.env_pool import EnvWorkers
from collector.errors import InvadersError
from collector.outputs import writable_folder, write_json
from collector.recording import Recording
from models.common import file_sha256, format_duration
from models.data import RecordingDataset, Split
from models.networks import Discriminator, discriminator_reward, observation_of
from models.policy import (
    AgentSpec,
    CheckpointRef,
    HybridPolicy,
    HybridSpec,
    Policy,
    UniformSpec,
    build,
    build_discriminator,
    hybrid_log_likelihood,
    require_env,
    trained_episodes,
)

__all__ = ["ALLOW_OTHER_ENV", "EvaluationPlan", "check_lambdas", "evaluate", "parse_lambdas"]

MANIFEST = "evaluate.json"


def summaries(paths: list[Path], *, rollout: bool = False) -> list[st.EpisodeSummary]:
    """The episodes of ``paths`` (with at least one agent step), in file order; a
    ``rollout``'s in the order of their episode index (see :mod:`analysis.rollout`), so that
    its statistics do not depend on which env or file played which episode."""
    out, seeds = [], []
    for p in paths:
        with Recording(p) as rec:
            episodes = [e for e in rec if e.agent_steps > 0]
            out += [st.summarise(e) for e in episodes]
            seeds += [e.seed for e in episodes]
    if not rollout:
        return out
    return [out[i] for i in rollout_episode_order(seeds, str(paths[0].parent))]


def rollout_disc_rewards(folder: Path, disc_fn) -> list[np.ndarray]:
    """eq. 4.4's per-step ``r(s, a)`` of each episode of the rollout in ``folder``, in the
    order of :func:`summaries` with ``rollout=True``."""
    return rollout_measures(folder, disc_fn, None)[0]


def rollout_measures(folder: Path, disc_fn, c2st) -> tuple[list[np.ndarray] | None, object]:
    """What a row needs of its rollout's agent steps, read once: eq. 4.4's per-step
    ``r(s, a)`` of each episode (``disc_fn``; in the order of :func:`summaries` with
    ``rollout=True``) and ``c2st(episodes)`` (each None where not asked for)."""
    # Read once here: its agent view is built in a temporary folder, not in the shared cache,
    # which every row of a 51-lambda sweep would grow by tens of megabytes.
    with tempfile.TemporaryDirectory(prefix="invaders-rollout-steps-") as tmp:
        data = RecordingDataset(folder, val_fraction=0.0, cache_dir=Path(tmp))
        steps = data.all
        rewards = None
        if disc_fn is not None:
            order = rollout_episode_order([e.seed for e in steps.episodes], str(folder))
            by_file = per_episode(seen_by(data, disc_fn), disc_fn)
            rewards = [by_file[i] for i in order]
        judged = c2st(steps.episodes) if c2st is not None else None
        del steps, data  # their memory maps, before their files go
    return rewards, judged


def played_measures(episodes: list | None, folder: Path, disc: bool, c2st) -> tuple | None:
    """:func:`rollout_measures`' answer from what the rollout took of its episodes while it
    played them (:class:`analysis.rollout.PlayedEpisode`, see :class:`MeasureSpec`): the
    rewards in episode order ``k``, the c2st's episodes in the order a reader of ``folder``
    meets them (by file, then index), so that both equal the re-simulated ones. None where it
    took nothing, or not all that is asked for (``disc``: the rewards; ``c2st``: the clips)."""
    if episodes is None:
        return None
    if (disc and any(e.rewards is None for e in episodes)) or (
        c2st is not None and any(e.clips is None for e in episodes)
    ):
        return None
    rewards = None
    if disc:
        order = rollout_episode_order([e.k for e in episodes], str(folder))
        rewards = [episodes[i].rewards for i in order]
    judged = None
    if c2st is not None:
        judged = c2st([e.clips for e in sorted(episodes, key=lambda e: (e.file, e.index))])
    return rewards, judged


@torch.inference_mode()
def per_episode(split: Split, fn, batch: int = 256) -> list[np.ndarray]:
    """``fn(obs, actions) -> (B,)`` over every step of every episode of a split."""
    out = []
    for ep in split.episodes:
        values = []
        for start in range(0, len(ep), batch):
            idx = np.arange(start, min(start + batch, len(ep)))
            values.append(np.asarray(fn(ep.observations(idx), ep.actions[idx])))
        out.append(np.concatenate(values) if values else np.zeros(0))
    return out


def disc_reward_fn(disc: Discriminator, device: torch.device):
    def fn(obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        logits = disc(torch.from_numpy(obs).to(device), torch.from_numpy(actions).to(device))
        return discriminator_reward(logits).double().cpu().numpy()  # -ln(1 - D)

    fn.observation = observation_of(disc)  # what it reads: see seen_by
    return fn


def seen_by(dataset: RecordingDataset, reader) -> Split:
    """Every episode of ``dataset`` as ``reader`` (a policy, or :func:`disc_reward_fn`'s
    function) reads it: the pixels view, or the objects view for a network trained on objects
    (issue 32; ``RecordingDataset.viewed_as``, built once)."""
    return dataset.viewed_as(getattr(reader, "observation", "pixels")).all


# -- the c2st of a row ---------------------------------------------------------------------------
def c2st_groups(players: list[str]) -> list[str] | None:
    """A sample's c2st fold groups: its episodes' players where it has at least as many
    players as folds (5), else None (each episode its own group: a single-player recording,
    a rollout). The same rule on both sides of every row."""
    return list(players) if len(set(players)) >= C2STConfig.folds else None


@dataclass(frozen=True)
class RowC2ST:
    """A row's classifier two-sample tests against the human data: the full one (behaviour
    and game state) and the behaviour-only one (None where not run)."""

    full: object | None
    behaviour: object | None = None


def row_c2st(
    human_episodes: list,
    human_players: list[str],
    episodes: list,
    players: list[str] | None,
    name: str,
    seed: int,
    *,
    human_name: str = "the human data",
    permutations: int | None = None,
    resamples: int | None = None,
    report: bool = True,
) -> RowC2ST:
    """The c2st of a row's ``episodes`` (their ``players``; None: one each, a rollout)
    against the human data, as every row of ``invaders evaluate`` has it: each side grouped
    by :func:`c2st_groups`, ``min(5, groups of either side)`` folds (at least 2), seeded by
    ``seed``. A test that cannot be run (too few clips or groups) is None, and says why on
    stderr. ``permutations`` / ``resamples``: other than :class:`C2STConfig`'s (the null
    draws need neither p nor interval); ``report`` False: no line on stderr. Shared with
    :mod:`analysis.per_player`."""
    human_groups = c2st_groups(human_players)
    row_groups = c2st_groups(players) if players is not None else None
    n_human = len(set(human_players)) if human_groups else len(human_episodes)
    n_row = len(set(row_groups)) if row_groups else len(episodes)
    settings = {"seed": seed, "folds": max(2, min(C2STConfig.folds, n_human, n_row))}
    if permutations is not None:
        settings["permutations"] = permutations
    if resamples is not None:
        settings["resamples"] = resamples
    config = C2STConfig(**settings)
    arguments = dict(groups_a=human_groups, groups_b=row_groups, names=(human_name, name))
    try:
        full = classifier_two_sample_test(human_episodes, episodes, config=config, **arguments)
    except InvadersError as exc:
        if report:
            print(f"row {name}: no c2st ({exc})", file=sys.stderr, flush=True)
        return RowC2ST(None)
    try:
        behaviour = c2st_behaviour(human_episodes, episodes, config=config, **arguments)
    except InvadersError as exc:
        behaviour = None
        if report:
            print(f"row {name}: no behaviour c2st ({exc})", file=sys.stderr, flush=True)
    return RowC2ST(full, behaviour)


def attach_c2st(row: Row, result: RowC2ST | None) -> None:
    """A row's c2st columns (and intervals) from :func:`row_c2st`."""
    if result is None:
        return
    if result.full is not None:
        full = result.full
        row.c2st_accuracy, row.c2st_p = full.accuracy, full.p
        row.intervals["c2st_accuracy"] = (full.accuracy_low, full.accuracy_high)
        row.c2st_seconds = full.seconds
    if result.behaviour is not None:
        beh = result.behaviour
        row.c2st_behaviour_accuracy, row.c2st_behaviour_p = beh.accuracy, beh.p
        row.intervals["c2st_behaviour_accuracy"] = (beh.accuracy_low, beh.accuracy_high)


def attach_matched(row: Row, result: MatchedResult) -> None:
    """A row's ``--matched`` columns (and intervals) from :mod:`analysis.matched`."""
    for key, value in result.values.items():
        setattr(row, key, value)
    row.intervals.update(result.intervals)
    row.matched_seconds = result.seconds


#: z of a two-sided 95% normal interval, to read a standard error off an interval
Z95 = 1.959963984540054


def vs_reference_p(row: Row, reference: Row) -> float | None:
    """One-sided p that ``row``'s c2st accuracy is above ``reference``'s (the human-reference
    row): z = (acc_row - acc_ref) / sqrt(se_row^2 + se_ref^2), each se the half-width of the
    accuracy's 95% interval / 1.96, p = 1 - Phi(z). Both rows share the scored players' clips,
    so their accuracies are positively correlated and the independent-samples spread is an
    overestimate: conservative (p too large, never too small, for that reason). None where
    either row lacks its c2st."""
    a, r = row.c2st_accuracy, reference.c2st_accuracy
    ia, ir = row.intervals.get("c2st_accuracy"), reference.intervals.get("c2st_accuracy")
    if a is None or r is None or ia is None or ir is None:
        return None
    se = math.hypot((ia[1] - ia[0]) / (2 * Z95), (ir[1] - ir[0]) / (2 * Z95))
    if not math.isfinite(se):
        return None
    if se == 0:
        return 0.0 if a > r else (0.5 if a == r else 1.0)
    return 0.5 * math.erfc((a - r) / se / math.sqrt(2))


def make_row(
    name: str,
    lam: float | None,
    cand: list[st.EpisodeSummary],
    human: list[st.EpisodeSummary],
    loglik: list[np.ndarray] | None,
    disc_rewards: list[np.ndarray] | None,
    *,
    number: int | None = None,
    source: str = "",
) -> Row:
    """The chapter 4 statistics of ``cand`` against ``human``. "Episode score" and "reward
    Z-score" are on the thesis's shaped reward (B.1), as in Tables 5.1 and A.1; the raw game
    points have their own ``raw_*`` columns."""
    m = st.moments(cand)
    return Row(
        row=number,
        name=name,
        source=source,
        lam=lam,
        policy_likelihood=st.log_policy_likelihood(loglik) if loglik else None,
        reward_score=st.reward_score(cand, human, shaped=True),
        episode_score=m["shaped_score_mean"],
        length_score=st.length_score(cand, human),
        discriminator_reward=st.discriminator_reward_score(disc_rewards) if disc_rewards else None,
        action_pair_kl=st.action_pair_kl(cand, human),
        action_kl=st.action_kl(cand, human),
        episode_score_std=m["shaped_score_std"],
        raw_reward_score=st.reward_score(cand, human),
        raw_score_mean=m["score_mean"],
        raw_score_std=m["score_std"],
        length_mean=m["length_mean"],
        length_std=m["length_std"],
        episodes=len(cand),
    )


# -- the plan -----------------------------------------------------------------------------------
@dataclass
class Inputs:
    """Everything an evaluation reads, loaded (and hashed) before anything is written."""

    human_data: RecordingDataset
    config: EnvConfig
    human: list[st.EpisodeSummary]
    reference_source: str  # the human data's source(s): the reference row's name
    agent_specs: list[AgentSpec | UniformSpec]  # one per --agent, in order
    agent_policies: list[Policy]
    hybrid_specs: list[HybridSpec]  # one per lambda
    hybrid_policy: HybridPolicy | None  # the sweep's networks (at the first lambda)
    networks: dict  # models.policy.build's cache: every checkpoint loaded once
    others: list[RecordingDataset]
    disc_fn: Callable[[np.ndarray, np.ndarray], np.ndarray] | None  # -ln(1 - D) per step
    hashes: dict[str, str]  # sha256 by absolute path, for the manifest
    scored_episodes: set[tuple[str, int]]  # (file sha256, episode) of the human data
    judgements: JudgementReport | None
    env_notes: list[str]  # agents played in another env than the human data's (allowed)
    #: the reference players' recordings (the human-reference row), None without reference rows
    reference_data: RecordingDataset | None = None
    #: eq. 4.4's discriminator, by checkpoint (what a rollout is asked to score with) and loaded
    disc_ref: CheckpointRef | None = None
    discriminator: Discriminator | None = None
    #: ``--matched N:K``'s starts in the human data and the people's own windows there
    matched: MatchedStarts | None = None


def _sources(dataset: RecordingDataset) -> str:
    return "+".join(sorted({str(f["source"]) for f in dataset.files}))


def agent_spec_of(agent: str, config: EnvConfig):
    """The policy spec of ``--agent AGENT`` (a run, or a built-in row of
    :func:`analysis.plan.builtin_agent`); the built-in rows play in ``config``, the human
    data's game."""
    kind = builtin_agent(agent)
    if kind is None:
        return AgentSpec(CheckpointRef.of(agent))
    if kind[0] == UNIFORM:
        return UniformSpec(config)
    if kind[0] == "scripted":
        return ScriptedSpec(kind[1], kind[2], label=agent, env=config)
    return CohortSpec(kind[1], env=config)


def _reference_data(plan: EvaluationPlan, scored: RecordingDataset) -> RecordingDataset:
    """The human-reference row's recordings: ``--reference-players``', else every player of
    ``--data`` (its ``--source``) other than the scored ones."""
    scored_players = sorted({str(f["player"]) for f in scored.files})
    try:
        reference = RecordingDataset(
            plan.data,
            val_fraction=0.0,
            players=plan.reference_players,
            exclude_players=None if plan.reference_players else scored_players,
            sources=plan.sources,
        )
    except InvadersError as exc:
        if plan.reference_players or "leaves out every player" not in str(exc):
            raise
        raise InvadersError(
            "the human-reference row needs recordings of players other than the scored ones "
            f"({', '.join(scored_players)}) in --data; there are none"
        ) from None
    missing = sorted(
        set(plan.reference_players or ()) - {str(f["player"]) for f in reference.files}
    )
    if missing:
        raise InvadersError(
            f"--reference-players {' '.join(missing)}: no matching recording in --data is of "
            f"{'that player' if len(missing) == 1 else 'those players'}"
        )
    if reference.env_config != scored.env_config:
        raise InvadersError(
            "the reference players' recordings were made with another environment config than "
            "the scored players'"
        )
    return reference


def load_inputs(plan: EvaluationPlan, device: torch.device) -> Inputs:
    """Load and check everything ``plan`` names; bad input fails here, before any write."""
    # --reference-players alone: the scored players are the others
    others = None if plan.scored_players else plan.reference_players
    human_data = RecordingDataset(
        plan.data,
        val_fraction=0.0,
        players=plan.scored_players,
        exclude_players=others,
        sources=plan.sources,
        progress=True,
        exclude_flag="--reference-players",
    )
    config = human_data.env_config
    reference_data = _reference_data(plan, human_data) if plan.reference_rows else None
    networks: dict = {}  # the one build cache: every checkpoint of the evaluation loaded once
    disc, disc_ref = None, None
    if plan.hybrid or plan.discriminator:
        disc_ref = CheckpointRef.of(plan.discriminator or plan.hybrid[1])
        disc = build_discriminator(disc_ref, device, networks, config)
    agent_specs = [agent_spec_of(agent, config) for agent in plan.agents]
    agent_policies = [build(spec, device, networks) for spec in agent_specs]
    hybrid_specs, hybrid_policy = [], None
    if plan.hybrid:
        policy_ref, disc_ref = (CheckpointRef.of(run) for run in plan.hybrid)
        t = plan.hybrid_temperature
        hybrid_specs = [HybridSpec(policy_ref, disc_ref, lam, t) for lam in plan.lambdas]
        hybrid_policy = build(hybrid_specs[0], device, networks)
    # Each agent plays in the env it was trained in; another than the human data's is refused
    # unless the plan allows it, and then the table says so.
    env_notes = []
    played = list(zip(plan.agents, agent_policies, strict=True))
    if hybrid_policy is not None:
        played.append((plan.hybrid[0], hybrid_policy))
    for what, policy in played:
        allow, flag = plan.allow_other_env, ALLOW_OTHER_ENV
        diff = require_env(what, policy.env_config, config, allow=allow, flag=flag)
        if diff:
            env_notes.append(f"{what} was trained and played in another environment: {diff}")
    others = [RecordingDataset(path, val_fraction=0.0) for path in plan.compare]
    for path, other in zip(plan.compare, others, strict=True):
        if other.env_config != config:
            raise InvadersError(
                f"{path} was recorded with another environment config than the human data"
            )
    judgements = read_judgements(plan.judgements) if plan.judgements else None
    refs = [ref for spec in [*agent_specs, *hybrid_specs[:1]] for ref in spec.checkpoints]
    if plan.discriminator:
        refs.append(CheckpointRef.of(plan.discriminator))
    hashes = {ref.path: ref.sha256 for ref in refs}
    for dataset in (human_data, reference_data):
        files = dataset.files if dataset is not None else []
        hashes.update({str(Path(f["path"]).resolve()): f["sha256"] for f in files})
    hashes.update({p: file_sha256(Path(p)) for p in plan.judgements})
    human_files = [Path(f["path"]) for f in human_data.files]
    matched = None
    if plan.matched:  # drawn here, so a K no episode is long enough for fails before any write
        n, k = matched_numbers(plan.matched)
        try:
            views = views_of(seen_by(human_data, None))
            matched = MatchedStarts.draw(human_files, n, k, plan.seed, views=views)
        except InvadersError as exc:
            raise InvadersError(f"--matched {plan.matched}: {exc}") from None
    return Inputs(
        human_data=human_data,
        config=config,
        human=summaries(human_files),
        reference_source=_sources(human_data),
        agent_specs=agent_specs,
        agent_policies=agent_policies,
        hybrid_specs=hybrid_specs,
        hybrid_policy=hybrid_policy,
        networks=networks,
        others=others,
        disc_fn=disc_reward_fn(disc, device) if disc is not None else None,
        disc_ref=disc_ref,
        discriminator=disc,
        hashes=hashes,
        scored_episodes={(f["sha256"], e) for f in human_data.files for e in f["episodes"]},
        judgements=judgements,
        env_notes=env_notes,
        reference_data=reference_data,
        matched=matched,
    )


def load_manifest(out: str | Path) -> dict:
    """What an evaluation in ``out`` was started with (for ``--resume``): ``args`` (the
    arguments) and ``inputs`` (the sha256 of each checkpoint and recording, by path)."""
    path = Path(out) / MANIFEST
    try:
        manifest = json.loads(path.read_text())
        if not isinstance(manifest, dict):
            raise ValueError
        if manifest.get("version") in (1, 2):
            raise InvadersError(
                f"cannot resume: {path} was written by an older invaders; start the "
                "evaluation again in another folder"
            )
        if manifest.get("version") != MANIFEST_VERSION or not all(
            isinstance(manifest.get(k), dict) for k in ("args", "inputs")
        ):
            raise ValueError
        return manifest
    except FileNotFoundError:
        raise InvadersError(f"cannot resume: {path} does not exist") from None
    except (ValueError, KeyError, TypeError):
        raise InvadersError(f"cannot resume: {path} is not an evaluation manifest") from None


def check_results_folder(out: Path, *, resume: bool, overwrite: bool) -> None:
    """Refuse ``out`` unless it is free, replaced (``overwrite``) or resumed (then it must hold
    a manifest)."""
    if resume:
        load_manifest(out)  # a clear error if there is nothing to resume
    elif out.exists() and any(out.iterdir()) and not overwrite:
        raise InvadersError(
            f"{out} already holds results; pass --resume to finish them or --overwrite to "
            "replace them"
        )


def open_results(out: Path, plan: EvaluationPlan, hashes: dict[str, str], *, resume: bool) -> None:
    """Start ``out`` (write the manifest), or check that a resumed evaluation is the same one:
    the same arguments and unchanged checkpoints, recordings and judgement files (``hashes``:
    the sha256 of each, by absolute path)."""
    if not resume:
        writable_folder(out)
        manifest = {"version": MANIFEST_VERSION, "args": plan.args(), "inputs": hashes}
        write_json(out / MANIFEST, manifest)
        return
    before = load_manifest(out)
    if before["args"] != plan.args():
        raise InvadersError(f"cannot resume: the arguments differ from {out / MANIFEST}")
    changed = [k for k, v in before["inputs"].items() if hashes.get(k) != v]
    if changed:
        raise InvadersError(f"cannot resume: {changed[0]} has changed since the evaluation began")


def _complete_rollouts(folder: Path, episodes: int, seed: int) -> list[Path] | None:
    """The recordings of a finished row's rollouts, or None if the row must be played: every
    episode ``k`` of ``0..episodes-1`` (game seed ``seed + k``) once, with that rollout seed."""
    paths = sorted(folder.glob("*.h5"))
    if not paths or any(folder.glob("*.journal")):
        return None
    seeds = []
    try:
        for p in paths:
            with Recording(p) as rec:
                if rec.metadata.get("rollout_seed") != seed:
                    return None
                seeds += [e.seed for e in rec]
    except InvadersError:
        return None
    return paths if sorted(seeds) == [seed + k for k in range(episodes)] else None


def _clear_row(folder: Path, prefix: str) -> None:
    """Remove the recordings of an incomplete (or replaced) row before it is played again, so
    that no file of another layout (other ``--envs`` or ``--episodes-per-task``) stays beside
    the new ones: only regular files named as this row's rollouts (``prefix-...env..h5``)."""
    for path in folder.glob(f"{prefix}-*env*.h5") if folder.is_dir() else ():
        if path.is_file() and not path.is_symlink():
            path.unlink()


# -- the row runner -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Sample:
    """The people a row is compared with: their episodes' summaries, the episodes as a reader
    sees them (``steps(reader)``: a policy's likelihood, the discriminator reward; the c2st
    reads the pixels view), each episode's player (the c2st's groups) and what the c2st calls
    them."""

    summaries: list[st.EpisodeSummary]
    steps: Callable[[object], Split]
    players: list[str]
    name: str = "the human data"

    @staticmethod
    def of(dataset: RecordingDataset, summaries_: list[st.EpisodeSummary]) -> Sample:
        return Sample(summaries_, lambda reader: seen_by(dataset, reader), players_of(dataset))


@dataclass
class Played:
    """A row's rollout, played here or on a cluster (``how``: ``played``) or read back from
    disk (``read back``): its files, its episodes' summaries in episode order ``k``, and what
    it took of them while it played (:class:`analysis.rollout.PlayedEpisode`; None when read
    back)."""

    name: str
    folder: Path
    paths: list[Path]
    summaries: list[st.EpisodeSummary]
    measured: list | None
    how: str


class RowRunner:
    """Plays (or, resuming, reads back) each row's rollouts and computes its statistics.

    Rows are numbered from the first candidate (1, 2, ...); the reference row (the human data
    compared with itself) has no number. Each row's bootstrap and permutation draws are seeded
    from the evaluation's seed and the row's name, so they do not depend on the other rows.

    A rollout is played once (:meth:`submit`, :meth:`play`) and takes, while it plays, what
    its rows need (eq. 4.4's rewards, the c2st's clips: :class:`analysis.rollout.MeasureSpec`);
    :meth:`candidate` scores it against a :class:`Sample` (the evaluation's human data, or
    :mod:`analysis.per_player`'s held-out episodes of one player). ``inputs``: the
    evaluation's (its row kinds: the reference rows, agents, recordings, the sweep); None: a
    runner of candidate rows only, its checkpoints loaded through ``cache``.
    """

    def __init__(
        self,
        plan: EvaluationPlan,
        inputs: Inputs | None,
        out: Path,
        *,
        resume: bool,
        overwrite: bool,
        pool: EnvWorkers | None,
        executor=None,
        lambda_batch: int = DEFAULT_LAMBDA_BATCH,
        device: torch.device | None = None,
        cache: dict | None = None,
    ):
        self.plan, self.inputs, self.out = plan, inputs, out
        self.resume, self.overwrite, self.pool = resume, overwrite, pool
        self.human = Sample.of(inputs.human_data, inputs.human) if inputs is not None else None
        self.disc_fn = inputs.disc_fn if inputs is not None else None
        # Who plays the rollouts: here (when a row needs them, the hybrid rows lambda_batch at
        # a time), or an executor such as analysis.cluster.RayRollouts (all at once, from
        # submit_all). Every checkpoint through one build cache.
        cache = inputs.networks if inputs is not None else cache
        self.rollouts = executor or LocalRollouts(
            pool, device=device, lambda_batch=lambda_batch, cache=cache
        )
        # what each rollout takes while it plays, so that no row is re-simulated: eq. 4.4's
        # r(s, a) and the c2st's clips
        disc_ref = inputs.disc_ref if inputs is not None else None
        self.measure = MeasureSpec(disc_ref, (C2STConfig.clip_steps,) if plan.c2st else ())
        self.jobs: dict[str, object] = {}  # row name -> its rollout's handle
        self._human_parts: list[np.ndarray] | None = None  # see _parts
        self.numbered = 0  # candidate rows finished so far
        self.played = 0  # rows whose rollouts were played in this process so far
        self.play_seconds = 0.0  # time spent waiting for them, for the ETA
        self.t0 = time.perf_counter()

    def submit_all(self) -> None:
        """Hand every row's rollout that is not already complete to the rollout runner; the
        rows complete on disk are read back."""
        for spec in [*self.inputs.agent_specs, *self.inputs.hybrid_specs]:
            self.submit(spec)

    def submit(self, spec) -> None:
        """Hand ``spec``'s rollout to the rollout runner, unless it is complete on disk and
        the evaluation resumes (then :meth:`play` reads it back)."""
        plan, name = self.plan, spec.name
        folder = self.out / "rollouts" / safe_name(name)
        if self.resume and _complete_rollouts(folder, plan.episodes, plan.seed) is not None:
            return
        if self.resume or self.overwrite:
            _clear_row(folder, safe_name(name))  # a resumed row's partial files go
        # each agent plays in the env it was trained in (load_inputs checked it)
        options = RolloutOptions(
            episodes=plan.episodes,
            num_envs=plan.num_envs,
            seed=plan.seed,
            name=name,
            overwrite=self.overwrite or self.resume,
        )
        self.jobs[name] = self.rollouts.submit(RolloutJob(spec, folder, options, self.measure))

        # Each kind of row.

    def reference(self) -> Row:
        inputs = self.inputs
        hybrid = inputs.hybrid_policy
        if self._sweep_scores(hybrid):  # eq. 4.4 from the sweep's one pass over the human data
            rewards = [r[np.arange(len(a)), a] for _, r, a in map(_split_pi_r_a, self._parts())]
        elif inputs.disc_fn:
            rewards = per_episode(seen_by(inputs.human_data, inputs.disc_fn), inputs.disc_fn)
        else:
            rewards = None
        name = inputs.reference_source
        row = self._row(name, None, inputs.human, None, rewards, source=name, reference=True)
        if inputs.matched is not None:  # the people's own lives lost and score over K steps
            options = self._matched_options(name)
            seed, resamples = options["seed"], options["resamples"]
            attach_matched(row, own_columns(inputs.matched.people, seed=seed, resamples=resamples))
        self._report(row, "reference")
        return row

    def reference_rows(self) -> list[Row]:
        """``human-reference`` (the reference players' recordings as a row) and, with
        ``--null-draws``, ``human-null``: see :func:`analysis.table.table_note`."""
        rows = [self.human_reference()]
        if self.plan.null_draws:
            null = self.human_null()
            rows += [null] if null is not None else []
        return rows

    def human_reference(self) -> Row:
        inputs = self.inputs
        data = inputs.reference_data
        rewards = (
            per_episode(seen_by(data, inputs.disc_fn), inputs.disc_fn) if inputs.disc_fn else None
        )
        files = [Path(f["path"]) for f in data.files]
        name = HUMAN_REFERENCE
        row = self._row(name, None, summaries(files), None, rewards, _sources(data), numbered=False)
        attach_c2st(row, self._c2st(name, players_of(data))(data.all.episodes))
        if inputs.matched is not None:  # its matched twin: the people's own windows halved
            attach_matched(row, human_twin(inputs.matched, **self._matched_options(name)))
        self._report(row, "reference")
        return row

    def human_null(self) -> Row | None:
        """The scored episodes split in two at random, ``--null-draws`` times (by player where
        each half has at least 5 players, else by episode), one half tested against the
        other: the c2st accuracy's mean, sd and 95th percentile over the draws. The other
        statistics are the first draw's (half A as the row, half B as the human data)."""
        human, plan = self.inputs.human_data, self.plan
        episodes, players = human.all.episodes, players_of(human)
        summaries_ = self.inputs.human
        folds = C2STConfig.folds
        by_player = len(set(players)) >= 2 * folds
        if len(episodes) < 4:
            print(
                f"no {HUMAN_NULL} row: {len(episodes)} scored episodes cannot be split into "
                "two halves of at least 2",
                file=sys.stderr,
                flush=True,
            )
            return None

        def split(j: int) -> tuple[list[int], list[int]]:
            rng = np.random.default_rng([plan.seed, zlib.crc32(HUMAN_NULL.encode()), j])
            if by_player:
                names = sorted(set(players))
                chosen = set(rng.permutation(names)[: len(names) // 2].tolist())
                half = [i for i, p in enumerate(players) if p in chosen]
            else:
                half = sorted(rng.permutation(len(episodes))[: len(episodes) // 2].tolist())
            return half, [i for i in range(len(episodes)) if i not in set(half)]

        full, behaviour = [], []
        draws = plan.null_draws if plan.c2st else 0  # --no-c2st: the first split's statistics
        for j in range(draws):
            half, other = split(j)
            result = row_c2st(
                [episodes[i] for i in other],
                [players[i] for i in other] if by_player else [str(i) for i in other],
                [episodes[i] for i in half],
                [players[i] for i in half] if by_player else None,
                f"{HUMAN_NULL} draw {j + 1}",
                plan.seed + j,
                human_name="the other half",
                permutations=0,
                resamples=1,
                report=False,
            )
            if result.full is not None:
                full.append(result.full.accuracy)
            if result.behaviour is not None:
                behaviour.append(result.behaviour.accuracy)
        half, other = split(0)
        row = make_row(
            HUMAN_NULL,
            None,
            [summaries_[i] for i in half],
            [summaries_[i] for i in other],
            None,
            None,
            source=_sources(human),
        )
        for what, ran in (("c2st", full), ("behaviour c2st", behaviour)):
            if len(ran) < draws:
                print(
                    f"row {HUMAN_NULL}: the {what} ran on {len(ran)} of the {draws} "
                    "draws (the others' halves had too few clips or groups)",
                    file=sys.stderr,
                    flush=True,
                )
        if len(full) >= 2:
            row.c2st_accuracy = float(np.mean(full))
            row.c2st_null_sd = float(np.std(full, ddof=1))
            row.c2st_null_p95 = float(np.percentile(full, 95))
        if len(behaviour) >= 2:
            row.c2st_behaviour_accuracy = float(np.mean(behaviour))
        self._report(row, "reference")
        return row

    def agent(self, spec, policy: Policy) -> Row:
        return self._candidate(policy, spec.name, None, in_sample=self._in_sample(spec))

    def _in_sample(self, spec) -> bool | None:
        """Whether a run of ``spec`` was trained on an episode of the human data (None: not
        a trained row, or unknown): :func:`models.policy.trained_episodes`."""
        seen = trained_episodes(spec)
        if seen is None:
            return None
        scored = self.inputs.scored_episodes
        whole_files = {sha for sha, e in seen if e is None}
        return bool(seen & scored) or any(sha in whole_files for sha, _ in scored)

    def existing(self, path: str, dataset: RecordingDataset) -> Row:
        """Recordings that exist already as a row: scripted players, saved rollouts, people."""
        inputs = self.inputs
        rewards = (
            per_episode(seen_by(dataset, inputs.disc_fn), inputs.disc_fn)
            if inputs.disc_fn
            else None
        )
        files = [Path(f["path"]) for f in dataset.files]
        row = self._row(Path(path).stem, None, summaries(files), None, rewards, _sources(dataset))
        attach_c2st(row, self._c2st(row.name, players_of(dataset))(dataset.all.episodes))
        self._report(row, "recorded")
        return row

    def _sweep_scores(self, hybrid: HybridPolicy | None) -> bool:
        """Whether the sweep's ``r(s, .)`` is eq. 4.4's: its discriminator is the evaluation's
        (one build cache: the same network) at temperature 1."""
        return (
            hybrid is not None
            and hybrid.discriminator is self.inputs.discriminator
            and hybrid.temperature == 1.0
        )

    def _parts(self) -> list[np.ndarray]:
        """The sweep's ``pi(.|s)``, ``r(s, .)`` and the human's actions on every step of the
        human data (:func:`_pi_and_r`), computed once: the reference row's eq. 4.4 and every
        lambda's likelihood read them."""
        if self._human_parts is None:
            first = self.inputs.hybrid_policy
            steps = seen_by(self.inputs.human_data, first)
            self._human_parts = per_episode(steps, _pi_and_r(first))
        return self._human_parts

    def hybrid_sweep(self) -> list[Row]:
        first = self.inputs.hybrid_policy
        # pi(.|s) and r(s, .) on the human data do not depend on lambda: compute them once,
        # then each lambda's likelihood (eq. 4.5 of eq. 5.1) is arithmetic.
        parts = self._parts()
        rows = []
        in_sample = self._in_sample(self.inputs.hybrid_specs[0])  # one policy and one D for all
        for spec in self.inputs.hybrid_specs:
            hybrid = build(spec, first.device, self.inputs.networks)  # the same two networks
            loglik = [hybrid_log_likelihood(*_split_pi_r_a(x), spec.lam) for x in parts]
            rows.append(self._candidate(hybrid, spec.name, spec.lam, loglik, in_sample))
        return rows

    # What they share.
    def play(self, name: str) -> Played:
        """The rollout of the row ``name``: played (submitted by :meth:`submit`), or read back
        from disk."""
        folder = self.out / "rollouts" / safe_name(name)
        measured = None  # what the rollout took while it played, if it did
        if name in self.jobs:  # submitted: played here (or on the cluster)
            started = time.perf_counter()
            handle = self.jobs.pop(name)
            paths = self.rollouts.result(handle)
            if hasattr(self.rollouts, "measures"):
                measured = self.rollouts.measures(handle)
            self.play_seconds += time.perf_counter() - started
            # a batch of hybrid rows is played at once: the runner counts them all
            self.played = getattr(self.rollouts, "completed", self.played + 1)
            how = "played"
        else:
            paths = _complete_rollouts(folder, self.plan.episodes, self.plan.seed)
            how = "read back"
        return Played(name, folder, paths, summaries(paths, rollout=True), measured, how)

    def _candidate(
        self, policy: Policy, name: str, lam: float | None, loglik=None, in_sample=None
    ) -> Row:
        return self.candidate(self.play(name), policy, lam, loglik, in_sample)

    def candidate(
        self,
        played: Played,
        policy: Policy,
        lam: float | None = None,
        loglik=None,
        in_sample=None,
        *,
        sample: Sample | None = None,
        number: int | None = None,
        label: str | None = None,
    ) -> Row:
        """The row of ``played`` (a rollout of ``policy``) against ``sample`` (default: the
        evaluation's human data): the statistics, eq. 4.4 (with a discriminator), the
        likelihood of the sample under ``policy`` (unless ``loglik`` is given), the c2st,
        and with ``--bootstrap`` the intervals and permutation p-values. ``number``: the row's
        number (default: the next one; given, no progress line is printed); ``label``: what
        seeds its draws and names it in the c2st's lines (default its name)."""
        sample = sample or self.human
        name, label = played.name, label or played.name
        if loglik is None and hasattr(policy, "log_likelihood"):  # a scripted player has none
            loglik = per_episode(sample.steps(policy), policy.log_likelihood)
        c2st = self._c2st(label, sample=sample) if self.plan.c2st else None
        taken = played_measures(played.measured, played.folder, self.disc_fn is not None, c2st)
        # a row read back (--resume) is re-simulated: its rollout took nothing in this process
        rewards, judged = taken or rollout_measures(played.folder, self.disc_fn, c2st)
        row = self._row(
            name, lam, played.summaries, loglik, rewards, f"agent:{safe_name(name)}",
            human=sample.summaries, number=number, label=label,
        )  # fmt: skip
        row.in_sample = in_sample
        attach_c2st(row, judged)
        if sample is self.human and self.inputs is not None and self.inputs.matched is not None:
            self.matched_row(row, policy, label, loglik)
        if number is None:
            self._report(row, played.how)
        return row

    def matched_row(self, row: Row, policy, label: str, loglik) -> None:
        """``--matched``: ``policy``'s continuations from the starts (played into
        ``OUT/matched/``, or a finished file of them kept) against the people's own next steps
        (:mod:`analysis.matched`); ``loglik``: the row's ``ln pi(a | s)`` on every step of the
        human data (None: a scripted player)."""
        starts, started = self.inputs.matched, time.perf_counter()
        folder = writable_folder(self.out / "matched")
        path = folder / f"{safe_name(label)}-takeover.h5"
        windows = play_matched(
            policy, starts, path, self.inputs.config, label=label, overwrite=self.overwrite
        )
        playing = time.perf_counter() - started
        ll = None
        if loglik:
            ll = window_loglik(loglik, seen_by(self.inputs.human_data, policy).episodes, starts)
        options = self._matched_options(label)
        result = matched_statistics(
            windows, starts.people, loglik=ll, groups=starts.groups(), name=label, **options
        )
        result.seconds = time.perf_counter() - started
        attach_matched(row, result)
        print(
            f"row {label}: matched {self.plan.matched} in {result.seconds:.1f} s "
            f"(continuations {playing:.1f} s)",
            file=sys.stderr,
            flush=True,
        )

    def _matched_options(self, label: str) -> dict:
        config = C2STConfig(seed=self.plan.seed) if self.plan.c2st else None
        return dict(
            seed=[self.plan.seed, zlib.crc32(f"matched {label}".encode())],
            resamples=self.plan.bootstrap,
            c2st=config,
            report=lambda line: print(line, file=sys.stderr, flush=True),
        )

    def _c2st(self, name: str, groups: list | None = None, sample: Sample | None = None):
        """The classifier two-sample tests of a row's episodes against ``sample`` (default:
        the human data; :func:`row_c2st`): ``groups`` are its episodes' players
        (recordings), None for a rollout. None where ``--no-c2st``."""
        sample = sample or self.human

        def test(episodes):
            if not self.plan.c2st:
                return None
            human = sample.steps(None).episodes  # the pixels view: the clips read frames
            return row_c2st(
                human, sample.players, episodes, groups, name, self.plan.seed,
                human_name=sample.name,
            )  # fmt: skip

        return test

    def _row(
        self, name, lam, cand, loglik, rewards, source: str, reference=False, numbered=True,
        *, human=None, number=None, label=None,
    ) -> Row:  # fmt: skip
        """A row of ``cand`` against the human data (or ``human``, summaries); ``reference``:
        the human data itself (no tests); ``numbered``: a candidate (the reference rows are
        not), numbered ``number`` (default: the next); ``label`` seeds its draws (default
        ``name``)."""
        human = self.inputs.human if human is None else human
        numbered = numbered and not reference
        counted = numbered and number is None
        if counted:
            number = self.numbered + 1
        elif not numbered:
            number = None
        row = make_row(name, lam, cand, human, loglik, rewards, number=number, source=source)
        n = self.plan.bootstrap
        if n:
            seed = [self.plan.seed, zlib.crc32((label or name).encode())]
            row.intervals = st.bootstrap_intervals(
                cand, human, loglik=loglik, disc_rewards=rewards, resamples=n, seed=seed
            )
            if not reference:
                p = st.permutation_pvalues(cand, human, permutations=n, seed=seed)
                row.score_p, row.length_p, row.action_pair_p = (
                    p["score_p"],
                    p["length_p"],
                    p["action_pair_p"],
                )
        if counted:
            self.numbered += 1
        return row

    def _report(self, row: Row, how: str) -> None:
        elapsed = time.perf_counter() - self.t0
        figures = f"score {row.episode_score:.1f} (shaped), length {row.length_mean:.0f} steps"
        if row.row is None:
            print(f"reference {row.name}: {figures}", file=sys.stderr, flush=True)
            return
        total = self.plan.candidate_rows
        # the rows still to play (not those of a batch played ahead), at the rate rows were
        # played so far (time spent playing only: loading, the reference row and rows read
        # back are not in it)
        ahead = getattr(self.rollouts, "played_ahead", lambda handle: False)
        to_play = sum(1 for handle in self.jobs.values() if not ahead(handle))
        eta = ""
        if self.played and to_play > 0:
            eta = f" ETA {format_duration(self.play_seconds / self.played * to_play)}"
        when = f"{format_duration(elapsed)} elapsed" if how == "played" else how
        print(
            f"row {row.row}/{total} {row.name}: {figures} ({when}){eta}",
            file=sys.stderr,
            flush=True,
        )


def _pi_and_r(hybrid: HybridPolicy):
    """Per step: ``pi(.|s)``, ``r(s, .)`` and the human's action, as one ``(B, 2A + 1)`` array
    (split by :func:`_split_pi_r_a`)."""

    def fn(obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        pi, r = (x.cpu().numpy() for x in hybrid.parts(obs))  # float64, as the hybrid plays
        return np.concatenate([pi, r, actions.reshape(-1, 1).astype(np.float64)], axis=1)

    return fn


def _split_pi_r_a(parts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = (parts.shape[1] - 1) // 2
    return parts[:, :n], parts[:, n : 2 * n], parts[:, 2 * n].astype(np.int64)


# -- the whole evaluation -----------------------------------------------------------------------
def evaluate(data: list[str], out: str | Path, **keywords) -> list[Row]:
    """:func:`run_evaluation` of the plan of ``data`` and the :class:`EvaluationPlan` fields in
    ``keywords`` (``agents``, ``compare``, ``hybrid``, ``lambdas``, ...); the other keywords
    are :func:`run_evaluation`'s."""
    how = ("device", "overwrite", "resume", "workers", "executor", "lambda_batch")
    runtime = {k: keywords.pop(k) for k in how if k in keywords}
    return run_evaluation(EvaluationPlan.make(data=data, **keywords), out, **runtime)


def run_evaluation(
    plan: EvaluationPlan,
    out: str | Path,
    *,
    device: torch.device | None = None,
    overwrite: bool = False,
    resume: bool = False,
    workers: int = 1,
    executor=None,
    lambda_batch: int = DEFAULT_LAMBDA_BATCH,
) -> list[Row]:
    """Write ``table.csv``, ``table.md``, ``plots/*.png`` and ``rollouts/`` under ``out``.

    With ``resume``, ``plan`` must be the one in ``out/evaluate.json`` (see
    :func:`load_manifest`); rows whose rollouts are complete are read back. ``workers`` > 1
    steps the rollouts' envs in that many processes, and ``lambda_batch`` hybrid rows play
    together, one forward pass of the policy and one of the discriminator per step for all of
    them. ``executor`` (e.g. :class:`analysis.cluster.RayRollouts`) plays the rows' rollouts
    elsewhere, all submitted before the first is needed. The table is the same either way.
    An evaluation refused before its first rollout (a cluster that cannot be reached) leaves
    nothing behind.
    """
    device = device or torch.device("cpu")
    out = Path(out)
    check_lambda_batch(lambda_batch)
    check_results_folder(out, resume=resume, overwrite=overwrite)
    inputs = load_inputs(plan, device)
    created = not out.exists()
    open_results(out, plan, inputs.hashes, resume=resume)
    # One pool of env workers for every row; nullcontext() steps the envs in this process.
    with EnvWorkers(workers) if workers > 1 else contextlib.nullcontext() as pool:
        runner = RowRunner(
            plan,
            inputs,
            out,
            resume=resume,
            overwrite=overwrite,
            pool=pool,
            executor=executor,
            lambda_batch=lambda_batch,
            device=device,
        )
        try:
            runner.submit_all()
        except BaseException:
            if not resume:  # nothing was played: the refused evaluation leaves nothing
                (out / MANIFEST).unlink(missing_ok=True)
                if created and out.is_dir() and not any(out.iterdir()):
                    out.rmdir()
            raise
        rows = [runner.reference()]
        if plan.reference_rows:
            rows += runner.reference_rows()
        rows += [
            runner.agent(spec, policy)
            for spec, policy in zip(inputs.agent_specs, inputs.agent_policies, strict=True)
        ]
        rows += [
            runner.existing(path, other)
            for path, other in zip(plan.compare, inputs.others, strict=True)
        ]
        if inputs.hybrid_policy is not None:
            rows += runner.hybrid_sweep()
    reference = next((r for r in rows if r.name == HUMAN_REFERENCE and r.row is None), None)
    if reference is not None:
        for row in rows:
            if row.row is not None:
                row.c2st_vs_reference_p = vs_reference_p(row, reference)
    if inputs.judgements is not None:
        inputs.judgements.attach(rows)
        inputs.judgements.write(out)
    write_table(rows, out, bootstrap=plan.bootstrap, notes=inputs.env_notes, matched=plan.matched)
    if plan.hybrid and len(plan.lambdas) > 1:
        write_plots(rows, out / "plots")
    return rows
