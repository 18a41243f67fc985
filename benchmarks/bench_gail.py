"""GAIL's training speed as a ratio to A2C's, same env count, same machine, same script.

    python benchmarks/bench_gail.py [--steps 4000] [--trpo-steps 1200] [--envs 4] [--rounds 3]
        [--trpo fvp_subsample=1 ...] [--trpo critic=shared]
        [--gail disc_overlap=off] [--threads 2]

Each row trains from scratch for the given agent steps (after a warm-up update excluded from
timing) on the shipped sample recording: plain A2C on the shaped reward, GAIL with the A2C
generator (thesis default: 3 generator updates per discriminator update), GAIL with the TRPO
generator, and a row for each ``--gail`` (A2C generator) or ``--trpo`` setting given. Rows run
in interleaved rounds (A2C, then every variant, again each round) and each ratio is against its
round's A2C, since the 2-core machine is shared. GAIL's extra cost is the discriminator's pass
over every generator pair (reused by its update) and its update on as many dataset pairs, whose
backward passes run beside the generator's work where ``disc_overlap`` turns that on; TRPO's is
its conjugate-gradient Fisher products, line search and critic steps.
"""

from __future__ import annotations

import argparse
import statistics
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


def discriminator_work(rounds: int) -> None:
    """One iteration's discriminator work alone (3 generator batches of 80 pairs, 240 data
    pairs, random screens): a no-grad reward pass per batch and then an update passing all 480
    pairs (the first session's way), against GAIL's now: the reward pass kept with its graph,
    each half's backward as its own job (run in turn here; ``--disc-overlap`` runs them in a
    second thread beside the generator, which only the end-to-end rows below can show).
    Interleaved, median of ``rounds``."""
    import torch

    from models.networks import Discriminator, gail_reward

    torch.manual_seed(0)
    disc = Discriminator().to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(disc.parameters(), lr=2.5e-4)
    screens = lambda n: torch.randint(0, 256, (n, 4, 84, 84), dtype=torch.uint8)  # noqa: E731
    gens = [(screens(80), torch.randint(0, 6, (80,))) for _ in range(3)]
    data = (screens(240), torch.randint(0, 6, (240,)))
    gen_obs, gen_act = torch.cat([o for o, _ in gens]), torch.cat([a for _, a in gens])

    def separate() -> None:
        for obs, act in gens:
            with torch.no_grad():
                gail_reward(disc(obs, act))
        gail.discriminator_update(disc, opt, gen_obs, gen_act, *data)

    def shared() -> None:
        step = gail._DiscriminatorStep(disc, opt, gail._Inline())
        for obs, act in gens:
            logits = disc(obs, act)
            gail_reward(logits.detach())
            step.generated(logits)
        step.data(*data)
        step.step()

    times: dict[str, list[float]] = {"separate passes (before)": [], "shared pass (now)": []}
    separate(), shared()
    for _ in range(rounds):
        for name, fn in zip(times, (separate, shared), strict=True):
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    base = statistics.median(times["separate passes (before)"])
    print("| discriminator work per iteration | ms | ratio |\n|---|---|---|")
    for name, ts in times.items():
        print(
            f"| {name} | {statistics.median(ts) * 1e3:.0f} | {statistics.median(ts) / base:.2f} |"
        )


def setting(text: str) -> bool | int | float | str:
    """A ``--trpo`` / ``--gail`` value: a bool, an int, a float, or a word (``critic=shared``)."""
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--trpo-steps", type=int, default=1200)
    ap.add_argument("--envs", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=3, help="interleaved repeats of every row")
    ap.add_argument(
        "--trpo",
        action="append",
        default=[],
        metavar="FIELD=VALUE,...",
        help="an extra TRPO-generator row with these settings, e.g. fvp_subsample=1 (repeatable)",
    )
    ap.add_argument(
        "--gail",
        action="append",
        default=[],
        metavar="FIELD=VALUE,...",
        help="an extra A2C-generator row with these settings, e.g. disc_overlap=off",
    )
    ap.add_argument(
        "--disc-rounds", type=int, default=8, help="discriminator-only timing rounds (0: skip)"
    )
    ap.add_argument("--threads", type=int, default=2, help="torch threads (1 on a shared machine)")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    if args.disc_rounds > 0:
        discriminator_work(args.disc_rounds)
    cpu = torch.device("cpu")
    variants: list[tuple[str, str, int, dict[str, bool | int | float | str]]] = [
        ("GAIL, A2C generator (g=3, d=1)", "a2c", args.steps, {}),
        ("GAIL, TRPO generator (g=3, d=1)", "trpo", args.trpo_steps, {}),
    ]
    for generator, specs, steps in (
        ("a2c", args.gail, args.steps),
        ("trpo", args.trpo, args.trpo_steps),
    ):
        for spec in specs:
            extra = {k: setting(v) for k, v in (kv.split("=") for kv in spec.split(","))}
            name = f"GAIL, {generator.upper()} generator, {spec}"
            variants.append((name, generator, steps, extra))
    ratios: dict[str, list[float]] = {name: [] for name, *_ in variants}
    rates: dict[str, list[float]] = {"A2C (shaped reward)": [], **{n: [] for n in ratios}}
    with tempfile.TemporaryDirectory() as tmp:
        data = RecordingDataset(SAMPLE, cache_dir=Path(tmp) / "cache")
        for r in range(args.rounds):  # A2C, then each variant, again each round
            run = TimedRun(Path(tmp) / f"a2c-{r}")
            a2c_cfg = a2c.A2CConfig(steps=args.steps, num_envs=args.envs, save_every=10**9)
            a2c.train(a2c_cfg, run, cpu)
            base = rate(run)
            rates["A2C (shaped reward)"].append(base)
            for i, (name, generator, steps, extra) in enumerate(variants):
                run = TimedRun(Path(tmp) / f"gail-{i}-{r}")
                cfg = gail.GAILConfig(
                    steps=steps,
                    generator=generator,
                    num_envs=args.envs,
                    save_every=10**9,
                    val_every=10**9,
                    val_max_steps=1,  # the last update's validation pass is not training
                    **extra,
                )
                gail.train(cfg, data, run, cpu)
                rates[name].append(rate(run))
                ratios[name].append(rate(run) / base)
            print(
                f"round {r + 1}: A2C {base:,.0f} steps/s, "
                + ", ".join(f"{ratios[n][-1]:.3f}" for n in ratios),
                flush=True,
            )
    print(
        f"\n{args.envs} envs x 20 steps per update, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, "
        f"{args.rounds} interleaved rounds (median)\n"
    )
    print("| variant | agent steps/s | ratio to A2C (same round) | ratios by round |")
    print("|---|---|---|---|")
    for name, rs in rates.items():
        rr = ratios.get(name, [1.0] * len(rs))
        by_round = ", ".join(f"{x:.2f}" for x in rr)
        print(
            f"| {name} | {statistics.median(rs):,.0f} | {statistics.median(rr):.2f} | {by_round} |"
        )


if __name__ == "__main__":
    main()
