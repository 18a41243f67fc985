"""How human is it? Every row of issue 20 scored on players no component was trained on, in one
resumable command, on the synthetic cohort or on any recordings folder.

    python benchmarks/human_likeness.py --out runs/hl [--preset small|thesis]
        [--data DIR --holdout-players P ...] [--source S ...] [--jobs 1|2] [--print-plan]

The stages, the rows (one ``TrainedRow`` each in ``ROWS``) and the table are the module
``analysis.pipeline.human_likeness`` (its docstring lists the stages) and
``analysis.pipeline.likeness_table`` (the goal imitator criteria).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from analysis.pipeline import human_likeness
from analysis.pipeline.human_likeness import COHORT_HOLDOUT, PRESETS
from collector.errors import InvadersError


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
    try:
        return human_likeness.run(args)
    except InvadersError as exc:  # an output that cannot be written, say: one sentence
        print(f"{Path(sys.argv[0]).name}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
