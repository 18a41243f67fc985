"""`invaders evaluate`'s wall time for a hybrid sweep, before and after one pass per row (issue 34).

"Before" is a tree of the code before the change (``--baseline``, e.g. a git worktree of the
commit before it: its evaluate re-simulates every rollout through ``RecordingDataset`` for the
discriminator reward and the c2st clips); "after" is this tree (the rollout takes them while it
plays). Both run ``python -m invaders evaluate`` in fresh processes on the same inputs,
alternating which goes first, ``--repeats`` times each, after one warm-up run each (which
builds the human data's agent-view cache, in a cache folder of the benchmark's own).

The inputs are made here, as the tests make theirs: human recordings of two scripted players
(``--human-episodes`` each, episodes of at most ``--max-frames`` frames) and an untrained A2C
policy and discriminator saved as checkpoints (seeded), swept over ``--lambdas``.

The script then checks that every ``table.csv`` of both trees is identical in every column
they share, and lists the columns the new tree adds. Run::

    git worktree add --detach /tmp/baseline e6ca7aa   # the tree before one pass per row
    python benchmarks/bench_evaluate.py --baseline /tmp/baseline
"""

from __future__ import annotations

import argparse
import csv
import os
import resource
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def make_inputs(work: Path, human_episodes: int, max_frames: int) -> tuple[Path, Path, Path]:
    """Human recordings and two checkpoints under ``work`` (made once, then reused)."""
    import torch

    from collector.env import EnvConfig
    from collector.scripted import record_scripted

    try:
        from models.checkpoint import save_networks
    except ImportError:  # before the checkpoint module
        from models.common import save_networks
    from models.networks import ActorCritic, Discriminator

    human, a2c, disc = work / "human", work / "a2c.pt", work / "disc.pt"
    if human.is_dir() and a2c.is_file() and disc.is_file():
        return human, a2c, disc
    config = EnvConfig(max_episode_frames=max_frames)
    for i, (player, epsilon) in enumerate((("shield_shoot", 0.1), ("move_to_shield", 0.2))):
        out = human / f"{player}.h5"
        record_scripted(
            player, str(out), episodes=human_episodes, epsilon=epsilon, seed=10 * i, config=config
        )
    torch.manual_seed(0)
    save_networks(a2c, "a2c", {"policy": ActorCritic()}, config)
    save_networks(disc, "discriminator", {"discriminator": Discriminator()}, config)
    return human, a2c, disc


def run_evaluate(tree: Path, arguments: list[str], out: Path, cache: Path) -> tuple[float, float]:
    """Wall seconds and CPU seconds (user + system, its env workers included) of one
    ``invaders evaluate`` of ``tree`` in a fresh process."""
    env = {**os.environ, "PYTHONPATH": str(tree), "XDG_CACHE_HOME": str(cache)}
    env.update(SDL_VIDEODRIVER="dummy", SDL_AUDIODRIVER="dummy")
    command = [sys.executable, "-m", "invaders", "evaluate", *arguments, "--out", str(out)]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    done = subprocess.run(command, cwd=tree, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - started
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if done.returncode != 0:
        sys.exit(f"evaluate in {tree} failed ({done.returncode}):\n{done.stderr[-3000:]}")
    return seconds, cpu


def read_table(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        return list(reader.fieldnames or []), list(reader)


def compare_tables(before: Path, after: Path) -> tuple[list[str], list[str]]:
    """The shared columns that differ (``column row-name: before != after``) and the columns
    ``after`` adds."""
    columns_b, rows_b = read_table(before)
    columns_a, rows_a = read_table(after)
    shared = [c for c in columns_b if c in columns_a]
    differ = []
    if [r["name"] for r in rows_b] != [r["name"] for r in rows_a]:
        differ.append("the rows differ")
    for rb, ra in zip(rows_b, rows_a, strict=False):
        differ += [f"{c} {rb['name']}: {rb[c]} != {ra[c]}" for c in shared if rb[c] != ra[c]]
    return differ, [c for c in columns_a if c not in columns_b]


def load() -> str:
    return "{:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--baseline",
        type=Path,
        required=True,
        help="a checkout of the tree to compare with (e.g. a git worktree of e6ca7aa)",
    )
    p.add_argument("--work", type=Path, default=Path("/tmp/bench_evaluate"))
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--episodes", type=int, default=6, help="rollouts per row")
    p.add_argument("--lambdas", default="0,0.5,1,2")
    p.add_argument("--bootstrap", type=int, default=200)
    p.add_argument("--human-episodes", type=int, default=4, help="per scripted player")
    p.add_argument("--max-frames", type=int, default=3000)
    args = p.parse_args()
    if not (args.baseline / "invaders").is_dir():
        sys.exit(f"{args.baseline} is not a tree of this project (no invaders/ in it)")
    args.work.mkdir(parents=True, exist_ok=True)
    human, a2c, disc = make_inputs(args.work, args.human_episodes, args.max_frames)
    cache = args.work / "cache"
    arguments = ["--data", str(human), "--hybrid", str(a2c), str(disc)]
    arguments += [f"--lambdas={args.lambdas}", "--episodes", str(args.episodes)]
    arguments += ["--envs", str(args.episodes), "--bootstrap", str(args.bootstrap)]
    arguments += ["--overwrite"]
    trees = {"before": args.baseline.resolve(), "after": ROOT}
    print(f"evaluate {' '.join(arguments)}", flush=True)
    print(f"load average at the start: {load()}", flush=True)
    times: dict[str, list[float]] = {"before": [], "after": []}
    cpus: dict[str, list[float]] = {"before": [], "after": []}
    tables: dict[str, list[Path]] = {"before": [], "after": []}
    for which, tree in trees.items():  # warm-up: the agent-view cache of the human data
        run_evaluate(tree, arguments, args.work / f"warm-{which}", cache)
    for i in range(args.repeats):
        order = ["before", "after"] if i % 2 == 0 else ["after", "before"]
        for which in order:
            out = args.work / f"{which}-{i}"
            seconds, cpu = run_evaluate(trees[which], arguments, out, cache)
            times[which].append(seconds)
            cpus[which].append(cpu)
            tables[which].append(out / "table.csv")
            print(
                f"repeat {i + 1} {which}: {seconds:.1f} s wall, {cpu:.1f} s CPU (load {load()})",
                flush=True,
            )
    for what, figures in (("wall", times), ("CPU", cpus)):
        median = {k: statistics.median(v) for k, v in figures.items()}
        print(
            f"{what}: median before {median['before']:.1f} s, after {median['after']:.1f} s: "
            f"after/before {median['after'] / median['before']:.2f} "
            f"(runs: before {', '.join(f'{t:.1f}' for t in figures['before'])}; "
            f"after {', '.join(f'{t:.1f}' for t in figures['after'])})"
        )
    print(f"load average at the end: {load()}")
    problems, added = [], []
    for b, a in zip(tables["before"], tables["after"], strict=True):
        differ, added = compare_tables(b, a)
        problems += differ
    for which in tables:  # each tree's repeats are one table
        for other in tables[which][1:]:
            problems += compare_tables(tables[which][0], other)[0]
    print(f"columns the new table adds: {', '.join(added) if added else 'none'}")
    if problems:
        print("the tables differ:\n  " + "\n  ".join(problems[:40]))
        return 1
    print("the tables are identical in every shared column")
    for which in ("warm-before", "warm-after"):
        shutil.rmtree(args.work / which, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
