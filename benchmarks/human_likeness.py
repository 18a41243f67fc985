"""How human is it? Every row of issue 20 scored on players no component was trained on, in one
resumable command, on the synthetic cohort or on any recordings folder.

    python benchmarks/human_likeness.py --out runs/hl [--preset small|thesis]
        [--data DIR --holdout-players P ...] [--source S ...] [--jobs 1|2] [--print-plan]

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

Reruns skip finished stages (``OUT/stages.json``) and resume interrupted ones; ``--print-plan``
prints every command and runs nothing. ``--jobs 2`` trains the BC lane (bc, disc-bc) beside the
A2C lane (a2c, disc-a2c, gail).
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # reproduce_thesis, beside this file

import reproduce_thesis as rt

#: the cohort's held-out players: three of the twelve, of three styles (spray and pray, slow
#: reactions, key holder), 10 of its 39 episodes
COHORT_HOLDOUT = ("P03", "P07", "P11")
#: on the cohort, the generating policy of a training player as a row (issue 31): a perfect
#: imitator of that one player, beside the human-reference row (a perfect imitator of all nine)
COHORT_GENERATING = "cohort:P05"
#: the reference rows of an evaluation with held-out players (analysis.table's names)
HUMAN_REFERENCE, HUMAN_NULL = "human-reference", "human-null"
REFERENCE_ROWS = (HUMAN_REFERENCE, HUMAN_NULL)
#: criterion (c) with a reference row: the row's c2st is not above the reference's at this level
ALPHA = 0.05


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
        lambdas=rt.SCALES["full"].lambdas,
        episodes=10,
        envs=8,
        disc_val_every=100,
        reason="the thesis's budgets",
    ),
}

#: the table's columns: (header, table.csv column, digits)
COLUMNS = (
    ("policy likelihood", "policy_likelihood", 3),
    ("shaped score", "episode_score", 1),
    ("length", "length_mean", 0),
    ("c2st accuracy", "c2st_accuracy", 3),
    ("behaviour c2st", "c2st_behaviour_accuracy", 3),
)


def data_flags(args: argparse.Namespace, data: Path) -> list[str]:
    flags = ["--data", str(data)]
    return flags + (["--source", *args.source] if args.source else [])


def train(p: rt.Pipeline, name: str, algorithm: str, length: int, extra: list[str], keep=()):
    return rt.stage_train(p, name, algorithm, length, extra, list(keep))


def evaluate(p: rt.Pipeline, name: str, s: Preset, data: list[str], holdout, agents, hybrid):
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


def merged_rows(a2c_results: Path, bc_results: Path, prefix: str = "") -> dict[str, dict]:
    """Both evaluations' rows by name, the hybrids named after their base; ``human`` once.
    ``prefix``: the stage prefix of the runs, taken off their rows' names (evaluate names a
    row after its run folder: ``heldout-bc`` is the table's ``bc``)."""
    rows = {}
    for base, results in (("a2c", a2c_results), ("bc", bc_results)):
        for name, r in rt.read_table(results).items():
            name = f"{base}-{name}" if r.get("lam") is not None else name.removeprefix(prefix)
            rows.setdefault(name, r)
    return rows


def criteria(rows: dict[str, dict]) -> dict[str, dict[str, bool | None]]:
    """Issue 20's goal imitator criteria for each candidate row: (a) a policy likelihood at
    least BC's, (b) mean shaped score and length inside the human 95% intervals, (c) with a
    ``human-reference`` row (held-out players, issue 31): a c2st accuracy not above the
    reference's (``c2st_vs_reference_p`` >= :data:`ALPHA`): the classifier tells the row from
    the scored players no better than it tells other people from them; without one, the
    lowest c2st accuracy of all rows. None: the row lacks the figure."""
    human = rows["human"]
    score_ci, length_ci = rt.interval(human, "score"), rt.interval(human, "length")
    candidates = {n: r for n, r in rows.items() if n != "human" and n not in REFERENCE_ROWS}
    relative = HUMAN_REFERENCE in rows
    bc = candidates.get("bc", {}).get("policy_likelihood")
    c2sts = [r["c2st_accuracy"] for r in candidates.values() if r.get("c2st_accuracy") is not None]
    out = {}
    for name, r in candidates.items():
        ll, acc = r.get("policy_likelihood"), r.get("c2st_accuracy")
        inside = (
            score_ci[0] <= r["episode_score"] <= score_ci[1]
            and length_ci[0] <= r["length_mean"] <= length_ci[1]
        )
        if relative:
            vs = r.get("c2st_vs_reference_p")
            c = None if vs is None else vs >= ALPHA
        else:
            c = None if acc is None else acc <= min(c2sts)
        out[name] = {"a": None if ll is None or bc is None else ll >= bc, "b": inside, "c": c}
    return out


