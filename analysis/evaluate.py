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
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from analysis import statistics as st
from analysis.cluster import LocalRollouts, PolicySpec, RolloutJob, check_lambda_batch
from analysis.judgements import JudgementReport, read_judgements
from analysis.rollout import rollout_episode_order, safe_name
from analysis.table import Row, write_plots, write_table
from collector.env import EnvConfig
from collector.env_pool import EnvWorkers
from collector.errors import InvadersError
from collector.outputs import writable_folder
from collector.recording import Recording
from models.common import file_sha256, format_duration
from models.data import RecordingDataset, Split
from models.networks import Discriminator, discriminator_reward
from models.policy import (
    HybridPolicy,
    Policy,
    hybrid_name,
    hybrid_reward,
    load_discriminator,
    load_policy,
    require_env,
)

#: the override of :func:`models.policy.require_env` (the table records what it allowed)
ALLOW_OTHER_ENV = "--allow-other-env"

MANIFEST = "evaluate.json"
#: hybrid rows played together (each with its own ``--envs`` emulators); the results are the same
DEFAULT_LAMBDA_BATCH = 8
#: 3: each rollout episode has its own action stream (older rollouts are other episodes)
MANIFEST_VERSION = 3
DEFAULT_BOOTSTRAP = 1000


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
    # Read once here: its agent view is built in a temporary folder, not in the shared cache,
    # which every row of a 51-lambda sweep would grow by tens of megabytes.
    with tempfile.TemporaryDirectory(prefix="invaders-rollout-steps-") as tmp:
        steps = RecordingDataset(folder, val_fraction=0.0, cache_dir=Path(tmp)).all
        rewards = per_episode(steps, disc_fn)
        order = rollout_episode_order([e.seed for e in steps.episodes], str(folder))
        del steps  # its memory maps, before their files go
    return [rewards[i] for i in order]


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

    return fn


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


def parse_lambdas(text: str) -> list[float]:
    """``start:stop:count`` (inclusive, like the thesis's 0:2:51) or a comma-separated list of
    distinct finite lambdas >= 0 (two that name the same row, to 3 decimals, are refused)."""
    try:
        if ":" in text:
            start, stop, count = text.split(":")
            n = int(count)
            if n < 1:
                raise InvadersError(
                    f"--lambdas {text}: the count must be at least 1, not {n}"
                ) from None
            values = [float(x) for x in np.linspace(float(start), float(stop), n)]
        else:
            values = [float(x) for x in text.split(",")]
    except ValueError:
        raise InvadersError(f"--lambdas must be START:STOP:COUNT or a list, not {text!r}") from None
    return check_lambdas(values, f"--lambdas {text}")


def check_lambdas(values: list[float], what: str = "the lambdas") -> list[float]:
    """Refuse a lambda that is not a finite number >= 0, and two that name the same row."""
    for lam in values:
        if not math.isfinite(lam) or lam < 0:
            raise InvadersError(f"{what}: each lambda must be a finite number >= 0")
    names = [hybrid_name(lam) for lam in values]
    repeated = next((n for i, n in enumerate(names) if n in names[:i]), None)
    if repeated is not None:
        raise InvadersError(f"{what} gives the row {repeated} twice; list each lambda once")
    return values


# -- the plan -----------------------------------------------------------------------------------
def _absolute(paths) -> list[str]:  # so that --resume works from any folder
    return [str(Path(x).resolve()) for x in paths]


def _checkpoint_file(run: str) -> Path:
    p = Path(run)
    return p / "checkpoint.pt" if p.is_dir() else p


