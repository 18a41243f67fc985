"""Recording and replay speed, as ratios against raw ALE stepping in the same process.

    python benchmarks/bench_recording.py [--episodes 6] [--rounds 3]

Reports:
* replay frames/s (`replay_episode`: reset with the seed, re-simulate, compare reward, lives,
  frame number and RAM on every frame + screen-hash checkpoints) against raw ALE stepping of the
  same actions (reset with the same seed, then bare `ale.act` calls);
* the writer's cost per frame on the caller's thread (what a game loop pays), and the end-to-end
  recording rate with the journal thread compressing frames;
* bytes per frame on disk with and without frames.
"""

from __future__ import annotations

import argparse
import statistics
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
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
