"""Which input makes an offline BC on object state dodge? (issue 32, round 6)

Trains `invaders train bc`'s network (two 256-unit ReLU layers, orthogonal init, policy head
gain 0.01), optimiser (Adam, lr 2.5e-4) and batch (64) offline on a BC run's training split
(its ``data.json``), with ``objects-action``'s per-step vectors and, per ``--variant``, extra
inputs on each step:

- ``base``: none (``objects-action`` itself);
- ``ego``: per alien shot its signed column offset to the cannon / 32 (``ego16``: / 16),
  clipped to [-1, 1], and the height of its lower end above the cannon's top row / 100;
- ``egox``: ``ego``'s, a proximity ``max(0, 1 - |dx| / 32)`` and a lower-half flag;
- ``map1``: the danger map (``collector.objects.danger_map``: the alien shots in the lower half
  in 8-px bins of their offset to the cannon, what ``objects-action-danger`` adds);
- ``oracle``: the cohort's own threat test (``collector.scripted.threat_offset``) and the way
  its dodge rule steps (``dodge_direction``): an upper bound, not a feature to ship.

Every ``--every`` updates it reports the log-likelihood of the players' actions on the
training, validation and held-out players' steps, and on the threat steps
(benchmarks/dodging.py) the probability it puts on moving away from / toward the shot; at the
end, the held-out figures at the best validation likelihood (early stopping, as `train bc`).
Only recordings of the synthetic cohort qualify (the threat test needs the players' styles).
Results: benchmarks/RESULTS.md, "Dodging: why the imitators die (issue 32, round 6)".
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from dodging import LEFTS, RIGHTS, cohort_style, player_recordings, threat_steps

from collector.errors import InvadersError
from collector.objects import (
    CANNON_OFFSET,
    DANGER_TOP,
    RAM_SHIP_X,
    RAM_SHOTS,
    SHOT_LOWEST,
    danger_map,
    episode_step_features,
    require_ram,
    stack_history,
    step_rams,
)
from collector.recording import Recording

VARIANTS = ("base", "ego", "ego16", "egox", "map1", "oracle")
#: the screen row of the cannon's top (what an alien shot's lower end reaches when it hits)
CANNON_TOP_ROW = 185
BATCH = 64


def shot_offsets(rams: np.ndarray):
    """Per alien shot: whether it is on screen, its column minus the cannon's, and its lower
    end's screen row; each float32 ``(T,)``."""
    r = rams.astype(np.float32)
    for ya, xa in RAM_SHOTS[:2]:
        on = rams[:, ya] <= SHOT_LOWEST
        dx = (r[:, xa] - 2) - (r[:, RAM_SHIP_X] + CANNON_OFFSET)
        yield on, dx, 2 * r[:, ya] + 11, rams[:, ya]


def ego(rams: np.ndarray, width: float) -> np.ndarray:
    """``ego``'s 4 inputs per step (0 for a shot off the screen)."""
    cols = []
    for on, dx, low, _ in shot_offsets(rams):
        cols.append(np.where(on, np.clip(dx / width, -1, 1), 0))
        cols.append(np.where(on, np.clip((CANNON_TOP_ROW - low) / 100, 0, 1), 0))
    return np.stack(cols, 1).astype(np.float32)


def egox(rams: np.ndarray) -> np.ndarray:
    """``egox``'s 8 inputs per step (0 for a shot off the screen)."""
    cols = []
    for on, dx, low, y in shot_offsets(rams):
        cols.append(np.where(on, np.clip(dx / 32, -1, 1), 0))
        cols.append(np.where(on, np.maximum(0, 1 - np.abs(dx) / 32), 0))
        cols.append(np.where(on, np.clip((CANNON_TOP_ROW - low) / 100, 0, 1), 0))
        cols.append(on & (y >= DANGER_TOP))
    return np.stack(cols, 1).astype(np.float32)


def variant_inputs(variant: str, rams: np.ndarray, threat: np.ndarray, way: np.ndarray):
    """The extra per-step inputs of ``variant``, float32 ``(T, n)`` (``n`` 0 for ``base``)."""
    if variant == "base":
        return np.zeros((len(rams), 0), np.float32)
    if variant in ("ego", "ego16"):
        return ego(rams, 32.0 if variant == "ego" else 16.0)
    if variant == "egox":
        return egox(rams)
    if variant == "map1":
        return danger_map(rams)
    return np.stack([threat, way > 0, way < 0], 1).astype(np.float32)  # oracle


def load(entries: list[tuple[Path, int]], variant: str, history: int):
    """Observations ``(N, history, F)``, actions, threat flags and dodge ways of the episodes
    ``entries`` (path, episode index)."""
    obs, actions, threats, ways = [], [], [], []
    for path, index in entries:
        with Recording(path) as rec:
            style = cohort_style(rec, path)
            ep = rec.episode(index)
            require_ram(ep)
            rams = step_rams(ep.reset_ram, ep.ram, rec.env_config.frame_skip)
            threat, way = threat_steps(rams, style)
            features = episode_step_features(ep, "objects-action")
            extra = variant_inputs(variant, rams, threat, way)
            obs.append(stack_history(np.concatenate([features, extra], 1), history))
            actions.append(ep.agent_view().actions.astype(np.int64))
            threats.append(threat)
            ways.append(way)
    return [np.concatenate(v) for v in (obs, actions, threats, ways)]


