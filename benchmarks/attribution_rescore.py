"""Re-read the per-player attribution of finished evaluations with another identifier.

    python benchmarks/attribution_rescore.py --identifier RUN \
        --own "COHORT/{player}/synthetic-{player}-session3.h5" \
        --eval kept-0-9=OUT/eval-... --eval seed0-0-9=OTHER/eval-bc ...

``benchmarks/per_player_imitators.py --choose-by attribution`` keeps, for each player, the
candidate whose selection rollouts its identifier names as the player most often: the scored
shares then come from the judge that chose. This reads the same scored rollouts (each
``--eval`` folder's ``rollouts/bc-<player>*``, its ``rollouts/uniform`` the floor) and the
player's own scoring episodes (``--own``, ``{player}`` filled in) with an identifier that took
no part in any choice (an ``invaders identify train`` run, configured otherwise), and prints the
criterion per player and evaluation: the imitator's share, at least half the player's own and
at least twice the uniform policy's (:func:`analysis.per_player.attribution_passes`). Figures:
benchmarks/RESULTS.md, "Per-player: a second identifier (issue 32, lead, round 9)".
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from collector.errors import InvadersError


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--identifier", required=True, help="an identify train run")
    ap.add_argument("--own", required=True, help="each player's own scoring episodes: a path "
                    "with {player} in it")  # fmt: skip
    ap.add_argument("--eval", action="append", required=True, metavar="LABEL=DIR",
                    help="a per-player evaluation folder (its rollouts/) and a label")  # fmt: skip
    ap.add_argument("--cache", default=None, help="the agent views' cache folder")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args(argv)
    evals = {}
    for item in args.eval:
        label, sep, folder = item.partition("=")
        if not sep or not label or not (Path(folder) / "rollouts").is_dir():
            raise InvadersError(f"--eval {item!r} is not LABEL=DIR with DIR/rollouts in it")
        evals[label] = Path(folder) / "rollouts"
    if "{player}" not in args.own:
        raise InvadersError("--own must name each player's file with {player} in it")

    from analysis.per_player import attributed_share, attribution_passes
    from models.data import RecordingDataset
    from models.identify import load_identifier

    identifier = load_identifier(args.identifier)

    def episodes(path: Path | str):
        return RecordingDataset(path, val_fraction=0.0, cache_dir=args.cache).all.episodes

    figures: dict[str, dict] = {}
    print("| player | own (clips) | bar | " + " | ".join(f"{label}: run, share, pass"
                                                         for label in evals) + " |")  # fmt: skip
    print("|---|---|---|" + "---|" * len(evals))
    for player in identifier.players:
        own, clips = attributed_share(identifier, episodes(args.own.format(player=player)), player)
        row = {"own": own, "own_clips": clips}
        cells = []
        for label, folder in evals.items():
            floor = attributed_share(identifier, episodes(folder / "uniform"), player)[0]
            runs = sorted(p for p in folder.iterdir() if p.name.startswith(f"bc-{player}"))
            if len(runs) != 1:
                raise InvadersError(f"{folder} holds {len(runs)} rollout folders of {player}")
            share = attributed_share(identifier, episodes(runs[0]), player)[0]
            passes = attribution_passes(share, own, floor)
            row[label] = {"run": runs[0].name, "share": share, "floor": floor, "passes": passes}
            cells.append(f"{runs[0].name}, {share:.2f}, {'yes' if passes else 'no'}")
        figures[player] = row
        print(f"| {player} | {own:.2f} ({clips}) | {own / 2:.2f} | " + " | ".join(cells) + " |")
    for label in evals:
        n = sum(bool(r[label]["passes"]) for r in figures.values())
        floor = max(r[label]["floor"] or 0.0 for r in figures.values())
        print(f"{label}: {n} of {len(figures)} pass (uniform policy's share <= {floor:.2f})")
    if args.json is not None:
        args.json.write_text(json.dumps(figures, indent=1))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except InvadersError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
