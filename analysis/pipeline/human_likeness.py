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
7. issue 32's rows on object state (docs/objects.md), where the preset gives them budgets
   (``small`` does; the thesis's reproduction does not): ``bc-objects`` (BC),
   ``bc-objects-action`` and ``bc-objects-action-danger`` (the same BC seeing the previous action,
   and the danger map too), three
   ``kl-a2c-objects-BETA`` (A2C from that BC with ``--kl-to`` it at each :data:`KL_BETAS`),
   ``gail-bc-objects`` (A2C-GAIL from it with ``--bc-coef``), ``kl-reward-a2c-objects`` (the
   KL in the reward too, beta 1 -> 0.05: :data:`KL_REWARD`) and ``disc-bc-objects`` (an
   objects discriminator against it, for the objects BC-hybrid), in the A2C lane
8. ``evaluate-a2c``  ``invaders evaluate --holdout-players``: uniform, every trained row and
                 the A2C-hybrid at the preset's lambdas, each with its c2st; on the cohort also
                 the generating policy of a training player (``--agent cohort:P05``); and the
                 reference rows ``human-reference`` and ``human-null`` (issue 31)
9. ``evaluate-bc``   the BC-hybrid at the same lambdas (evaluate sweeps one hybrid a call);
   ``evaluate-bc-objects`` the objects BC-hybrid (:data:`HYBRIDS`)
10. ``table``    ``OUT/table.md`` / ``table.csv`` (every evaluation's rows, hybrids renamed
                 ``a2c-hybrid_lam_X`` / ``bc-hybrid_lam_X`` / ``bc-objects-hybrid_lam_X``),
                 the goal imitator criteria of issue 20 per row, read against the reference
                 rows (issue 31), and ``OUT/c2st.png``

The trained rows (2, 3, 6, 7) are the entries of :data:`ROWS`: a row is one
:class:`TrainedRow` there. Reruns skip finished stages (``OUT/stages.json``) and resume
interrupted ones; ``--print-plan`` prints every command and runs nothing. ``--jobs 2`` trains
the BC lane (bc, disc-bc) beside the A2C lane (a2c, disc-a2c, gail).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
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
    #: issue 32's rows on object state (docs/objects.md; 0: no such row, as in the thesis's
    #: reproduction): BC's updates, each KL-A2C's steps (one row per :data:`KL_BETAS`), the
    #: BC-anchored GAIL's steps, and the objects BC-hybrid's discriminator's iterations
    bc_objects_updates: int = 0
    kl_a2c_steps: int = 0
    gail_objects_steps: int = 0
    disc_objects_iterations: int = 0
    #: the KL-in-the-reward A2C's steps (:data:`KL_REWARD`; 0: no such row)
    kl_reward_steps: int = 0


PRESETS = {
    # ~29 min at load 10-12 before the objects rows; with them 20 min at load 3-7, --jobs 2
    # (benchmarks/RESULTS.md, "Issue 32's rows in the held-out table")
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
        # issue 32's objects rows, measured on this preset's cohort (29 training episodes) at
        # load 14 (benchmarks/RESULTS.md, "objects rows"): objects BC ran 74-94 updates/s and
        # its validation log-likelihood peaked at update 350 (-1.365; within 0.02 of it from
        # update 150, falling after ~1,100 as it overfits): 1,000 updates, the best kept
        bc_objects_updates=1_000,
        # KL-A2C on objects ran 360 steps/s; at 20,000 steps its score was still rising (its
        # likelihood is BC's start, held by the KL): 50,000 steps, ~2.5 min a row
        kl_a2c_steps=50_000,
        # BC-anchored A2C-GAIL on objects ran 250 steps/s; its validation log-likelihood
        # stayed at -1.36 +- 0.01 (BC's) from 2,400 to 12,000 steps: 30,000 steps, ~2 min
        gail_objects_steps=30_000,
        # the objects discriminator ran 3.3 iterations/s; validation accuracy 0.75-0.80 from
        # 25 iterations on: 200 iterations, ~1 min
        disc_objects_iterations=200,
        # KL in the reward, beta 1 -> 0.05 (round 5, issue 32): at 100,000 steps the best
        # held-out likelihood of the recipes tried and, on seed 0, the longest games (663; seed
        # 1: 445), meeting no criterion (benchmarks/RESULTS.md, "Best imitator row"); ~4-6 min
        # at 300-400 steps/s, so the preset's ~20 min becomes ~26 (estimated from the stage
        # times, not rerun)
        kl_reward_steps=100_000,
        reason="a budget for a busy shared 2-core CPU (A2C trained at 8 to 23 steps/s there): "
        "A2C and both pixels discriminators are barely trained; no pixels GAIL row: at "
        "thousands of steps A2C-GAIL is an untrained policy, and the mid run's 250,000 steps "
        "take hours here; the objects rows (issue 32) are trained to their validation "
        "likelihood's plateau",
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


OBJECTS = ["--observation", "objects"]
#: the objects rows' lane: the A2C lane (a2c, disc-a2c: ~10 min at load 14) is the shorter
#: one beside the BC lane (bc's agent view and pixels updates, disc-bc: ~15 min), so with
#: --jobs 2 the objects rows (~10 min there) train while the pixels BC does
OBJECTS_LANE = "a2c"
#: the KL-A2C rows' --kl-coef, one row each: from barely held (0.01; the entropy bonus is 0.01
#: too) to BC's distribution weighing as much as the game's shaped reward (1)
KL_BETAS = ("0.01", "0.1", "1")
#: the BC-anchored GAIL's --bc-coef (C times BC's loss beside the generator's A2C loss)
GAIL_BC_COEF = "0.5"
#: the KL-in-the-reward row (issue 32, round 5; docs/training.md): r - beta KL per state as well
#: as the loss term, beta on a line from 1 to 0.05 over the run, no entropy bonus (the KL to BC
#: is its regulariser; B.3's bonus pulls toward the uniform policy), and the validation
#: likelihood in metrics.csv (benchmarks/learning_curves.py draws it)
KL_REWARD = ("--kl-coef", "1", "--kl-coef-end", "0.05", "--kl-in-reward", "--val-every", "25")


def without_entropy_bonus(flags: list[str]) -> list[str]:
    """``flags`` with ``--ent-coef 0`` for B.3's value."""
    before = ["", *flags[:-1]]
    return [("0" if b == "--ent-coef" else f) for b, f in zip(before, flags, strict=True)]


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
    # issue 32 (not from the thesis): the recipes from BC on object state, all in one lane
    # since they start from the objects BC; A2C's environment flags are the data's, which a
    # run from BC must share (docs/training.md, "Recipes from BC")
    TrainedRow("bc-objects", "bc", "bc_objects_updates", lambda c: [*OBJECTS], lane=OBJECTS_LANE),
    # the same BC seeing the previous action too (key holding, docs/objects.md): the round-5
    # best row, (a) and (c) met, (b) not (benchmarks/RESULTS.md, "Previous action as input")
    TrainedRow(
        "bc-objects-action",
        "bc",
        "bc_objects_updates",
        lambda c: ["--observation", "objects-action"],
        lane=OBJECTS_LANE,
    ),
    # the same BC seeing the danger map too (issue 32, round 6: which 8-px bins beside the
    # cannon hold an alien shot coming down; docs/objects.md): it steps away from shots as the
    # players do and meets (a), (b) and (c) (benchmarks/RESULTS.md, "Dodging")
    TrainedRow(
        "bc-objects-action-danger",
        "bc",
        "bc_objects_updates",
        lambda c: ["--observation", "objects-action-danger"],
        lane=OBJECTS_LANE,
    ),
    *(
        TrainedRow(
            f"kl-a2c-objects-{beta}",
            "a2c",
            "kl_a2c_steps",
            lambda c, beta=beta: [
                *a2c_flags(THESIS_BATCHES),
                *c.env,
                *OBJECTS,
                *("--init-from", str(c.runs["bc-objects"]), "--kl-to", str(c.runs["bc-objects"])),
                *("--kl-coef", beta),
            ],
            lane=OBJECTS_LANE,
            data=False,
        )
        for beta in KL_BETAS
    ),
    TrainedRow(
        "gail-bc-objects",
        "gail",
        "gail_objects_steps",
        lambda c: [
            *gail_flags(THESIS_BATCHES, "a2c"),
            *OBJECTS,
            *("--init-from", str(c.runs["bc-objects"]), "--bc-coef", GAIL_BC_COEF),
        ],
        lane=OBJECTS_LANE,
    ),
    TrainedRow(
        "kl-reward-a2c-objects",
        "a2c",
        "kl_reward_steps",
        lambda c: [
            *without_entropy_bonus(a2c_flags(THESIS_BATCHES)),
            *c.env,
            *OBJECTS,
            *("--init-from", str(c.runs["bc-objects"]), "--kl-to", str(c.runs["bc-objects"])),
            *KL_REWARD,
        ],
        lane=OBJECTS_LANE,
        data=False,
    ),
)


@dataclass(frozen=True)
class Runs:
    """The trained components of the table's rows: each trained row's run by name (in
    :data:`ROWS`' order; a row the preset gives no budget is not there) and the hybrids'
    discriminators."""

    rows: dict[str, Path]
    disc_a2c: Path
    disc_bc: Path
    #: the discriminators of the :data:`HYBRIDS` the preset trains, by their base row
    discs: dict[str, Path] = field(default_factory=dict)


@dataclass(frozen=True)
class Hybrid:
    """An eq. 5.1 hybrid beyond the A2C- and BC-hybrids: a discriminator against its base
    row (stage ``PREFIXdisc-<base>``, in the base's lane after its rows) and its own
    evaluation (``PREFIXevaluate-<base>``: evaluate sweeps one hybrid a call), its rows named
    ``<base>-hybrid_lam_X``."""

    base: str  # the row it reweights
    budget: str  # the Preset field with its discriminator's iterations; 0: no such hybrid
    flags: tuple[str, ...] = ()  # the discriminator's own training flags


#: issue 32's hybrid: the objects BC reweighted by a discriminator that reads object state too
#: (a hybrid's policy and discriminator read the same kind, models.policy.HybridPolicy)
HYBRIDS = (Hybrid("bc-objects", "disc_objects_iterations", tuple(OBJECTS)),)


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
        def stages() -> tuple[dict[str, Path], Path, dict[str, Path]]:
            runs = {}
            for row in rows:
                if row.lane == which and (row.name in reuse or getattr(preset, row.budget)):
                    runs[row.name] = train_row(row, runs)
            agent = ["--agent", str(runs[which]), *exclude]
            name = f"{prefix}disc-{which}"
            base = train(p, name, "discriminator", preset.disc_iterations, disc, agent)
            discs = {}
            for h in HYBRIDS:
                if h.base in runs and getattr(preset, h.budget):
                    agent = ["--agent", str(runs[h.base]), *exclude]
                    length = getattr(preset, h.budget)
                    extra = [*disc, *h.flags]
                    discs[h.base] = train(
                        p, f"{prefix}disc-{h.base}", "discriminator", length, extra, agent
                    )
            return runs, base, discs

        return stages

    lanes = p.two_lanes(lane("a2c"), lane("bc"), jobs)
    (a2c_runs, disc_a2c, a2c_discs), (bc_runs, disc_bc, bc_discs) = lanes
    trained = a2c_runs | bc_runs
    rows_run = {r.name: trained[r.name] for r in rows if r.name in trained}
    return Runs(rows_run, disc_a2c, disc_bc, a2c_discs | bc_discs)


def evaluate_rows(
    p: Pipeline,
    preset: Preset,
    dflags: list[str],
    holdout: list[str],
    runs: Runs,
    prefix="",
    generating=(),
) -> tuple[Path, ...]:
    """The evaluations (stages ``PREFIXevaluate-a2c``, ``-bc`` and one per trained
    :data:`HYBRIDS` entry, ``-<base>``) on ``holdout`` (none: every player): uniform, every
    trained row, the ``generating`` policies (e.g. ``cohort:P05``) and the A2C-hybrid; the
    BC-hybrid; each further hybrid. With ``holdout`` all have the reference rows."""
    agents = ["uniform", *runs.rows.values(), *generating]
    hybrids = (
        ("a2c", agents, (runs.rows["a2c"], runs.disc_a2c)),
        ("bc", [], (runs.rows["bc"], runs.disc_bc)),
        *((base, [], (runs.rows[base], disc)) for base, disc in runs.discs.items()),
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
    ev_a2c, ev_bc, *more = evaluate_rows(p, preset, dflags, holdout, runs, generating=generating)
    what = "SYNTHETIC cohort" if args.data is None else f"data {data}"
    if args.print_plan:
        print(f"[table] {out / 'table.md'}, {out / 'table.csv'}, {out / 'c2st.png'}")
        return 0
    table = write_table(p, ev_a2c, ev_bc, what, dict(zip(runs.discs, more, strict=True)))
    print(f"wrote {table} ({time.monotonic() - start:.0f} s this invocation)")
    return 0
