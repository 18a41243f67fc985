"""Cost of a hybrid lambda sweep's rollouts, played row by row and with the rows batched.

    python benchmarks/bench_sweep.py [--lambdas L] [--episodes E] [--envs N] [--frames F]

Side by side in one process, on an untrained A2C and discriminator (the cost of a forward pass
does not depend on the weights), through the evaluation's own rollout runner
(:class:`analysis.cluster.LocalRollouts`, envs stepped in this process):

(a) one A2C row of E episodes;
(b) a sweep of L hybrid rows (eq. 5.1), E episodes each, ``--lambda-batch 1``;
(c) the same sweep with all L rows played together (``--lambda-batch L``: one forward pass of
    the A2C and one of the discriminator per step for every row's envs), and (c8) 8 at a time
    (the default ``--lambda-batch``);

and the per-row pass that follows in ``invaders evaluate``: eq. 4.4's ``r(s, a)`` over the
row's own rollouts (:func:`analysis.rows.rollout_disc_rewards`, which rebuilds each
episode's observations by replay; a fresh agent-step cache, as a new evaluation has).

The issue's goal is (c) <= 1.3 x L x (a). Episodes are cut at F frames so that a run takes a
few minutes; every row plays the same number of agent steps (L x E x F / 4).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from analysis.cluster import LocalRollouts, RolloutJob
from analysis.evaluate import disc_reward_fn
from analysis.rollout import RolloutOptions
from analysis.rows import rollout_disc_rewards
from collector.env import EnvConfig
from collector.recording import Recording
from models.checkpoint import save_networks
from models.networks import ActorCritic, Discriminator
from models.policy import AgentSpec, CheckpointRef, HybridSpec


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lambdas", type=int, default=11, help="L, rows of the sweep (default 11)")
    ap.add_argument("--episodes", type=int, default=2, help="E, episodes per row (default 2)")
    ap.add_argument("--envs", type=int, default=2, help="envs per row (default 2)")
    ap.add_argument("--frames", type=int, default=1200, help="F, frames per episode (1200)")
    args = ap.parse_args()
    torch.manual_seed(0)
    torch.set_num_threads(1)
    config = EnvConfig(max_episode_frames=args.frames)
    disc = Discriminator().eval()
    lams = [float(x) for x in np.linspace(0, 2, args.lambdas)]

    with tempfile.TemporaryDirectory() as tmp:
        os.environ["XDG_CACHE_HOME"] = str(Path(tmp) / "cache")  # a fresh agent-step cache
        # untrained networks, as checkpoints: rollout jobs name their policy by its files
        save_networks(Path(tmp) / "a2c.pt", "a2c", {"policy": ActorCritic()}, config)
        save_networks(Path(tmp) / "disc.pt", "discriminator", {"discriminator": disc}, config)
        a2c_ref, disc_ref = (
            CheckpointRef.of(Path(tmp) / "a2c.pt"),
            CheckpointRef.of(Path(tmp) / "disc.pt"),
        )
        a2c = AgentSpec(a2c_ref)

        def play(tag: str, specs: list, lambda_batch: int) -> tuple[Cost, list[Path]]:
            runner = LocalRollouts(lambda_batch=lambda_batch)
            jobs = []
            for i, spec in enumerate(specs):
                options = RolloutOptions(
                    episodes=args.episodes, num_envs=args.envs, seed=0, config=config
                )
                options = dataclasses.replace(options, name=f"row{i}", progress=False)
                job = RolloutJob(spec, Path(tmp) / tag / str(i), options)
                jobs.append(runner.submit(job))
            cost = Cost.start()
            for job in jobs:
                runner.result(job)
            return cost.stop(), [job.out for job in jobs]

        hybrids = [HybridSpec(a2c_ref, disc_ref, lam) for lam in lams]
        play("warm-up", [a2c, hybrids[0]], 1)  # first calls (torch, the ROM), not timed
        a2c_runs = [play(f"a2c{i}", [a2c], 1)[0] for i in range(3)]
        a = sorted(a2c_runs, key=lambda c: c.cpu)[1]  # the median of 3
        b, _ = play("unbatched", hybrids, 1)
        c8, _ = play("batched8", hybrids, 8)
        c, rows = play("batched", hybrids, len(lams))
        steps = 0
        for p in sorted(rows[0].glob("*.h5")):
            with Recording(p) as rec:
                steps += sum(e.agent_steps for e in rec)
        cost = Cost.start()
        rollout_disc_rewards(rows[0], disc_reward_fn(disc, torch.device("cpu")))
        d = cost.stop()

    L = len(lams)
    print(
        f"{L} lambdas x {args.episodes} episodes x {args.frames} frames ({steps} agent steps "
        f"per row), {args.envs} envs per row, CPU, torch threads 1; CPU seconds of this "
        "process (wall seconds)\n"
    )
    lines = [
        ("(a) one A2C row (median of 3)", f"{a} ({steps / a.cpu:,.0f} agent steps per CPU s)"),
        (f"(b) {L} hybrid rows, --lambda-batch 1", f"{b} ({b.cpu / L:.2f} CPU s/row)"),
        (f"(c8) {L} hybrid rows, --lambda-batch 8", f"{c8} ({c8.cpu / L:.2f} CPU s/row)"),
        (f"(c) {L} hybrid rows, --lambda-batch {L}", f"{c} ({c.cpu / L:.2f} CPU s/row)"),
        ("(c) / (L x (a)): batched sweep against one A2C row per lambda", c.ratio(a, L)),
        ("(c8) / (L x (a)): the default batch against the same", c8.ratio(a, L)),
        ("(b) / (L x (a)): unbatched sweep against the same", b.ratio(a, L)),
        ("(b) / (c): batching's speed-up", b.ratio(c)),
        ("(b) / (c8): the default batch's speed-up", b.ratio(c8)),
        ("per-row discriminator-reward pass (replay + r(s,a)), one row", f"{d}"),
        ("that pass against a batched row's rollouts", d.ratio(c, 1 / L)),
    ]
    print("| measure | value |\n|---|---|")
    for what, value in lines:
        print(f"| {what} | {value} |")


@dataclass
class Cost:
    """CPU seconds of this process (every thread: the recording journals' too) and wall
    seconds; on a shared machine the CPU seconds are the steadier measure."""

    cpu: float
    wall: float

    @staticmethod
    def start() -> Cost:
        return Cost(-time.process_time(), -time.perf_counter())

    def stop(self) -> Cost:
        return Cost(self.cpu + time.process_time(), self.wall + time.perf_counter())

    def ratio(self, other: Cost, times: float = 1) -> str:
        return f"{self.cpu / (times * other.cpu):.2f}x ({self.wall / (times * other.wall):.2f}x)"

    def __str__(self) -> str:
        return f"{self.cpu:.1f} s ({self.wall:.1f} s)"


if __name__ == "__main__":
    main()
