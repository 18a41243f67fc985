"""The Python half of ``benchmarks/gpu_check.sh``: the speed rows and the CPU-against-device
table check, each appending its section to the check's one Markdown file.

    python benchmarks/gpu_check.py speed --device cuda --steps 10000 --envs 4 16 --md FILE
    python benchmarks/gpu_check.py compare DEVICE_RESULTS CPU_RESULTS --device cuda --md FILE

``speed``: A2C (B.3's 4 envs x 20 steps, and any other ``--envs``) and GAIL with the A2C
generator (its defaults: 3 generator batches per discriminator update) trained from scratch for
``--steps`` agent steps on the CPU and on ``--device``, interleaved in one process (CPU then
device, each env count, each round), rates from ``bench_gail``'s timed run folder (the first
update, with CUDA's start-up, is outside the timed window). Ratios are device / CPU of the same
round.

``compare``: ``invaders evaluate``'s ``table.csv`` from the same weights and seeds evaluated on
the device and on the CPU. What "match" means: statistics that play no rollout (every statistic
of the data's own row, and every row's policy likelihood, which scores the recorded episodes)
agree to ``DETERMINISTIC_RTOL`` (GPUs run convolutions in TF32 by default, so bit equality is not
expected); a statistic of a rollout row lies inside the other device's 95% bootstrap interval,
both ways (identical rollouts are likely, since actions are drawn from seeded NumPy streams,
but not guaranteed: a probability that differs in its last bits can pick another action, and
the episode then diverges). Exits 1 when anything does not match.
"""

from __future__ import annotations

import os

# Before torch is imported: spinning OpenMP threads collapse throughput on a shared machine
# (see models/__init__.py), as in bench_a2c.py.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import csv
import json
import math
import statistics
import sys
import tempfile
from pathlib import Path

from analysis.statistics import TABLE_A1

DETERMINISTIC_RTOL = 1e-2
#: Statistics compared between the two tables (their names in table.csv): Table A.1's six, the
#: action KL and the mean length.
STATISTICS = (*TABLE_A1, "action_kl", "length_mean")


def append(md: Path, lines: list[str]) -> None:
    with open(md, "a") as fh:
        fh.write("\n".join(lines) + "\n\n")


