"""Training speed (issue 26): A2C now, A2C at a baseline commit, Stable-Baselines3 and ALE's
stepping alone at each env count, and GAIL with the A2C generator against A2C, in one run.

    python benchmarks/bench_speed.py [--steps 4000] [--envs 4 8 16] [--rounds 1]
        [--baseline COMMIT] [--gail-steps 2400] [--bf16] [--profile]
    python benchmarks/bench_speed.py --plan 30   # reproduce_thesis.py's stages: rate x budget
    python benchmarks/bench_speed.py --same 8000  # the baseline's and this tree's runs agree?

Needs the ``bench`` extra (stable-baselines3) and git (the baseline's code is ``git archive``d
into a temporary folder). Rows at each env count ``N`` (agent steps/s summed over envs, timed
as ``bench_a2c.py`` does: after a warm-up, between the per-update timestamps):

* ALE alone: ``collector.env.make_vector_env`` stepped with random actions and no network, the
  ceiling of any training loop on this env;
* ours now: ``models.a2c.train`` at ``A2CConfig(num_envs=N, num_steps=20)``;
* ours now, acting passes not reused: the same with ``A2CLearner.act`` replaced by ``logits``,
  so the update passes its batch forward again (the share of that saving);
* ours at the baseline: the same training call with the baseline commit's ``models`` and
  ``collector`` (default: the commit before this work);
* ours, bf16 (with ``--bf16``): ``precision="bf16"``, the opt-in;
* SB3: ``bench_a2c.run_sb3`` (``n_steps=20``, ``DummyVecEnv``, the same game and network).

Then at 4 envs: A2C, GAIL with the A2C generator (thesis defaults, g = 3, d = 1) now and at the
baseline, each ratio against its round's A2C. Every row runs in a fresh child process (its
imports and its memory its own) and rows are interleaved (the order reversed every other round)
since the machine is shared. ``--profile`` first prints where one A2C update's
time goes at each env count.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch, as bench_a2c

import argparse
import contextlib
import io
import json
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import bench_a2c
import numpy as np
import torch
from bench_gail import SAMPLE, TimedRun, rate

ROOT = Path(__file__).resolve().parents[1]
#: the last commit before issue 26's speed work (before A2C reused its acting passes)
BASELINE = "8179db033371c0b01dfa8f33326bdcc768523fde"


def ale_alone(num_envs: int, warmup: int, steps: int, seed: int) -> tuple[float, int, float]:
    from collector.env import EnvConfig, make_vector_env

    envs = make_vector_env(EnvConfig(), num_envs)
    envs.reset(seed=seed)
    rng = np.random.default_rng(seed)
    per_env = -(-steps // num_envs)
    actions = rng.integers(0, 6, size=(warmup // num_envs + per_env, num_envs))
    try:
        for a in actions[: warmup // num_envs]:
            envs.step(a)
        t = time.perf_counter()
        for a in actions[warmup // num_envs :]:
            envs.step(a)
        secs = time.perf_counter() - t
    finally:
        envs.close()
    return per_env * num_envs / secs, per_env * num_envs, secs


def ours_without_reuse(num_envs: int, warmup: int, steps: int, seed: int):
    from models.a2c import A2CLearner

    act = A2CLearner.act
    A2CLearner.act = A2CLearner.logits  # the update passes the batch forward again
    try:
        return bench_a2c.run_ours(num_envs, warmup, steps, seed)
    finally:
        A2CLearner.act = act


def gail_rate(steps: int, num_envs: int, generator: bool) -> float:
    """A2C's (``generator`` False) or GAIL-A2C's agent steps/s (the first update untimed)."""
    from models import a2c, gail
    from models.data import RecordingDataset

    cpu = torch.device("cpu")
    with tempfile.TemporaryDirectory() as tmp:
        run = TimedRun(Path(tmp) / "run")
        if generator:
            data = RecordingDataset(SAMPLE, cache_dir=Path(tmp) / "cache")
            cfg = gail.GAILConfig(
                steps=steps, num_envs=num_envs, save_every=10**9, val_every=10**9, val_max_steps=1
            )
            gail.train(cfg, data, run, cpu)
        else:
            a2c.train(a2c.A2CConfig(steps=steps, num_envs=num_envs, save_every=10**9), run, cpu)
        return rate(run)


#: ``--child`` rows: each runs in a fresh process, so no row inherits another's memory or state
ROWS: dict[str, Callable[..., tuple[float, int, float]]] = {
    "ale": ale_alone,
    "a2c": bench_a2c.run_ours,
    "a2c-not-reused": lambda *a: ours_without_reuse(*a),
    "a2c-bf16": lambda *a: bench_a2c.run_ours(*a, precision="bf16"),
    "sb3": bench_a2c.run_sb3,
    "gail-a2c": lambda envs, warmup, steps, seed: (gail_rate(steps, envs, False), steps, 0.0),
    "gail": lambda envs, warmup, steps, seed: (gail_rate(steps, envs, True), steps, 0.0),
}


def child(job: str) -> None:
    """``--child JOB``: one row in this process, its rate as JSON on stdout."""
    spec = json.loads(job)
    torch.set_num_threads(spec["threads"])
    bench_a2c.NUM_THREADS = spec["threads"]
    with contextlib.redirect_stdout(sys.stderr):
        out = ROWS[spec["row"]](spec["envs"], spec["warmup"], spec["steps"], spec["seed"])
    print(json.dumps(out))


def in_child(tree: Path, row: str, envs: int, warmup: int, steps: int, seed: int) -> float:
    """Steps/s of ``row`` in a child process that imports the project from ``tree``."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    job = dict(row=row, envs=envs, warmup=warmup, steps=steps, seed=seed)
    job["threads"] = torch.get_num_threads()
    r = subprocess.run(
        [sys.executable, __file__, "--child", json.dumps(job)],
        env=env,
        capture_output=True,
        text=True,
        cwd=tree,
        check=False,
    )
    if r.returncode != 0:
        raise RuntimeError(f"the row {row} failed:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])[0]


def profile(num_envs: int, updates: int) -> None:
    """Where one A2C update's time goes: env stepping, acting passes, the rest of collection,
    the update's passes (bootstrap value, replayed trunk, heads, loss), backward, Adam."""
    from models.a2c import A2CLearner, EnvRunner
    from models.configs import A2CConfig

    cfg = A2CConfig(num_envs=num_envs)
    torch.manual_seed(0)
    learner = A2CLearner(cfg, torch.device("cpu"))
    runner = EnvRunner(bench_a2c.EnvConfig(), num_envs, torch.device("cpu"), 0)
    spent: dict[str, float] = {}

    def timed(name: str, fn: Callable) -> Callable:
        def wrapper(*a, **kw):
            t = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                spent[name] = spent.get(name, 0.0) + time.perf_counter() - t

        return wrapper

    runner.envs.step = timed("env stepping (ALE + wrappers)", runner.envs.step)
    act = timed("acting passes (batch N)", learner.act)
    learner._forward = timed("update: replayed trunk + heads", learner._forward)
    backward, step = torch.Tensor.backward, learner.optimizer.step
    learner.optimizer.step = timed("Adam", step)
    try:
        torch.Tensor.backward = timed("backward", backward)
        for u in range(updates + 1):
            if u == 1:
                spent.clear()
                start = time.perf_counter()
            t = time.perf_counter()
            batch = runner.collect(act, cfg.num_steps)
            spent["collection"] = spent.get("collection", 0.0) + time.perf_counter() - t
            learner.update(batch, batch.rewards)
    finally:
        torch.Tensor.backward = backward
        runner.close()
    wall = time.perf_counter() - start
    spent["collection"] -= spent["env stepping (ALE + wrappers)"] + spent["acting passes (batch N)"]
    spent = {("collection, the rest" if k == "collection" else k): v for k, v in spent.items()}
    spent["update, the rest (bootstrap pass, loss, clip)"] = wall - sum(spent.values())
    print(
        f"\n{num_envs} envs: {updates * num_envs * 20 / wall:,.0f} steps/s over {updates} updates"
    )
    print("| part | ms per update | share |\n|---|---|---|")
    for k, v in spent.items():
        print(f"| {k} | {1e3 * v / updates:.1f} | {v / wall:.0%} |")


def plan_rates(seconds_each: int) -> None:
    """Each training stage of ``reproduce_thesis.py --scale full`` at its own settings, run
    briefly (the first update untimed) on the shipped sample; rate x budget = its time."""
    from reproduce_thesis import SCALES

    from models import a2c, bc, discriminator, gail
    from models.configs import BCConfig, DiscriminatorConfig
    from models.data import RecordingDataset
    from models.policy import AgentSpec, CheckpointRef, build

    full, cpu = SCALES["full"], torch.device("cpu")
    rates: dict[str, tuple[float, str]] = {}
    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stderr(io.StringIO()):
        tmp = Path(tmp)
        data = RecordingDataset(SAMPLE, cache_dir=tmp / "cache")

        def timed(name: str, unit: str, train: Callable[[TimedRun], Any], last: int = 0) -> None:
            """``last``: updates at the end left out (a final validation pass)."""
            run = TimedRun(tmp / name)
            train(run)
            run.marks = run.marks[: len(run.marks) - last]
            rates[name] = (rate(run), unit)

        n = max(2, int(seconds_each * 250 / 80)) * 80  # about seconds_each at 250 steps/s
        cfg_a2c = a2c.A2CConfig(steps=n, num_envs=full.a2c_envs, num_steps=full.a2c_num_steps)
        timed("A2C", "steps", lambda run: a2c.train(cfg_a2c, run, cpu))
        gail_cfg = dict(num_envs=full.gail_envs, num_steps=full.gail_num_steps, g_steps=3)
        gail_cfg.update(save_every=10**9, val_every=10**9, val_max_steps=1)
        cfg = gail.GAILConfig(steps=max(2, n // 240) * 240, **gail_cfg)
        timed("GAIL, A2C generator", "steps", lambda run: gail.train(cfg, data, run, cpu))
        trpo = gail.GAILConfig(
            steps=max(2, n // 600) * 60,
            **{**gail_cfg, "num_envs": full.trpo_envs},
            generator="trpo",
        )
        timed("GAIL, TRPO generator", "steps", lambda run: gail.train(trpo, data, run, cpu))
        agent = build(AgentSpec(CheckpointRef.of(tmp / "A2C")), cpu)
        disc = DiscriminatorConfig(
            iterations=max(4, seconds_each), batch_size=full.disc_batch, val_every=10**9
        )
        timed(
            "discriminator",
            "iterations",
            lambda run: discriminator.train(disc, data, agent, run, cpu),
            last=1,  # its last iteration is a validation (480 held-out agent pairs)
        )
        cfg_bc = BCConfig(updates=max(3, seconds_each * 10), val_every=10**9)
        timed("BC", "updates", lambda run: bc.train(cfg_bc, data, run, cpu))
    gail_runs = 1 + len(full.betas) + 1  # A2C-GAIL, the mixed rewards, the held-out GAIL
    budget = {
        "A2C": (full.a2c_steps, 1),
        "GAIL, A2C generator": (full.gail_steps, gail_runs),
        "GAIL, TRPO generator": (full.trpo_steps, 1),
        "discriminator": (full.disc_max, 4),  # against A2C and BC, and their held-out ones
        "BC": (full.bc_updates, 2),
    }
    print(
        "\n`reproduce_thesis.py --scale full`, its training stages "
        f"(load average {os.getloadavg()[0]:.1f})\n"
    )
    print("| stage | rate | budget | runs | hours |\n|---|---|---|---|---|")
    total = 0.0
    for name, (per_s, unit) in rates.items():
        each, runs = budget[name]
        hours = each * runs / per_s / 3600
        total += hours
        print(f"| {name} | {per_s:,.1f} {unit}/s | {each:,} {unit} | {runs} | {hours:.1f} |")
    print(f"| training, in all (one after another) | | | | {total:.1f} |")


SAME_RUNS = {  # name: `invaders train` arguments (the thesis's 4 x 20 unless named)
    "A2C, seed 0": ["a2c", "--seed", "0"],
    "A2C, seed 1": ["a2c", "--seed", "1"],
    "A2C, seed 2": ["a2c", "--seed", "2"],
    "A2C, 8 envs": ["a2c", "--num-envs", "8"],
    "A2C, 16 envs": ["a2c", "--num-envs", "16"],
    "GAIL, A2C generator": ["gail", "--data", str(SAMPLE), "--val-every", "5"],
}


def check_same(tree: Path, steps: int, out: Path) -> None:
    """``--same STEPS``: each of :data:`SAME_RUNS` trained for ``steps`` by the baseline and by
    this tree (``invaders train``, same seed): whether every ``metrics.csv`` cell but the rate
    and every weight of the checkpoint are the same."""
    import csv

    print("| run | updates (before / now) | differing cells | weights bit for bit |")
    print("|---|---|---|---|")
    for name, args in SAME_RUNS.items():
        runs = []
        for where, label in ((tree, "before"), (ROOT, "now")):
            run = out / f"{name.replace(' ', '').replace(',', '-')}-{label}"
            cmd = [sys.executable, "-m", "invaders", "train", *args, "--steps", str(steps)]
            cmd += ["--out", str(run), "--device", "cpu"]
            env = {**os.environ, "PYTHONPATH": str(where)}
            subprocess.run(cmd, env=env, cwd=where, check=True, capture_output=True)
            rows = list(csv.DictReader((run / "metrics.csv").open()))
            state = torch.load(run / "checkpoint.pt", weights_only=True)
            runs.append((rows, state))
        (a, sa), (b, sb) = runs
        cells = sum(x[k] != y[k] for x, y in zip(a, b, strict=False) for k in x if k != "fps")
        nets = [k for k in ("model", "discriminator") if k in sa]
        same = all(torch.equal(sa[k][p], sb[k][p]) for k in nets for p in sa[k])
        print(f"| {name} | {len(a)} / {len(b)} | {cells} | {same} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=4000, help="timed env steps per row")
    ap.add_argument("--warmup", type=int, default=800, help="untimed env steps first")
    ap.add_argument("--envs", type=int, nargs="+", default=[4, 8, 16])
    ap.add_argument("--rounds", type=int, default=1, help="interleaved rounds (median shown)")
    ap.add_argument("--baseline", default=BASELINE, help="commit of the 'before' rows")
    ap.add_argument("--gail-steps", type=int, default=2400, help="0: no GAIL rows")
    ap.add_argument("--bf16", action="store_true", help="add the precision=bf16 rows")
    ap.add_argument("--profile", action="store_true", help="first, where an update's time goes")
    ap.add_argument("--threads", type=int, default=2, help="torch threads")
    ap.add_argument(
        "--same",
        type=int,
        metavar="STEPS",
        help="only: train A2C (3 seeds, 8 and 16 envs) and GAIL for STEPS at the baseline and now "
        "and compare their metrics and weights",
    )
    ap.add_argument(
        "--plan",
        type=int,
        metavar="SECONDS",
        help="only: each training stage of reproduce_thesis.py for about SECONDS, x its budget",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args.child)
    torch.set_num_threads(args.threads)
    bench_a2c.NUM_THREADS = args.threads
    if args.plan:
        return plan_rates(args.plan)
    if args.profile:
        for n in args.envs:
            profile(n, max(3, 2400 // (20 * n)))

    w, s, seed = args.warmup, args.steps, args.seed
    with tempfile.TemporaryDirectory(prefix="bench_speed_") as tmp:
        tree = Path(tmp) / "baseline"
        tree.mkdir()
        archive = subprocess.run(
            ["git", "-C", str(ROOT), "archive", args.baseline], capture_output=True, check=True
        )
        subprocess.run(["tar", "-x", "-C", str(tree)], input=archive.stdout, check=True)
        if args.same:
            return check_same(tree, args.same, Path(tmp))
        rows: dict[tuple[str, int], list[float]] = {}
        g = args.gail_steps
        before = f"ours at {args.baseline[:7]} (before)"
        table = [
            ("ALE alone (no network)", ROOT, "ale"),
            ("ours now", ROOT, "a2c"),
            ("ours now, acting passes not reused", ROOT, "a2c-not-reused"),
            *([("ours now, precision=bf16 (opt-in)", ROOT, "a2c-bf16")] if args.bf16 else []),
            (before, tree, "a2c"),
            ("SB3 A2C, n_steps=20, DummyVecEnv", ROOT, "sb3"),
        ]
        gail_table = [
            ("A2C", ROOT, "gail-a2c"),
            ("GAIL, A2C generator, now", ROOT, "gail"),
            (f"GAIL, A2C generator, at {args.baseline[:7]} (before)", tree, "gail"),
        ]
        for r in range(args.rounds):
            for n in args.envs:
                for name, where, row in table if r % 2 == 0 else table[::-1]:
                    steps_s = in_child(where, row, n, w, s, seed)
                    rows.setdefault((name, n), []).append(steps_s)
                    print(f"round {r + 1}, {n} envs: {name}: {steps_s:,.0f} steps/s", flush=True)
            for name, where, row in gail_table if g else []:
                steps_s = in_child(where, row, 4, 0, g, seed)
                rows.setdefault((name, 0), []).append(steps_s)
                print(f"round {r + 1}, 4 envs: {name}: {steps_s:,.0f} steps/s", flush=True)

    med = {k: statistics.median(v) for k, v in rows.items()}
    print(
        f"\ntorch {torch.__version__}, {torch.get_num_threads()} torch threads, "
        f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}, {os.cpu_count()} CPUs, "
        f"load average {os.getloadavg()[0]:.1f}; {args.steps:,} timed steps per row after "
        f"{args.warmup:,}; {args.rounds} round(s), median shown\n"
    )
    print("| envs | row | steps/s | / SB3 | / before | / ALE alone |\n|---|---|---|---|---|---|")
    for n in args.envs:
        sb3, old, ale = (
            med[("SB3 A2C, n_steps=20, DummyVecEnv", n)],
            med[(before, n)],
            med[("ALE alone (no network)", n)],
        )
        for (name, m), v in med.items():
            if m == n:
                print(
                    f"| {n} | {name} | {v:,.0f} | {v / sb3:.2f} | {v / old:.2f} | {v / ale:.2f} |"
                )
    if args.gail_steps:
        print("\n| 4 envs | steps/s | / A2C (same round, median) |\n|---|---|---|")
        base = rows[("A2C", 0)]
        for (name, m), v in rows.items():
            if m == 0:
                ratios = [x / b for x, b in zip(v, base, strict=True)]
                print(f"| {name} | {statistics.median(v):,.0f} | {statistics.median(ratios):.2f} |")


if __name__ == "__main__":
    main()
