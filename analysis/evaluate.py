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
* the **row runner** (:class:`analysis.rows.RowRunner`): plays (or reads back) each row's
  rollouts and turns episodes into a :class:`analysis.table.Row` with its bootstrap intervals
  and permutation tests;
* the **writers** (:mod:`analysis.table`): ``table.csv``, ``table.md`` and the plots.

Since a rollout is a function of the policy and the seed, and the intervals are seeded, a
resumed table equals an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import json
import math
from pathlib import Path

import numpy as np
import torch

from analysis.cluster import check_lambda_batch
from analysis.judgements import read_judgements
from analysis.matched import MatchedStarts, views_of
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
from analysis.rollout import CohortSpec, ScriptedSpec
from analysis.rows import Inputs, RowRunner, seen_by, sources_of, summaries
from analysis.table import HUMAN_REFERENCE, Row, write_plots, write_table
from collector.env import EnvConfig
from collector.env_pool import EnvWorkers
from collector.errors import InvadersError
from collector.outputs import writable_folder, write_json
from models.common import file_sha256
from models.data import RecordingDataset
from models.networks import Discriminator, discriminator_reward, observation_of
from models.policy import (
    AgentSpec,
    CheckpointRef,
    HybridSpec,
    UniformSpec,
    build,
    build_discriminator,
    require_env,
)

__all__ = ["ALLOW_OTHER_ENV", "EvaluationPlan", "check_lambdas", "evaluate", "parse_lambdas"]

MANIFEST = "evaluate.json"


def disc_reward_fn(disc: Discriminator, device: torch.device):
    def fn(obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        logits = disc(torch.from_numpy(obs).to(device), torch.from_numpy(actions).to(device))
        return discriminator_reward(logits).double().cpu().numpy()  # -ln(1 - D)

    fn.observation = observation_of(disc)  # what it reads: see seen_by
    return fn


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


# -- the plan -----------------------------------------------------------------------------------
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
        reference_source=sources_of(human_data),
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
