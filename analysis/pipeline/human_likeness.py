"""How human is it? Every row of issue 20 scored on players no component was trained on
(``benchmarks/human_likeness.py``), on the synthetic cohort or on any recordings folder.

Without ``--data`` it records the SYNTHETIC 12-participant cohort (``invaders cohort
--no-frames``) into ``OUT/cohort`` and holds out :data:`COHORT_HOLDOUT`; with ``--data`` it
takes any recordings folder unchanged (an imported dataset, with ``--source human``) and the
players given with ``--holdout-players``. Every trained component leaves the held-out players
out (``--exclude-player``), and both evaluations score only them (``--holdout-players``), so the
table's ``in_sample`` column is ``no`` for every row. The stages, each the project's own
command run as a subprocess:

1. ``cohort``    the synthetic cohort (only without ``--data``)
2. ``bc``        behavioural cloning on the other players (2.3.1)
3. ``a2c``       A2C on the shaped reward (B.3; it sees no recordings)
4. ``disc-a2c``  the discriminator against the A2C agent (5.4.1), for the thesis's hybrid
5. ``disc-bc``   a discriminator against the BC agent, for the BC-based hybrid: the hybrid's
                 eq. 5.1 reweights the base policy by ``exp(lam r)``, and ``r`` only says
                 something about the base's own mistakes if D learnt to tell that base's play
                 from people's (A2C's D has seen nothing of BC's play)
6. ``gail``      A2C-GAIL (5.3), where the preset affords it
7. ``evaluate-a2c``  ``invaders evaluate --holdout-players``: uniform, BC, A2C, GAIL and the
                 A2C-hybrid at the preset's lambdas, each with its c2st; on the cohort also
                 the generating policy of a training player (``--agent cohort:P05``); and the
                 reference rows ``human-reference`` and ``human-null`` (issue 31)
8. ``evaluate-bc``   the BC-hybrid at the same lambdas (evaluate sweeps one hybrid a call)
9. ``table``     ``OUT/table.md`` / ``table.csv`` (both evaluations' rows, hybrids renamed
                 ``a2c-hybrid_lam_X`` / ``bc-hybrid_lam_X``), the goal imitator criteria of
                 issue 20 per row, read against the reference rows (issue 31), and
                 ``OUT/c2st.png``

The trained rows (2, 3, 6) are the entries of :data:`ROWS`: a row is one
:class:`TrainedRow` there. Reruns skip finished stages (``OUT/stages.json``) and resume
interrupted ones; ``--print-plan`` prints every command and runs nothing. ``--jobs 2`` trains
the BC lane (bc, disc-bc) beside the A2C lane (a2c, disc-a2c, gail).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from analysis.pipeline.likeness_table import write_table
from analysis.pipeline.presets import SCALES
from analysis.pipeline.stages import (
    Pipeline,
    a2c_flags,
    env_flags,
    gail_flags,
    stage_cohort,
    stage_train,
)

#: the cohort's held-out players: three of the twelve, of three styles (spray and pray, slow
#: reactions, key holder), 10 of its 39 episodes
COHORT_HOLDOUT = ("P03", "P07", "P11")
#: on the cohort, the generating policy of a training player as a row (issue 31): a perfect
#: imitator of that one player, beside the human-reference row (a perfect imitator of all nine)
COHORT_GENERATING = "cohort:P05"


@dataclass(frozen=True)
class Preset:
    bc_updates: int
    a2c_steps: int
    disc_iterations: int
    gail_steps: int  # 0: no GAIL row (see the preset's reason)
    lambdas: str
    episodes: int
    envs: int
    disc_val_every: int
    reason: str  # why these budgets, for the table's header
    disc_batch: int = 240  # B.4
    #: the discriminator's --val-agent-pairs (None: its default, 8 games played once; 0: fresh
    #: pairs at each validation, cheaper at a small budget)
    disc_val_agent_pairs: int | None = None
    max_frames: int | None = None  # the cohort's (stage_cohort reads these two)
    cohort_frames: bool = False  # c2st and BC read the agent view, rebuilt by replay


PRESETS = {
    # ~30 min of wall time on a busy shared 2-core CPU with --jobs 2 (benchmarks/RESULTS.md)
    "small": Preset(
        bc_updates=800,
        a2c_steps=4_000,
        disc_iterations=50,
        disc_batch=120,
        gail_steps=0,
        lambdas="0,1,2",
        episodes=5,
        envs=5,
        disc_val_every=25,
        disc_val_agent_pairs=0,
        reason="a budget for a busy shared 2-core CPU (A2C trained at 8 to 23 steps/s there): "
        "A2C and both discriminators are barely trained; no GAIL row: at thousands of steps "
        "A2C-GAIL is an untrained policy, and the mid run's 250,000 steps take hours here",
    ),
    # the thesis's budgets (5.5, B.2-B.4) and BC's default; hours to days on a CPU
    "thesis": Preset(
        bc_updates=5_000,
        a2c_steps=2_000_000,
        disc_iterations=30_000,
        gail_steps=2_500_000,
        lambdas=SCALES["full"].lambdas,
        episodes=10,
        envs=8,
        disc_val_every=100,
        reason="the thesis's budgets",
    ),
}


def data_flags(args: argparse.Namespace, data: Path) -> list[str]:
    flags = ["--data", str(data)]
    return flags + (["--source", *args.source] if args.source else [])


def train(p: Pipeline, name: str, algorithm: str, length: int, extra: list[str], keep=()):
    return stage_train(p, name, algorithm, length, extra, list(keep))


def evaluate(p: Pipeline, name: str, s: Preset, data: list[str], holdout, agents, hybrid):
    """``invaders evaluate`` of these rows into ``OUT/name``, scoring only the ``holdout``
    players' recordings (none: every player's)."""
    results, lambdas = p.out / name, s.lambdas
    params = {"agents": [str(a) for a in agents], "hybrid": [str(h) for h in hybrid]}
    params |= {"lambdas": lambdas, "episodes": s.episodes, "holdout": list(holdout)}
    if p.done(name, params):
        p.skip(name)
        return results
    if (results / "evaluate.json").exists():
        argv = ["evaluate", "--out", str(results), "--resume", "--device", p.args.device]
    else:
        argv = ["evaluate", *data] + (["--holdout-players", *holdout] if holdout else [])
        for a in agents:
            argv += ["--agent", str(a)]
        argv += ["--hybrid", str(hybrid[0]), str(hybrid[1]), "--lambdas", lambdas]
        argv += ["--episodes", str(s.episodes), "--envs", str(s.envs), "--out", str(results)]
        argv += ["--device", p.args.device] + (["--overwrite"] if results.exists() else [])
    p.invaders(name, params, argv)
    return results


# -- the trained rows ---------------------------------------------------------------------------
#: the thesis's batch shapes (B.3), whatever the preset's budgets
THESIS_BATCHES = SCALES["full"]


@dataclass(frozen=True)
class RowContext:
    """What a row's training flags may depend on."""

    preset: Preset
    runs: dict[str, Path]  # the rows its lane trained before it, by name
    env: list[str]  # ``train a2c``'s flags for the data's environment (stages.env_flags)


