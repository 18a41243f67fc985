"""The objects training env against ALE alone at the same number of envs (issue 32).

    python benchmarks/bench_object_env.py [--envs 8] [--steps 4000] [--rounds 3]

Rows, each agent steps per second summed over the envs, stepped with the same random actions
after 50 untimed steps of each env, no network:

* ALE alone: ``collector.env.make_vector_env``, ALE's native vector env (C++ threads, 84x84
  grey 4-frame stacks), as ``bench_speed.ale_alone``: the ceiling issue 32's goal is read
  against.
* raw ALE loop: ``N`` ``ale_py`` interfaces, each acting ``frame_skip`` frames and reading its
  RAM, in one Python thread: the emulator's own cost.
* objects env: ``make_agent_vector_env(config, N, observation="objects")``, the env A2C trains
  on (``ObjectVectorEnv`` + shaped reward + episode statistics, float32 ``(N, 4, 56)``).

Every row runs in a fresh child process; rows interleave and each round reverses their order
(the machine is shared); the table gives each row's median over the rounds and its ratio to ALE
alone's median, with the load average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ROWS = ("ALE alone", "raw ALE loop", "objects env")
WARMUP = 50


def rate(row: str, num_envs: int, steps: int) -> float:
    import numpy as np

    from collector.env import EnvConfig, make_agent_vector_env, make_env, make_vector_env

    config = EnvConfig()
    per_env = -(-steps // num_envs)
    actions = np.random.default_rng(0).integers(0, 6, size=(WARMUP + per_env, num_envs))
    if row == "raw ALE loop":
        envs = [make_env(config, obs_type="ram") for _ in range(num_envs)]
        for e in envs:
            e.reset(seed=0)
        ales = [e.unwrapped.ale for e in envs]
        action_set = ales[0].getMinimalActionSet()
        ram = np.zeros((num_envs, 128), np.uint8)

        def step(a) -> None:
            for i, ale in enumerate(ales):
                for _ in range(config.frame_skip):
                    ale.act(action_set[a[i]])
                if ale.game_over():
                    ale.reset_game()
                ale.getRAM(ram[i])
    else:
        if row == "ALE alone":
            vec = make_vector_env(config, num_envs)
        else:
            vec = make_agent_vector_env(config, num_envs, observation="objects")
        vec.reset(seed=0)
        step = vec.step
    for a in actions[:WARMUP]:
        step(a)
    t = time.perf_counter()
    for a in actions[WARMUP:]:
        step(a)
    return per_env * num_envs / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--steps", type=int, default=4000, help="timed agent steps of a row")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(rate(args.child, args.envs, args.steps)))
        return
    load_before = os.getloadavg()
    rates: dict[str, list[float]] = {row: [] for row in ROWS}
    for r in range(args.rounds):
        for row in ROWS if r % 2 == 0 else ROWS[::-1]:
            argv = [sys.executable, __file__, "--child", row]
            argv += ["--envs", str(args.envs), "--steps", str(args.steps)]
            out = subprocess.run(
                argv,
                capture_output=True,
                text=True,
                cwd=ROOT,
                env={**os.environ, "PYTHONPATH": str(ROOT)},
                check=False,
            )
            if out.returncode != 0:
                raise SystemExit(f"the row {row} failed:\n{out.stderr[-3000:]}")
            rates[row].append(float(out.stdout.strip().splitlines()[-1]))
    base = statistics.median(rates["ALE alone"])
    print(f"{args.envs} envs, {args.steps} timed agent steps a row, median of {args.rounds}")
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores")
    print("| row | steps/s (median) | rounds | / ALE alone |\n|---|---|---|---|")
    for row in ROWS:
        med = statistics.median(rates[row])
        each = ", ".join(f"{x:,.0f}" for x in rates[row])
        print(f"| {row} | {med:,.0f} | {each} | {med / base:.2f}x |")
    load_after = os.getloadavg()
    print(f"load average before {load_before[0]:.1f}, after {load_after[0]:.1f}")


if __name__ == "__main__":
    main()
