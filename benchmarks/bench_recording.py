"""Recording and replay speed, as ratios against raw ALE stepping in the same process.

    python benchmarks/bench_recording.py [--episodes 6] [--rounds 3]

Reports:
* replay frames/s (`replay_episode`: reset with the seed, re-simulate, compare reward, lives,
  frame number and RAM on every frame + screen-hash checkpoints) against raw ALE stepping of the
  same actions (reset with the same seed, then bare `ale.act` calls);
* the writer's cost per frame on the caller's thread (what a game loop pays), and the end-to-end
  recording rate with the journal thread compressing frames;
* bytes per frame on disk with and without frames.

    python benchmarks/bench_recording.py --finish-memory [--frames 10000,108000,432000]
        [--baseline-tree DIR]

measures instead the peak resident memory of ``invaders recover`` (a fresh process each time,
``/usr/bin/time``'s maximum resident set size) on journals of 10,000, 108,000 (30 min) and
432,000 (2 h) frames with frames stored, as :class:`RecordingWriter` writes them (episodes of
at most the default 108,000-frame limit), and prints the ratios to the smallest.
``--baseline-tree`` runs the same on an older tree as well
(``git archive REV collector invaders | tar -x -C DIR``).
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from collector.env import EnvConfig, FrameStepper
from collector.recorder import Pacer
from collector.recording import FrameRecord, Recording, RecordingWriter
from collector.replay import replay_episode
from collector.schema import make_header
from collector.scripted import record_scripted

PACED_FPS = 600.0
REPO = Path(__file__).resolve().parents[1]
#: Distinct real screens a benchmark session cycles through (a whole number of blocks).
SCREEN_CYCLE = 1024


def raw_ale_fps(rec: Recording) -> float:
    """Baseline: reset with the episode's seed (as any replay must), then nothing but
    ``ale.act`` on the same actions."""
    stepper = FrameStepper(rec.env_config)
    ale, action_set = stepper.ale, stepper.ale.getMinimalActionSet()
    frames, seconds = 0, 0.0
    for ep in rec:
        actions = [action_set[a] for a in ep.actions]
        t = time.perf_counter()
        stepper.env.reset(seed=ep.seed)
        for a in actions:
            ale.act(a)
        seconds += time.perf_counter() - t
        frames += len(actions)
    stepper.close()
    return frames / seconds


def replay_fps(rec: Recording) -> float:
    stepper = FrameStepper(rec.env_config)
    frames, seconds = 0, 0.0
    for ep in rec:
        ep.actions, ep.ram  # noqa: B018 - read from disk before timing, as the baseline does
        r = replay_episode(ep, stepper)
        assert r.ok, r.divergence
        frames += r.frames
        seconds += r.seconds
    stepper.close()
    return frames / seconds


def writer_costs(tmp: Path, store_frames: bool, n: int = 3000) -> dict[str, float]:
    """What the writer costs the thread that records.

    Paced at ``PACED_FPS`` (faster than play, slower than the compressor) it measures the
    per-frame cost a game loop sees: median and p99 of ``add_frame``. Unpaced, it measures the
    end-to-end rate including compression on the journal thread and the final ``.h5``.
    """
    rng = np.random.default_rng(0)
    stepper = FrameStepper(EnvConfig())  # real screens, so compression costs what it does in play
    stepper.reset(0)
    screens, rams = [], []
    for _ in range(n):
        stepper.step(int(rng.integers(6)))
        screens.append(stepper.screen().copy())
        rams.append(stepper.ram.copy())
    stepper.close()
    header = make_header(EnvConfig(), "scripted:bench", "bench")
    out: dict[str, float] = {}
    for paced in (True, False):
        path = tmp / f"w{int(store_frames)}{int(paced)}.h5"
        t0 = time.perf_counter()
        w = RecordingWriter(path, header, store_frames=store_frames)
        w.begin_episode(0, 3, rams[0], screens[0])
        pacer = Pacer(PACED_FPS) if paced else None
        costs = np.empty(n)
        for i in range(n):
            t = time.perf_counter()
            w.add_frame(FrameRecord(i % 6, 0, 0, 3, i + 1, rams[i], i / 60, screens[i]))
            costs[i] = time.perf_counter() - t
            if pacer:
                pacer.wait()
        w.end_episode(True, False, screens[-1])
        w.close()
        if paced:
            out["median_us"] = float(np.median(costs) * 1e6)
            out["p99_us"] = float(np.percentile(costs, 99) * 1e6)
            out["max_us"] = float(costs.max() * 1e6)
        else:
            out["fps"] = n / (time.perf_counter() - t0)
        path.unlink()
    return out


def play_frames(n: int = SCREEN_CYCLE) -> list[tuple]:
    """``n`` frames of real play (random actions): (action, reward, lives, ram, screen)."""
    rng = np.random.default_rng(0)
    stepper = FrameStepper(EnvConfig())
    stepper.reset(0)
    out = []
    while len(out) < n:
        action = int(rng.integers(6))
        reward, terminated, truncated = stepper.step(action)
        out.append((stepper.action, reward, stepper.lives, stepper.ram.copy(),
                    stepper.screen().copy()))  # fmt: skip
        if terminated or truncated:
            stepper.reset(len(out))
    stepper.close()
    return out


class _MemoChunks:
    """Compress each distinct block of screens once: a session cycling ``SCREEN_CYCLE`` real
    screens repeats its blocks, and zlib is deterministic, so the journal is the one the writer
    writes (:func:`check_journal_builder` compares them), built in seconds, not minutes."""

    def __init__(self, encode):
        self.encode, self.memo = encode, {}

    def __call__(self, frames: np.ndarray) -> bytes:
        key = (len(frames), frames[0].tobytes(), frames[-1].tobytes())
        if key not in self.memo:
            self.memo[key] = self.encode(frames)
        return self.memo[key]


def write_session_journal(
    path: Path, frames: int, *, episode_frames: int = 108_000, memo: bool = True
) -> Path:
    """The journal a ``frames``-frame session with frames leaves when it is killed (no close
    record), written by :class:`RecordingWriter`: episodes of ``episode_frames`` (the default
    limit) and a shorter last one, real screens, times increasing over the session."""
    import collector.journal as journal

    played = play_frames()
    header = make_header(EnvConfig(), "human", "bench")
    header["created"] = "2026-12-23T00:00:00Z"  # so two builds can be compared byte for byte
    real = journal.encode_frames_chunk
    if memo:
        journal.encode_frames_chunk = _MemoChunks(real)
    try:
        w = RecordingWriter(path, header, store_frames=True)
        done, episode = 0, 0
        while done < frames:
            n = min(episode_frames, frames - done)
            w.begin_episode(episode, 3, played[0][3], played[0][4])
            for i in range(n):
                action, reward, lives, ram, screen = played[i % SCREEN_CYCLE]
                t = (done + i) / 60
                w.add_frame(FrameRecord(action, 0, reward, lives, i + 1, ram, t, screen))
            w.end_episode(False, n == episode_frames, played[(n - 1) % SCREEN_CYCLE][4])
            done, episode = done + n, episode + 1
        w.abandon()
    finally:
        journal.encode_frames_chunk = real
    return Path(f"{path}.journal")


def check_journal_builder(tmp: Path) -> None:
    """The memoised build is byte for byte what the writer writes (but each episode's
    ``started`` time)."""
    import json

    from collector.journal import BEGIN, MAGIC, _records

    def records(p: Path) -> list:
        out = []
        for _off, kind, payload in _records(p.read_bytes(), len(MAGIC)):
            if kind == BEGIN:
                payload = {k: v for k, v in json.loads(payload).items() if k != "started"}
            out.append((kind, payload))
        return out

    a = write_session_journal(tmp / "memo.h5", 2500, episode_frames=1000, memo=True)
    b = write_session_journal(tmp / "real.h5", 2500, episode_frames=1000, memo=False)
    assert records(a) == records(b), "the memoised journal differs from the writer's"
    a.unlink()
    b.unlink()


def recover_peak_rss(journal: Path, tree: Path) -> tuple[int, float]:
    """Peak RSS (bytes) and wall seconds of ``invaders recover JOURNAL`` run from ``tree``.

    Measured by ``/usr/bin/time`` (``%M``): a child's own ``ru_maxrss`` would start at this
    process's size, which Linux carries across the fork and exec."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    report = journal.with_name("rss.txt")
    command = [sys.executable, "-m", "invaders", "recover", str(journal)]
    t = time.perf_counter()
    r = subprocess.run(
        ["/usr/bin/time", "-f", "%M", "-o", str(report), *command],
        env=env, cwd=journal.parent, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    seconds = time.perf_counter() - t
    if r.returncode != 0:
        raise SystemExit(f"recover of {journal} failed ({r.returncode}): {r.stderr[-2000:]}")
    kib = int(report.read_text().split()[-1])
    report.unlink()
    return kib * 1024, seconds


def finish_memory(frames: list[int], baseline_tree: Path | None, episode_frames: int) -> None:
    trees = {"this tree": REPO}
    if baseline_tree is not None:
        trees = {"baseline": baseline_tree, **trees}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        check_journal_builder(tmp)
        results: dict[str, dict[int, tuple[int, float]]] = {name: {} for name in trees}
        sizes = {}
        for n in frames:
            t = time.perf_counter()
            master = write_session_journal(tmp / f"s{n}.h5", n, episode_frames=episode_frames)
            sizes[n] = (master.stat().st_size, time.perf_counter() - t)
            for name, tree in trees.items():
                run = tmp / name.replace(" ", "_")
                run.mkdir(exist_ok=True)
                journal = run / master.name
                os.link(master, journal)  # recover deletes its journal; the master stays
                results[name][n] = recover_peak_rss(journal, tree)
                (run / master.name.removesuffix(".journal")).unlink()
            master.unlink()
        shutil.rmtree(tmp, ignore_errors=True)
    first = frames[0]
    print("| frames | journal | " + " | ".join(
        f"{name}: peak RSS, s (ratio to {first:,})" for name in trees) + " |")  # fmt: skip
    print("|---|---|" + "---|" * len(trees))
    for n in frames:
        cells = []
        for name in trees:
            rss, seconds = results[name][n]
            ratio = rss / results[name][first][0]
            cells.append(f"{rss / 2**20:,.0f} MiB, {seconds:.1f} s ({ratio:.2f}x)")
        size, build = sizes[n]
        print(f"| {n:,} | {size / 2**20:,.0f} MiB (built in {build:.0f} s) | "
              + " | ".join(cells) + " |")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--finish-memory", action="store_true", help="peak RSS of invaders recover")
    ap.add_argument("--frames", default="10000,108000,432000")
    ap.add_argument("--baseline-tree", type=Path, default=None)
    ap.add_argument("--episode-frames", type=int, default=108_000, help="longest episode")
    args = ap.parse_args()
    if args.finish_memory:
        frames = [int(x) for x in args.frames.split(",")]
        finish_memory(frames, args.baseline_tree, args.episode_frames)
        return
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        with_frames, no_frames = tmp / "frames.h5", tmp / "noframes.h5"
        t = time.perf_counter()
        record_scripted("shield_shoot", str(with_frames), episodes=args.episodes, epsilon=0.05)
        rec_with = time.perf_counter() - t
        t = time.perf_counter()
        record_scripted(
            "shield_shoot",
            str(no_frames),
            episodes=args.episodes,
            epsilon=0.05,
            store_frames=False,
        )
        rec_without = time.perf_counter() - t
        with Recording(no_frames) as rec:
            total_frames = int(rec.lengths.sum())
            raws, replays = [], []
            for _ in range(args.rounds):  # interleaved so both see the same machine state
                raws.append(raw_ale_fps(rec))
                replays.append(replay_fps(rec))
        ratios = [r / b for r, b in zip(replays, raws, strict=True)]
        writer = {"with frames": writer_costs(tmp, True), "no frames": writer_costs(tmp, False)}
        rows = [
            (
                f"raw ALE stepping, frames/s (median of {args.rounds})",
                f"{statistics.median(raws):,.0f}",
            ),
            ("replay + verify, frames/s", f"{statistics.median(replays):,.0f}"),
            (
                "**replay / raw ALE ratio**",
                f"**{statistics.median(ratios):.2f}** (rounds: "
                f"{', '.join(f'{r:.2f}' for r in ratios)})",
            ),
        ]
        for label, w in writer.items():
            rows.append(
                (
                    f"writer cost per frame on the recording thread, {label} "
                    f"(paced {PACED_FPS:.0f} fps): median / p99 / max",
                    f"{w['median_us']:.1f} / {w['p99_us']:.1f} / {w['max_us']:.0f} µs",
                )
            )
        for label, w in writer.items():
            rows.append(
                (
                    f"writer end to end, unpaced (incl. compression and the final .h5), {label}",
                    f"{w['fps']:,.0f} frames/s",
                )
            )
        rows += [
            (
                "scripted recording end to end, with frames",
                f"{total_frames / rec_with:,.0f} frames/s",
            ),
            (
                "scripted recording end to end, no frames",
                f"{total_frames / rec_without:,.0f} frames/s",
            ),
            (
                "bytes per frame on disk, with frames",
                f"{with_frames.stat().st_size / total_frames:,.0f}",
            ),
            (
                "bytes per frame on disk, no frames",
                f"{no_frames.stat().st_size / total_frames:,.0f}",
            ),
        ]
        print(f"{total_frames} frames in {args.episodes} shield_shoot episodes (eps 0.05)\n")
        print("| measure | value |\n|---|---|")
        for name, value in rows:
            print(f"| {name} | {value} |")


if __name__ == "__main__":
    main()