def no_flags(context: RowContext) -> list[str]:
    return []


@dataclass(frozen=True)
class TrainedRow:
    """One trained agent row of the table: the stage ``invaders train ALGORITHM`` into
    ``OUT/PREFIX<name>`` and the evaluation's ``--agent`` (its row is named ``name``)."""

    name: str
    algorithm: str
    budget: str  # the Preset field with its length; a preset with 0 trains no such row
    #: the training flags of a fresh run (``--resume`` takes the run's own config)
    flags: Callable[[RowContext], list[str]] = no_flags
    #: the lane it trains in: "a2c" (then disc-a2c) or "bc" (then disc-bc); --jobs 2 trains
    #: the two side by side, so a row may use the runs of its own lane only
    lane: str = "a2c"
    #: trains on the recordings: ``--data`` and ``--exclude-player`` given, on ``--resume`` too
    data: bool = True
    #: reads nothing the held-out players change: one run (``OUT/<name>``, no prefix) serves
    #: in-sample and held out, and a caller's run may stand in for it (``reuse``)
    shared: bool = False


#: the rows every held-out evaluation trains and scores, in the table's order (after uniform)
ROWS = (
    TrainedRow("bc", "bc", "bc_updates", lane="bc"),
    TrainedRow(
        "a2c",
        "a2c",
        "a2c_steps",
        lambda c: [*a2c_flags(THESIS_BATCHES), *c.env],
        data=False,
        shared=True,
    ),
    TrainedRow("gail", "gail", "gail_steps", lambda c: gail_flags(THESIS_BATCHES, "a2c")),
)


@dataclass(frozen=True)
class Runs:
    """The trained components of the table's rows: each trained row's run by name (in
    :data:`ROWS`' order; a row the preset gives no budget is not there) and the hybrids'
    discriminators."""

    rows: dict[str, Path]
    disc_a2c: Path
    disc_bc: Path