@dataclass(frozen=True)
class EvaluationPlan:
    """What an evaluation does: its arguments, checked, with absolute paths. The manifest's
    ``args`` are :meth:`args`, so ``--resume`` rebuilds the same plan from them."""

    data: list[str]
    agents: list[str] = field(default_factory=list)
    compare: list[str] = field(default_factory=list)
    hybrid: list[str] | None = None
    lambdas: list[float] = field(default_factory=list)
    discriminator: str | None = None
    episodes: int = 10
    num_envs: int = 8
    seed: int = 0
    players: list[str] | None = None
    sources: list[str] | None = None
    bootstrap: int = DEFAULT_BOOTSTRAP
    judgements: list[str] = field(default_factory=list)
    allow_other_env: bool = False  # compare agents trained in another env (table.md says so)
    hybrid_temperature: float = 1.0  # NOT from the thesis: see models.policy.hybrid_reward

    @classmethod
    def make(
        cls,
        data: list[str],
        *,
        agents: list[str] = (),
        compare: list[str] = (),
        hybrid: tuple[str, str] | list[str] | None = None,
        lambdas: list[float] = (),
        discriminator: str | None = None,
        episodes: int = 10,
        num_envs: int = 8,
        seed: int = 0,
        players: list[str] | None = None,
        sources: list[str] | None = None,
        bootstrap: int = DEFAULT_BOOTSTRAP,
        judgements: list[str] = (),
        allow_other_env: bool = False,
        hybrid_temperature: float = 1.0,
    ) -> EvaluationPlan:
        """The plan of these arguments (``evaluate``'s), checked; paths made absolute."""
        plan = cls(
            data=_absolute(data),
            agents=_absolute(agents),
            compare=_absolute(compare),
            hybrid=_absolute(hybrid) if hybrid else None,
            lambdas=[float(x) for x in lambdas],
            discriminator=_absolute([discriminator])[0] if discriminator else None,
            episodes=int(episodes),
            num_envs=int(num_envs),
            seed=int(seed),
            players=list(players) if players else None,
            sources=list(sources) if sources else None,
            bootstrap=int(bootstrap),
            judgements=_absolute(judgements),
            allow_other_env=bool(allow_other_env),
            hybrid_temperature=float(hybrid_temperature),
        )
        t = plan.hybrid_temperature
        if not (math.isfinite(t) and t > 0):
            raise InvadersError(f"--hybrid-temperature must be a positive number, not {t:g}")
        if plan.bootstrap != 0 and plan.bootstrap < 100:
            raise InvadersError(
                f"--bootstrap must be 0 (no intervals or tests) or at least 100, not "
                f"{plan.bootstrap}"
            )
        check_lambdas(plan.lambdas)
        return plan

    def args(self) -> dict:
        return asdict(self)

    @property
    def candidate_rows(self) -> int:
        return len(self.agents) + len(self.compare) + len(self.lambdas)


@dataclass
class Inputs:
    """Everything an evaluation reads, loaded (and hashed) before anything is written."""

    human_data: RecordingDataset
    config: EnvConfig
    human: list[st.EpisodeSummary]
    reference_source: str  # the human data's source(s): the reference row's name
    agent_policies: list[Policy]
    hybrid_policy: HybridPolicy | None
    others: list[RecordingDataset]
    disc_fn: Callable[[np.ndarray, np.ndarray], np.ndarray] | None  # -ln(1 - D) per step
    hashes: dict[str, str]  # sha256 by absolute path, for the manifest
    judgements: JudgementReport | None
    env_notes: list[str]  # agents played in another env than the human data's (allowed)


def _sources(dataset: RecordingDataset) -> str:
    return "+".join(sorted({str(f["source"]) for f in dataset.files}))


