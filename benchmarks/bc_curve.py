"""Learning curves of a BC run with its games (issue 32): retrains a BC run's recipe in-process
(its ``config.json`` and the recordings and split of its ``data.json``, seeded as ``invaders
train bc`` seeds it) and every ``--every`` updates plays ``--games`` games with the current
weights, writing ``OUT/metrics.csv`` in the form ``benchmarks/learning_curves.py`` draws:

    python benchmarks/bc_curve.py --run RUN --out DIR [--updates N] [--every 100] [--games 5]
    python benchmarks/learning_curves.py DIR --x-label updates --out docs/FIGURE.png ...

Columns: ``steps`` (updates), ``val_loglik`` (the validation log-likelihood of the run's
validation episodes at that update, as BC logs it), ``length`` and ``shaped_score`` (means of
the games: agent steps and the shaped score, B.1, of games played with actions sampled from
the current weights, game seeds ``--seed`` + 0 .. games - 1 at every point, so points differ
by the weights alone). ``--updates`` defaults to the run's; at the run's own budget the last
validation figure is checked against the run's ``metrics.csv`` (the same run, retrained).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from collector.errors import InvadersError
from collector.outputs import atomic_write


def play(policy, config, observation: str, games: int, seed: int, rng) -> tuple[float, float]:
    """Mean agent steps and shaped score of ``games`` games, one env each in turn."""
    from collector.env import make_agent_env

    lengths, scores = [], []
    env = make_agent_env(config, observation=observation)
    try:
        for g in range(games):
            obs, _ = env.reset(seed=seed + g)
            steps, score, done = 0, 0.0, False
            while not done:
                action = int(policy.sample(obs[None], rng)[0])
                obs, reward, terminated, truncated, _ = env.step(action)
                steps, score, done = steps + 1, score + float(reward), terminated or truncated
            lengths.append(steps)
            scores.append(score)
    finally:
        env.close()
    return sum(lengths) / games, sum(scores) / games


def curve(run: Path, updates: int | None, every: int, games: int, seed: int) -> list[dict]:
    import numpy as np
    import torch

    from models.bc import BC
    from models.checkpoint import read_data_json
    from models.configs import BCConfig
    from models.data import RecordingDataset
    from models.policy import NetworkPolicy

    try:
        saved = json.loads((run / "config.json").read_text())
    except (OSError, ValueError) as exc:
        raise InvadersError(f"{run} has no readable config.json: {exc}") from None
    if saved.get("kind") != "bc":
        raise InvadersError(f"{run} is not a bc run (config.json kind {saved.get('kind')!r})")
    cfg = BCConfig(**{**saved["config"], "updates": updates or saved["config"]["updates"]})
    data_json = read_data_json(run / "data.json")
    data = RecordingDataset(
        [f["path"] for f in data_json["files"]],
        val_fraction=float(data_json.get("val_fraction", 0.1)),
        split_by_player=data_json.get("split_by") == "player",
        observation=cfg.observation,
    )
    if data.describe()["split"]["val"] != data_json["split"]["val"]:
        raise InvadersError(f"{run}'s recordings no longer give its validation split")
    torch.set_num_threads(1)  # as models.loop.fit on objects
    torch.manual_seed(cfg.seed)  # as models.loop.fit: the networks' init, then the sampling
    bc = BC(cfg, data, torch.device("cpu"), np.random.default_rng(cfg.seed))
    game_rng = np.random.default_rng([seed, 1])
    rows, val = [], ""
    for u in range(1, cfg.updates + 1):
        row = bc.update()
        val = row["val_loglik"] if row["val_loglik"] != "" else val
        if u % every == 0 or u == cfg.updates:
            bc.model.eval()
            policy = NetworkPolicy(bc.model, "bc", env_config=data.env_config)
            length, score = play(policy, data.env_config, cfg.observation, games, seed, game_rng)
            bc.model.train()
            rows.append({"steps": u, "val_loglik": val, "length": length, "shaped_score": score})
            print(f"update {u}: val {val}, length {length:.0f}, score {score:.1f}", flush=True)
    if updates in (None, saved["config"]["updates"]):
        with open(run / "metrics.csv", newline="") as fh:
            logged = [r["val_loglik"] for r in csv.DictReader(fh) if r["val_loglik"]]
        if logged and abs(float(logged[-1]) - float(val)) > 1e-4:
            print(f"note: the run logged {logged[-1]} at its end, the retrained {val}")
    return rows


def main(argv: list[str] | None = None) -> int:
    a = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    a.add_argument("--run", required=True, type=Path, help="a bc run folder")
    a.add_argument("--out", required=True, type=Path, help="folder for metrics.csv")
    a.add_argument("--updates", type=int, default=None, help="default: the run's")
    a.add_argument("--every", type=int, default=100)
    a.add_argument("--games", type=int, default=5)
    a.add_argument("--seed", type=int, default=0, help="first game seed")
    args = a.parse_args(argv)
    try:
        if args.every < 1 or args.games < 1 or (args.updates is not None and args.updates < 1):
            raise InvadersError("--every, --games and --updates must be at least 1")
        rows = curve(args.run, args.updates, args.every, args.games, args.seed)
        args.out.mkdir(parents=True, exist_ok=True)
        fields = ["steps", "val_loglik", "length", "shaped_score"]

        def write(tmp):
            with open(tmp, "w", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=fields)
                w.writeheader()
                w.writerows(rows)

        atomic_write(args.out / "metrics.csv", write)
    except InvadersError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out / 'metrics.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
