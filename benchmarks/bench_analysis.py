"""Cost of the chapter 4 statistics, of rollouts, and of a hybrid lambda sweep.

    python benchmarks/bench_analysis.py

1. All statistics over 40 episodes of 900 agent steps (the thesis's data size): the counting
   statistics alone, and with the network passes that eq. 4.4 and 4.5 need (ln pi and D on
   36,000 observations).
2. Rollout agent steps/s with 8 environments played at once (one batched policy call per step)
   against 1 environment, on the same policy; then the 8 envs stepped in worker processes
   (``collector.env_pool.EnvWorkers``, one per core) against stepping them here.
3. Where a rollout step's time goes: the policy call per observation at batch 8 and 256 (A2C
   and the hybrid), and one env's agent step with recording (``RecordedEnvs``, no policy).
4. The sweep: seconds per lambda for 1, 2 and 4 episodes per lambda (8 envs), extrapolated to
   the thesis's 51 lambdas, in this process and with the workers.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from analysis import statistics as st
from analysis.rollout import rollout
from collector.env import EnvConfig
from collector.env_pool import EnvWorkers, RecordedEnvs
from collector.recording import Recording
from collector.schema import make_header
from models.networks import ActorCritic, Discriminator, discriminator_reward
from models.policy import HybridPolicy, NetworkPolicy


def main() -> None:
    import torch

    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    eps = [
        st.EpisodeSummary(
            float(rng.integers(0, 800)), float(rng.normal()), 900, rng.integers(0, 6, 900)
        )
        for _ in range(40)
    ]
    other = [
        st.EpisodeSummary(
            float(rng.integers(0, 800)), float(rng.normal()), 900, rng.integers(0, 6, 900)
        )
        for _ in range(40)
    ]
    t = time.perf_counter()
    for _ in range(20):
        st.reward_score(other, eps), st.length_score(other, eps)
        st.action_kl(other, eps), st.action_pair_kl(other, eps), st.moments(other)
    counting = (time.perf_counter() - t) / 20

    policy = NetworkPolicy(ActorCritic(), "bench")
    disc = Discriminator().eval()
    obs = rng.integers(0, 256, (256, 4, 84, 84), dtype=np.uint8)
    acts = rng.integers(0, 6, 256)
    t = time.perf_counter()
    with torch.inference_mode():
        for _ in range(4):
            policy.log_likelihood(obs, acts)
            discriminator_reward(disc(torch.from_numpy(obs), torch.from_numpy(acts)))
    per_step = (time.perf_counter() - t) / (4 * 256)
    network = per_step * 36_000

    hybrid = HybridPolicy(policy, disc, 1.0)

    def ms_per_obs(pol, batch: int) -> float:
        x = rng.integers(0, 256, (batch, 4, 84, 84), dtype=np.uint8)
        pol.probabilities(x)  # warm-up
        n, t = 0, time.perf_counter()
        while time.perf_counter() - t < 2.0:
            pol.probabilities(x)
            n += 1
        return (time.perf_counter() - t) / n / batch * 1e3

    call = {(name, b): ms_per_obs(pol, b) for name, pol in (("A2C", policy), ("hybrid", hybrid))
            for b in (8, 256)}  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        envs = RecordedEnvs(
            EnvConfig(), [Path(tmp) / "e.h5"], make_header(EnvConfig(), "agent:bench", "bench")
        )
        envs.reset({0: 0})
        n, t = 0, time.perf_counter()
        while n < 2000:
            if envs.step({0: int(rng.integers(0, 6))})[0].done:
                envs.reset({0: n})
            n += 1
        env_ms = (time.perf_counter() - t) / n * 1e3
        envs.discard()
    n_workers = min(os.cpu_count() or 1, 8)
    with tempfile.TemporaryDirectory() as tmp, EnvWorkers(n_workers) as pool:

        def steps_per_second(envs: int, workers, tag: str) -> float:
            t = time.perf_counter()
            paths = rollout(
                policy, Path(tmp) / tag, episodes=8, num_envs=envs, seed=0, progress=False,
                workers=workers,
            )  # fmt: skip
            seconds = time.perf_counter() - t
            steps = 0
            for p in paths:
                with Recording(p) as rec:
                    steps += sum(e.agent_steps for e in rec)
            return steps / seconds

        rates = {1: steps_per_second(1, None, "r1"), 8: steps_per_second(8, None, "r8")}
        rates["workers"] = steps_per_second(8, pool, "rw")
        sweep: dict[tuple[int, str], float] = {}
        for n in (1, 2, 4):
            for how, workers in (("here", None), ("workers", pool)):
                t = time.perf_counter()
                rollout(
                    hybrid, Path(tmp) / f"s{n}{how}", episodes=n, num_envs=8, seed=0,
                    progress=False, workers=workers,
                )  # fmt: skip
                sweep[n, how] = time.perf_counter() - t

    print("| measure | value |\n|---|---|")
    print(
        f"| counting statistics (reward/length scores, action and pair KL, moments), "
        f"40 x 900 steps | {counting * 1e3:.1f} ms |"
    )
    print(
        f"| ln pi + D for eq. 4.4/4.5 on 36,000 observations (batches of 256, CPU) | "
        f"{network:.0f} s ({1 / per_step:,.0f} obs/s) |"
    )
    for (name, b), ms in call.items():
        print(f"| policy call, {name}, batch {b} | {ms:.2f} ms per observation |")
    print(f"| one env's agent step with recording, no policy | {env_ms:.2f} ms |")
    print(f"| rollout, 1 env | {rates[1]:,.0f} agent steps/s |")
    print(
        f"| rollout, 8 envs batched | {rates[8]:,.0f} agent steps/s ({rates[8] / rates[1]:.2f}x) |"
    )
    print(
        f"| rollout, 8 envs batched, stepped in {n_workers} worker processes | "
        f"{rates['workers']:,.0f} agent steps/s ({rates['workers'] / rates[8]:.2f}x the 8 envs "
        f"stepped here) |"
    )
    for (n, how), s in sweep.items():
        where = "here" if how == "here" else f"{n_workers} workers"
        print(
            f"| hybrid sweep: {n} episode(s) per lambda, envs stepped {where} | {s:.1f} s per "
            f"lambda, {51 * s / 60:.1f} min for 51 lambdas |"
        )


if __name__ == "__main__":
    main()
