"""Object state against pixels (issue 32): the two ratios its goals name, in one run.

    python benchmarks/bench_objects.py [--rounds 3] [--bc-pixels-updates 30]
        [--bc-objects-updates 1500] [--a2c-steps 8000]

* BC on objects / BC on pixels, gradient updates per second (goal: at least 20x):
  ``models.bc.train`` on ``recordings/sample`` at the defaults (M = 64 pairs an update), the
  one thing changed ``--observation``, run as ``invaders train bc`` runs it (``models.bc.train``
  through ``fit``: its metrics line per update, and on objects its one torch thread);
  validation and checkpoints are kept out of the timed window, the first update (the warm-up)
  is not timed, and both views are cached before any row runs, so a row times the updates
  alone (drawing the batch from the cached view included). Two more rows time ``BC.update``
  on objects alone on 1 and on 2 torch threads: why ``fit`` gives the objects networks one.
* A2C on objects / ALE alone at 8 envs, agent steps per second (goal: at least 0.5x): ALE alone
  is ``bench_speed.ale_alone``'s row (``collector.env.make_vector_env``, ALE's native vector
  env, stepped with random actions, no network, no shaped reward: the ceiling of any training
  loop on this game); A2C is ``models.a2c.train`` at ``--observation objects``, 8 envs x 20
  steps, timed between the first update's end and the last's (``bench_gail.rate``).

Every row runs in a fresh child process (its imports and memory its own), rows interleave and
each round reverses their order (the machine is shared); the table gives each row's median
over the rounds and each ratio of medians, with the load average before and after.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch, as bench_a2c

import argparse
import contextlib
import io
import json
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
SAMPLE = ROOT / "recordings" / "sample"
NUM_ENVS = 8


def bc_rate(observation: str, updates: int, cache: str) -> float:
    """BC's updates/s on ``observation`` as ``invaders train bc`` runs it (``models.bc.train``,
    so ``fit``'s thread choice too): between the first update's end and the last's."""
    import torch
    from bench_gail import TimedRun, rate

    from models.bc import BCConfig, train
    from models.data import RecordingDataset

    data = RecordingDataset(SAMPLE, cache_dir=Path(cache), observation=observation)
    if updates < 2:
        return 0.0  # building the view only
    cfg = BCConfig(observation=observation, updates=updates, val_every=10**9, save_every=10**9)
    with tempfile.TemporaryDirectory(prefix="bench_objects_") as tmp:
        run = TimedRun(Path(tmp) / "run")
        train(cfg, data, run, torch.device("cpu"))
        return rate(run)


def bc_threads_rate(threads: int, updates: int, cache: str) -> float:
    """BC's objects update alone (``BC.update``, no ``fit``) on ``threads`` torch threads: why
    ``fit`` runs the objects networks on one."""
    import numpy as np
    import torch

    from models.bc import BC, BCConfig
    from models.data import RecordingDataset

    torch.set_num_threads(threads)
    data = RecordingDataset(SAMPLE, cache_dir=Path(cache), observation="objects")
    cfg = BCConfig(observation="objects", val_every=10**9)
    algo = BC(cfg, data, torch.device("cpu"), np.random.default_rng(0))
    algo.update()
    t = time.perf_counter()
    for _ in range(updates):
        algo.update()
    return updates / (time.perf_counter() - t)


