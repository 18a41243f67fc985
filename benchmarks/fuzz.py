"""Robustness fuzz run: damaged recordings, journals, imported datasets and answers files.

    PYTHONPATH=. python benchmarks/fuzz.py [--per-class 125] [--journals 400]
        [--import-per-class 4] [--crowdplay-per-class 8] [--answers-per-class 40]
        [--parts recordings,journals,...]

For each damage class of ``tests/fuzzing.py`` (byte flips, truncation, zeroed blocks, dtype /
shape / length edits, attribute edits, huge dimensions) it makes ``--per-class`` seeded variants
of a two-episode scripted recording, opens each with ``Recording``, reads every array and view,
and replays every episode with frame checks; then it damages ``--journals`` copies of an
abandoned session's journal and runs ``recover`` on each. It prints the markdown tables of
``benchmarks/RESULTS.md`` (the goal: 0 tracebacks, 0 wrongly accepted, 0 intact records lost),
the slowest variant and the peak memory. Each variant has a 60 s alarm: a hang is counted.

The importers (``invaders import agc`` from its folder, ``import atari-head`` from a zip and
from a folder) and the answers files (``invaders judgements``) are fuzzed by the classes of
``tests/fuzzing.py`` (numbers out of range, row edits, damaged text, damaged or oversized PNGs,
missing screens, FIFOs, damaged archives and archive bombs, oversized members; CrowdPlay's
damaged SQLite, truncated gz/bz2, pickle bytes, wrong shapes and types, huge arrays, pickles
that would call a function, decompression bombs, from ``tests/crowdplay_fuzzing.py``; field types,
missing keys, deep nesting, damaged lines, study edits). Each of those variants runs in a
forked child, so a hang (killed after 60 s), a death by signal and the child's peak memory are
all seen; the goal is 0 tracebacks, 0 hangs, 0 signals, 0 wrongly accepted, and every refused
input under 1 GB. The child shares the parent's pages, so its peak includes the parent's
imports (about 200-300 MB): an upper bound.
"""

from __future__ import annotations

import argparse
import collections
import os
import resource
import shutil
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


_NEW_COLS = ["variants", "clean error", "accepted", "wrongly accepted", "traceback", "hang",
             "signal"]  # fmt: skip


def _new_table(first: str, counts: dict, peaks: dict) -> list[str]:
    rows = [
        f"| {first} | variants | clean error | accepted | wrongly accepted | tracebacks | hangs "
        "| signal deaths | peak MB of a refused input |",
        "|---|--:|--:|--:|--:|--:|--:|--:|--:|",
    ]
    total: collections.Counter = collections.Counter()
    for key, c in counts.items():
        total.update(c)
        rows.append(f"| {key} | " + " | ".join(str(c[k]) for k in _NEW_COLS) +
                    f" | {peaks.get(key, 0):.0f} |")  # fmt: skip
    peak = max(peaks.values(), default=0)
    rows.append("| **all** | " + " | ".join(str(total[k]) for k in _NEW_COLS) + f" | {peak:.0f} |")
    return rows


def _count(counts, peaks, key, outcome, detail, peak, bad, what) -> None:
    c = counts.setdefault(key, collections.Counter())
    c["variants"] += 1
    c[outcome] += 1
    if outcome == "clean error":
        peaks[key] = max(peaks.get(key, 0.0), peak)
        if "\n" in detail or not detail:
            bad.append(f"{what}: a refusal that is not one sentence: {detail[:200]!r}")
    if outcome in ("traceback", "wrongly accepted", "hang", "signal"):
        bad.append(f"{what}: {outcome}: {detail[:200]}")
    if peak > 1024 and outcome == "clean error":
        bad.append(f"{what}: refused at {peak:.0f} MB")


def import_rows(folder: Path, per_class: int) -> tuple[list[str], list[str], float]:
    bases = fuzzing.make_import_bases(folder / "bases")
    counts: dict[str, collections.Counter] = {}
    peaks: dict[str, float] = {}
    bad: list[str] = []
    slowest = 0.0
    for layout, base in bases.items():
        for damage in fuzzing.IMPORT_DAMAGE:
            for seed in range(per_class):
                at = folder / "variant"
                shutil.rmtree(at, ignore_errors=True)
                path = fuzzing.write_import_variant(base, at / "in", damage, seed)
                t0 = time.perf_counter()
                outcome, detail, peak = fuzzing.in_child(
                    fuzzing.classify_import, path, layout, at / "out"
                )
                slowest = max(slowest, time.perf_counter() - t0)
                what = f"{layout} / {damage} seed {seed}"
                _count(counts, peaks, f"{layout}: {damage}", outcome, detail, peak, bad, what)
    shutil.rmtree(folder / "variant", ignore_errors=True)
    return _new_table("import: layout and damage", counts, peaks), bad, slowest


