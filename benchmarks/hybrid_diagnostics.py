"""Where the eq. 5.1 hybrid's weight comes from: ``r`` against ``lambda * pi`` on given states.

    python benchmarks/hybrid_diagnostics.py --a2c RUN --disc RUN --states NAME=RECORDINGS ...
        [--lams 0.5 1 2] [--pairs 2000] [--temperature 1]

For each set of states (recordings: the data, an agent's rollouts, a hybrid's rollouts) it
draws ``--pairs`` agent steps uniformly and prints, per lambda, the mean ``lambda * pi`` and
``r = -ln(1 - D)`` over all six actions, ``r``'s mean share of the weight ``lambda * pi + r``
(0: the hybrid is A2C; 1: it ignores A2C), the hybrid's mean total-variation distance from A2C,
and the mean ``D`` of the recorded actions. Uses :func:`models.discriminator.reward_scale`.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from models.data import RecordingDataset
from models.discriminator import reward_scale
from models.policy import load_discriminator, load_policy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--a2c", required=True, help="the hybrid's policy run")
    ap.add_argument("--disc", required=True, help="the hybrid's discriminator run")
    ap.add_argument("--states", nargs="+", required=True, metavar="NAME=RECORDINGS")
    ap.add_argument("--lams", type=float, nargs="+", default=[0.5, 1.0, 2.0])
    ap.add_argument("--pairs", type=int, default=2000)
    ap.add_argument("--temperature", type=float, default=1.0)
    args = ap.parse_args()
    device = torch.device("cpu")
    print(
        "| states | lambda | mean lam*pi | mean r | median r | r share | TV from A2C | D of the "
        "recorded action |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for spec in args.states:
        name, _, path = spec.partition("=")
        data = RecordingDataset(path, val_fraction=0.0)
        policy = load_policy(args.a2c, device, data.env_config)
        disc = load_discriminator(args.disc, device, data.env_config)
        rng = np.random.default_rng(0)
        obs, act = data.all.sample(min(args.pairs, len(data.all)), rng)
        with torch.inference_mode():
            d_taken = torch.sigmoid(disc(torch.from_numpy(obs), torch.from_numpy(act)))
        for lam in args.lams:
            s = reward_scale(policy, disc, obs, lam, args.temperature)
            print(
                f"| {name} | {lam:g} | {s['mean_lam_pi']:.3f} | {s['mean_r']:.3f} | "
                f"{s['median_r']:.3f} | {s['r_share']:.3f} | {s['tv_from_pi']:.3f} | "
                f"{float(d_taken.mean()):.3f} |"
            )


if __name__ == "__main__":
    main()
