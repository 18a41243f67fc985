"""The discriminator remedies of issue 15 (NOT from the thesis) against the default.

    python benchmarks/bench_remedies.py --data DIR --agent A2C_RUN --out WORK_DIR \\
        [--iterations 300] [--batch-size 64] [--temperatures 2 4] [--lam 1]

Trains the B.4 discriminator with the default settings and with each remedy (label smoothing,
weight decay, early stopping on held-out accuracy), all from the same seed against the same
agent, then scores every one, and the default at each hybrid temperature, on the same pairs:
the fixed held-out set of validation-episode pairs (the trainer's own) and one set of fresh agent
pairs played once here. Columns: balanced held-out accuracy, expected calibration error, mean
``D`` and ``r = -ln(1 - D)`` on data and on agent pairs, and ``r``'s share of eq. 5.1's weight
``lam * pi + r`` (over all actions) on data and on agent states (near 0: the hybrid is A2C).
Uses no ``invaders`` command; ``invaders cohort --out DIR`` writes a synthetic cohort to test on.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import torch

from models import discriminator  # first: models/ sets OMP_WAIT_POLICY before torch loads
from models.a2c import EnvRunner
from models.common import RunDir
from models.configs import DiscriminatorConfig
from models.data import RecordingDataset
from models.policy import load_discriminator, load_policy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--agent", required=True, help="the a2c run the discriminator learns against")
    ap.add_argument("--out", required=True, help="folder for the runs (one sub-folder each)")
    ap.add_argument("--iterations", type=int, default=300)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--val-every", type=int, default=25)
    ap.add_argument("--label-smoothing", type=float, default=0.1)
    ap.add_argument("--weight-decay", type=float, default=1e-3)
    ap.add_argument("--patience", type=int, default=2)
    ap.add_argument("--temperatures", type=float, nargs="*", default=[2.0, 4.0])
    ap.add_argument("--lam", type=float, default=1.0)
    ap.add_argument("--agent-pairs", type=int, default=480)
    args = ap.parse_args()

    device = torch.device("cpu")
    data = RecordingDataset(args.data, val_fraction=0.1, progress=True)
    agent = load_policy(args.agent, device, data.env_config)
    base = DiscriminatorConfig(
        iterations=args.iterations, batch_size=args.batch_size, val_every=args.val_every
    )
    variants = {
        "default (B.4)": base,
        f"label smoothing {args.label_smoothing:g}": base.replace(
            label_smoothing=args.label_smoothing
        ),
        f"weight decay {args.weight_decay:g}": base.replace(weight_decay=args.weight_decay),
        f"early stop, patience {args.patience}": base.replace(early_stop_patience=args.patience),
    }
    done: dict[str, int] = {}
    for i, (name, cfg) in enumerate(variants.items()):
        print(f"training {name}: {dataclasses.asdict(cfg)}", flush=True)
        run = RunDir(Path(args.out) / f"run{i}", resume=False, overwrite=True)
        done[name] = discriminator.train(cfg, data, agent, run, device)

    # one scoring set for every row: the trainer's fixed held-out data pairs, fresh agent pairs
    probe = discriminator.StandaloneDiscriminator(base, data, agent, device, None)  # type: ignore[arg-type]
    runner = EnvRunner(data.env_config, 8, device, seed=424242)
    batch = runner.collect(agent.net.logits, -(-args.agent_pairs // 8))
    runner.close()
    keep = batch.valid.flatten() > 0
    a_obs = batch.obs.flatten(0, 1)[keep][: args.agent_pairs]
    a_act = batch.actions.flatten()[keep][: args.agent_pairs]
    d_obs, d_act = probe.val_obs, probe.val_act
    assert d_obs is not None and d_act is not None, "the data needs validation episodes"

    rows = []
    for i, name in enumerate(variants):
        disc = load_discriminator(Path(args.out) / f"run{i}", device, data.env_config)
        temps = [1.0] + (args.temperatures if i == 0 else [])
        for t in temps:
            rows.append((name if t == 1.0 else f"default, hybrid temperature {t:g}", done[name], t))
            rows[-1] += (score(disc, agent, d_obs, d_act, a_obs, a_act, t, args.lam),)

    print(
        f"\n| remedy (NOT from the thesis) | iterations | held-out acc | ECE | mean D data / agent "
        f"| mean r data / agent | r share data / agent states (lam {args.lam:g}) |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, iters, _, s in rows:
        print(
            f"| {name} | {iters} | {s['val_acc']:.3f} | {s['val_ece']:.3f} "
            f"| {s['val_d_data']:.3f} / {s['val_d_agent']:.3f} "
            f"| {s['val_r_data']:.3f} / {s['val_r_agent']:.3f} "
            f"| {s['share_data']:.3f} / {s['share_agent']:.3f} |"
        )


@torch.inference_mode()
def score(disc, agent, d_obs, d_act, a_obs, a_act, temperature: float, lam: float) -> dict:
    """The calibration columns with ``D_T = sigmoid(logit / T)``, and ``r``'s share of the
    hybrid's weight on data and on agent states."""
    row = discriminator.calibration(
        disc(d_obs, d_act) / temperature, disc(a_obs, a_act) / temperature
    )
    for side, obs in (("data", d_obs), ("agent", a_obs)):
        s = discriminator.reward_scale(agent, disc, obs, lam, temperature)
        row[f"share_{side}"] = s["r_share"]
    return row


if __name__ == "__main__":
    main()