def ale_rate(steps: int) -> float:
    """ALE alone (as ``bench_speed.ale_alone``): ``collector.env.make_vector_env`` at 8 envs
    stepped with random actions, no network, after 50 untimed steps of each env."""
    import numpy as np

    from collector.env import EnvConfig, make_vector_env

    envs = make_vector_env(EnvConfig(), NUM_ENVS)
    envs.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 6, size=(50 + steps // NUM_ENVS, NUM_ENVS))
    try:
        for a in actions[:50]:
            envs.step(a)
        t = time.perf_counter()
        for a in actions[50:]:
            envs.step(a)
        return len(actions[50:]) * NUM_ENVS / (time.perf_counter() - t)
    finally:
        envs.close()


def a2c_rate(steps: int) -> float:
    """``models.a2c.train`` on objects at 8 envs x 20 steps: agent steps/s between the first
    update's end and the last's (``bench_gail.rate``)."""
    import torch
    from bench_gail import TimedRun, rate

    from models import a2c

    cfg = a2c.A2CConfig(
        observation="objects", steps=steps, num_envs=NUM_ENVS, save_every=10**9, seed=0
    )
    with tempfile.TemporaryDirectory(prefix="bench_objects_") as tmp:
        run = TimedRun(Path(tmp) / "run")
        a2c.train(cfg, run, torch.device("cpu"))
        return rate(run)


def child(job: dict) -> float:
    import torch

    torch.set_num_threads(job["threads"])
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        if job["row"] == "ale":
            return ale_rate(job["steps"])
        if job["row"] == "a2c-objects":
            return a2c_rate(job["steps"])
        if job["row"].startswith("bc-objects-update-"):
            threads = int(job["row"].removeprefix("bc-objects-update-").removesuffix("t"))
            return bc_threads_rate(threads, job["updates"]["objects"] // 3, job["cache"])
        kind = job["row"].removeprefix("bc-")
        return bc_rate(kind, job["updates"].get(kind, 0), job["cache"])


def in_child(job: dict) -> float:
    r = subprocess.run(
        [sys.executable, __file__, "--child", json.dumps(job)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{HERE}"},
        check=False,
    )
    if r.returncode != 0:
        raise SystemExit(f"the row {job['row']} failed:\n{r.stderr[-3000:]}")
    return float(json.loads(r.stdout.strip().splitlines()[-1]))


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else the platform's machine."""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.machine()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--bc-pixels-updates", type=int, default=30, help="updates of a pixels row")
    ap.add_argument("--bc-objects-updates", type=int, default=1500, help="of an objects row")
    ap.add_argument("--a2c-steps", type=int, default=8000, help="timed agent steps of a row")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: all)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(json.loads(args.child))))
        return
    import torch

    threads = args.threads or torch.get_num_threads()
    rows = ["bc-pixels", "bc-objects", "ale", "a2c-objects"]
    rows += ["bc-objects-update-1t", "bc-objects-update-2t"]  # BC.update alone, 1 / 2 threads
    rates: dict[str, list[float]] = {r: [] for r in rows}
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="bench_objects_") as cache:
        # both views built once, before any row is timed (each row reads them from the cache)
        for observation in ("pixels", "objects"):
            in_child(dict(row=f"bc-{observation}", updates={}, cache=cache, threads=threads))
        for k in range(args.rounds):
            for row in rows if k % 2 == 0 else rows[::-1]:
                updates = {"pixels": args.bc_pixels_updates, "objects": args.bc_objects_updates}
                job = dict(row=row, updates=updates, steps=args.a2c_steps, cache=cache)
                rates[row].append(in_child({**job, "threads": threads}))
                print(f"round {k + 1}: {row} {rates[row][-1]:,.1f}/s", file=sys.stderr)
    load_after = os.getloadavg()
    med = {r: statistics.median(v) for r, v in rates.items()}
    bc, a2c = med["bc-objects"] / med["bc-pixels"], med["a2c-objects"] / med["ale"]
    print(
        f"machine: {cpu_model()}, {os.cpu_count()} cores; torch threads {threads}; "
        f"load average before {load_before[0]:.2f} / "
        f"{load_before[1]:.2f} / {load_before[2]:.2f}, after {load_after[0]:.2f} / "
        f"{load_after[1]:.2f} / {load_after[2]:.2f}; {args.rounds} rounds, medians\n"
    )
    print("| row | rate (median) | rounds |\n|---|---|---|")
    units = dict.fromkeys([r for r in rows if r.startswith("bc-")], "updates/s")
    for r in rows:
        each = ", ".join(f"{v:,.1f}" for v in rates[r])
        print(f"| {r} | {med[r]:,.1f} {units.get(r, 'steps/s')} | {each} |")
    print(f"\nBC objects / BC pixels: {bc:.1f}x (goal >= 20x: {'met' if bc >= 20 else 'NOT met'})")
    print(
        f"A2C objects / ALE alone at {NUM_ENVS} envs: {a2c:.2f}x "
        f"(goal >= 0.5x: {'met' if a2c >= 0.5 else 'NOT met'})"
    )
    one = med["bc-objects-update-1t"] / med["bc-objects-update-2t"]
    print(f"BC objects update alone, 1 torch thread / 2: {one:.1f}x")


if __name__ == "__main__":
    main()