def _cell(r: dict, column: str, digits: int) -> str:
    value = r.get(column)
    if value is None:
        return ""
    text = f"{value:.{digits}f}"
    if column == "c2st_accuracy" and r.get("c2st_null_sd") is not None:  # human-null
        return text + f" (sd {r['c2st_null_sd']:.{digits}f}, p95 {r['c2st_null_p95']:.{digits}f})"
    ci = r.get("ci", {}).get(column)
    if ci and (r["row"] is not None or r.get("name") == HUMAN_REFERENCE):
        text += f" [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"
    return text


def _p(r: dict, column: str) -> str:
    return "" if r.get(column) is None else f"{r[column]:.3f}"


def reference_lines(rows: dict[str, dict]) -> list[str]:
    """What the reference rows say, in sentences (none without them)."""
    ref, null = rows.get(HUMAN_REFERENCE), rows.get(HUMAN_NULL)
    if ref is None or ref.get("c2st_accuracy") is None:
        return []
    text = (
        f"Reference: the other players' own recordings score c2st {ref['c2st_accuracy']:.3f} "
        "against the scored players (`human-reference`: a perfect imitator of the training "
        "players would score about this)"
    )
    if null is not None and null.get("c2st_accuracy") is not None:
        text += (
            f"; the scored episodes split in two score {null['c2st_accuracy']:.3f} on average "
            f"(sd {null['c2st_null_sd']:.3f}, 95th percentile {null['c2st_null_p95']:.3f}: "
            "`human-null`, how far from 0.5 chance alone goes at this sample size)"
        )
    return [
        text + ". A row passes (c) when its accuracy is not significantly above the "
        f"reference's (`vs ref p` >= {ALPHA}, a one-sided test, `analysis.evaluate."
        "vs_reference_p`); that says the classifier tells it from the scored players no better "
        "than it tells other people from them, not that the two cannot be told apart."
    ]


def _mark(value: bool | None) -> str:
    return "" if value is None else ("yes" if value else "no")


def table_lines(rows: dict[str, dict], header: str) -> list[str]:
    met = criteria(rows)
    human = rows["human"]
    score_ci, length_ci = rt.interval(human, "score"), rt.interval(human, "length")
    lines = [
        header,
        "",
        "| row | in_sample | " + " | ".join(h for h, _, _ in COLUMNS) + " | c2st p | vs ref p "
        "| (a) | (b) | (c) |",
        "|---|---|" + "---|" * (len(COLUMNS) + 5),
    ]
    for name, r in rows.items():
        cells = [_cell(r, c, d) for _, c, d in COLUMNS]
        if name == "human":
            cells[1] += f" [{score_ci[0]:.1f}, {score_ci[1]:.1f}]"
            cells[2] += f" [{length_ci[0]:.0f}, {length_ci[1]:.0f}]"
        m = met.get(name, {})
        p, vs = _p(r, "c2st_p"), _p(r, "c2st_vs_reference_p")
        marks = [_mark(m.get(k)) for k in "abc"]
        lines.append(
            f"| {name} | {r.get('in_sample') or ''} | " + " | ".join([*cells, p, vs, *marks]) + " |"
        )
    goal = [n for n, m in met.items() if all(m.values())]
    relative = HUMAN_REFERENCE in rows
    c_text = (
        f"(c) c2st accuracy not above the human-reference row's (vs ref p >= {ALPHA})"
        if relative
        else "(c) the lowest c2st accuracy of all rows (no reference rows: no held-out players)"
    )
    lines += [
        "",
        "Intervals are 95%: the table's bootstrap intervals for the rows, normal intervals of "
        "the mean for the human row's score and length (the range criterion (b) uses). "
        "(a) policy likelihood >= BC's; (b) mean shaped score and length inside the human "
        f"intervals; {c_text}. Rows meeting all three: "
        + (", ".join(goal) if goal else "none")
        + ".",
    ]
    reference = reference_lines(rows)
    return lines + (["", *reference] if reference else [])


