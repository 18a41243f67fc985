"""Is the classifier two-sample test (analysis/c2st.py) calibrated? Issue 31.

On independent sets of full-length games of one scripted player (``shield_shoot``, epsilon 0.1,
each set its own seed), two sets are the same play, so a calibrated test's 95% interval holds
0.5 in >= 95% of pairs and ``p <= 0.05`` comes in ~5%. The same player at epsilon 0.05 against
0.10 and against 0.20 gives the power. Both the full test (behaviour and game state,
:func:`classifier_two_sample_test`) and the behaviour-only one (:func:`c2st_behaviour`) are run
on every pair, each with the old interval beside the new (the cluster bootstrap over groups that
resamples without refitting: what the test reports with ``permutations=0``, from the same
observed fit).

    python benchmarks/c2st_calibration.py --pairs 66 --cache DIR [--draws 12] [--sizes 10 20 40]

Episodes are generated once into ``DIR`` in blocks of 10 (block ``b`` of epsilon ``e`` has its
own seed; even blocks are recorded with ``record_scripted`` as ``invaders scripted`` does, odd
ones played through the rollout path, :func:`analysis.rollout.rollout` with a scripted agent as
``invaders rollout --scripted`` does) and read back as agent-step episodes
(:class:`models.data.RecordingDataset`, its agent views cached in ``DIR/views``). Then:

* **null, 10 a side**: ``--pairs N`` pairs of distinct blocks of the epsilon-0.1 pool (all
  pairs of the first ``m`` blocks, ``m (m - 1) / 2 >= N``, as issue 31's 12 sets and 66 pairs),
* **null, 20 and 40 a side**: ``--draws`` draws of 4 (8) distinct blocks, split in two,
* **power**: ``--draws`` draws of ``n`` episodes of epsilon 0.05 against ``n`` of 0.10 (0.20),
  each drawn without replacement from its pool (so draws overlap at 40).

Each test's result is one JSON line in ``DIR/results.jsonl`` (a rerun skips what is there); the
table (markdown) is printed at the end. ``--summary`` prints it from the results alone.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from analysis.c2st import C2STConfig, c2st_behaviour, classifier_two_sample_test
from collector.errors import InvadersError

BLOCK = 10
POLICY = "shield_shoot"
#: each epsilon's pool: its seeds start here, 100 apart per block
SEED_BASE = {0.1: 10_000, 0.05: 20_000, 0.2: 30_000}
TESTS = {"full": classifier_two_sample_test, "behaviour": c2st_behaviour}


def block_path(cache: Path, epsilon: float, block: int) -> Path:
    how = "recorded" if block % 2 == 0 else "rollout"
    return cache / "episodes" / f"eps{epsilon:.2f}-b{block:02d}-{how}"


def make_block(cache: Path, epsilon: float, block: int) -> Path:
    """Block ``block`` of epsilon ``epsilon``'s pool: 10 full-length games in a folder of its
    own (written under a temporary name and renamed, so a folder there is complete)."""
    from analysis.rollout import ScriptedAgent, rollout
    from collector.scripted import record_scripted

    final = block_path(cache, epsilon, block)
    if final.is_dir():
        return final
    partial = final.with_name(final.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)
    partial.mkdir(parents=True)
    seed = SEED_BASE[epsilon] + 100 * block
    if block % 2 == 0:
        record_scripted(
            POLICY, str(partial / "games.h5"), episodes=BLOCK, epsilon=epsilon, seed=seed,
            store_frames=False,
        )  # fmt: skip
    else:
        agent = ScriptedAgent(POLICY, epsilon)
        rollout(agent, partial, episodes=BLOCK, num_envs=1, seed=seed, progress=False)
    os.replace(partial, final)
    return final


def load_pool(cache: Path, epsilon: float, blocks: int) -> list[list]:
    """The pool's blocks as lists of agent-step episodes, generating what is missing."""
    from models.data import RecordingDataset

    pool = []
    for b in range(blocks):
        t = time.perf_counter()
        folder = make_block(cache, epsilon, b)
        data = RecordingDataset(folder, val_fraction=0.0, cache_dir=cache / "views")
        pool.append(list(data.all.episodes))
        print(
            f"pool eps {epsilon}: block {b} ({folder.name}) {time.perf_counter() - t:.1f} s",
            file=sys.stderr,
            flush=True,
        )
    return pool