# -- speed --------------------------------------------------------------------------------------
def speed(args: argparse.Namespace) -> int:
    import torch
    from bench_gail import SAMPLE, TimedRun, rate  # beside this file

    from models import a2c, gail
    from models.common import resolve_device
    from models.data import RecordingDataset

    device = resolve_device(args.device)
    devices = [torch.device("cpu"), device]
    # keyed by (trainer, envs, 0 for the CPU baseline / 1 for the device): in a dry run both
    # are the CPU
    rates: dict[tuple[str, int, int], list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        data = RecordingDataset(SAMPLE, cache_dir=Path(tmp) / "cache")
        for r in range(args.rounds):
            for envs in args.envs:
                for leg, dev in enumerate(devices):
                    run = TimedRun(Path(tmp) / f"a2c-{r}-{envs}-{leg}")
                    cfg = a2c.A2CConfig(steps=args.steps, num_envs=envs, save_every=10**9)
                    a2c.train(cfg, run, dev)
                    rates.setdefault(("A2C", envs, leg), []).append(rate(run))
                    run = TimedRun(Path(tmp) / f"gail-{r}-{envs}-{leg}")
                    cfg = gail.GAILConfig(
                        steps=args.steps,
                        num_envs=envs,
                        save_every=10**9,
                        val_every=10**9,
                        val_max_steps=1,
                    )
                    gail.train(cfg, data, run, dev)
                    rates.setdefault(("GAIL", envs, leg), []).append(rate(run))
                    print(
                        f"round {r + 1}, {envs} envs, {dev}: A2C "
                        f"{rates[('A2C', envs, leg)][-1]:,.0f}, GAIL "
                        f"{rates[('GAIL', envs, leg)][-1]:,.0f} steps/s",
                        flush=True,
                    )
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu (dry run)"
    lines = [
        "## Training speed: agent steps per second, CPU against the device",
        "",
        f"`python benchmarks/gpu_check.py speed --device {args.device} --steps {args.steps} "
        f"--envs {' '.join(map(str, args.envs))} --rounds {args.rounds}`: each run trains from "
        f"scratch for {args.steps:,} agent steps (20 steps per env per update), CPU and device "
        f"interleaved in one process; device: {name}; CPU: {torch.get_num_threads()} torch "
        f"threads; torch {torch.__version__}; median of {args.rounds} round(s).",
        "",
        "| trainer | envs | CPU steps/s | device steps/s | device / CPU (by round) |",
        "|---|---|---|---|---|",
    ]
    out = {}
    for trainer in ("A2C", "GAIL"):
        for envs in args.envs:
            cpu, dev = rates[(trainer, envs, 0)], rates[(trainer, envs, 1)]
            ratios = [d / c for d, c in zip(dev, cpu, strict=True)]
            label = "GAIL (A2C generator, g 3, d 1)" if trainer == "GAIL" else "A2C"
            lines.append(
                f"| {label} | {envs} | {statistics.median(cpu):,.0f} | "
                f"{statistics.median(dev):,.0f} | " + ", ".join(f"{x:.2f}" for x in ratios) + " |"
            )
            out[f"{trainer}-{envs}"] = {"cpu": cpu, "device": dev}
    append(args.md, lines)
    (args.md.parent / "speed.json").write_text(json.dumps(out, indent=2) + "\n")
    return 0


# -- compare ------------------------------------------------------------------------------------
def read_rows(results: Path) -> dict[str, dict[str, str]]:
    from collector.errors import InvadersError

    path = results / "table.csv"
    if not path.is_file():
        raise InvadersError(f"{path} does not exist: run invaders evaluate into {results} first")
    with open(path, newline="") as fh:
        return {r["name"]: r for r in csv.DictReader(fh)}


def _num(text: str | None) -> float | None:
    if text in (None, ""):
        return None
    return float(text)


def match_rows(
    device_rows: dict[str, dict[str, str]], cpu_rows: dict[str, dict[str, str]]
) -> list[dict]:
    """One check per (row, statistic) present in both tables: ``{row, statistic, device, cpu,
    rule, ok}`` (see the module's docstring for the rules)."""
    from collector.errors import InvadersError

    if set(device_rows) != set(cpu_rows):
        raise InvadersError(
            f"the tables hold other rows: {sorted(device_rows)} against {sorted(cpu_rows)}"
        )
    checks = []
    for name, d in device_rows.items():
        c = cpu_rows[name]
        reference = d.get("row", "") == ""
        for stat in STATISTICS:
            dv, cv = _num(d.get(stat)), _num(c.get(stat))
            if dv is None and cv is None:
                continue
            if dv is None or cv is None:
                checks.append(
                    dict(row=name, statistic=stat, device=dv, cpu=cv, rule="both given", ok=False)
                )
                continue
            if reference or stat == "policy_likelihood":
                ok = math.isclose(dv, cv, rel_tol=DETERMINISTIC_RTOL, abs_tol=1e-6)
                rule = f"equal to {DETERMINISTIC_RTOL:g} relative (no rollout)"
            else:
                lo_c, hi_c = _num(c.get(f"{stat}_low")), _num(c.get(f"{stat}_high"))
                lo_d, hi_d = _num(d.get(f"{stat}_low")), _num(d.get(f"{stat}_high"))
                if None in (lo_c, hi_c, lo_d, hi_d):
                    ok, rule = False, "needs both 95% intervals"
                else:
                    ok = lo_c <= dv <= hi_c and lo_d <= cv <= hi_d
                    rule = "inside the other's 95% interval, both ways"
            checks.append(dict(row=name, statistic=stat, device=dv, cpu=cv, rule=rule, ok=ok))
    return checks


def compare(args: argparse.Namespace) -> int:
    from collector.errors import InvadersError

    try:
        device_rows, cpu_rows = read_rows(args.device_results), read_rows(args.cpu_results)
        checks = match_rows(device_rows, cpu_rows)
    except InvadersError as e:
        print(f"gpu_check compare: {e}", file=sys.stderr)
        return 2
    identical = [
        n
        for n, d in device_rows.items()
        if d.get("row", "") != ""
        and all(d.get(k) == cpu_rows[n].get(k) for k in ("episode_score", "length_mean"))
    ]
    bad = [c for c in checks if not c["ok"]]
    lines = [
        f"## Tables: the same weights evaluated on {args.device} and on the CPU",
        "",
        f"`{args.device_results}/table.csv` against `{args.cpu_results}/table.csv`. Match: no-"
        f"rollout statistics (the data's own row; every row's policy likelihood) equal to "
        f"{DETERMINISTIC_RTOL:g} relative; rollout statistics inside the other device's 95% "
        "bootstrap interval, both ways. Rollout rows with the same mean score and length on "
        f"both (likely identical rollouts, not required): {len(identical)} of "
        f"{sum(1 for d in device_rows.values() if d.get('row', '') != '')}"
        + (f" ({', '.join(identical)})" if identical else "")
        + ".",
        "",
        f"**{'MATCH' if not bad else 'MISMATCH'}**: {len(checks) - len(bad)} of {len(checks)} "
        "checks pass.",
        "",
        "| row | statistic | device | CPU | rule | ok |",
        "|---|---|---|---|---|---|",
    ]
    for c in checks:
        lines.append(
            f"| {c['row']} | {c['statistic']} | {c['device']:.6g} | {c['cpu']:.6g} | "
            f"{c['rule']} | {'yes' if c['ok'] else '**no**'} |"
            if c["device"] is not None and c["cpu"] is not None
            else f"| {c['row']} | {c['statistic']} | {c['device']} | {c['cpu']} | {c['rule']} "
            "| **no** |"
        )
    append(args.md, lines)
    return 1 if bad else 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("speed", help="A2C and GAIL steps/s on the CPU and the device")
    s.add_argument("--device", required=True, help="cuda, or cpu for a dry run")
    s.add_argument("--steps", type=int, default=10_000, help="agent steps per run")
    s.add_argument("--envs", type=int, nargs="+", default=[4, 16], help="env counts")
    s.add_argument("--rounds", type=int, default=1)
    s.add_argument("--md", type=Path, required=True, help="the Markdown file to append to")
    c = sub.add_parser("compare", help="the device's table against the CPU's")
    c.add_argument("device_results", type=Path)
    c.add_argument("cpu_results", type=Path)
    c.add_argument("--device", required=True)
    c.add_argument("--md", type=Path, required=True)
    args = ap.parse_args(argv)
    if args.cmd == "speed" and (args.steps < 1 or args.rounds < 1 or min(args.envs) < 1):
        ap.error("--steps, --rounds and --envs must be at least 1")
    return speed(args) if args.cmd == "speed" else compare(args)


if __name__ == "__main__":
    sys.exit(main())