def crowdplay_rows(folder: Path, per_class: int) -> tuple[list[str], list[str], float]:
    """``invaders import crowdplay`` on damaged CrowdPlay datasets (``tests/crowdplay_fuzzing``):
    each variant in a forked child, as the other importers' are."""
    from tests import crowdplay_fuzzing

    base = crowdplay_fuzzing.make_base()
    counts: dict[str, collections.Counter] = {}
    peaks: dict[str, float] = {}
    bad: list[str] = []
    slowest = 0.0
    for damage in crowdplay_fuzzing.CROWDPLAY_DAMAGE:
        for seed in range(per_class):
            at = folder / "cp-variant"
            shutil.rmtree(at, ignore_errors=True)
            root = crowdplay_fuzzing.write_variant(base, at / "in", damage, seed)
            t0 = time.perf_counter()
            outcome, detail, peak = fuzzing.in_child(crowdplay_fuzzing.classify, root, at / "out")
            slowest = max(slowest, time.perf_counter() - t0)
            what = f"crowdplay / {damage} seed {seed}"
            _count(counts, peaks, f"crowdplay: {damage}", outcome, detail, peak, bad, what)
    shutil.rmtree(folder / "cp-variant", ignore_errors=True)
    return _new_table("import crowdplay: damage", counts, peaks), bad, slowest


def answers_rows(folder: Path, per_class: int) -> tuple[list[str], list[str]]:
    counts: dict[str, collections.Counter] = {}
    peaks: dict[str, float] = {}
    bad: list[str] = []
    for damage in fuzzing.ANSWERS_DAMAGE:
        for seed in range(per_class):
            path = fuzzing.write_answers_variant(folder / "answers.jsonl", damage, seed)
            outcome, detail, peak = fuzzing.in_child(fuzzing.classify_answers, path)
            _count(counts, peaks, damage, outcome, detail, peak, bad, f"{damage} seed {seed}")
    # what no random edit makes: a FIFO and a file larger than any answers file
    fifo = folder / "fifo.jsonl"
    os.mkfifo(fifo)
    big = folder / "big.jsonl"
    big.write_bytes(fuzzing._lines(fuzzing.base_answers()))
    with open(big, "ab") as fh:
        fh.truncate(65 << 20)
    for name, path in (("FIFO", fifo), ("larger than any answers file", big)):
        outcome, detail, peak = fuzzing.in_child(fuzzing.classify_answers, path)
        _count(counts, peaks, name, outcome, detail, peak, bad, name)
    return _new_table("answers file damage", counts, peaks), bad


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-class", type=int, default=125, help="recording variants per class")
    ap.add_argument("--journals", type=int, default=400, help="journal variants")
    ap.add_argument(
        "--import-per-class", type=int, default=4, help="import variants per layout and class"
    )
    ap.add_argument(
        "--crowdplay-per-class", type=int, default=8, help="CrowdPlay import variants per class"
    )
    ap.add_argument("--answers-per-class", type=int, default=40, help="answers file variants")
    ap.add_argument(
        "--parts",
        default="recordings,journals,importers,answers",
        help="which of recordings, journals, importers, answers to run (comma-separated)",
    )
    args = ap.parse_args()
    parts = set(args.parts.split(","))
    signal.signal(signal.SIGALRM, _alarm)
    t0 = time.perf_counter()
    tables: list[list[str]] = []
    problems: list[str] = []
    notes: list[str] = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for name in ("r", "j", "i", "a"):
            (folder / name).mkdir()
        if "recordings" in parts:
            rows, bad, slowest = recording_rows(folder / "r", args.per_class)
            tables.append(rows)
            problems += bad
            notes.append(f"slowest recording variant {slowest:.1f} s")
        if "journals" in parts:
            rows, bad = journal_rows(folder / "j", args.journals)
            tables.append(rows)
            problems += bad
        if "importers" in parts:
            rows, bad, slowest = import_rows(folder / "i", args.import_per_class)
            tables.append(rows)
            problems += bad
            notes.append(f"slowest import variant {slowest:.1f} s")
            rows, bad, slowest = crowdplay_rows(folder / "i", args.crowdplay_per_class)
            tables.append(rows)
            problems += bad
            notes.append(f"slowest CrowdPlay import variant {slowest:.1f} s")
        if "answers" in parts:
            rows, bad = answers_rows(folder / "a", args.answers_per_class)
            tables.append(rows)
            problems += bad
    print("\n\n".join("\n".join(t) for t in tables))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    notes.append(f"peak memory of this process {peak:.0f} MB")
    print(f"\n{time.perf_counter() - t0:.0f} s in all; " + "; ".join(notes))
    for line in problems:
        print("PROBLEM", line)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
