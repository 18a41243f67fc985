"""The row runner of ``invaders evaluate`` (:class:`RowRunner`): plays (or, resuming, reads
back) each row's rollouts and turns its episodes into a :class:`analysis.table.Row` with its
statistics, likelihoods, c2st, bootstrap intervals and permutation tests, against a
:class:`Sample` of people (the evaluation's human data, or :mod:`analysis.per_player`'s held-out
episodes of one player).

What a row needs of its rollout is taken while it plays (:class:`analysis.rollout.MeasureSpec`)
or, for a row read back, read once from its files (:func:`rollout_measures`). The plan, the
loading of what it names (:func:`analysis.evaluate.load_inputs`, into :class:`Inputs`) and the
table's assembly are :mod:`analysis.evaluate`'s.
"""

from __future__ import annotations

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
from analysis.cluster import LocalRollouts, RolloutJob
from analysis.judgements import JudgementReport
from analysis.matched import (
    MatchedResult,
    MatchedStarts,
    human_twin,
    matched_statistics,
    own_columns,
    play_matched,
    window_loglik,
)
from analysis.plan import DEFAULT_LAMBDA_BATCH, EvaluationPlan
from analysis.rollout import MeasureSpec, RolloutOptions, rollout_episode_order, safe_name
from analysis.table import HUMAN_NULL, HUMAN_REFERENCE, Row
from collector.env import EnvConfig
from collector.env_pool import EnvWorkers
from collector.errors import InvadersError
from collector.outputs import writable_folder
from collector.recording import Recording
from models.common import format_duration
from models.data import RecordingDataset, Split
from models.networks import Discriminator
from models.policy import (
    AgentSpec,
    CheckpointRef,
    HybridPolicy,
    HybridSpec,
    Policy,
    UniformSpec,
    build,
    hybrid_log_likelihood,
    trained_episodes,
)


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


# -- what the rows read -------------------------------------------------------------------------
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


def sources_of(dataset: RecordingDataset) -> str:
    """A dataset's sources, joined by ``+``: the name of its row."""
    return "+".join(sorted({str(f["source"]) for f in dataset.files}))


# -- the row runner -----------------------------------------------------------------------------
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
        row = self._row(
            name, None, summaries(files), None, rewards, sources_of(data), numbered=False
        )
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
            source=sources_of(human),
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
        row = self._row(Path(path).stem, None, summaries(files), None, rewards, sources_of(dataset))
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