def write_csv(rows: dict[str, dict], path: Path) -> None:
    met = criteria(rows)
    keys = ["name", "in_sample"]
    for _, c, _ in COLUMNS:
        keys += [c, f"{c}_low", f"{c}_high"]
    keys += ["c2st_p", "c2st_vs_reference_p", "c2st_null_sd", "c2st_null_p95", "episodes"]
    keys += ["criterion_a", "criterion_b", "criterion_c"]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(keys)
        for name, r in rows.items():
            line = [name, r.get("in_sample")]
            for _, c, _ in COLUMNS:
                ci = r.get("ci", {}).get(c, (None, None))
                line += [r.get(c), *ci]
            m = met.get(name, {})
            line += [r.get(k) for k in ("c2st_p", "c2st_vs_reference_p", "c2st_null_sd")]
            line += [r.get("c2st_null_p95"), r.get("episodes"), *(m.get(k) for k in "abc")]
            w.writerow(["" if v is None else v for v in line])


def plot_c2st(rows: dict[str, dict], path: Path) -> None:
    """c2st accuracy per row with its 95% interval; 0.5 (cannot tell) marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    named = [(n, r) for n, r in rows.items() if r.get("c2st_accuracy") is not None]
    fig, ax = plt.subplots(figsize=(6.5, 0.45 * len(named) + 1.2))
    for i, (_, r) in enumerate(reversed(named)):
        acc = r["c2st_accuracy"]
        low, high = r.get("ci", {}).get("c2st_accuracy", (acc, acc))
        ax.errorbar(acc, i, xerr=[[acc - low], [high - acc]], fmt="o", color="C0", capsize=3)
    ax.set_yticks(range(len(named)), [n for n, _ in reversed(named)])
    ax.axvline(0.5, color="grey", linestyle="--", label="0.5: cannot tell from the data")
    ref, null = rows.get(HUMAN_REFERENCE, {}), rows.get(HUMAN_NULL, {})
    if ref.get("c2st_accuracy") is not None:
        ax.axvline(ref["c2st_accuracy"], color="C2", label="human-reference (other players)")
    if null.get("c2st_null_p95") is not None:
        ax.axvspan(0.5, null["c2st_null_p95"], color="grey", alpha=0.15,
                   label="human-null: up to its 95th percentile")  # fmt: skip
    ax.set_xlim(0.4, 1.02)
    ax.set_xlabel("c2st accuracy against the scored players (95% interval)")
    ax.legend(loc="upper left", fontsize=8)  # the left of the plot is empty
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_table(p: rt.Pipeline, a2c_results: Path, bc_results: Path, what: str) -> Path:
    rows = merged_rows(a2c_results, bc_results)
    header = f"# How human is it: held-out players ({what})"
    (p.out / "table.md").write_text("\n".join(table_lines(rows, header)) + "\n")
    write_csv(rows, p.out / "table.csv")
    plot_c2st(rows, p.out / "c2st.png")
    return p.out / "table.md"


@dataclass(frozen=True)
class Runs:
    """The trained components of the table's rows (``gail`` None where not trained)."""

    a2c: Path
    disc_a2c: Path
    bc: Path
    disc_bc: Path
    gail: Path | None


def train_rows(
    p: rt.Pipeline,
    preset: Preset,
    dflags: list[str],
    holdout: list[str],
    a2c_env: list[str],
    prefix: str = "",
    a2c: Path | None = None,
    jobs: int = 1,
) -> Runs:
    """Train every component that reads recordings with ``holdout`` left out (none: in-sample),
    as stages ``PREFIX<name>``; ``a2c``: an A2C run to reuse (A2C reads no recordings).
    ``jobs`` 2: the BC lane beside the A2C lane."""
    # given on --resume too: a run resumed without --data re-reads the files of its data.json,
    # from which the held-out players are already gone, and refuses the saved --exclude-player
    exclude = [*dflags, *(["--exclude-player", *holdout] if holdout else [])]
    disc = ["--batch-size", str(preset.disc_batch), "--val-every", str(preset.disc_val_every)]
    disc += ["--save-every", str(preset.disc_val_every)]
    if preset.disc_val_agent_pairs is not None:
        disc += ["--val-agent-pairs", str(preset.disc_val_agent_pairs)]
    full = rt.SCALES["full"]  # the thesis's batch shapes (B.3)

    def discriminator(name: str, agent: Path) -> Path:
        return train(
            p, prefix + name, "discriminator", preset.disc_iterations, disc,
            ["--agent", str(agent), *exclude],
        )  # fmt: skip

    def a2c_lane():
        run = a2c or train(p, "a2c", "a2c", preset.a2c_steps, [*rt.a2c_flags(full), *a2c_env])
        gail = None
        if preset.gail_steps:
            flags = rt.gail_flags(full, "a2c")
            gail = train(p, prefix + "gail", "gail", preset.gail_steps, flags, exclude)
        return run, discriminator("disc-a2c", run), gail

    def bc_lane():
        bc = train(p, prefix + "bc", "bc", preset.bc_updates, [], exclude)
        return bc, discriminator("disc-bc", bc)

    if jobs == 1 or p.plan:  # a plan shows each child's share of the cores all the same
        p.lanes = jobs
        (a2c_run, disc_a2c, gail), (bc, disc_bc) = a2c_lane(), bc_lane()
    else:
        p.lanes = 2
        pool = ThreadPoolExecutor(max_workers=2)
        lanes = pool.submit(p.lane, a2c_lane), pool.submit(p.lane, bc_lane)
        try:
            (a2c_run, disc_a2c, gail), (bc, disc_bc) = lanes[0].result(), lanes[1].result()
        except KeyboardInterrupt:  # the children got it too: each saves and stops
            pool.shutdown(wait=True)
            raise SystemExit("\ninterrupted; rerun the same command to resume") from None
        finally:
            pool.shutdown(wait=True)
    p.lanes = 1  # the evaluations run alone, with every core
    return Runs(a2c_run, disc_a2c, bc, disc_bc, gail)


