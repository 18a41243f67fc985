"""GAIL's training speed as a ratio to A2C's, same env count, same machine, same script.

    python benchmarks/bench_gail.py [--steps 4000] [--trpo-steps 1200] [--envs 4]

Each row trains from scratch for the given agent steps (after a warm-up update excluded from
timing) on the shipped sample recording: plain A2C on the shaped reward, GAIL with the A2C
generator (thesis default: 3 generator updates per discriminator update), and GAIL with the
TRPO generator. GAIL's extra cost is the discriminator's forward pass on every generator pair,
its update on as many dataset pairs, and, for TRPO, conjugate-gradient Fisher products.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from models import a2c, gail  # first: models/ sets OMP_WAIT_POLICY before torch loads
from models.common import RunDir
from models.data import RecordingDataset

SAMPLE = Path(__file__).parents[1] / "recordings" / "sample"


class TimedRun(RunDir):
    """A run folder that notes when each update is logged."""

    def __init__(self, path: Path):
        super().__init__(path, resume=False)
        self.marks: list[tuple[float, int]] = []

    def log(self, row) -> None:
        self.marks.append((time.perf_counter(), int(row["steps"])))
        super().log(row)


def rate(run: TimedRun) -> float:
    (t0, s0), (t1, s1) = run.marks[0], run.marks[-1]  # the first update is the warm-up
    return (s1 - s0) / (t1 - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--trpo-steps", type=int, default=1200)
    ap.add_argument("--envs", type=int, default=4)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(2)
    cpu = torch.device("cpu")
    with tempfile.TemporaryDirectory() as tmp:
        data = RecordingDataset(SAMPLE, cache_dir=Path(tmp) / "cache")
        rows = []
        run = TimedRun(Path(tmp) / "a2c")
        a2c.train(a2c.A2CConfig(steps=args.steps, num_envs=args.envs, save_every=10**9), run, cpu)
        base = rate(run)
        rows.append(("A2C (shaped reward)", base))
        for generator, steps in (("a2c", args.steps), ("trpo", args.trpo_steps)):
            run = TimedRun(Path(tmp) / f"gail-{generator}")
            cfg = gail.GAILConfig(
                steps=steps,
                generator=generator,
                num_envs=args.envs,
                save_every=10**9,
                val_every=10**9,
            )
            gail.train(cfg, data, run, cpu)
            rows.append((f"GAIL, {generator.upper()} generator (g=3, d=1)", rate(run)))
    print(f"\n{args.envs} envs x 20 steps per update, torch {torch.__version__}, 2 threads\n")
    print("| variant | agent steps/s | ratio to A2C |\n|---|---|---|")
    for name, r in rows:
        print(f"| {name} | {r:,.0f} | {r / base:.2f} |")


if __name__ == "__main__":
    main()