def load_inputs(plan: EvaluationPlan, device: torch.device) -> Inputs:
    """Load and check everything ``plan`` names; bad input fails here, before any write."""
    human_data = RecordingDataset(
        plan.data, val_fraction=0.0, players=plan.players, sources=plan.sources, progress=True
    )
    config = human_data.env_config
    disc = None
    if plan.hybrid or plan.discriminator:
        disc = load_discriminator(plan.discriminator or plan.hybrid[1], device, config)
    agent_policies = [load_policy(agent, device, config) for agent in plan.agents]
    hybrid_policy = (
        HybridPolicy(
            load_policy(plan.hybrid[0], device, config), disc, 0.0, plan.hybrid_temperature
        )
        if plan.hybrid
        else None
    )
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
    runs = [*plan.agents, *(plan.hybrid or ())]
    runs += [plan.discriminator] if plan.discriminator else []
    hashes = {str(_checkpoint_file(r).resolve()): file_sha256(_checkpoint_file(r)) for r in runs}
    hashes.update({str(Path(f["path"]).resolve()): f["sha256"] for f in human_data.files})
    hashes.update({p: file_sha256(Path(p)) for p in plan.judgements})
    human_files = [Path(f["path"]) for f in human_data.files]
    return Inputs(
        human_data=human_data,
        config=config,
        human=summaries(human_files),
        reference_source=_sources(human_data),
        agent_policies=agent_policies,
        hybrid_policy=hybrid_policy,
        others=others,
        disc_fn=disc_reward_fn(disc, device) if disc is not None else None,
        hashes=hashes,
        judgements=judgements,
        env_notes=env_notes,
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


def open_results(out: Path, plan: EvaluationPlan, inputs: Inputs, *, resume: bool) -> None:
    """Start ``out`` (write the manifest), or check that a resumed evaluation is the same one:
    the same arguments and unchanged checkpoints, recordings and judgement files."""
    if not resume:
        writable_folder(out)
        manifest = {"version": MANIFEST_VERSION, "args": plan.args(), "inputs": inputs.hashes}
        (out / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
        return
    before = load_manifest(out)
    if before["args"] != plan.args():
        raise InvadersError(f"cannot resume: the arguments differ from {out / MANIFEST}")
    changed = [k for k, v in before["inputs"].items() if inputs.hashes.get(k) != v]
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
class RowRunner:
    """Plays (or, resuming, reads back) each row's rollouts and computes its statistics.

    Rows are numbered from the first candidate (1, 2, ...); the reference row (the human data
    compared with itself) has no number. Each row's bootstrap and permutation draws are seeded
    from the evaluation's seed and the row's name, so they do not depend on the other rows.
    """

    def __init__(
        self,
        plan: EvaluationPlan,
        inputs: Inputs,
        out: Path,
        *,
        resume: bool,
        overwrite: bool,
        pool: EnvWorkers | None,
        executor=None,
        lambda_batch: int = DEFAULT_LAMBDA_BATCH,
    ):
        self.plan, self.inputs, self.out = plan, inputs, out
        self.resume, self.overwrite, self.pool = resume, overwrite, pool
        # Who plays the rollouts: here (when a row needs them, the hybrid rows lambda_batch at
        # a time), or an executor such as analysis.cluster.RayRollouts (all at once, from
        # submit_all).
        self.rollouts = executor or LocalRollouts(pool, lambda_batch=lambda_batch)
        self.jobs: dict[str, object] = {}  # row name -> its rollout's handle
        self.numbered = 0  # candidate rows finished so far
        self.submitted = 0  # rows whose rollouts are played in this process
        self.played = 0  # of those, rows played so far, for the ETA
        self.t0 = time.perf_counter()

    def submit_all(self) -> None:
        """Hand every row's rollout that is not already complete to the rollout runner."""
        plan, inputs = self.plan, self.inputs
        rows = [
            (policy, PolicySpec.agent(agent), Path(agent).name)
            for agent, policy in zip(plan.agents, inputs.agent_policies, strict=True)
        ]
        if inputs.hybrid_policy is not None:
            a2c, disc = inputs.hybrid_policy.policy, inputs.hybrid_policy.discriminator
            t = plan.hybrid_temperature
            rows += [
                (
                    HybridPolicy(a2c, disc, lam, t),
                    PolicySpec.hybrid(*plan.hybrid, lam, temperature=t),
                    hybrid_name(lam, t),
                )
                for lam in plan.lambdas
            ]
        for policy, spec, name in rows:
            folder = self.out / "rollouts" / safe_name(name)
            if self.resume and _complete_rollouts(folder, plan.episodes, plan.seed) is not None:
                continue
            if self.resume or self.overwrite:
                _clear_row(folder, safe_name(name))
            options = dict(episodes=plan.episodes, num_envs=plan.num_envs, seed=plan.seed)
            # a resumed row's partial files go
            # each agent plays in the env it was trained in (load_inputs checked it)
            options.update(config=policy.env_config, name=name, progress=True)
            options.update(overwrite=self.overwrite or self.resume)
            job = RolloutJob(policy, spec, folder, options)
            self.jobs[name] = self.rollouts.submit(job)
            self.submitted += 1

    # Each kind of row.
    def reference(self) -> Row:
        inputs = self.inputs
        rewards = per_episode(inputs.human_data.all, inputs.disc_fn) if inputs.disc_fn else None
        name = inputs.reference_source
        row = self._row(name, None, inputs.human, None, rewards, source=name, reference=True)
        self._report(row, "reference")
        return row

    def agent(self, policy: Policy, name: str) -> Row:
        return self._candidate(policy, name, None)

    def existing(self, path: str, dataset: RecordingDataset) -> Row:
        """Recordings that exist already as a row: scripted players, saved rollouts, people."""
        inputs = self.inputs
        rewards = per_episode(dataset.all, inputs.disc_fn) if inputs.disc_fn else None
        files = [Path(f["path"]) for f in dataset.files]
        row = self._row(Path(path).stem, None, summaries(files), None, rewards, _sources(dataset))
        self._report(row, "recorded")
        return row

    def hybrid_sweep(self) -> list[Row]:
        hybrid = self.inputs.hybrid_policy
        # pi(.|s) and r(s, .) on the human data do not depend on lambda: compute them once,
        # then each lambda's likelihood (eq. 4.5 of eq. 5.1) is arithmetic.
        parts = per_episode(self.inputs.human_data.all, _pi_and_r(hybrid))
        rows = []
        for lam in self.plan.lambdas:
            hybrid.lam = lam  # the sweep reuses one A2C and one discriminator
            loglik = [_hybrid_loglik(x, lam) for x in parts]
            name = hybrid_name(lam, hybrid.temperature)
            rows.append(self._candidate(hybrid, name, lam, loglik))
        return rows

    # What they share.
    def _candidate(self, policy: Policy, name: str, lam: float | None, loglik=None) -> Row:
        plan, inputs = self.plan, self.inputs
        folder = self.out / "rollouts" / safe_name(name)
        paths = _complete_rollouts(folder, plan.episodes, plan.seed) if self.resume else None
        how = "read back"
        if paths is None:
            paths = self.rollouts.result(self.jobs.pop(name))  # submitted by submit_all
            # here, a batch of hybrid rows is played at once: the runner counts them all
            self.played = getattr(self.rollouts, "completed", self.played + 1)
            how = "played"
        if loglik is None:
            loglik = per_episode(inputs.human_data.all, policy.log_likelihood)
        rewards = None
        if inputs.disc_fn is not None:
            rewards = rollout_disc_rewards(folder, inputs.disc_fn)
        cand = summaries(paths, rollout=True)
        row = self._row(name, lam, cand, loglik, rewards, f"agent:{safe_name(name)}")
        self._report(row, how)
        return row

    def _row(self, name, lam, cand, loglik, rewards, source: str, reference=False) -> Row:
        human = self.inputs.human
        number = None if reference else self.numbered + 1
        row = make_row(name, lam, cand, human, loglik, rewards, number=number, source=source)
        n = self.plan.bootstrap
        if n:
            seed = [self.plan.seed, zlib.crc32(name.encode())]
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
        if not reference:
            self.numbered += 1
        return row

    def _report(self, row: Row, how: str) -> None:
        elapsed = time.perf_counter() - self.t0
        figures = f"score {row.episode_score:.1f} (shaped), length {row.length_mean:.0f} steps"
        if row.row is None:
            print(f"reference {row.name}: {figures}", file=sys.stderr, flush=True)
            return
        total = self.plan.candidate_rows
        to_play = self.submitted - self.played
        eta = (
            f" ETA {format_duration(elapsed / self.played * to_play)}"
            if self.played and to_play
            else ""
        )
        when = f"{format_duration(elapsed)} elapsed" if how == "played" else how
        print(
            f"row {row.row}/{total} {row.name}: {figures} ({when}){eta}",
            file=sys.stderr,
            flush=True,
        )


def _pi_and_r(hybrid: HybridPolicy):
    """Per step: ``[pi(a_j|s), r(s, a_j), one-hot(a)]`` for the human's step, ``(B, 18)``."""

    @torch.inference_mode()
    def fn(obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        t = torch.from_numpy(obs).to(hybrid.device)
        pi = hybrid.policy.probabilities_t(t).double().cpu().numpy()
        r = hybrid_reward(hybrid.discriminator.all_actions(t), hybrid.temperature)
        r = r.double().cpu().numpy()
        onehot = np.eye(pi.shape[1])[actions]
        return np.concatenate([pi, r, onehot], axis=1)

    return fn


def _hybrid_loglik(parts: np.ndarray, lam: float) -> np.ndarray:
    """``ln pi_lambda(a|s)`` (eq. 5.1) from the output of :func:`_pi_and_r`."""
    n = parts.shape[1] // 3
    pi, r, onehot = parts[:, :n], parts[:, n : 2 * n], parts[:, 2 * n :]
    w = lam * pi + r
    return np.log((w * onehot).sum(axis=1) / w.sum(axis=1))


# -- the whole evaluation -----------------------------------------------------------------------
def evaluate(
    data: list[str],
    out: str | Path,
    *,
    device: torch.device | None = None,
    overwrite: bool = False,
    resume: bool = False,
    workers: int = 1,
    executor=None,
    lambda_batch: int = DEFAULT_LAMBDA_BATCH,
    **arguments,
) -> list[Row]:
    """Write ``table.csv``, ``table.md``, ``plots/*.png`` and ``rollouts/`` under ``out``.

    ``arguments`` are the fields of :class:`EvaluationPlan` (``agents``, ``compare``,
    ``hybrid``, ``lambdas``, ``discriminator``, ``episodes``, ``num_envs``, ``seed``,
    ``players``, ``sources``, ``bootstrap``, ``judgements``, ``allow_other_env``). With
    ``resume`` they must be those in ``out/evaluate.json`` (see :func:`load_manifest`); rows
    whose rollouts are complete are read back. ``workers`` > 1 steps the rollouts' envs in that
    many processes, and ``lambda_batch`` hybrid rows play together, one forward pass of the
    A2C and one of the discriminator per step for all of them (the results are the same either
    way). ``executor`` (e.g.
    :class:`analysis.cluster.RayRollouts`) plays the rows' rollouts elsewhere, all submitted
    before the first is needed; the table is the same.
    """
    device = device or torch.device("cpu")
    out = Path(out)
    check_lambda_batch(lambda_batch)
    plan = EvaluationPlan.make(data, **arguments)
    if resume:
        load_manifest(out)  # a clear error if there is nothing to resume
    elif out.exists() and any(out.iterdir()) and not overwrite:
        raise InvadersError(
            f"{out} already holds results; pass --resume to finish them or --overwrite to "
            "replace them"
        )
    inputs = load_inputs(plan, device)
    open_results(out, plan, inputs, resume=resume)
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
        )
        runner.submit_all()
        rows = [runner.reference()]
        rows += [
            runner.agent(policy, Path(agent).name)
            for agent, policy in zip(plan.agents, inputs.agent_policies, strict=True)
        ]
        rows += [
            runner.existing(path, other)
            for path, other in zip(plan.compare, inputs.others, strict=True)
        ]
        if inputs.hybrid_policy is not None:
            rows += runner.hybrid_sweep()
    if inputs.judgements is not None:
        inputs.judgements.attach(rows)
        inputs.judgements.write(out)
    write_table(rows, out, bootstrap=plan.bootstrap, notes=inputs.env_notes)
    if plan.hybrid and len(plan.lambdas) > 1:
        write_plots(rows, out / "plots")
    return rows
