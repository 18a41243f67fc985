"""How novel are an evaluation's rollouts to the open-set identifier? (issue 32, round 6)

For each agent's rollouts in an ``invaders evaluate --per-player`` folder (``EVAL/rollouts/*``),
the open-set identifier (``invaders identify train``; by default the one the evaluation names)
scores every non-overlapping clip: the median and least novelty for the player it names top
(a clip whose novelty is above the identifier's threshold is ``unknown``), for a per-player
imitator (``bc-PXX``) the median novelty for its own player, and how many clips are named as
which player. Median novelties far above the threshold mean the identifier cannot attribute
the imitators' play at all (round 5's failure); near it, attribution is decided by who is
named. Results: benchmarks/RESULTS.md, "Per-player imitators on the danger map (issue 32,
round 6)".
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

import numpy as np

from collector.errors import InvadersError


def evaluation_identifier(evaluation: Path) -> Path:
    """The identifier an evaluation's ``evaluate.json`` names."""
    path = evaluation / "evaluate.json"
    try:
        named = json.loads(path.read_text())["args"]["identifier"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InvadersError(
            f"{path} does not name the evaluation's identifier ({exc}); give --identify"
        ) from None
    if not isinstance(named, str) or not named:
        raise InvadersError(
            f"{path} names no identifier (the evaluation had none); give --identify"
        )
    return Path(named)


def rollout_rows(evaluation: Path, ident, cache_dir: Path | None) -> list[dict[str, object]]:
    """One row per agent folder under ``evaluation/rollouts`` (see the module's docstring)."""
    import torch

    from models.data import RecordingDataset
    from models.identify import clip_ends, identify_features

    rollouts = evaluation / "rollouts"
    folders = sorted(p for p in rollouts.iterdir() if p.is_dir()) if rollouts.is_dir() else []
    if not folders:
        raise InvadersError(f"{evaluation} holds no rollouts folder of agents (rollouts/*)")
    mean, std = ident.model.mean.cpu(), ident.model.std.cpu()
    rows = []
    for folder in folders:
        data = RecordingDataset(folder, val_fraction=0.0, cache_dir=cache_dir)
        own_player = folder.name.split("-")[-1]
        own = own_player if own_player in ident.players else None
        top, named, own_novelty = [], [], []
        # how long the agent lives: an imitator that dies early plays states its player's
        # clips do not show
        lengths = [len(episode.actions) for episode in data.all.episodes]
        for episode in data.all.episodes:
            ends = clip_ends(len(episode.actions), ident.clip_steps)
            features = identify_features(episode, ends, ident.clip_steps)
            if not len(features):
                continue
            probs, answers = ident.answers(features)
            z = (torch.from_numpy(features).double() - mean) / std
            novelty = ident.open_set.score(z).numpy()
            top.extend(novelty[np.arange(len(answers)), probs.argmax(1)])
            named.extend(answers)
            if own is not None:
                own_novelty.extend(novelty[:, ident.players.index(own)])
        counts = collections.Counter("unknown" if k < 0 else ident.players[k] for k in named)
        rows.append(
            {
                "agent": folder.name,
                "clips": len(named),
                "length": float(np.mean(lengths)) if lengths else float("nan"),
                "median": float(np.median(top)) if top else float("nan"),
                "min": float(np.min(top)) if top else float("nan"),
                "own": float(np.median(own_novelty)) if own_novelty else None,
                "named": dict(counts.most_common()),
            }
        )
    return rows


def table(rows: list[dict[str, object]], threshold: float) -> str:
    lines = [
        f"threshold {threshold:.3f}",
        "",
        "| agent | mean length | clips | median novelty (top) | min | median novelty (own player) "
        "| named |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        own = "-" if r["own"] is None else f"{r['own']:.2f}"
        named = ", ".join(f"{k} {v}" for k, v in r["named"].items())
        cells = [r["agent"], f"{r['length']:.0f}", str(r["clips"]), f"{r['median']:.2f}"]
        cells += [f"{r['min']:.2f}", own, named]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    a = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    a.add_argument("evaluation", type=Path, help="an `invaders evaluate --per-player` folder")
    a.add_argument(
        "--identify",
        type=Path,
        help="the identifier run (default: the one the evaluation's evaluate.json names)",
    )
    a.add_argument("--cache-dir", type=Path, help="the feature cache (default: the project's)")
    args = a.parse_args(argv)
    try:
        if not args.evaluation.is_dir():
            raise InvadersError(f"{args.evaluation} is not an evaluation folder")
        from models.identify import load_identifier

        ident = load_identifier(args.identify or evaluation_identifier(args.evaluation))
        if ident.open_set is None:
            raise InvadersError(
                f"{ident.path} is a closed-set identifier (from before issue 31): it has no novelty"
            )
        rows = rollout_rows(args.evaluation, ident, args.cache_dir)
    except InvadersError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(table(rows, ident.open_set.threshold))
    return 0


if __name__ == "__main__":
    sys.exit(main())
