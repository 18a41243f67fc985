"""Player identification on the synthetic cohort: held-out top-1 over several splits, which
features carry it, and what a training costs (issue 21).

    python benchmarks/bench_identify.py --data runs/cohort [--seeds 5] [--updates 500]

For each split seed (``models.data.held_out_by_player``: one held-out episode of each of the 12
players), an identifier is trained as ``invaders identify train`` trains it (the same
:class:`models.identify.Identify`, updates run in this process) and scored on the held-out
clips (15 s, non-overlapping); then the same with only the first 94 features (the classifier
two-sample test's, :mod:`models.clips`) and with only the 33 that identification adds (rhythm,
the per-step track, the fine x histogram). Prints a markdown table.

The open set over cohorts (issue 31):

    python benchmarks/bench_identify.py --cohorts C0 C7 C13 [--strangers FILE ...]

trains one identifier per cohort (``invaders cohort --seed S``; split seed 0) and scores it,
closed-set top-1 (the top answer), open-set top-1 (``unknown`` counts wrong) and the unknown
rate, on its own held-out clips and on every clip of each other cohort (the same players'
styles, other games: cross-cohort), and the unknown rate on each ``--strangers`` recording
(scripted players that are none of the cohort's).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from models.clips import FEATURE_NAMES as CLIP_FEATURES
from models.configs import IdentifyConfig
from models.data import RecordingDataset
from models.identify import Identifier, Identify, clip_ends, identify_features, trained_players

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


def _trained(folder: str, updates: int) -> tuple[Identifier, Identify]:
    """An identifier trained as ``identify train`` trains it (split seed 0), in this process."""
    data = RecordingDataset(folder, val_fraction=0.1, split_seed=0, split_by_player=True)
    algo = Identify(
        IdentifyConfig(updates=updates), data, trained_players(data), torch.device("cpu")
    )
    for _ in range(updates):
        algo.update()
    model = algo.model.eval()
    identifier = Identifier(
        model, algo.players, algo.clip_steps, data.env_config, torch.device("cpu"), Path(folder),
        open_set=algo.open_set,
    )  # fmt: skip
    return identifier, algo


def _scores(identifier: Identifier, features: np.ndarray, truth: np.ndarray) -> tuple:
    """Closed-set top-1, open-set top-1 and the unknown rate of clips of known players
    (``truth``: player index; -1 for a player the identifier does not know)."""
    probs, named = identifier.answers(features)
    return (
        float(np.mean(probs.argmax(1) == truth)),
        float(np.mean(named == truth)),
        float(np.mean(named < 0)),
    )


def _all_clips(identifier: Identifier, folder: str) -> tuple[np.ndarray, np.ndarray]:
    """Every non-overlapping clip of every episode of ``folder`` and its player's index."""
    data = RecordingDataset(folder, val_fraction=0.0)
    index = {p: k for k, p in enumerate(identifier.players)}
    xs, ys = [np.zeros((0, len(identifier.model.mean)))], [np.zeros(0, np.int64)]
    for e, player in zip(data.all.episodes, data.episode_players, strict=True):
        ends = clip_ends(len(e), identifier.clip_steps)
        if len(ends):
            xs.append(identify_features(e, ends, identifier.clip_steps))
            ys.append(np.full(len(ends), index.get(player, -1)))
    return np.concatenate(xs), np.concatenate(ys)


def open_set_main(args) -> None:
    rows, cross, strangers = [], [], {f: [] for f in args.strangers}
    clips: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # the same features for any of them
    for c in args.cohorts:
        started = time.perf_counter()
        identifier, algo = _trained(c, args.updates)
        held = _scores(identifier, algo.val_x.numpy(), algo.val_y.numpy())
        rows.append((c, len(algo.val_y), identifier.open_set.threshold, *held))
        for other in args.cohorts:
            if other != c:
                if other not in clips:
                    clips[other] = _all_clips(identifier, other)
                x, y = clips[other]
                cross.append((c, other, len(y), *_scores(identifier, x, y)))
        for f in args.strangers:
            if f not in clips:
                clips[f] = _all_clips(identifier, f)
            x = clips[f][0]
            strangers[f].append((len(x), float(np.mean(identifier.answers(x)[1] < 0))))
        print(f"{c}: {time.perf_counter() - started:.0f} s", flush=True)
    print("\n| cohort | held-out clips | threshold | closed top-1 | open top-1 | unknown |")
    print("|---|---|---|---|---|---|")
    for c, n, t, closed, opened, unknown in rows:
        print(f"| {c} | {n} | {t:.2f} | {closed:.3f} | {opened:.3f} | {unknown:.3f} |")
    means = np.mean([r[3:] for r in rows], axis=0)
    print(f"| mean | | | {means[0]:.3f} | {means[1]:.3f} | {means[2]:.3f} |")
    print("\n| trained on | predicts | clips | closed top-1 | open top-1 | unknown |")
    print("|---|---|---|---|---|---|")
    for c, other, n, closed, opened, unknown in cross:
        print(f"| {c} | {other} | {n} | {closed:.3f} | {opened:.3f} | {unknown:.3f} |")
    if cross:
        means = np.mean([r[3:] for r in cross], axis=0)
        print(f"| mean | | | {means[0]:.3f} | {means[1]:.3f} | {means[2]:.3f} |")
    if strangers:
        print("\n| stranger (none of the players) | clips | unknown, per identifier |")
        print("|---|---|---|")
        for f, values in strangers.items():
            shown = ", ".join(f"{u:.2f}" for _, u in values)
            print(f"| {Path(f).name} | {values[0][0]} | {shown} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="the cohort's folder (invaders cohort)")
    ap.add_argument("--cohorts", nargs="+", metavar="DIR", help="the open set over cohorts")
    ap.add_argument("--strangers", nargs="*", default=[], metavar="FILE")
    ap.add_argument("--seeds", type=int, default=5, help="split seeds 0..N-1 (default 5)")
    ap.add_argument("--updates", type=int, default=IdentifyConfig.updates)
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.cohorts:
        open_set_main(args)
        return
    if not args.data:
        ap.error("give --data (the feature table) or --cohorts (the open set)")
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
