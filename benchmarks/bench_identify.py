"""Player identification on the synthetic cohort: held-out top-1 over several splits, which
features carry it, and what a training costs (issue 21).

    python benchmarks/bench_identify.py --data runs/cohort [--seeds 5] [--updates 500]

For each split seed (``models.data.held_out_by_player``: one held-out episode of each of the 12
players), an identifier is trained as ``invaders identify train`` trains it (the same
:class:`models.identify.Identify`, updates run in this process) and scored on the held-out
clips (15 s, non-overlapping); then the same with only the first 94 features (the classifier
two-sample test's, :mod:`models.clips`) and with only the 33 that identification adds (rhythm,
the per-step track, the fine x histogram). Prints a markdown table.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from models.clips import FEATURE_NAMES as CLIP_FEATURES
from models.configs import IdentifyConfig
from models.data import RecordingDataset
from models.identify import Identify, trained_players

SUBSETS = {
    "all 127": slice(None),
    "c2st's 94 only": slice(0, len(CLIP_FEATURES)),
    "the 33 added only": slice(len(CLIP_FEATURES), None),
}


def held_out_top1(algo: Identify, columns: slice, updates: int) -> tuple[float, float]:
    """Train ``algo`` on the feature ``columns`` only; its held-out top-1 and top-3."""
    x, vx = algo.x, algo.val_x
    algo.x, algo.val_x = x[:, columns].contiguous(), vx[:, columns].contiguous()
    from models.networks import PlayerClassifier

    algo.model = PlayerClassifier(len(algo.players), algo.x.shape[1])
    algo.model.standardise_by(algo.x)
    algo.optimizer = torch.optim.Adam(algo.model.parameters(), lr=algo.cfg.learning_rate)
    for _ in range(updates):
        algo.update()
    scores = algo.held_out_scores()
    algo.x, algo.val_x = x, vx
    return float(scores["val_top1"]), float(scores["val_top3"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="the cohort's folder (invaders cohort)")
    ap.add_argument("--seeds", type=int, default=5, help="split seeds 0..N-1 (default 5)")
    ap.add_argument("--updates", type=int, default=IdentifyConfig.updates)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = IdentifyConfig(updates=args.updates)
    results: dict[str, list[tuple[float, float]]] = {name: [] for name in SUBSETS}
    seconds, clips = [], []
    for seed in range(args.seeds):
        data = RecordingDataset(args.data, val_fraction=0.1, split_seed=seed, split_by_player=True)
        started = time.perf_counter()
        algo = Identify(cfg, data, trained_players(data), torch.device("cpu"))
        for name, columns in SUBSETS.items():
            results[name].append(held_out_top1(algo, columns, args.updates))
            if name == "all 127":
                seconds.append(time.perf_counter() - started)
        clips.append(len(algo.val_y))
        print(f"split {seed}: " + ", ".join(f"{n} {v[-1][0]:.3f}" for n, v in results.items()))
    print(f"\n{args.seeds} splits; held-out clips per split: {clips}")
    took = statistics.mean(seconds)
    print(f"features + {args.updates} updates (all 127): {took:.1f} s a split\n")
    print("| features | top-1 per split | mean top-1 | mean top-3 |")
    print("|---|---|---|---|")
    for name, values in results.items():
        top1 = [v[0] for v in values]
        top3 = [v[1] for v in values]
        shown = ", ".join(f"{v:.2f}" for v in top1)
        print(f"| {name} | {shown} | {np.mean(top1):.3f} | {np.mean(top3):.3f} |")


if __name__ == "__main__":
    main()
