"""The thesis pipeline (``benchmarks/reproduce_thesis.py``): the thesis's chapter 5 experiments
(Table 5.1, Table A.1, figures 5.5-5.10) as one resumable run of stages, on any recordings folder.

Without ``--data`` it records the SYNTHETIC 12-participant cohort (``invaders cohort``) into
``OUT/cohort`` and uses it; with ``--data`` it takes any recordings folder unchanged (an imported
human dataset, say, with ``--source human``). Every preset trains with the thesis's batches:
A2C with 4 envs x 20 steps (B.3); A2C-GAIL with B.3's A2C as generator and 3 generator updates
per discriminator update (3 x 80 = 240 pairs); TRPO-GAIL with one env of 20 steps a batch, 3
batches per discriminator update (B.2's "20 * 3 = 60"); the discriminator with 240 + 240 pairs
(B.4). The stages, each the project's own command run as a subprocess, are:

1. ``cohort``   the synthetic cohort (only without ``--data``)
2. ``a2c``      A2C on the shaped reward (thesis B.3)
3. ``disc``     the hybrid's discriminator (5.4.1, B.4): at full scale one run of 30,000
               iterations (fig. 5.4); the smaller presets train it in chunks until its balanced
               held-out accuracy has not improved for ``patience`` chunks and copy the best
               chunk's checkpoint to ``OUT/disc-best`` (early stopping: not from the thesis)
4. ``gail-a2c``, ``gail-trpo``, ``gail-beta<B>``  GAIL with the A2C and TRPO generators, and the
               mixed reward ``r + beta R`` (5.3) at several beta
5. ``evaluate`` the chapter 4 statistics for all of them, the data itself, and the eq. 5.1
               hybrid at 51 lambdas (0..2), ``--episodes`` rollouts per row
6. issue 20's rows (not from the thesis; the stages of ``benchmarks/human_likeness.py``):
               ``bc`` (BC on the data, ``bc_updates``), ``disc-bc`` (a discriminator against
               the BC agent, one run of ``disc_max`` iterations, so that the BC-hybrid's ``r``
               is about BC's play: A2C's has seen none of it), the ``uniform`` and ``bc``
               rows added to ``evaluate``, and ``evaluate-bc`` (the BC-hybrid at
               ``bc_lambdas``). Then, held out, every
               component that reads recordings retrained without ``--holdout-players``
               (default with the cohort: P03 P07 P11): ``heldout-bc``, ``heldout-gail`` (the
               A2C generator only), ``heldout-disc-a2c`` and ``heldout-disc-bc`` (one run of
               ``disc_max`` iterations each, no early stopping), with the A2C agent reused (it
               reads no recordings), and ``heldout-evaluate-a2c`` / ``heldout-evaluate-bc``
               scoring those players' recordings alone (uniform, BC, A2C, GAIL, both hybrids
               at ``bc_lambdas``). With ``--data`` and no ``--holdout-players`` these are
               skipped.
7. ``report``   ``OUT/report.md``: the settings against the thesis's (every deviation with its
               reason, generated from the presets), this run's Table 5.1 and A.1 beside the
               thesis's (in-sample, as the thesis's are), issue 20's tables (every row with
               ``in_sample`` and its c2st, in-sample and on the held-out players, with the goal
               imitator criteria; ``OUT/c2st-heldout.png``), the thesis's findings judged by
               significance rules (holds / does not hold / not distinguishable at n, with the
               episodes per row that would give 80% power; every comparison in an appendix),
               the participants against each other, and the stages' wall times with the
               projected full-run time

``--print-plan`` prints every stage's exact command (from OUT's current state: a finished stage
is shown as skipped) and the settings table, and runs and writes nothing. Every stage is
skipped when ``OUT/stages.json`` says it finished with the same parameters, and continued with
``--resume`` when it was interrupted, so rerunning the same command after a Ctrl-C (which the
running command gets too, and saves on) or a crash picks up where it stopped. ``--scale
smoke`` runs tiny budgets (minutes) to prove the pipeline; ``--scale mid`` fits one working
session on a 2-core CPU with ``--jobs 2`` (A2C at 2M steps, GAIL at a tenth of the thesis's
budget); ``--scale full`` (the default) is the real experiment (A2C 10M steps, whose budget the
thesis does not state; ``report.md`` gives the projected time from the run's own rates).
``--thesis-only`` runs the thesis's stages alone (1-5, with ``bc`` for the evaluation's BC
row) and skips the rest of 6 (``disc-bc``, ``evaluate-bc``, the held-out stages); the report
names them as not run. ``--jobs 2`` trains the GAIL runs beside the A2C agent and its
discriminator (two lanes, the cores shared between them).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import asdict
from pathlib import Path

from analysis.pipeline import human_likeness as hl
from analysis.pipeline.presets import Scale, settings_rows, settings_table
from analysis.pipeline.report import NOT_THESIS_STAGES, write_report
from analysis.pipeline.stages import (
    HELDOUT,
    Pipeline,
    a2c_flags,
    data_flags,
    env_flags,
    gail_flags,
    stage_cohort,
    stage_discriminator,
    stage_evaluate,
    stage_train,
)


def issue_20_preset(scale: Scale, name: str) -> hl.Preset:
    """The budgets of issue 20's stages (:mod:`analysis.pipeline.human_likeness`) at this
    scale: the thesis's rows' budgets, the discriminators as one run of ``disc_max``
    iterations."""
    return hl.Preset(
        bc_updates=scale.bc_updates,
        a2c_steps=scale.a2c_steps,
        disc_iterations=scale.disc_max,
        gail_steps=scale.gail_steps,
        lambdas=scale.bc_lambdas,
        episodes=scale.episodes,
        envs=scale.envs,
        disc_val_every=scale.disc_val_every,
        disc_batch=scale.disc_batch,
        reason=f"reproduce_thesis.py --scale {name}",
    )


def run(args: argparse.Namespace, scale: Scale, overridden: list[str]) -> int:
    """``benchmarks/reproduce_thesis.py`` with its parsed arguments, at ``scale`` (the preset
    with the settings ``overridden`` on the command line)."""
    if args.holdout_players is None and args.data is None:
        args.holdout_players = list(hl.COHORT_HOLDOUT)
    out = Path(args.out)
    if not args.print_plan:
        out.mkdir(parents=True, exist_ok=True)
    p = Pipeline(out, scale, args, plan=args.print_plan)
    p.state.setdefault("_scale", {"wall_s": 0.0})["params"] = asdict(scale)
    p.state["_scale"]["done"] = True
    p.state["_scale"]["overridden"] = overridden
    start = time.monotonic()
    if args.print_plan:
        print(
            f"# plan: --scale {args.scale}"
            + (
                " with --jobs 2: lane 1 (a2c, disc) runs beside lane 2 (gail-*)"
                if args.jobs == 2
                else ""
            )
            + "; nothing is run",
            flush=True,
        )
    data = stage_cohort(p) if args.data is None else Path(args.data)
    dflags = data_flags(args, data)
    from collector.env import EnvConfig

    cohort_env = None
    if args.data is None:  # the environment `invaders cohort` records in
        cohort_env = EnvConfig(
            **({"max_episode_frames": scale.max_frames} if scale.max_frames else {})
        )
    train_a2c_flags = [*a2c_flags(scale), *env_flags(data, cohort_env)]

    def hybrid_lane() -> tuple[Path, Path]:
        a2c = stage_train(p, "a2c", "a2c", scale.a2c_steps, train_a2c_flags)
        return a2c, stage_discriminator(p, a2c, dflags)

    def gail_lane() -> list[Path]:
        a2c_gen = [*dflags, *gail_flags(scale, "a2c")]
        gail = stage_train(p, "gail-a2c", "gail", scale.gail_steps, a2c_gen)
        n = scale.gail_steps
        betas = [
            stage_train(p, f"gail-beta{b:g}", "gail", n, [*a2c_gen, "--beta", f"{b:g}"])
            for b in scale.betas
        ]
        trpo_flags = [*dflags, *gail_flags(scale, "trpo")]
        trpo = stage_train(p, "gail-trpo", "gail", scale.trpo_steps, trpo_flags)
        return [gail, trpo, *betas]  # the evaluation's order

    checks = issue_20_preset(scale, args.scale)

    def issue_20_stages(a2c: Path, disc: Path, gails: list[Path]) -> None:
        """Issue 20's rows (not from the thesis): in-sample, the uniform and BC rows beside
        the thesis's and the BC-hybrid (its discriminator trained against BC: A2C's has seen
        nothing of BC's play); held out, every component retrained without the held-out
        players (A2C reads no recordings and is reused) and scored on them alone."""
        train_disc = [*dflags, "--batch-size", str(scale.disc_batch)]
        train_disc += ["--val-every", str(scale.disc_val_every)]
        train_disc += ["--save-every", str(scale.disc_save_every)]
        bc = stage_train(p, "bc", "bc", scale.bc_updates, dflags)
        if args.thesis_only:
            stage_evaluate(p, dflags, [a2c, *gails, "uniform", bc], (a2c, disc))
            print(f"[{', '.join(NOT_THESIS_STAGES)}] --thesis-only: not run", flush=True)
            return
        disc_bc = stage_train(
            p, "disc-bc", "discriminator", scale.disc_max, train_disc, ["--agent", str(bc)]
        )
        stage_evaluate(p, dflags, [a2c, *gails, "uniform", bc], (a2c, disc))
        hl.evaluate(p, "evaluate-bc", checks, dflags, [], [], (bc, disc_bc))
        if not args.holdout_players:
            print("[heldout-*] no --holdout-players: no held-out stages", flush=True)
            return
        runs = hl.train_rows(
            p, checks, dflags, args.holdout_players, [], HELDOUT, {"a2c": a2c}, args.jobs
        )
        hl.evaluate_rows(p, checks, dflags, args.holdout_players, runs, HELDOUT)

    # The GAIL runs need neither the A2C agent nor the discriminator: with --jobs 2 they train
    # beside them, each child with its share of the cores.
    (a2c, disc), gails = p.two_lanes(hybrid_lane, gail_lane, args.jobs)
    issue_20_stages(a2c, disc, gails)
    if args.print_plan:
        synthetic = "cohort" if args.data is None else None
        print(f"[report] {out / 'report.md'}\n\n## Settings against the thesis's\n")
        print(
            "\n".join(settings_table(settings_rows(scale, args.scale, set(overridden), synthetic)))
        )
        return 0
    report = write_report(p, data, p.out / "results")
    print(f"wrote {report} ({time.monotonic() - start:.0f} s this invocation)")
    return 0