def cases(pairs: int, draws: int, sizes: list[int], blocks_null: int, blocks_alt: int):
    """Every test to run: (key, kind, size, which episodes of A and B) in the order run."""
    out = []
    for i, (p, q) in enumerate(
        itertools.islice(itertools.combinations(range(blocks_null), 2), pairs)
    ):
        out.append((f"null-10-{i}", "null", 10, [(0.1, p, None)], [(0.1, q, None)]))
    for n in sizes:
        for d in range(draws):
            rng = np.random.default_rng([31, n, d])
            for other in (0.1, 0.2):
                pick_a = rng.permutation(blocks_alt * BLOCK)[:n]
                pick_b = rng.permutation((blocks_null if other == 0.1 else blocks_alt) * BLOCK)[:n]
                a = [(0.05, int(j) // BLOCK, int(j) % BLOCK) for j in pick_a]
                b = [(other, int(j) // BLOCK, int(j) % BLOCK) for j in pick_b]
                out.append((f"power-{other}-{n}-{d}", f"0.05 vs {other}", n, a, b))
    for n in sizes:
        if n == 10 or 2 * n // BLOCK > blocks_null:
            continue
        for d in range(draws):
            chosen = np.random.default_rng([32, n, d]).permutation(blocks_null)[: 2 * n // BLOCK]
            half = len(chosen) // 2
            a = [(0.1, int(c), None) for c in chosen[:half]]
            b = [(0.1, int(c), None) for c in chosen[half:]]
            out.append((f"null-{n}-{d}", "null", n, a, b))
    return out


def episodes_of(pools: dict, spec: list) -> list:
    out = []
    for epsilon, block, index in spec:
        games = pools[epsilon][block]
        out += games if index is None else [games[index]]
    return out


def run_case(pools, key, kind, size, a_spec, b_spec) -> list[dict]:
    a, b = episodes_of(pools, a_spec), episodes_of(pools, b_spec)
    rows = []
    for test_name, test in TESTS.items():
        t = time.perf_counter()
        new = test(a, b)
        old = test(a, b, config=C2STConfig(permutations=0))  # the same observed fit
        assert old.accuracy == new.accuracy
        rows.append(
            {
                "key": key, "kind": kind, "size": size, "test": test_name,
                "accuracy": new.accuracy, "p": new.p, "clips": new.clips,
                "low": new.accuracy_low, "high": new.accuracy_high,
                "old_low": old.accuracy_low, "old_high": old.accuracy_high,
                "seconds": time.perf_counter() - t,
            }
        )  # fmt: skip
    return rows


def rate(values) -> str:
    values = list(values)
    return f"{np.mean(values):.3f}" if values else "-"


def summary(results: list[dict]) -> str:
    """The markdown table: per (kind, size, test) the draws, mean and sd of the accuracy,
    the share with p <= 0.05, and each interval's coverage of 0.5 (null) or exclusion of 0.5
    (power)."""
    lines = [
        "| pairs | a side | test | draws | mean acc (sd) | max | p <= 0.05 "
        "| new 95% holds 0.5 | old 95% holds 0.5 | mean width new / old |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    keyed = {}
    for r in results:
        keyed.setdefault(
            (r["kind"] != "null", r["kind"], r["size"], r["test"] != "full"), []
        ).append(r)
    for (_, kind, size, _), rs in sorted(keyed.items()):
        acc = np.array([r["accuracy"] for r in rs])
        holds = [r["low"] <= 0.5 <= r["high"] for r in rs]
        old = [r["old_low"] <= 0.5 <= r["old_high"] for r in rs]
        width = np.mean([r["high"] - r["low"] for r in rs])
        old_width = np.mean([r["old_high"] - r["old_low"] for r in rs])
        lines.append(
            f"| {kind} | {size} | {rs[0]['test']} | {len(rs)} | {acc.mean():.3f} ({acc.std():.3f}) "
            f"| {acc.max():.3f} | {rate(r['p'] <= 0.05 for r in rs)} | {rate(holds)} "
            f"| {rate(old)} | {width:.3f} / {old_width:.3f} |"
        )
    return "\n".join(lines)


def read_results(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    with path.open() as f:
        return [json.loads(line) for line in f if line.strip()]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pairs", type=int, default=66, help="null pairs at 10 a side (default 66)")
    p.add_argument("--draws", type=int, default=12, help="draws per power and larger-null cell")
    p.add_argument("--sizes", type=int, nargs="+", default=[10, 20, 40], help="episodes a side")
    p.add_argument("--cache", required=True, help="folder for the episodes and results")
    p.add_argument("--summary", action="store_true", help="print the table of DIR's results")
    args = p.parse_args()
    try:
        cache = Path(args.cache)
        results_path = cache / "results.jsonl"
        if args.summary:
            print(summary(read_results(results_path)))
            return
        if args.pairs < 1 or args.draws < 0 or min(args.sizes) < 1:
            raise InvadersError("--pairs must be >= 1, --draws >= 0 and --sizes >= 1")
        if any(n % BLOCK for n in args.sizes):
            raise InvadersError(f"--sizes must be multiples of {BLOCK}")
        blocks_null = max(
            math.ceil((1 + math.sqrt(1 + 8 * args.pairs)) / 2), 2 * max(args.sizes) // BLOCK
        )
        blocks_alt = max(max(args.sizes) // BLOCK * 2, 2)
        cache.mkdir(parents=True, exist_ok=True)
        started = time.perf_counter()
        pools = {0.1: load_pool(cache, 0.1, blocks_null)}
        if args.draws:
            pools |= {e: load_pool(cache, e, blocks_alt) for e in (0.05, 0.2)}
        print(f"episodes ready in {time.perf_counter() - started:.0f} s", file=sys.stderr)
        done = {(r["key"], r["test"]) for r in read_results(results_path)}
        todo = cases(args.pairs, args.draws, args.sizes, blocks_null, blocks_alt)
        for n, (key, kind, size, a, b) in enumerate(todo):
            if all((key, t) in done for t in TESTS):
                continue
            rows = run_case(pools, key, kind, size, a, b)
            with results_path.open("a") as f:
                f.writelines(json.dumps(r) + "\n" for r in rows)
            print(
                f"[{n + 1}/{len(todo)}] {key}: "
                + ", ".join(f"{r['test']} {r['accuracy']:.3f} p {r['p']:.3f}" for r in rows)
                + f" ({time.perf_counter() - started:.0f} s)",
                file=sys.stderr,
                flush=True,
            )
        print(summary(read_results(results_path)))
    except InvadersError as exc:
        sys.exit(f"c2st_calibration: {exc}")


if __name__ == "__main__":
    main()
