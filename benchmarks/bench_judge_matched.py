"""How long a matched judging clip takes to prepare, by source (issue 37, docs/takeover.md
"Matched judging"): the person's own clip of a start (read from stored frames, or re-simulated
from its seed to the start) against an agent's continuation of it (its source episode replayed
to the start, verified, then its own steps), each as the first clip of its source episode
(the replay's cache of verified starts emptied before each), in this one run.

    python benchmarks/bench_judge_matched.py --data RECORDING [--starts 8] [--steps 32]

Prints each start's two times and the median of agent / person: the work a session does for
an agent's clip that it does not for the person's, which is why matched clips are prepared on
a worker thread (a screen that held its keys before one kind of clip would tell the judge).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path


def prepared_s(clip) -> float:
    """Seconds from opening ``clip`` until it can play (its first frame made)."""
    from collector.judging import ClipFrames

    t0 = time.perf_counter()
    frames = ClipFrames(clip)
    try:
        while not frames.prepare():
            time.sleep(0.001)
        return time.perf_counter() - t0
    finally:
        frames.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="a replayable recording (the person's)")
    parser.add_argument("--starts", type=int, default=8)
    parser.add_argument("--steps", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    import collector.replay as replay
    from analysis.takeover import takeover
    from collector.clip_draw import draw_matched
    from collector.recording import Recording
    from models.policy import UniformSpec, build

    with Recording(args.data) as rec:
        config, stored = rec.env_config, all(ep.has_frames for ep in rec)
    with tempfile.TemporaryDirectory() as tmp:
        out = takeover(build(UniformSpec(config)), args.data, Path(tmp), starts=args.starts,
                       steps=args.steps, seed=args.seed, progress=False)  # fmt: skip
        _frames, starts = draw_matched([str(out)], clips=args.starts, design="unpaired",
                                       seed=args.seed)  # fmt: skip
        print(f"person's clips {'read from stored frames' if stored else 're-simulated'}")
        print("| start frame | person's clip, s | agent's clip, s | agent / person |")
        print("|---|---|---|---|")
        ratios = []
        for s in starts:
            times = []
            for clip in (s.person, s.agents[0]):
                replay._verified_starts.clear()  # as the first clip of its source episode
                times.append(prepared_s(clip))
            ratios.append(times[1] / times[0])
            print(f"| {s.person.start_frame} | {times[0]:.2f} | {times[1]:.2f} | "
                  f"{ratios[-1]:.2f}x |")  # fmt: skip
        print(f"median agent / person: {statistics.median(ratios):.2f}x")


if __name__ == "__main__":
    main()
