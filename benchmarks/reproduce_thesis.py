"""Reproduce the thesis's chapter 5 experiments (Table 5.1, Table A.1, figures 5.5-5.10) with
one resumable command, on any recordings folder.

    python benchmarks/reproduce_thesis.py --out runs/thesis [--data DIR] [--scale smoke|mid|full]
        [--jobs 2] [--threads N]
        [--source S ...] [--player P ...] [--a2c-steps N] [--gail-steps N] [--trpo-steps N]
        [--episodes K] [--device auto]

Without ``--data`` it records the SYNTHETIC 12-participant cohort (``invaders cohort``) into
``OUT/cohort`` and uses it; with ``--data`` it takes any recordings folder unchanged (an imported
human dataset, say, with ``--source human``). The stages, each the project's own command run as
a subprocess, are:

1. ``cohort``   the synthetic cohort (only without ``--data``)
2. ``a2c``      A2C on the shaped reward (thesis B.3)
3. ``disc``     the hybrid's discriminator (5.4.1, B.4), trained in chunks of iterations until
               its balanced held-out accuracy (held-out data episodes, held-out agent pairs) has
               not improved for ``patience`` chunks; the best chunk's checkpoint is copied to
               ``OUT/disc-best`` (early stopping on held-out accuracy: not from the thesis,
               which stopped at 30,000 iterations, fig. 5.4)
4. ``gail-a2c``, ``gail-trpo``, ``gail-beta<B>``  GAIL with the A2C and TRPO generators, and the
               mixed reward ``r + beta R`` (5.3) at several beta
5. ``evaluate`` the chapter 4 statistics for all of them, the data itself, and the eq. 5.1
               hybrid at 51 lambdas (0..2), ``--episodes`` rollouts per row
6. ``report``   ``OUT/report.md``: this run's Table 5.1 and A.1 beside the thesis's, whether each
               of the thesis's six findings holds (with 95% intervals), the participants against
               each other, and the stages' wall times with the projected full-run time

Every stage is skipped when ``OUT/stages.json`` says it finished with the same parameters, and
continued with ``--resume`` when it was interrupted, so rerunning the same command after a
Ctrl-C (which the running command gets too, and saves on) or a crash picks up where it
stopped. ``--scale smoke`` runs tiny budgets (minutes) to prove the pipeline; ``--scale mid``
is the largest run that fits one working session (about 2.5 h on a 2-core CPU with ``--jobs
2``: A2C at 2M steps, GAIL at a tenth of the thesis's budget); ``--scale full`` (the default) is
the real experiment (17-20 hours on an idle 2-core CPU; ``report.md`` and
``benchmarks/RESULTS.md`` give the projection). ``--jobs 2`` trains the GAIL runs beside the A2C
agent and its discriminator (two lanes, the cores shared between them).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

# The thesis's numbers, copied from its text (5.5.1 Table 5.1 and appendix A, Table A.1). Scores
# there are the shaped return of B.1 (+1 per alien, -5 per life), lengths agent steps.
THESIS_TABLE_5_1 = {  # name: (mean episode score, mean episode length)
    "Human": (4.67, 902.03),
    "A2C-GAIL": (-11.90, 426.30),
    "A2C": (33.20, 1093.80),
}
# name: (policy likelihood, reward Z-score, episode score, length Z-score, disc. reward, pair KL)
THESIS_TABLE_A_1 = {
    "a2c_model": (-4.77972, 2.8165, 33.2, 1.11483, 0.00231342, 2.73048),
    "hybrid_lam_0.000": (-1.74375, 1.17135, -7.2, 1.40722, 5.08242, 2.15605),
    "hybrid_lam_0.080": (-1.74738, 1.40496, 7.3, 1.50127, 4.49132, 2.40947),
    "hybrid_lam_0.160": (-1.74654, 0.983802, 0.3, 1.37512, 5.25002, 2.42748),
    "hybrid_lam_0.240": (-1.74808, 0.96406, 1.7, 1.00492, 5.77154, 2.46312),
    "hybrid_lam_0.320": (-1.75107, 1.30296, 3.6, 1.5151, 5.52948, 2.43462),
    "hybrid_lam_0.400": (-1.75161, 1.24374, 7.4, 1.1255, 3.30222, 2.55552),
    "hybrid_lam_0.480": (-1.75379, 1.67477, 5.1, 1.63675, 5.30675, 2.58446),
    "hybrid_lam_0.560": (-1.75422, 1.10883, -3.5, 1.62437, 6.79383, 2.5816),
    "hybrid_lam_0.640": (-1.75532, 1.24045, 0.9, 1.25135, 5.35763, 2.48657),
    "hybrid_lam_0.720": (-1.75595, 1.30625, 0.5, 1.40203, 5.74207, 2.56655),
    "hybrid_lam_0.800": (-1.75678, 1.52341, 7.7, 1.35337, 4.93273, 2.55758),
    "hybrid_lam_0.880": (-1.75645, 1.39838, 9.3, 1.06414, 3.90177, 2.56226),
    "hybrid_lam_0.960": (-1.75798, 1.80967, -0.4, 1.96943, 6.72612, 2.62607),
    "hybrid_lam_1.040": (-1.76117, 1.49709, 11.1, 1.11653, 4.04588, 2.63288),
    "hybrid_lam_1.120": (-1.76129, 1.67148, 5.4, 1.62123, 5.56308, 2.64164),
    "hybrid_lam_1.200": (-1.76267, 1.53986, 9, 1.25444, 4.99194, 2.56275),
    "hybrid_lam_1.280": (-1.76331, 1.37864, 9.7, 0.96417, 3.95315, 2.56961),
    "hybrid_lam_1.360": (-1.76665, 1.38851, 11, 1.09552, 3.66257, 2.59049),
    "hybrid_lam_1.440": (-1.7672, 1.08909, 5.9, 1.03313, 4.98112, 2.6813),
    "hybrid_lam_1.520": (-1.76558, 1.07593, -2.9, 1.28827, 6.13521, 2.72655),
    "hybrid_lam_1.600": (-1.76628, 1.41154, 13.5, 0.983147, 3.72604, 2.66811),
    "hybrid_lam_1.680": (-1.76908, 1.03645, -2.3, 1.42926, 6.15837, 2.65395),
    "hybrid_lam_1.760": (-1.77003, 1.70438, 4, 1.75981, 6.18236, 2.67785),
    "hybrid_lam_1.840": (-1.77242, 1.14503, -0.8, 1.3286, 5.41162, 2.70298),
    "hybrid_lam_1.920": (-1.77244, 1.1549, -1.7, 1.22862, 6.2183, 2.76307),
    "hybrid_lam_2.000": (-1.77269, 1.80309, 6.2, 1.7157, 4.88072, 2.59342),
}
THESIS_BUDGETS = "GAIL and mixed-reward runs ~2.5M steps each (5.5.2); discriminator 30,000 "
THESIS_BUDGETS += "iterations (fig. 5.4); the A2C budget is not stated (trained on a GPU, B.3)"


@dataclass(frozen=True)
class Scale:
    a2c_steps: int
    a2c_envs: int
    gail_steps: int
    trpo_steps: int
    betas: tuple[float, ...]
    disc_chunk: int  # iterations between held-out checks of the early stopping
    disc_max: int
    disc_patience: int  # chunks without improvement before stopping
    disc_val_every: int
    disc_save_every: int
    lambdas: str
    episodes: int
    envs: int
    max_frames: int | None  # truncate the cohort's (and so every rollout's) episodes
    cohort_frames: bool


SCALES = {
    "full": Scale(
        a2c_steps=2_000_000,
        a2c_envs=16,
        gail_steps=2_500_000,  # 5.5.2: "around 2.5 x 10^6 timesteps each"
        trpo_steps=1_000_000,  # not stated for the human data; TRPO runs at 0.1x A2C here
        betas=(0.01, 0.05, 0.1, 0.5, 1.0),  # 5.5.2 (its list repeats 0.01)
        disc_chunk=2_000,
        disc_max=30_000,
        disc_patience=3,
        disc_val_every=100,
        disc_save_every=500,
        lambdas="0:2:51",
        episodes=10,
        envs=8,
        max_frames=None,
        cohort_frames=True,
    ),
    # The largest run that finishes in one working session (about 2.5 h) on a 2-core CPU with
    # --jobs 2: A2C at the floor of 2M steps, the discriminator in chunks of 500
    # iterations, GAIL at a tenth and TRPO-GAIL at an eightieth of the thesis's 2.5M steps, and
    # two of its five betas. Findings that need the GAIL budgets are weaker here than in full.
    "mid": Scale(
        a2c_steps=2_000_000,
        a2c_envs=16,
        gail_steps=250_000,
        trpo_steps=30_000,
        betas=(0.1, 1.0),
        disc_chunk=500,
        disc_max=4_000,
        disc_patience=2,
        disc_val_every=50,
        disc_save_every=250,
        lambdas="0:2:51",
        episodes=10,
        envs=8,
        max_frames=None,
        cohort_frames=True,
    ),
    "smoke": Scale(
        a2c_steps=1_600,
        a2c_envs=4,
        gail_steps=480,
        trpo_steps=240,
        betas=(0.1, 1.0),
        disc_chunk=10,
        disc_max=30,
        disc_patience=1,
        disc_val_every=5,
        disc_save_every=5,
        lambdas="0:2:3",
        episodes=2,
        envs=2,
        max_frames=400,
        cohort_frames=False,
    ),
}


# -- stages -------------------------------------------------------------------------------------
class Pipeline:
    def __init__(self, out: Path, scale: Scale, args: argparse.Namespace):
        self.out, self.scale, self.args = out, scale, args
        self.state_path = out / "stages.json"
        self.state = json.loads(self.state_path.read_text()) if self.state_path.exists() else {}
        # --jobs 2 runs two lanes of stages from two threads: one lock for the state and its
        # file, and the lanes still at work share the CPU's cores between their children
        self.lock = threading.RLock()
        self.lanes = 1

    def save(self) -> None:
        with self.lock:
            tmp = self.state_path.with_suffix(".tmp")
            tmp.write_text(json.dumps(self.state, indent=2) + "\n")
            tmp.replace(self.state_path)

    def torch_threads(self) -> int:
        """A child's torch threads: the CPU's cores shared among the lanes still at work (so
        the discriminator's chunks get every core once the GAIL lane has finished)."""
        cores = self.args.threads or os.cpu_count() or 1
        return max(1, cores // max(1, self.lanes))

    def lane(self, stages):
        """Run ``stages()`` as one of the lanes at work; returns what it returns."""
        try:
            return stages()
        finally:
            with self.lock:
                self.lanes -= 1

    def done(self, name: str, params: dict) -> bool:
        entry = self.state.get(name, {})
        return bool(entry.get("done")) and entry.get("params") == params

    def invaders(self, name: str, params: dict, argv: list[str]) -> None:
        """Run ``invaders ARGV`` as stage ``name``; wall time accumulates over resumes."""
        with self.lock:
            entry = self.state.setdefault(name, {"wall_s": 0.0})
            entry.update(params=params, done=False)
            self.save()
            threads = self.torch_threads()
        print(f"[{name}] invaders {' '.join(argv)} ({threads} torch threads)", flush=True)
        env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
        env["OMP_NUM_THREADS"] = str(threads)
        start = time.monotonic()
        child = subprocess.Popen([sys.executable, "-m", "invaders", *argv], env=env)
        try:
            code = child.wait()
        except KeyboardInterrupt:  # the child got the Ctrl-C too: let it save and stop
            child.wait()
            raise SystemExit(
                f"\ninterrupted in stage {name}; rerun the same command to resume"
            ) from None
        finally:
            with self.lock:
                entry["wall_s"] += time.monotonic() - start
                self.save()
        if code != 0:
            raise SystemExit(f"stage {name} failed (exit {code}); rerun the same command to resume")
        entry["done"] = True
        self.save()

    def skip(self, name: str) -> None:
        print(f"[{name}] done already ({self.state[name]['wall_s']:.0f} s); skipped", flush=True)


def run_flags(run: Path) -> list[str]:
    """``--resume`` for a run with a checkpoint, ``--overwrite`` for one killed before its first."""
    if (run / "checkpoint.pt").exists():
        return ["--resume"]
    return ["--overwrite"] if run.exists() else []


def data_flags(args: argparse.Namespace, data: Path) -> list[str]:
    flags = ["--data", str(data)]
    if args.source:
        flags += ["--source", *args.source]
    if args.player:
        flags += ["--player", *args.player]
    return flags


def env_flags(data: Path) -> list[str]:
    """``train a2c``'s environment flags for the environment the data were recorded in, so the
    A2C agent trains, plays and is compared in the data's MDP (evaluate refuses another)."""
    from collector.recording import Recording, find_recordings

    files, _ = find_recordings(data)
    if not files:
        return []
    with Recording(files[0]) as rec:
        cfg = rec.env_config
    return [
        "--sticky",
        str(cfg.repeat_action_probability),
        "--max-frames",
        str(cfg.max_episode_frames),
    ]


def stage_cohort(p: Pipeline) -> Path:
    data = p.out / "cohort"
    params = {"max_frames": p.scale.max_frames, "frames": p.scale.cohort_frames}
    if p.done("cohort", params):
        p.skip("cohort")
        return data
    argv = ["cohort", "--out", str(data)]
    if any(data.glob("*/*.h5")):
        argv.append("--resume")
    if not p.scale.cohort_frames:
        argv.append("--no-frames")
    if p.scale.max_frames:
        argv += ["--max-frames", str(p.scale.max_frames)]
    p.invaders("cohort", params, argv)
    return data


def stage_train(p: Pipeline, name: str, algorithm: str, length: int, extra: list[str]) -> Path:
    run = p.out / name
    params = {"length": length, "extra": extra}
    if p.done(name, params):
        p.skip(name)
        return run
    resume = run_flags(run)
    flag = "--iterations" if algorithm == "discriminator" else "--steps"
    argv = ["train", algorithm, "--out", str(run), flag, str(length), "--device", p.args.device]
    # --resume takes the run's own config; only the length may be given again
    argv += resume + ([] if resume == ["--resume"] else extra)
    p.invaders(name, params, argv)
    return run


def read_metrics(run: Path) -> list[dict[str, str]]:
    with open(run / "metrics.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def held_out_accuracy(rows: list[dict[str, str]], upto: int, since: int) -> float | None:
    """Balanced held-out accuracy (mean of data and fresh-agent accuracy) over the validation
    rows logged in iterations ``(since, upto]``."""
    vals = []
    for r in rows:
        it = int(r["steps"])
        if since < it <= upto and r.get("val_acc_agent"):
            agent = float(r["val_acc_agent"])
            data = float(r["val_acc_data"]) if r.get("val_acc_data") else agent
            vals.append((agent + data) / 2)
    return float(np.mean(vals)) if vals else None


def stage_discriminator(p: Pipeline, a2c: Path, data: list[str]) -> Path:
    """Chunks of iterations until the held-out accuracy stops improving (see the docstring)."""
    s = p.scale
    best_dir, run = p.out / "disc-best", p.out / "disc"
    params = {
        "chunk": s.disc_chunk,
        "max": s.disc_max,
        "patience": s.disc_patience,
        "data": data,
    }
    if p.done("disc", params):
        p.skip("disc")
        return best_dir
    sel_path = p.out / "disc-selection.json"
    sel = json.loads(sel_path.read_text()) if sel_path.exists() else {"history": []}
    best, stale = -1.0, 0
    for h in sel["history"]:  # replay the stopping rule over the chunks already done
        if h["improved"]:
            best, stale = h["accuracy"], 0
        else:
            stale += 1
    it = sel["history"][-1]["iterations"] if sel["history"] else 0
    entry = p.state.setdefault("disc", {"wall_s": 0.0})
    while it < s.disc_max and stale < s.disc_patience:
        target = min(it + s.disc_chunk, s.disc_max)
        extra = [
            *data,
            "--val-every",
            str(s.disc_val_every),
            "--save-every",
            str(s.disc_save_every),
        ]
        resume = run_flags(run)
        argv = ["train", "discriminator", "--out", str(run), "--iterations", str(target)]
        argv += ["--agent", str(a2c), "--device", p.args.device, *resume]
        if resume != ["--resume"]:
            argv += extra
        wall = entry["wall_s"]
        p.invaders("disc", params, argv)  # marks it done; undone below until the stop
        entry = p.state["disc"]
        acc = held_out_accuracy(read_metrics(run), target, it)
        improved = acc is not None and acc > best + 0.002
        if improved:
            best = acc
            best_dir.mkdir(exist_ok=True)
            for f in ("checkpoint.pt", "config.json", "data.json"):
                if (run / f).exists():
                    shutil.copy2(run / f, best_dir / f)
        stale = 0 if improved else stale + 1
        sel["history"].append(
            {
                "iterations": target,
                "accuracy": acc,
                "improved": improved,
                "wall_s": entry["wall_s"] - wall,
            }
        )
        sel["best"] = max(sel["history"], key=lambda h: h["accuracy"] or -1)
        sel_path.write_text(json.dumps(sel, indent=2) + "\n")
        print(
            f"[disc] {target} iterations: held-out accuracy {fmt(acc)}"
            f"{' (best so far)' if improved else ''}",
            flush=True,
        )
        it = target
        entry["done"] = False
        p.save()
    entry["done"] = True
    p.save()
    return best_dir


def stage_evaluate(p: Pipeline, data: list[str], agents: list[Path], hybrid: tuple[Path, Path]):
    s = p.scale
    results = p.out / "results"
    params = {"agents": [str(a) for a in agents], "lambdas": s.lambdas, "episodes": s.episodes}
    if p.done("evaluate", params):
        p.skip("evaluate")
        return results
    if (results / "evaluate.json").exists():
        argv = ["evaluate", "--out", str(results), "--resume", "--device", p.args.device]
    else:
        argv = ["evaluate", *data]
        for a in agents:
            argv += ["--agent", str(a)]
        argv += ["--hybrid", str(hybrid[0]), str(hybrid[1]), "--lambdas", s.lambdas]
        argv += ["--episodes", str(s.episodes), "--envs", str(s.envs), "--out", str(results)]
        argv += ["--device", p.args.device] + (["--overwrite"] if results.exists() else [])
    p.invaders("evaluate", params, argv)
    return results


# -- the report ---------------------------------------------------------------------------------
def read_table(results: Path) -> dict[str, dict]:
    """``invaders evaluate``'s ``table.csv`` by row name, the reference row (the data itself,
    named after its sources) as ``human``. ``shaped_score_mean/std`` are its shaped episode
    score (``episode_score``, B.1), and ``ci`` holds its 95% bootstrap intervals by column."""
    rows = {}
    with open(results / "table.csv", newline="") as fh:
        for raw in csv.DictReader(fh):
            r = {k: _num(v) for k, v in raw.items()}
            r["shaped_score_mean"], r["shaped_score_std"] = (
                r["episode_score"],
                r["episode_score_std"],
            )
            r["ci"] = {
                k[: -len("_low")]: (r[k], r[k[: -len("_low")] + "_high"])
                for k in raw
                if k.endswith("_low") and r[k] is not None
            }
            rows["human" if r["row"] is None else str(r["name"])] = r
    return rows


def _num(v: str) -> float | str | None:
    if v == "":
        return None
    try:
        return float(v)
    except ValueError:
        return v


def interval(row: dict, key: str) -> tuple[float, float]:
    """95% interval of the mean ``key`` (``score``: the shaped score, or ``length``): the
    table's bootstrap interval, or a normal one from its standard deviation."""
    table_column = {"score": "episode_score", "length": "length_mean"}[key]
    if table_column in row.get("ci", {}):
        return row["ci"][table_column]
    col = "shaped_score" if key == "score" else key
    mean, sd, n = row[f"{col}_mean"], row[f"{col}_std"], max(row["episodes"], 1)
    half = 1.96 * sd * math.sqrt(n / max(n - 1, 1)) / math.sqrt(n)  # ddof=1 from ddof=0
    return mean - half, mean + half


def ranks(x) -> np.ndarray:
    """Ranks from 0, ties sharing their mean rank."""
    x = np.asarray(x, dtype=np.float64)
    order = np.argsort(x, kind="stable")
    r = np.empty(len(x))
    r[order] = np.arange(len(x))
    for v in np.unique(x):
        tied = x == v
        r[tied] = r[tied].mean()
    return r


def spearman(x, y) -> float:
    """Spearman's rank correlation (0 when either side is constant)."""
    rx, ry = ranks(x), ranks(y)
    if np.std(rx) == 0 or np.std(ry) == 0:
        return 0.0
    return float(np.corrcoef(rx, ry)[0, 1])


def fmt_ci(ci: tuple[float, float]) -> str:
    return f"[{ci[0]:.1f}, {ci[1]:.1f}]"


def ci_of(row: dict, column: str, digits: int = 3) -> str:
    """`` [low, high]``: the table's 95% bootstrap interval of ``column``, if it has one."""
    ci = row.get("ci", {}).get(column)
    return f" [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]" if ci else ""


def findings(rows: dict, betas: tuple[float, ...]) -> list[tuple[str, str, str]]:
    """``(finding, verdict, evidence)`` for the thesis's six findings (issue 15)."""
    human = rows["human"]
    h_score, h_len = human["shaped_score_mean"], human["length_mean"]
    a2c, gail = rows["a2c"], rows["gail-a2c"]
    hyb = sorted((r for r in rows.values() if r["lam"] is not None), key=lambda r: r["lam"])
    lams = np.array([r["lam"] for r in hyb])
    out = []

    a2c_ci, gail_ci = interval(a2c, "score"), interval(gail, "score")
    trpo_ci = interval(rows["gail-trpo"], "score")
    ok = a2c_ci[0] > h_score and gail_ci[1] < h_score
    out.append(
        (
            "1. A2C is superhuman and GAIL sub-human on score",
            "holds" if ok else "does not hold",
            f"human {h_score:.2f}; A2C {fmt_ci(a2c_ci)}; A2C-GAIL {fmt_ci(gail_ci)} "
            f"(TRPO-GAIL {fmt_ci(trpo_ci)}); shaped score, 95% intervals",
        )
    )

    mixed = [(b, rows[f"gail-beta{b:g}"]) for b in betas]
    scores = [r["shaped_score_mean"] for _, r in mixed]
    rho = spearman([b for b, _ in mixed], scores)
    below = all(interval(r, "score")[1] < h_score for _, r in mixed)
    ok = rho > 0 and scores[-1] > gail["shaped_score_mean"] and below
    out.append(
        (
            "2. higher beta raises GAIL's score without reaching the human level",
            "holds" if ok else "does not hold",
            f"Spearman(beta, score) {rho:+.2f}; "
            + "; ".join(f"beta {b:g} {fmt_ci(interval(r, 'score'))}" for b, r in mixed)
            + f"; GAIL {gail['shaped_score_mean']:.1f}; human {h_score:.2f}",
        )
    )

    ll = np.array([r["policy_likelihood"] for r in hyb])
    worst = hyb[int(np.argmin(ll))]
    gap = ll.min() - a2c["policy_likelihood"]
    slope = float(np.polyfit(lams, ll, 1)[0]) if len(hyb) > 1 else 0.0
    drop = ll[0] - ll[-1]
    ok = gap > 1.0 and slope < 0 and drop < 0.5 * gap
    out.append(
        (
            "3. hybrids' policy likelihood is far above A2C's and falls slowly with lambda",
            "holds" if ok else "does not hold",
            f"hybrids {ll.min():.3f}{ci_of(worst, 'policy_likelihood')} (lowest, lambda "
            f"{worst['lam']:.2f}) to {ll.max():.3f} vs A2C {a2c['policy_likelihood']:.3f}"
            f"{ci_of(a2c, 'policy_likelihood')} "
            f"(gap {gap:.2f} nats); slope {slope:+.3f} per unit lambda, drop {drop:.3f} over the "
            f"sweep (thesis: -1.744 -> -1.773, A2C -4.780)",
        )
    )

    centred = [
        r["lam"]
        for r in hyb
        if interval(r, "score")[0] <= h_score <= interval(r, "score")[1]
        and interval(r, "length")[0] <= h_len <= interval(r, "length")[1]
    ]
    ok = len(centred) >= max(2, len(hyb) // 10)
    out.append(
        (
            "4. for a range of lambda the hybrids' score and length are centred on the human level",
            "holds" if ok else "does not hold",
            f"{len(centred)} of {len(hyb)} lambdas have the human mean score ({h_score:.2f}) and "
            f"length ({h_len:.0f}) inside both 95% intervals"
            + (f": lambda {', '.join(f'{x:.2f}' for x in centred[:12])}" if centred else ""),
        )
    )

    kl = np.array([r["action_pair_kl"] for r in hyb])
    below = float(np.mean(kl < a2c["action_pair_kl"]))
    rho = spearman(lams, kl)
    ok = below >= 0.75 and rho > 0
    out.append(
        (
            "5. hybrids' action-pair KL is below A2C's and rises with lambda",
            "holds" if ok else "does not hold",
            f"{100 * below:.0f}% of lambdas below A2C's {a2c['action_pair_kl']:.3f}"
            f"{ci_of(a2c, 'action_pair_kl')} "
            f"(hybrids {kl.min():.3f}..{kl.max():.3f}); Spearman(lambda, KL) {rho:+.2f}",
        )
    )

    dr = np.array([r["discriminator_reward"] for r in hyb])
    middle = hyb[int(np.argsort(dr)[len(dr) // 2])]
    a2c_dr = a2c["discriminator_reward"]
    ok = float(np.median(dr)) > max(10 * a2c_dr, a2c_dr + 1.0)
    out.append(
        (
            "6. the discriminator reward of hybrids is far above A2C's",
            "holds" if ok else "does not hold",
            f"hybrids median {np.median(dr):.3f} (lambda {middle['lam']:.2f}: "
            f"{middle['discriminator_reward']:.3f}{ci_of(middle, 'discriminator_reward')}; range "
            f"{dr.min():.3f}..{dr.max():.3f}) vs A2C {a2c_dr:.4f}"
            f"{ci_of(a2c, 'discriminator_reward', 4)}; the data itself "
            f"{human['discriminator_reward']:.3f} "
            f"(thesis: 3.3-6.8 vs 0.0023)",
        )
    )
    return out


def selected_episodes(data: Path, args: argparse.Namespace) -> dict[tuple[str, str], list]:
    """``{(source, player): [EpisodeSummary]}`` of the recordings ``--source/--player`` select
    (the same rule as the training and evaluation commands)."""
    from analysis import statistics as st
    from collector.recording import Recording, find_recordings

    out: dict[tuple[str, str], list] = {}
    for path in find_recordings(data)[0]:
        with Recording(path) as rec:
            if args.player and rec.player not in args.player:
                continue
            if args.source and not any(
                rec.source == s or rec.source.startswith(f"{s}:") for s in args.source
            ):
                continue
            out.setdefault((rec.source, rec.player), []).extend(
                st.summarise(e) for e in rec if e.agent_steps > 0
            )
    return out


def participants_table(data: Path, args: argparse.Namespace) -> list[str]:
    """Each participant against the others: do they differ the way people do?"""
    from analysis import statistics as st

    by_player: dict[str, list] = {}
    for (_, player), episodes in selected_episodes(data, args).items():
        by_player.setdefault(player, []).extend(episodes)
    if len(by_player) < 2:
        return []
    lines = [
        "| participant | episodes | shaped score | length | reward Z | length Z | action KL "
        "| action-pair KL |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for player, eps in sorted(by_player.items()):
        rest = [e for p, es in by_player.items() if p != player for e in es]
        m = st.moments(eps)
        lines.append(
            f"| {player} | {len(eps)} | {m['shaped_score_mean']:.1f} ± {m['shaped_score_std']:.1f}"
            f" | {m['length_mean']:.0f} ± {m['length_std']:.0f}"
            f" | {st.reward_score(eps, rest, shaped=True):.2f}"
            f" | {st.length_score(eps, rest):.2f} | {st.action_kl(eps, rest):.3f}"
            f" | {st.action_pair_kl(eps, rest):.3f} |"
        )
    every = [e for es in by_player.values() for e in es]
    m = st.moments(every)
    lines.append(
        f"| all | {len(every)} | {m['shaped_score_mean']:.1f} ± {m['shaped_score_std']:.1f} | "
        f"{m['length_mean']:.0f} ± {m['length_std']:.0f} | | | | |"
    )
    return lines


def fmt(v, digits=3) -> str:
    return "" if v is None else f"{v:.{digits}f}"


def write_report(p: Pipeline, data: Path, results: Path) -> Path:
    rows = read_table(results)
    s = p.scale
    lines = [f"# Reproducing the thesis: {p.args.scale} scale", ""]
    sources = sorted({source for source, _ in selected_episodes(data, p.args)})
    scripted = [x for x in sources if not x.startswith("human")]
    if scripted:
        lines += [
            f"**The data is SYNTHETIC, not people** (sources {', '.join(scripted)}; "
            "`scripted:cohort` is the 12-participant cohort of `invaders cohort`, standing in "
            "for the thesis's 12 people). Nothing here is a statement about human players.",
            "",
        ]
    lines += [
        f"Data: `{data}` (sources {', '.join(sources)})"
        + (f", --source {' '.join(p.args.source)}" if p.args.source else "")
        + (f", --player {' '.join(p.args.player)}" if p.args.player else ""),
        f"Budgets: A2C {s.a2c_steps:,} steps ({s.a2c_envs} envs); GAIL {s.gail_steps:,} steps, "
        f"TRPO-GAIL {s.trpo_steps:,}; mixed reward beta {', '.join(f'{b:g}' for b in s.betas)}; "
        f"discriminator up to {s.disc_max:,} iterations in chunks of {s.disc_chunk:,}; lambdas "
        f"{s.lambdas}, {s.episodes} episodes per row. Thesis: {THESIS_BUDGETS}.",
        "",
        "Scores are the shaped return of B.1 (+1 per alien, -5 per life lost), as in the thesis's "
        "tables; lengths are agent steps. Intervals are 95% normal intervals of the mean.",
        "",
        "## Table 5.1",
        "",
        "| | thesis score | thesis length | score here [95%] | length here [95%] |",
        "|---|---|---|---|---|",
    ]
    for thesis_name, ours in (("Human", "human"), ("A2C-GAIL", "gail-a2c"), ("A2C", "a2c")):
        r = rows[ours]
        ts, tl = THESIS_TABLE_5_1[thesis_name]
        lines.append(
            f"| {thesis_name} | {ts} | {tl} | {r['shaped_score_mean']:.2f} "
            f"{fmt_ci(interval(r, 'score'))} | {r['length_mean']:.1f} "
            f"{fmt_ci(interval(r, 'length'))} |"
        )
    for name in ["gail-trpo", *[f"gail-beta{b:g}" for b in s.betas]]:
        r = rows[name]
        lines.append(
            f"| {name} (not in 5.1) | | | {r['shaped_score_mean']:.2f} "
            f"{fmt_ci(interval(r, 'score'))} | {r['length_mean']:.1f} "
            f"{fmt_ci(interval(r, 'length'))} |"
        )
    lines += [
        "",
        "## Table A.1",
        "",
        "Each cell: this run [its 95% bootstrap interval, from `invaders evaluate`] / the "
        "thesis (the thesis prints 27 of its 51 rows). The reward Z-score and the episode score "
        "are on the shaped return. `human` is the data itself.",
        "",
        "| name | policy likelihood | reward Z | episode score | length Z | disc. reward "
        "| action-pair KL |",
        "|---|---|---|---|---|---|---|",
    ]
    keys = (
        "policy_likelihood",
        "reward_score",
        "shaped_score_mean",
        "length_score",
        "discriminator_reward",
        "action_pair_kl",
    )
    for name, r in rows.items():
        thesis = THESIS_TABLE_A_1.get("a2c_model" if name == "a2c" else name)
        cells = []
        for i, k in enumerate(keys):
            digits = 1 if k == "shaped_score_mean" else 3
            ours = fmt(r[k], digits)
            ci = r.get("ci", {}).get("episode_score" if k == "shaped_score_mean" else k)
            if ci and r["row"] is not None:
                ours += f" [{fmt(ci[0], digits)}, {fmt(ci[1], digits)}]"
            cells.append(f"{ours} / {thesis[i]:g}" if thesis else ours)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "## The thesis's findings", ""]
    for finding, verdict, evidence in findings(rows, s.betas):
        lines.append(f"- **{finding}: {verdict}.** {evidence}.")
    sel_path = p.out / "disc-selection.json"
    if sel_path.exists():
        sel = json.loads(sel_path.read_text())
        lines += [
            "",
            "## Discriminator early stopping (not from the thesis)",
            "",
            "Held-out accuracy (mean of held-out data episodes and held-out agent pairs) after "
            "each chunk: "
            + ", ".join(f"{h['iterations']}: {fmt(h['accuracy'])}" for h in sel["history"])
            + f". Used: the checkpoint at {sel['best']['iterations']} iterations.",
        ]
    part = participants_table(data, p.args)
    if part:
        lines += [
            "",
            "## Participants against each other",
            "",
            "Each participant's episodes against all the others' (Z-scores divide by the "
            "others' standard deviation; KLs are D_KL(others || participant)).",
            "",
            *part,
        ]
    lines += ["", "## Wall time", "", "| stage | wall s |", "|---|---|"]
    for name, entry in p.state.items():
        if name.startswith("_"):
            continue
        lines.append(f"| {name} | {entry['wall_s']:.0f} |")
    lines += ["", *projection(p)]
    report = p.out / "report.md"
    report.write_text("\n".join(lines) + "\n")
    return report


def projection(p: Pipeline) -> list[str]:
    """Full-scale hours projected from this run's measured training rates."""
    full = SCALES["full"]

    def rate(run: str) -> float | None:
        path = p.out / run / "metrics.csv"
        if not path.exists():
            return None
        fps = [float(r["fps"]) for r in read_metrics(p.out / run) if r.get("fps")]
        return float(np.median(fps)) if fps else None

    a2c, gail, trpo = rate("a2c"), rate("gail-a2c"), rate("gail-trpo")
    disc_entry = p.state.get("disc", {})
    sel_path = p.out / "disc-selection.json"
    disc_its = (
        json.loads(sel_path.read_text())["history"][-1]["iterations"] if sel_path.exists() else 0
    )
    out = [
        "Projected full-scale time from the rates measured in this run (median fps of each "
        "run's updates; startup excluded):",
        "",
    ]
    total = 0.0
    if a2c:
        h = full.a2c_steps / a2c / 3600
        total += h
        out.append(f"- A2C {full.a2c_steps:,} steps at {a2c:.0f} steps/s: {h:.1f} h")
    if gail:
        h = full.gail_steps * (1 + len(full.betas)) / gail / 3600
        total += h
        out.append(
            f"- A2C-GAIL and {len(full.betas)} mixed-reward runs, {full.gail_steps:,} steps each "
            f"at {gail:.0f} steps/s: {h:.1f} h"
        )
    if trpo:
        h = full.trpo_steps / trpo / 3600
        total += h
        out.append(f"- TRPO-GAIL {full.trpo_steps:,} steps at {trpo:.0f} steps/s: {h:.1f} h")
    if disc_its and disc_entry.get("wall_s"):
        per_it = disc_entry["wall_s"] / disc_its  # includes startups: an upper bound
        h = full.disc_max * per_it / 3600
        total += h
        out.append(
            f"- discriminator, at most {full.disc_max:,} iterations at {1 / per_it:.1f} it/s "
            f"(startups included): {h:.1f} h"
        )
    ev = p.state.get("evaluate", {}).get("wall_s")
    if ev and (p.out / "results" / "table.csv").exists():
        rows = read_table(p.out / "results")
        steps = sum(r["length_mean"] * r["episodes"] for n, r in rows.items() if n != "human")
        per_step = ev / max(steps, 1)
        n_rows_full = 4 + len(full.betas) + 51
        human_len = rows["human"]["length_mean"]
        length = max(human_len, 900)
        h = per_step * n_rows_full * full.episodes * length / 3600
        total += h
        out.append(
            f"- evaluate, {n_rows_full} rows x {full.episodes} episodes of ~{length:.0f}"
            f" steps at {1 / per_step:.0f} agent steps/s (all costs included): {h:.1f} h"
        )
    out.append(f"- total: {total:.1f} h on this machine")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="folder for every run, the results and report")
    ap.add_argument("--data", default=None, help="recordings folder (default: the cohort)")
    ap.add_argument("--source", nargs="+", default=None, help="only these sources in --data")
    ap.add_argument("--player", nargs="+", default=None, help="only these players in --data")
    ap.add_argument("--scale", choices=sorted(SCALES), default="full")
    ap.add_argument("--a2c-steps", type=int, default=None)
    ap.add_argument("--gail-steps", type=int, default=None)
    ap.add_argument("--trpo-steps", type=int, default=None)
    ap.add_argument("--episodes", type=int, default=None, help="rollouts per evaluated row")
    ap.add_argument("--device", default="auto")
    ap.add_argument(
        "--jobs",
        type=int,
        choices=(1, 2),
        default=1,
        help="2: train the GAIL runs beside the A2C agent and its discriminator (default 1)",
    )
    ap.add_argument(
        "--threads",
        type=int,
        default=None,
        help="CPU cores shared among the running stages' torch threads (default: all)",
    )
    args = ap.parse_args(argv)
    if args.threads is not None and args.threads < 1:
        ap.error("--threads must be at least 1")
    scale = SCALES[args.scale]
    overrides = {
        k: getattr(args, k)
        for k in ("a2c_steps", "gail_steps", "trpo_steps", "episodes")
        if getattr(args, k) is not None
    }
    scale = replace(scale, **overrides)
    if scale.episodes < 2:
        ap.error("--episodes must be at least 2 (the intervals need two)")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    p = Pipeline(out, scale, args)
    p.state.setdefault("_scale", {"wall_s": 0.0})["params"] = asdict(scale)
    p.state["_scale"]["done"] = True
    start = time.monotonic()
    if args.data is not None and not Path(args.data).exists():
        raise SystemExit(f"--data {args.data} does not exist")
    data = stage_cohort(p) if args.data is None else Path(args.data)
    dflags = data_flags(args, data)
    a2c_flags = ["--num-envs", str(scale.a2c_envs), *env_flags(data)]

    def hybrid_lane() -> tuple[Path, Path]:
        a2c = stage_train(p, "a2c", "a2c", scale.a2c_steps, a2c_flags)
        return a2c, stage_discriminator(p, a2c, dflags)

    def gail_lane() -> list[Path]:
        gail = stage_train(p, "gail-a2c", "gail", scale.gail_steps, dflags)
        n = scale.gail_steps
        betas = [
            stage_train(p, f"gail-beta{b:g}", "gail", n, [*dflags, "--beta", f"{b:g}"])
            for b in scale.betas
        ]
        trpo_flags = [*dflags, "--generator", "trpo"]
        trpo = stage_train(p, "gail-trpo", "gail", scale.trpo_steps, trpo_flags)
        return [gail, trpo, *betas]  # the evaluation's order

    # The GAIL runs need neither the A2C agent nor the discriminator: with --jobs 2 they train
    # beside them, each child with its share of the cores.
    if args.jobs == 1:
        (a2c, disc), gails = hybrid_lane(), gail_lane()
    else:
        p.lanes = 2
        pool = ThreadPoolExecutor(max_workers=2)
        lanes = pool.submit(p.lane, hybrid_lane), pool.submit(p.lane, gail_lane)
        try:
            (a2c, disc), gails = lanes[0].result(), lanes[1].result()
        except KeyboardInterrupt:
            # Ctrl-C reached the children too: each saves and stops, and its lane ends
            pool.shutdown(wait=True)
            raise SystemExit("\ninterrupted; rerun the same command to resume") from None
        finally:
            pool.shutdown(wait=True)
    results = stage_evaluate(p, dflags, [a2c, *gails], (a2c, disc))
    report = write_report(p, data, results)
    print(f"wrote {report} ({time.monotonic() - start:.0f} s this invocation)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
