"""Where a takeover's time goes (issue 37, docs/cluster.md "Continuations on a cluster"): the
verified replay up to the starts against playing the continuations, in CPU seconds of this
process, and how many frames tasks of a given size replay in all against one pass per episode
(an episode whose starts fall in two tasks is replayed up to its starts in each).

    python benchmarks/takeover_cost.py --data /tmp/I/small/cohort/P03 /tmp/I/small/cohort/P07 \
        /tmp/I/small/cohort/P11 --agent /tmp/I/small/bc-objects/checkpoint.pt \
        --starts 200 --steps 32

It writes nothing but a temporary file of continuations.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def replayed_frames(moments) -> int:
    """Frames one replay per episode plays to reach every start of ``moments``."""
    last: dict[tuple, int] = {}
    for m in moments:
        key = (m.file, m.episode)
        last[key] = max(last.get(key, 0), m.frame)
    return sum(last.values())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", nargs="+", required=True, help="recordings (files or folders)")
    p.add_argument("--agent", required=True, help="a run or checkpoint")
    p.add_argument("--starts", type=int, default=200)
    p.add_argument("--steps", type=int, default=32)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--task-sizes", type=int, nargs="+", default=[16, 32, 64])
    args = p.parse_args()

    import torch

    from analysis.takeover import play_continuations, source_config
    from collector.recording import find_recordings
    from collector.takeover import sample_starts, start_states
    from models.policy import agent_spec, build

    torch.set_num_threads(1)  # as a Ray task plays
    files = [f for d in args.data for f in find_recordings(d)[0]]
    config = source_config(files)
    policy = build(agent_spec(args.agent, config))
    t0 = time.process_time()
    moments = sample_starts(files, args.starts, steps=args.steps, seed=args.seed)
    t1 = time.process_time()
    states = start_states(moments)
    t2 = time.process_time()
    with tempfile.TemporaryDirectory() as tmp:  # as a task plays them (batched)
        out = Path(tmp) / "cost.h5"
        how = dict(seed=args.seed, steps=args.steps, label="cost", progress=False)
        play_continuations(policy, moments, states, out, config, **how)
    t3 = time.process_time()
    print(
        f"N={args.starts} K={args.steps} {policy.name} ({policy.observation}), CPU s: "
        f"sampling {t1 - t0:.1f}, start states (verified replay) {t2 - t1:.1f}, "
        f"play {t3 - t2:.1f}"
    )
    one = replayed_frames(moments)
    for n in args.task_sizes:
        tasks = [moments[i : i + n] for i in range(0, len(moments), n)]
        total = sum(replayed_frames(t) for t in tasks)
        print(f"tasks of {n}: {len(tasks)} tasks replay {total / one:.2f}x the frames of one pass")


if __name__ == "__main__":
    main()
