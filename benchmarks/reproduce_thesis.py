"""Reproduce the thesis's chapter 5 experiments (Table 5.1, Table A.1, figures 5.5-5.10) with
one resumable command, on any recordings folder.

    python benchmarks/reproduce_thesis.py --out runs/thesis [--data DIR] [--scale smoke|mid|full]
        [--jobs 2] [--threads N] [--print-plan]
        [--source S ...] [--player P ...] [--a2c-steps N] [--gail-steps N] [--trpo-steps N]
        [--episodes K] [--device auto] [--holdout-players P ...] [--thesis-only]

The stages, resume, ``--print-plan`` and the report are the module ``analysis.pipeline``
(``thesis``: the stages in order, as its docstring lists them; ``report``: ``OUT/report.md``).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from analysis.pipeline import thesis
from analysis.pipeline.presets import SCALES
from collector.errors import InvadersError

__all__ = ["SCALES", "main", "parser"]  # SCALES: benchmarks/bench_speed.py reads it


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="folder for every run, the results and report")
    ap.add_argument("--data", default=None, help="recordings folder (default: the cohort)")
    ap.add_argument("--source", nargs="+", default=None, help="only these sources in --data")
    ap.add_argument("--player", nargs="+", default=None, help="only these players in --data")
    ap.add_argument(
        "--holdout-players",
        nargs="+",
        default=None,
        metavar="PLAYER",
        help="players every held-out component leaves out (train --exclude-player) and the "
        "held-out evaluations score (default with the cohort: P03 P07 P11; without it, --data "
        "gets no held-out stages)",
    )
    ap.add_argument("--scale", choices=sorted(SCALES), default="full")
    ap.add_argument("--a2c-steps", type=int, default=None)
    ap.add_argument("--gail-steps", type=int, default=None)
    ap.add_argument("--trpo-steps", type=int, default=None)
    ap.add_argument("--episodes", type=int, default=None, help="rollouts per evaluated row")
    ap.add_argument("--device", default="auto")
    ap.add_argument(
        "--jobs",
        type=int,
        choices=(1, 2),
        default=1,
        help="2: train the GAIL runs beside the A2C agent and its discriminator (default 1)",
    )
    ap.add_argument(
        "--threads",
        type=int,
        default=None,
        help="CPU cores shared among the running stages' torch threads (default: all)",
    )
    ap.add_argument(
        "--thesis-only",
        action="store_true",
        help="only the thesis's stages (and bc, for the evaluation's BC row): skip disc-bc, "
        "evaluate-bc and the held-out stages (the report names them as not run)",
    )
    ap.add_argument(
        "--print-plan",
        action="store_true",
        help="print every stage's command (from OUT's current state) and the settings against "
        "the thesis's, and run nothing",
    )
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = parser()
    args = ap.parse_args(argv)
    if args.threads is not None and args.threads < 1:
        ap.error("--threads must be at least 1")
    scale = SCALES[args.scale]
    overrides = {
        k: getattr(args, k)
        for k in ("a2c_steps", "gail_steps", "trpo_steps", "episodes")
        if getattr(args, k) is not None
    }
    scale = replace(scale, **overrides)
    if scale.episodes < 2:
        ap.error("--episodes must be at least 2 (the intervals need two)")
    if args.data is not None and not Path(args.data).exists():
        raise SystemExit(f"--data {args.data} does not exist")
    try:
        return thesis.run(args, scale, sorted(overrides))
    except InvadersError as exc:  # an output that cannot be written, say: one sentence
        print(f"{ap.prog}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
