"""Per-player imitators on the cohort (issue 32): every recipe trained per player on object
state and scored with ``invaders evaluate --per-player`` and the open-set attribution test, in
one resumable command.

    python benchmarks/per_player_imitators.py --out runs/pp [--data DIR] [--players P01 ...]
        [--recipes bc kl gail] [--observation objects] [--episodes 10] [--print-plan]

Stages (each the project's own command, skipped when ``OUT/stages.json`` says it finished
with the same parameters, resumed when it was interrupted):

1. ``pooled-bc``: BC on object state (``--observation``, default ``objects``, every run's
   kind) on every player with ``--val-per-player``, so that each player's held-out episodes
   (the same ones in every run) are outside the pooled run's training;
2. ``identify``: the player identifier, on the same per-player split (same fraction, seed 0);
3. ``bc-P``: per-player BC fine-tuned from the pooled run (``train bc --player P --init-from``);
4. ``pooled-kl`` and ``kl-P``: KL-regularised A2C from the pooled BC and from each player's BC
   (``train a2c --init-from BC --kl-to BC``);
5. ``gail-P``: BC-anchored GAIL per player from the player's BC (``--player P --bc-coef``);
6. ``eval-<recipe>``: ``evaluate --per-player`` of each recipe's 12 runs against the pooled
   rows (pooled BC; for KL-A2C also the pooled KL-A2C) and the uniform policy, with the
   identifier's attribution test.

The per-player criterion (issue 32): a player passes when its imitator's held-out likelihood
is above the pooled row's of the same recipe (the pooled BC for BC and GAIL, the pooled KL-A2C
for KL-A2C) and its clips pass the attribution test; ``OUT/summary.md`` counts the players that
pass for each recipe.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

from analysis.pipeline.stages import Pipeline, env_flags, stage_train
from collector.objects import OBJECT_KINDS
from collector.outputs import write_text

COHORT = Path("/tmp/I/small/cohort")
PLAYERS = [f"P{k:02d}" for k in range(1, 13)]
RECIPES = ("bc", "kl", "gail")
#: A2C's B.3 batch shape, as the human-likeness preset's objects rows
A2C_SHAPE = ["--num-envs", "4", "--num-steps", "20", "--gamma", "0.99", "--ent-coef", "0.01"]


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, type=Path, help="folder for every run and result")
    ap.add_argument("--data", type=Path, default=COHORT, help=f"recordings (default {COHORT})")
    ap.add_argument("--players", nargs="+", default=PLAYERS, help="the imitated players")
    ap.add_argument("--recipes", nargs="+", choices=RECIPES, default=list(RECIPES))
    ap.add_argument(
        "--observation", choices=OBJECT_KINDS, default="objects",
        help="the object-state kind every run trains on (default objects)",
    )  # fmt: skip
    ap.add_argument("--pooled-updates", type=int, default=1500, help="pooled objects BC updates")
    ap.add_argument("--bc-updates", type=int, default=300, help="per-player BC updates")
    ap.add_argument("--bc-learning-rate", default="1e-4", help="per-player BC learning rate")
    ap.add_argument("--kl-steps", type=int, default=20000, help="KL-A2C agent steps per run")
    ap.add_argument("--kl-coef", default="1", help="KL-A2C's BETA")
    ap.add_argument("--gail-steps", type=int, default=10000, help="GAIL agent steps per run")
    ap.add_argument("--bc-coef", default="0.5", help="GAIL's BC anchor C")
    ap.add_argument("--episodes", type=int, default=10, help="rollouts per evaluated row")
    ap.add_argument("--envs", type=int, default=5, help="envs per evaluated row")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=None, help="CPU cores for the children")
    ap.add_argument("--print-plan", action="store_true", help="print the commands, run nothing")
    return ap.parse_args(argv)


def evaluate(p: Pipeline, name: str, args, runs: list[Path], agents: list[Path | str], ident):
    """``evaluate --per-player`` of ``runs`` against ``agents`` into ``OUT/name``."""
    results = p.out / name
    params = {"runs": [str(r) for r in runs], "agents": [str(a) for a in agents]}
    params |= {"episodes": args.episodes, "identifier": str(ident)}
    if p.done(name, params):
        p.skip(name)
        return results
    if (results / "evaluate.json").exists():
        argv = ["evaluate", "--out", str(results), "--resume", "--device", args.device]
    else:
        argv = ["evaluate", "--data", str(args.data), "--per-player", *map(str, runs)]
        for a in agents:
            argv += ["--agent", str(a)]
        argv += ["--identifier", str(ident), "--episodes", str(args.episodes)]
        argv += ["--envs", str(args.envs), "--out", str(results), "--device", args.device]
        argv += ["--overwrite"] if results.exists() else []
    p.invaders(name, params, argv)
    return results


def summary(out: Path, evaluations: dict[str, tuple[Path, str]]) -> str:
    """The per-player criterion from each evaluation's ``per_player.csv``: ``evaluations``
    maps a recipe to its results folder and the pooled row of the same recipe, whose
    likelihood the imitator must beat."""
    lines = ["# Per-player imitators: the issue 32 criterion", ""]
    for recipe, (folder, against) in evaluations.items():
        path = folder / "per_player.csv"
        if not path.is_file():
            continue
        rows = list(csv.DictReader(path.open()))
        pooled = [c[: -len("_loglik")] for c in rows[0] if c.endswith("_loglik")]
        pooled = [c for c in pooled if c != "imitator"]
        cols = ["player", "imitator loglik", *(f"{n} loglik" for n in pooled)]
        cols += ["own clips", "imitator clips", "uniform clips", f"beats {against}"]
        cols += ["attribution", "both"]
        lines += [f"## {recipe} ({path})", "", "| " + " | ".join(cols) + " |"]
        lines.append("|" + "---|" * len(cols))
        passing = 0
        for r in rows:
            mine = float(r["imitator_loglik"])
            better = mine > float(r[f"{against}_loglik"])
            attributed = r.get("attribution_pass") == "yes"
            passing += better and attributed
            cells = [
                r["player"],
                f"{mine:.3f}",
                *(f"{float(r[f'{n}_loglik']):.3f}" for n in pooled),
            ]
            shares = ("attributed_own", "attributed_imitator", "attribution_floor")
            cells += [f"{float(r[c]):.2f}" if r.get(c) else "" for c in shares]
            cells.append("yes" if better else "no")
            cells.append(r.get("attribution_pass") or "undecided")
            cells.append("yes" if better and attributed else "no")
            lines.append("| " + " | ".join(cells) + " |")
        lines += ["", f"Players passing both: {passing} of {len(rows)}.", ""]
    text = "\n".join(lines) + "\n"
    write_text(out / "summary.md", text)
    return text


def report(args, evaluations: dict[str, tuple[Path, str]]) -> None:
    if not args.print_plan:
        print(summary(args.out, evaluations), flush=True)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    args.out = args.out.resolve()
    args.data = args.data.resolve()
    if not args.print_plan:
        args.out.mkdir(parents=True, exist_ok=True)
    p = Pipeline(args.out, None, args, plan=args.print_plan)
    data = ["--data", str(args.data), "--val-per-player", "--observation", args.observation]
    pooled = stage_train(p, "pooled-bc", "bc", args.pooled_updates, data)
    ident = p.out / "identify"
    params = {"data": str(args.data)}
    if p.done("identify", params):
        p.skip("identify")
    else:
        argv = ["identify", "train", "--out", str(ident)]
        if (ident / "checkpoint.pt").exists():
            argv.append("--resume")
        else:
            argv += ["--data", str(args.data)] + (["--overwrite"] if ident.exists() else [])
        p.invaders("identify", params, argv)
    bc_runs = []
    for player in args.players:
        extra = [*data, "--player", player, "--init-from", str(pooled), "--val-every", "25"]
        extra += ["--learning-rate", args.bc_learning_rate]
        bc_runs.append(stage_train(p, f"bc-{player}", "bc", args.bc_updates, extra))
    evaluations = {}
    if "bc" in args.recipes:
        results = evaluate(p, "eval-bc", args, bc_runs, [pooled, "uniform"], ident)
        evaluations["bc"] = results, pooled.name
        report(args, evaluations)
    if "kl" in args.recipes:
        kl = ["--observation", args.observation, *A2C_SHAPE, *env_flags(args.data)]
        kl += ["--kl-coef", args.kl_coef]
        pooled_kl = stage_train(
            p, "pooled-kl", "a2c", args.kl_steps,
            [*kl, "--init-from", str(pooled), "--kl-to", str(pooled)],
        )  # fmt: skip
        kl_runs = []
        for player, bc in zip(args.players, bc_runs, strict=True):
            extra = [*kl, "--init-from", str(bc), "--kl-to", str(bc)]
            kl_runs.append(stage_train(p, f"kl-{player}", "a2c", args.kl_steps, extra))
        agents = [pooled, pooled_kl, "uniform"]
        evaluations["kl"] = evaluate(p, "eval-kl", args, kl_runs, agents, ident), pooled_kl.name
        report(args, evaluations)
    if "gail" in args.recipes:
        gail = [*data, "--generator", "a2c", *A2C_SHAPE[:4], "--g-steps", "3", "--d-steps", "1"]
        gail += ["--gamma", "0.99", "--bc-coef", args.bc_coef]
        gail_runs = []
        for player, bc in zip(args.players, bc_runs, strict=True):
            extra = [*gail, "--player", player, "--init-from", str(bc)]
            gail_runs.append(stage_train(p, f"gail-{player}", "gail", args.gail_steps, extra))
        results = evaluate(p, "eval-gail", args, gail_runs, [pooled, "uniform"], ident)
        evaluations["gail"] = results, pooled.name  # no pooled GAIL: the pooled BC it starts from
        report(args, evaluations)
    return 0


if __name__ == "__main__":
    sys.exit(main())