def run_split(run: Path) -> dict[str, list[tuple[Path, int]]]:
    """The training and validation episodes a bc run recorded in its ``data.json``."""
    path = run / "data.json" if run.is_dir() else run
    try:
        split = json.loads(path.read_text())["split"]
        out = {
            part: [(Path(e["path"]), int(e["episode"])) for e in split[part]]
            for part in ("train", "val")
        }
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InvadersError(
            f"{path} is not a bc run's data.json with a train / val split ({exc})"
        ) from None
    if not out["train"] or not out["val"]:
        raise InvadersError(f"{path}'s split has no training or no validation episode")
    return out


def score(model, obs, actions, threat, way) -> tuple[float, float, float, float]:
    """Mean log-likelihood on all steps and on the threat steps; mean probability of moving
    away and toward on the threat steps."""
    import torch

    with torch.inference_mode():
        logp = torch.log_softmax(model(torch.from_numpy(obs)), -1).numpy()
    p = np.exp(logp)
    loglik = logp[np.arange(len(actions)), actions]
    right, left = p[:, RIGHTS].sum(1), p[:, LEFTS].sum(1)
    away = np.where(way > 0, right, left)[threat].mean()
    toward = np.where(way > 0, left, right)[threat].mean()
    return loglik.mean(), loglik[threat].mean(), away, toward


def train(args, train_set, val_set, held_out) -> None:
    import torch
    from torch import nn
    from torch.nn import functional as F

    from models.networks import ObjectsMLP

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    trunk = ObjectsMLP(train_set[0].shape[1:])
    head = nn.Linear(trunk.width, 6)
    nn.init.orthogonal_(head.weight, 0.01)
    nn.init.zeros_(head.bias)
    model = nn.Sequential(trunk, head)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    obs, actions = torch.from_numpy(train_set[0]), torch.from_numpy(train_set[1])
    best = (-np.inf, 0, None)
    start = time.perf_counter()
    print(
        f"# variant {args.variant} k={args.history} inputs {np.prod(train_set[0].shape[1:])} "
        f"train {len(train_set[1])} val {len(val_set[1])} held-out {len(held_out[1])} steps"
    )
    print("update train_ll away toward | val_ll | held-out ll threat_ll away toward")
    for update in range(1, args.updates + 1):
        i = torch.from_numpy(rng.integers(len(actions), size=BATCH))
        loss = F.cross_entropy(model(obs[i]), actions[i])
        opt.zero_grad()
        loss.backward()
        opt.step()
        if update % args.every == 0 or update == args.updates:
            model.eval()
            st, sv, sh = (score(model, *s) for s in (train_set, val_set, held_out))
            model.train()
            if sv[0] > best[0]:
                best = (sv[0], update, sh)
            print(
                f"{update:6d} {st[0]:7.3f} {st[2]:6.3f} {st[3]:6.3f} | {sv[0]:7.3f} | "
                f"{sh[0]:7.3f} {sh[1]:7.3f} {sh[2]:6.3f} {sh[3]:6.3f}",
                flush=True,
            )
    val, update, sh = best
    print(
        f"# best val {val:.3f} at {update}: held-out ll {sh[0]:.3f} away {sh[2]:.3f} "
        f"toward {sh[3]:.3f}; {time.perf_counter() - start:.0f} s"
    )


def main(argv: list[str] | None = None) -> int:
    a = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    a.add_argument(
        "--split-of",
        required=True,
        type=Path,
        help="a bc run (or its data.json) whose training / validation episodes to train on",
    )
    a.add_argument("--data", required=True, type=Path, help="the synthetic cohort's folder")
    a.add_argument(
        "--players", nargs="+", default=["P03", "P07", "P11"], help="the held-out players"
    )
    a.add_argument("--variant", choices=VARIANTS, default="base")
    a.add_argument("--history", type=int, default=4, help="steps per observation")
    a.add_argument("--updates", type=int, default=1000)
    a.add_argument("--every", type=int, default=250, help="updates between reports")
    a.add_argument("--lr", type=float, default=2.5e-4)
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--threads", type=int, default=1, help="torch threads")
    args = a.parse_args(argv)
    try:
        for flag in ("history", "updates", "every", "threads"):
            if getattr(args, flag) < 1:
                raise InvadersError(f"--{flag} must be at least 1, not {getattr(args, flag)}")
        if not args.lr > 0:
            raise InvadersError(f"--lr must be positive, not {args.lr}")
        split = run_split(args.split_of)
        found = player_recordings(args.data, list(dict.fromkeys(args.players)))
        held = []
        for paths in found.values():
            for path in paths:
                with Recording(path) as rec:
                    held += [(path, ep.index) for ep in rec]
        sets = [load(e, args.variant, args.history) for e in (split["train"], split["val"], held)]
        train(args, *sets)
    except InvadersError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