def evaluate_rows(
    p: rt.Pipeline,
    preset: Preset,
    dflags: list[str],
    holdout: list[str],
    runs: Runs,
    prefix="",
    generating=(),
) -> tuple[Path, Path]:
    """The two evaluations (stages ``PREFIXevaluate-a2c`` and ``-bc``) on ``holdout`` (none:
    every player): uniform, BC, A2C, GAIL, the ``generating`` policies (e.g. ``cohort:P05``)
    and the A2C-hybrid; the BC-hybrid. With ``holdout`` both have the reference rows."""
    agents = ["uniform", runs.bc, runs.a2c] + ([runs.gail] if runs.gail else [])
    agents += list(generating)
    hybrids = (("a2c", agents, (runs.a2c, runs.disc_a2c)), ("bc", [], (runs.bc, runs.disc_bc)))
    return tuple(
        evaluate(p, f"{prefix}evaluate-{base}", preset, dflags, holdout, rows, hybrid)
        for base, rows, hybrid in hybrids
    )


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="folder for every run, the results and table")
    ap.add_argument("--data", default=None, help="recordings folder (default: the cohort)")
    ap.add_argument(
        "--holdout-players",
        nargs="+",
        default=None,
        metavar="PLAYER",
        help=f"players left out of training and scored (default with the cohort: "
        f"{' '.join(COHORT_HOLDOUT)}; required with --data)",
    )
    ap.add_argument("--source", nargs="+", default=None, help="only these sources in --data")
    ap.add_argument("--preset", choices=sorted(PRESETS), default="small")
    ap.add_argument("--episodes", type=int, default=None, help="rollouts per evaluated row")
    ap.add_argument("--lambdas", default=None, help="the hybrids' lambdas (a list or S:E:N)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--jobs", type=int, choices=(1, 2), default=1, help="2: two training lanes")
    ap.add_argument("--threads", type=int, default=None, help="CPU cores shared by the lanes")
    ap.add_argument("--print-plan", action="store_true", help="print the commands, run nothing")
    args = ap.parse_args(argv)
    if args.data is not None:
        if not args.holdout_players:
            ap.error("--data needs --holdout-players: the players left out and scored")
        if not Path(args.data).exists():
            ap.error(f"--data {args.data} does not exist")
    elif args.holdout_players is None:
        args.holdout_players = list(COHORT_HOLDOUT)
    if args.threads is not None and args.threads < 1:
        ap.error("--threads must be at least 1")
    if args.episodes is not None and args.episodes < 2:
        ap.error("--episodes must be at least 2 (the intervals need two)")
    args.scale = args.preset  # the name Pipeline's report helpers read
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    preset = PRESETS[args.preset]
    preset = replace(
        preset,
        **{k: getattr(args, k) for k in ("episodes", "lambdas") if getattr(args, k) is not None},
    )
    out = Path(args.out)
    if not args.print_plan:
        out.mkdir(parents=True, exist_ok=True)
    p = rt.Pipeline(out, preset, args, plan=args.print_plan)
    p.state["_preset"] = {"wall_s": 0.0, "params": asdict(preset), "done": True}
    start = time.monotonic()
    if args.print_plan:
        print(f"# plan: --preset {args.preset} ({preset.reason}); nothing is run", flush=True)
    data = rt.stage_cohort(p) if args.data is None else Path(args.data)
    holdout = list(args.holdout_players)
    dflags = data_flags(args, data)
    from collector.env import EnvConfig

    a2c_env = rt.env_flags(data, EnvConfig() if args.data is None else None)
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


if __name__ == "__main__":
    sys.exit(main())
