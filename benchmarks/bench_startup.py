"""Whole-process startup of the CLI, as ratios against importing what a recording command needs.

    python benchmarks/bench_startup.py [--rounds 7]

Every figure is a fresh process, timed from spawn to exit (wall clock), interleaved round by
round, median reported:

* baseline: ``python -c "import ale_py, gymnasium, h5py"`` (what any recording command needs);
* ``invaders --help`` (goal: <= 1.5x the baseline);
* ``invaders replay`` of a 600-frame file (one episode, truncated at 600 frames);
* ``invaders replay`` of an 8-episode file against a whole-process raw ALE script that reads the
  same file's seeds and actions with h5py and steps ALE with them (goal: replay >= 0.9x, i.e.
  raw seconds / replay seconds).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RAW_ALE = """
import sys, h5py, numpy as np, ale_py, gymnasium as gym
gym.register_envs(ale_py)
ale_py.ALEInterface.setLoggerMode(ale_py.LoggerMode.Error)
env = gym.make("ALE/SpaceInvaders-v5", frameskip=1, repeat_action_probability=0.0,
               full_action_space=False, max_num_frames_per_episode=108000)
ale = env.unwrapped.ale
action_set = ale.getMinimalActionSet()
with h5py.File(sys.argv[1], "r") as f:
    for name in sorted(f["episodes"]):
        ep = f["episodes"][name]
        env.reset(seed=int(ep.attrs["seed"]))
        for a in ep["actions"][:]:
            ale.act(action_set[a])
"""


def invaders() -> list[str]:
    """The installed console script next to this Python, else ``python -m invaders``."""
    script = Path(sys.executable).with_name("invaders")
    return [str(script)] if script.exists() else [sys.executable, "-m", "invaders"]


def timed(argv: list[str]) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(argv, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed:\n{r.stderr}")
    return seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args()
    cli = invaders()
    with tempfile.TemporaryDirectory() as tmp:
        short, eight = Path(tmp) / "short.h5", Path(tmp) / "eight.h5"
        for path, extra in (
            (short, ["--episodes", "1", "--max-frames", "600"]),
            (eight, ["--episodes", "8"]),
        ):
            timed([*cli, "scripted", "shield_shoot", "--out", str(path), "--no-frames", *extra])
        cases = {
            "import ale_py, gymnasium, h5py": [
                sys.executable,
                "-c",
                "import ale_py, gymnasium, h5py",
            ],
            "invaders --help": [*cli, "--help"],
            "invaders replay (600 frames)": [*cli, "replay", str(short)],
            "raw ALE script (8 episodes)": [sys.executable, "-c", RAW_ALE, str(eight)],
            "invaders replay (8 episodes)": [*cli, "replay", str(eight)],
        }
        times: dict[str, list[float]] = {name: [] for name in cases}
        for r in range(args.rounds):
            order = list(cases.items()) if r % 2 == 0 else list(cases.items())[::-1]
            for name, argv in order:
                times[name].append(timed(argv))
        frames = subprocess.run(
            [*cli, "inspect", str(eight), "--json"], capture_output=True, text=True
        ).stdout
    med = {name: statistics.median(t) for name, t in times.items()}
    base = med["import ale_py, gymnasium, h5py"]
    total = sum(int(e["length"]) for e in json.loads(frames)["episodes"])
    print(
        f"{args.rounds} rounds, median wall seconds per process; {os.cpu_count()} CPUs; "
        f"command: {shutil.which(cli[0]) or cli[0]}; the 8-episode file has {total:,} frames\n"
    )
    print("| process | seconds | ratio |\n|---|---|---|")
    for name, seconds in med.items():
        if name.startswith("invaders replay (8"):
            ratio = (
                f"**{med['raw ALE script (8 episodes)'] / seconds:.2f}x the raw script's speed**"
            )
        elif name.startswith("raw"):
            ratio = "(baseline of the next row)"
        else:
            ratio = f"{seconds / base:.2f}x the import" if name != next(iter(med)) else "1.00"
        print(f"| {name} | {seconds:.2f} | {ratio} |")


if __name__ == "__main__":
    main()
