"""Robustness fuzz run: damaged recordings and journals through the public readers, in-process.

    PYTHONPATH=. python benchmarks/fuzz.py [--per-class 125] [--journals 400]

For each damage class of ``tests/fuzzing.py`` (byte flips, truncation, zeroed blocks, dtype /
shape / length edits, attribute edits, huge dimensions) it makes ``--per-class`` seeded variants
of a two-episode scripted recording, opens each with ``Recording``, reads every array and view,
and replays every episode with frame checks; then it damages ``--journals`` copies of an
abandoned session's journal and runs ``recover`` on each. It prints the markdown tables of
``benchmarks/RESULTS.md`` (the goal: 0 tracebacks, 0 wrongly accepted, 0 intact records lost),
the slowest variant and the peak memory. Each variant has a 60 s alarm: a hang is counted.
"""

from __future__ import annotations

import argparse
import collections
import resource
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests import fuzzing

HANG_S = 60


class Hang(Exception):
    pass


def _alarm(_signum, _frame):
    raise Hang


def recording_rows(folder: Path, per_class: int) -> tuple[list[str], list[str], float]:
    base = fuzzing.make_base_recording(folder / "base.h5")
    original, _ = fuzzing.exercise(base)
    counts: dict[str, collections.Counter] = {d: collections.Counter() for d in fuzzing.DAMAGE}
    bad: list[str] = []
    slowest = 0.0
    for damage in fuzzing.DAMAGE:
        for seed in range(per_class):
            variant = fuzzing.make_variant(base, folder / "variant.h5", damage, seed)
            t0 = time.perf_counter()
            signal.alarm(HANG_S)
            try:
                outcome, detail = fuzzing.classify(variant, original)
            except Hang:
                outcome, detail = "hang", f"over {HANG_S} s"
            finally:
                signal.alarm(0)
            slowest = max(slowest, time.perf_counter() - t0)
            counts[damage][outcome] += 1
            if outcome in ("traceback", "wrongly accepted", "hang"):
                bad.append(f"{damage} seed {seed}: {outcome}: {detail[:200]}")
    rows = [
        "| damage class | variants | clean error | detected (replay) | accepted, unchanged | "
        "accepted, undetectable change | wrongly accepted | tracebacks | hangs |",
        "|---|--:|--:|--:|--:|--:|--:|--:|--:|",
    ]
    total = collections.Counter()
    for damage, c in counts.items():
        total.update(c)
        rows.append(_row(damage, c))
    rows.append(_row("**all**", total))
    return rows, bad, slowest


def _row(name: str, c: collections.Counter) -> str:
    cells = [
        c.total(),
        c["clean error"],
        c["detected"],
        c["accepted"],
        c["undetectable"],
        c["wrongly accepted"],
        c["traceback"],
        c["hang"],
    ]
    return f"| {name} | " + " | ".join(str(v) for v in cells) + " |"


def journal_rows(folder: Path, n: int) -> tuple[list[str], list[str]]:
    ref, data, layout = fuzzing.prepare_journal_base(folder)
    counts: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    bad = []
    for seed in range(n):
        damaged, span, how = fuzzing.damage_journal(data, np.random.default_rng(seed))
        journal = folder / "j.h5.journal"
        signal.alarm(HANG_S)
        try:
            problem = fuzzing.check_recover(ref, journal, damaged, span, layout)
        except Hang:
            problem = "hang"
        finally:
            signal.alarm(0)
        kept = (folder / "j.h5.damaged-journal").exists()
        refused = journal.exists()
        for p in folder.glob("j.h5*"):
            p.unlink()
        c = counts[how]
        c["variants"] += 1
        c["refused (header hit)" if refused else "recovered"] += 1
        c["journal kept"] += kept
        if problem:
            c["traceback" if problem.startswith(("traceback", "hang")) else "lost"] += 1
            bad.append(f"journal seed {seed} ({how} at {span}): {problem}")
    cols = ["variants", "recovered", "refused (header hit)", "journal kept", "lost", "traceback"]
    rows = [
        "| journal damage | variants | recovered | refused (session header hit) | damaged "
        "journal kept | intact records lost | tracebacks |",
        "|---|--:|--:|--:|--:|--:|--:|",
    ]
    total = collections.Counter()
    for how, c in sorted(counts.items()):
        total.update(c)
        rows.append(f"| {how} | " + " | ".join(str(c[k]) for k in cols) + " |")
    rows.append("| **all** | " + " | ".join(str(total[k]) for k in cols) + " |")
    return rows, bad


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-class", type=int, default=125, help="recording variants per class")
    ap.add_argument("--journals", type=int, default=400, help="journal variants")
    args = ap.parse_args()
    signal.signal(signal.SIGALRM, _alarm)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        (folder / "r").mkdir()
        (folder / "j").mkdir()
        rec_rows, rec_bad, slowest = recording_rows(folder / "r", args.per_class)
        j_rows, j_bad = journal_rows(folder / "j", args.journals)
    print("\n".join(rec_rows))
    print()
    print("\n".join(j_rows))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"\n{time.perf_counter() - t0:.0f} s in all; slowest recording variant "
        f"{slowest:.1f} s; peak memory {peak:.0f} MB"
    )
    for line in rec_bad + j_bad:
        print("PROBLEM", line)
    return 1 if rec_bad or j_bad else 0


if __name__ == "__main__":
    sys.exit(main())