def train_rows(
    p: Pipeline,
    preset: Preset,
    dflags: list[str],
    holdout: list[str],
    a2c_env: list[str],
    prefix: str = "",
    reuse: dict[str, Path] | None = None,
    jobs: int = 1,
    rows: tuple[TrainedRow, ...] = ROWS,
) -> Runs:
    """Train ``rows`` with ``holdout`` left out of every one that reads recordings (none:
    in-sample), as stages ``PREFIX<name>``, and a discriminator against each lane's base row
    (``PREFIXdisc-a2c``, ``PREFIXdisc-bc``); ``reuse``: runs of shared rows to take as they
    are (A2C reads no recordings). ``jobs`` 2: the BC lane beside the A2C lane."""
    # given on --resume too: a run resumed without --data re-reads the files of its data.json,
    # from which the held-out players are already gone, and refuses the saved --exclude-player
    exclude = [*dflags, *(["--exclude-player", *holdout] if holdout else [])]
    disc = ["--batch-size", str(preset.disc_batch), "--val-every", str(preset.disc_val_every)]
    disc += ["--save-every", str(preset.disc_val_every)]
    if preset.disc_val_agent_pairs is not None:
        disc += ["--val-agent-pairs", str(preset.disc_val_agent_pairs)]
    reuse = reuse or {}

    def train_row(row: TrainedRow, runs: dict[str, Path]) -> Path:
        if row.shared and row.name in reuse:
            return reuse[row.name]
        flags = row.flags(RowContext(preset, dict(runs), a2c_env))
        name = row.name if row.shared else prefix + row.name
        length = getattr(preset, row.budget)
        return train(p, name, row.algorithm, length, flags, exclude if row.data else ())

    def lane(which: str):
        def stages() -> tuple[dict[str, Path], Path]:
            runs = {}
            for row in rows:
                if row.lane == which and (row.name in reuse or getattr(preset, row.budget)):
                    runs[row.name] = train_row(row, runs)
            agent = ["--agent", str(runs[which]), *exclude]
            name = f"{prefix}disc-{which}"
            return runs, train(p, name, "discriminator", preset.disc_iterations, disc, agent)

        return stages

    (a2c_runs, disc_a2c), (bc_runs, disc_bc) = p.two_lanes(lane("a2c"), lane("bc"), jobs)
    trained = a2c_runs | bc_runs
    return Runs({r.name: trained[r.name] for r in rows if r.name in trained}, disc_a2c, disc_bc)


def evaluate_rows(
    p: Pipeline,
    preset: Preset,
    dflags: list[str],
    holdout: list[str],
    runs: Runs,
    prefix="",
    generating=(),
) -> tuple[Path, Path]:
    """The two evaluations (stages ``PREFIXevaluate-a2c`` and ``-bc``) on ``holdout`` (none:
    every player): uniform, every trained row, the ``generating`` policies (e.g.
    ``cohort:P05``) and the A2C-hybrid; the BC-hybrid. With ``holdout`` both have the
    reference rows."""
    agents = ["uniform", *runs.rows.values(), *generating]
    hybrids = (
        ("a2c", agents, (runs.rows["a2c"], runs.disc_a2c)),
        ("bc", [], (runs.rows["bc"], runs.disc_bc)),
    )
    return tuple(
        evaluate(p, f"{prefix}evaluate-{base}", preset, dflags, holdout, rows, hybrid)
        for base, rows, hybrid in hybrids
    )


def run(args: argparse.Namespace) -> int:
    """``benchmarks/human_likeness.py`` with its parsed arguments."""
    preset = PRESETS[args.preset]
    preset = replace(
        preset,
        **{k: getattr(args, k) for k in ("episodes", "lambdas") if getattr(args, k) is not None},
    )
    out = Path(args.out)
    if not args.print_plan:
        out.mkdir(parents=True, exist_ok=True)
    p = Pipeline(out, preset, args, plan=args.print_plan)
    p.state["_preset"] = {"wall_s": 0.0, "params": asdict(preset), "done": True}
    start = time.monotonic()
    if args.print_plan:
        print(f"# plan: --preset {args.preset} ({preset.reason}); nothing is run", flush=True)
    data = stage_cohort(p) if args.data is None else Path(args.data)
    holdout = list(args.holdout_players)
    dflags = data_flags(args, data)
    from collector.env import EnvConfig

    a2c_env = env_flags(data, EnvConfig() if args.data is None else None)
    runs = train_rows(p, preset, dflags, holdout, a2c_env, jobs=args.jobs)
    generating = [COHORT_GENERATING] if args.data is None else []
    ev_a2c, ev_bc = evaluate_rows(p, preset, dflags, holdout, runs, generating=generating)
    what = "SYNTHETIC cohort" if args.data is None else f"data {data}"
    if args.print_plan:
        print(f"[table] {out / 'table.md'}, {out / 'table.csv'}, {out / 'c2st.png'}")
        return 0
    table = write_table(p, ev_a2c, ev_bc, what)
    print(f"wrote {table} ({time.monotonic() - start:.0f} s this invocation)")
    return 0
