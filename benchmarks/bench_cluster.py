"""Ray against the local process pool on this machine: one small evaluate lambda sweep, and
what starting Ray costs.

    PYTHONPATH=. python benchmarks/bench_cluster.py [--lambdas 4] [--episodes 2] [--envs 2]

1. Start-up: ``import ray`` and ``ray.init(num_cpus=CORES)`` (a local node), in this process.
2. The same ``evaluate`` (an untrained A2C and discriminator, a hybrid sweep over LAMBDAS,
   EPISODES per row, ENVS envs per row) three ways, side by side in this process:
   the local pool (``--workers CORES``, the default), in this process (``--workers 1``), and
   on the local Ray node (each row's rollout one task of one CPU). The tables must be equal;
   the ratio is Ray's time over the local pool's (start-up not included).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--lambdas", type=int, default=4)
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--envs", type=int, default=2)
    opts = ap.parse_args()

    import torch

    from analysis.cluster import RayRollouts
    from analysis.evaluate import evaluate
    from collector.env import EnvConfig
    from models.checkpoint import save_networks
    from models.networks import ActorCritic, Discriminator

    cores = os.cpu_count() or 1
    tmp = Path(tempfile.mkdtemp(prefix="bench-cluster-"))
    torch.manual_seed(0)
    save_networks(tmp / "a2c.pt", "a2c", {"policy": ActorCritic()}, EnvConfig())
    save_networks(tmp / "disc.pt", "discriminator", {"discriminator": Discriminator()}, EnvConfig())
    lambdas = [2 * i / max(1, opts.lambdas - 1) for i in range(opts.lambdas)]
    args = dict(
        hybrid=(str(tmp / "a2c.pt"), str(tmp / "disc.pt")),
        lambdas=lambdas,
        episodes=opts.episodes,
        num_envs=opts.envs,
        seed=0,
    )

    t = time.perf_counter()
    import ray

    t_import = time.perf_counter() - t
    t = time.perf_counter()
    ray.init(num_cpus=cores, include_dashboard=False, log_to_driver=False)
    t_init = time.perf_counter() - t
    try:
        times = {}
        for how in ("pool", "here", "ray"):
            out = tmp / how
            t = time.perf_counter()
            if how == "ray":
                evaluate(["recordings/sample"], out, executor=RayRollouts(ray), **args)
            else:
                evaluate(["recordings/sample"], out, workers=cores if how == "pool" else 1, **args)
            times[how] = time.perf_counter() - t
        tables = {how: (tmp / how / "table.csv").read_bytes() for how in times}
    finally:
        ray.shutdown()
    rows = len(lambdas)
    print(f"{cores} cores; {rows} hybrid rows x {opts.episodes} episodes, {opts.envs} envs each")
    print(f"ray start-up: import {t_import:.1f} s, ray.init {t_init:.1f} s")
    for how, label in (
        ("pool", f"local pool (--workers {cores})"),
        ("here", "in this process (--workers 1)"),
        ("ray", f"Ray, local node of {cores} CPUs"),
    ):
        s = times[how]
        print(f"{label:34s} {s:6.1f} s  {s / rows:5.2f} s/row  {s / times['pool']:.2f}x pool")
    print(f"tables identical: {len(set(tables.values())) == 1}")


if __name__ == "__main__":
    main()
