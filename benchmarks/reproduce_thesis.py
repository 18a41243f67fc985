"""Reproduce the thesis's chapter 5 experiments (Table 5.1, Table A.1, figures 5.5-5.10) with
one resumable command, on any recordings folder.

    python benchmarks/reproduce_thesis.py --out runs/thesis [--data DIR] [--scale smoke|mid|full]
        [--jobs 2] [--threads N] [--print-plan]
        [--source S ...] [--player P ...] [--a2c-steps N] [--gail-steps N] [--trpo-steps N]
        [--episodes K] [--device auto] [--holdout-players P ...] [--thesis-only]

Without ``--data`` it records the SYNTHETIC 12-participant cohort (``invaders cohort``) into
``OUT/cohort`` and uses it; with ``--data`` it takes any recordings folder unchanged (an imported
human dataset, say, with ``--source human``). Every preset trains with the thesis's batches:
A2C with 4 envs x 20 steps (B.3); A2C-GAIL with B.3's A2C as generator and 3 generator updates
per discriminator update (3 x 80 = 240 pairs); TRPO-GAIL with one env of 20 steps a batch, 3
batches per discriminator update (B.2's "20 * 3 = 60"); the discriminator with 240 + 240 pairs
(B.4). The stages, each the project's own command run as a subprocess, are:

1. ``cohort``   the synthetic cohort (only without ``--data``)
2. ``a2c``      A2C on the shaped reward (thesis B.3)
3. ``disc``     the hybrid's discriminator (5.4.1, B.4): at full scale one run of 30,000
               iterations (fig. 5.4); the smaller presets train it in chunks until its balanced
               held-out accuracy has not improved for ``patience`` chunks and copy the best
               chunk's checkpoint to ``OUT/disc-best`` (early stopping: not from the thesis)
4. ``gail-a2c``, ``gail-trpo``, ``gail-beta<B>``  GAIL with the A2C and TRPO generators, and the
               mixed reward ``r + beta R`` (5.3) at several beta
5. ``evaluate`` the chapter 4 statistics for all of them, the data itself, and the eq. 5.1
               hybrid at 51 lambdas (0..2), ``--episodes`` rollouts per row
6. issue 20's rows (not from the thesis; the stages of ``benchmarks/human_likeness.py``):
               ``bc`` (BC on the data, ``bc_updates``), ``disc-bc`` (a discriminator against
               the BC agent, one run of ``disc_max`` iterations, so that the BC-hybrid's ``r``
               is about BC's play: A2C's has seen none of it), the ``uniform`` and ``bc``
               rows added to ``evaluate``, and ``evaluate-bc`` (the BC-hybrid at
               ``bc_lambdas``). Then, held out, every
               component that reads recordings retrained without ``--holdout-players``
               (default with the cohort: P03 P07 P11): ``heldout-bc``, ``heldout-gail`` (the
               A2C generator only), ``heldout-disc-a2c`` and ``heldout-disc-bc`` (one run of
               ``disc_max`` iterations each, no early stopping), with the A2C agent reused (it
               reads no recordings), and ``heldout-evaluate-a2c`` / ``heldout-evaluate-bc``
               scoring those players' recordings alone (uniform, BC, A2C, GAIL, both hybrids
               at ``bc_lambdas``). With ``--data`` and no ``--holdout-players`` these are
               skipped.
7. ``report``   ``OUT/report.md``: the settings against the thesis's (every deviation with its
               reason, generated from the presets), this run's Table 5.1 and A.1 beside the
               thesis's (in-sample, as the thesis's are), issue 20's tables (every row with
               ``in_sample`` and its c2st, in-sample and on the held-out players, with the goal
               imitator criteria; ``OUT/c2st-heldout.png``), the thesis's findings judged by
               significance rules (holds / does not hold / not distinguishable at n, with the
               episodes per row that would give 80% power; every comparison in an appendix),
               the participants against each other, and the stages' wall times with the
               projected full-run time

``--print-plan`` prints every stage's exact command (from OUT's current state: a finished stage
is shown as skipped) and the settings table, and runs and writes nothing. Every stage is
skipped when ``OUT/stages.json`` says it finished with the same parameters, and continued with
``--resume`` when it was interrupted, so rerunning the same command after a Ctrl-C (which the
running command gets too, and saves on) or a crash picks up where it stopped. ``--scale
smoke`` runs tiny budgets (minutes) to prove the pipeline; ``--scale mid`` fits one working
session on a 2-core CPU with ``--jobs 2`` (A2C at 2M steps, GAIL at a tenth of the thesis's
budget); ``--scale full`` (the default) is the real experiment (A2C 10M steps, whose budget the
thesis does not state; ``report.md`` gives the projected time from the run's own rates).
``--thesis-only`` runs the thesis's stages alone (1-5, with ``bc`` for the evaluation's BC
row) and skips the rest of 6 (``disc-bc``, ``evaluate-bc``, the held-out stages); the report
names them as not run. ``--jobs 2`` trains the GAIL runs beside the A2C agent and its
discriminator (two lanes, the cores shared between them).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from statistics import NormalDist
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from collector.env import EnvConfig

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


@dataclass(frozen=True)
class Scale:
    """One preset's settings. Those with a thesis value in :data:`THESIS_SETTINGS` are compared
    with it in the report's deviation table; the rest (``disc_chunk``, ``disc_val_every``,
    ``disc_save_every``, ``envs``, ``cohort_frames``) are bookkeeping that changes no result,
    or (``bc_updates``, ``bc_lambdas``) set rows the thesis does not have (issue 20)."""

    a2c_steps: int
    gail_steps: int
    trpo_steps: int
    betas: tuple[float, ...]
    disc_max: int
    disc_patience: int  # chunks without a better held-out accuracy before stopping; 0: off
    disc_chunk: int  # iterations between held-out checks of the early stopping
    disc_val_every: int
    disc_save_every: int
    lambdas: str
    episodes: int
    envs: int  # envs each evaluated row plays at once
    max_frames: int | None  # truncate the cohort's (and so every rollout's) episodes
    cohort_frames: bool
    # Issue 20's rows, not from the thesis: BC's updates (2.3.1 gives no budget; 5,000 is
    # `train bc`'s default) and the lambdas of the BC-hybrid and of the held-out hybrids.
    bc_updates: int = 5_000
    bc_lambdas: str = "0,0.5,1,2"
    # The batch shapes of B.2 / B.3 / B.4, the same at every scale.
    a2c_envs: int = 4
    a2c_num_steps: int = 20
    gail_envs: int = 4
    gail_num_steps: int = 20
    g_steps: int = 3
    d_steps: int = 1
    trpo_envs: int = 1
    trpo_num_steps: int = 20
    disc_batch: int = 240


SCALES = {
    "full": Scale(
        # The thesis gives no A2C budget; its A2C scored a shaped 33.2, and the mid run's 2M
        # steps reached 6.6 (benchmarks/RESULTS.md), so the full preset trains five times longer.
        a2c_steps=10_000_000,
        gail_steps=2_500_000,  # 5.5.2: "around 2.5 x 10^6 timesteps each"
        trpo_steps=1_000_000,  # not stated for the human data
        betas=(0.01, 0.05, 0.1, 0.5, 1.0),  # 5.5.2 (its list repeats 0.01)
        disc_max=30_000,  # fig. 5.4, one run without early stopping
        disc_patience=0,
        disc_chunk=2_000,
        disc_val_every=100,
        disc_save_every=500,
        lambdas="0:2:51",
        episodes=10,
        envs=8,
        max_frames=None,
        cohort_frames=True,
    ),
    # The largest run that finishes in one working session on a 2-core CPU with --jobs 2: A2C at
    # 2M steps, the discriminator in chunks of 500 iterations with early stopping, GAIL at a
    # tenth and TRPO-GAIL at an eightieth of the thesis's 2.5M steps, and two of its five betas.
    "mid": Scale(
        a2c_steps=2_000_000,
        gail_steps=250_000,
        trpo_steps=30_000,
        betas=(0.1, 1.0),
        disc_max=4_000,
        disc_patience=2,
        disc_chunk=500,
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
        gail_steps=480,
        trpo_steps=240,
        betas=(0.1, 1.0),
        disc_max=30,
        disc_patience=1,
        disc_chunk=10,
        disc_val_every=5,
        disc_save_every=5,
        lambdas="0:2:3",
        episodes=2,
        envs=2,
        max_frames=400,
        cohort_frames=False,
        bc_updates=20,
        bc_lambdas="0,2",
    ),
}


# -- the thesis's settings, and this run's deviations from them -----------------------------------
@dataclass(frozen=True)
class ThesisSetting:
    label: str
    value: object  # None: the thesis does not state it
    where: str  # where the thesis says so (or that it does not)


#: Every :class:`Scale` field that sets a result, with the thesis's value.
THESIS_SETTINGS = {
    "a2c_envs": ThesisSetting("A2C envs", 4, "B.3"),
    "a2c_num_steps": ThesisSetting("A2C steps per env per update", 20, "B.3"),
    "a2c_steps": ThesisSetting("A2C budget (agent steps)", None, "not stated (B.3: on a GPU)"),
    "gail_envs": ThesisSetting("A2C-GAIL generator envs", 4, "B.3: B.3's A2C"),
    "gail_num_steps": ThesisSetting("A2C-GAIL steps per env per update", 20, "B.3"),
    "g_steps": ThesisSetting("GAIL generator updates per iteration", 3, "B.2, B.3"),
    "d_steps": ThesisSetting("GAIL discriminator updates per iteration", 1, "B.2, B.3"),
    "gail_steps": ThesisSetting("GAIL and mixed-reward budget (steps each)", 2_500_000, "5.5.2"),
    "trpo_envs": ThesisSetting(
        "TRPO-GAIL generator envs", 1, "B.2: a batch is 20 steps; 3 batches give 20 * 3 = 60 pairs"
    ),
    "trpo_num_steps": ThesisSetting("TRPO-GAIL steps per batch", 20, "B.2"),
    "trpo_steps": ThesisSetting("TRPO-GAIL budget (steps)", None, "not stated for the human data"),
    "betas": ThesisSetting("mixed-reward beta", (0.01, 0.05, 0.1, 0.5, 1.0), "5.5.2"),
    "disc_batch": ThesisSetting("discriminator batch (agent + data pairs)", 240, "B.4"),
    "disc_max": ThesisSetting("discriminator iterations", 30_000, "fig. 5.4"),
    "disc_patience": ThesisSetting("discriminator early stopping", 0, "fig. 5.4: none"),
    "lambdas": ThesisSetting("hybrid lambdas", "0:2:51", "5.5.4"),
    "episodes": ThesisSetting("episodes per evaluated row", None, "not stated"),
    "max_frames": ThesisSetting("episode truncation (frames)", None, "B.1: whole episodes"),
}
#: Why a preset departs from the thesis, by preset and setting (a setting without an entry
#: here falls back to :data:`DEFAULT_REASONS`).
SCALE_REASONS = {
    "mid": {
        "a2c_steps": "time: one working session (the thesis does not state its budget)",
        "gail_steps": "time: six 2.5M-step GAIL runs take most of a day on a 2-core CPU; the mid "
        "preset fits one working session",
        "trpo_steps": "time: TRPO-GAIL is the slowest trainer per step",
        "betas": "time: two of the five mixed-reward runs",
        "disc_max": "time: fits one working session; held-out accuracy had levelled off "
        "by 2,500 iterations in the 2026-12-14 mid run",
        "disc_patience": "time: stops when the held-out accuracy has not improved for this many "
        "chunks (not from the thesis)",
    },
    "smoke": {
        k: "smoke preset: tiny budgets that only prove the pipeline" for k in THESIS_SETTINGS
    },
}
DEFAULT_REASONS = {
    "a2c_steps": "our choice: the thesis's A2C scored a shaped 33.2; 2M steps scored 6.6 in the "
    "2026-12-14 mid run",
    "trpo_steps": "our choice",
    "episodes": "our choice: the thesis does not say how many rollouts each row had",
}


def _setting_text(key: str, value) -> str:
    if value is None:
        return "whole episodes" if key == "max_frames" else "not stated"
    if key == "disc_patience":
        return "off" if value == 0 else f"after {value} chunks without a better held-out accuracy"
    if isinstance(value, tuple):
        return ", ".join(f"{v:g}" for v in value)
    if isinstance(value, int) and not isinstance(value, bool):
        return f"{value:,}"
    return str(value)


def settings_rows(
    scale: Scale, scale_name: str, overridden: set[str], synthetic: str | bool | None
) -> list[dict[str, str]]:
    """Every result-setting of this run against the thesis: ``{label, thesis, here, status,
    why}`` with status ``same``, ``deviation`` or ``not stated``. Built from :class:`Scale`,
    :data:`THESIS_SETTINGS` and the training commands' own defaults (models.configs), so the
    report's table follows the code. ``synthetic``: ``"cohort"`` (the synthetic cohort), True
    (other scripted recordings), False (people) or None (``--data`` not read, for a plan)."""
    from models.configs import A2CConfig, GAILConfig

    rows = [
        {
            "label": "data",
            "thesis": "39 episodes of 12 people (5.5.1)",
            "here": "SYNTHETIC: scripted players"
            + (" (the 12-participant cohort of `invaders cohort`)" if synthetic == "cohort" else "")
            if synthetic
            else "the recordings given with --data",
            "status": "deviation" if synthetic else "other data",
            "why": "scripted players stand in for the thesis's people (its recordings are not "
            "public): nothing here is a statement about people"
            if synthetic
            else "the thesis's recordings are not public",
        }
    ]
    for key, t in THESIS_SETTINGS.items():
        here = getattr(scale, key)
        if t.value is None and key != "max_frames":
            status = "not stated"
        else:
            status = "same" if here == t.value else "deviation"
        if key in overridden:
            why = f"set on the command line (--{key.replace('_', '-')})"
        else:
            why = SCALE_REASONS.get(scale_name, {}).get(key) or DEFAULT_REASONS.get(key, "")
        rows.append(
            {
                "label": t.label,
                "thesis": t.where
                if status == "not stated"
                else f"{_setting_text(key, t.value)} ({t.where})",
                "here": _setting_text(key, here),
                "status": status,
                "why": why if status != "same" else "",
            }
        )
    # The training commands' own defaults where the thesis gives nothing or something else.
    for label, cls, name, status, why in (
        ("A2C Adam learning rate", A2CConfig, "learning_rate", "not stated", "our choice"),
        (
            "A2C-GAIL generator learning rate",
            GAILConfig,
            "learning_rate",
            "not stated",
            "at A2C's 7e-4 the generator's entropy collapsed within ~10 updates (models.configs)",
        ),
        (
            "A2C-GAIL generator advantage normalisation",
            GAILConfig,
            "normalize_advantages",
            "deviation",
            "B.3's A2C does not normalise; on the dense GAIL reward raw advantages collapsed "
            "the generator's entropy within a few updates (models.configs)",
        ),
        ("TRPO critic", GAILConfig, "critic", "not stated", _help(GAILConfig, "critic")),
        ("TRPO conjugate-gradient iterations", GAILConfig, "cg_iters", "not stated", ""),
    ):
        value = next(f.default for f in fields(cls) if f.name == name)
        rows.append(
            {
                "label": label,
                "thesis": "not stated" if status == "not stated" else "none (B.3's A2C)",
                "here": f"{value:g}" if isinstance(value, float) else str(value),
                "status": status,
                "why": why or _help(cls, name),
            }
        )
    return rows


def _help(cls, name: str) -> str:
    return next(f.metadata.get("help", "") for f in fields(cls) if f.name == name)


def settings_table(rows: list[dict[str, str]]) -> list[str]:
    """The deviation table (deviations first, then the settings the thesis does not state) and
    one line naming the settings that are the thesis's."""
    lines = [
        "| setting | thesis | here | status | why |",
        "|---|---|---|---|---|",
    ]
    for status in ("deviation", "other data", "not stated"):
        for r in rows:
            if r["status"] == status:
                lines.append(
                    f"| {r['label']} | {r['thesis']} | {r['here']} | {status} | {r['why']} |"
                )
    same = [f"{r['label']} {r['here']}" for r in rows if r["status"] == "same"]
    lines += ["", "As the thesis: " + ("; ".join(same) if same else "nothing") + "."]
    return lines


# -- stages -------------------------------------------------------------------------------------
class Pipeline:
    """The stages' shared state. ``plan``: print each stage's command instead of running it
    (``--print-plan``): nothing is run and nothing is written."""

    def __init__(self, out: Path, scale: Scale, args: argparse.Namespace, plan: bool = False):
        self.out, self.scale, self.args, self.plan = out, scale, args, plan
        self.state_path = out / "stages.json"
        self.state = json.loads(self.state_path.read_text()) if self.state_path.exists() else {}
        # --jobs 2 runs two lanes of stages from two threads: one lock for the state and its
        # file, and the lanes still at work share the CPU's cores between their children
        self.lock = threading.RLock()
        self.lanes = 1

    def save(self) -> None:
        if self.plan:
            return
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
        if self.plan:
            return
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
        if code in (130, -signal.SIGINT):  # a Ctrl-C this process did not get (it ran in the
            # background, where SIGINT is ignored): the child saved and stopped
            raise SystemExit(f"\ninterrupted in stage {name}; rerun the same command to resume")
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


def env_flags(data: Path, cohort: EnvConfig | None = None) -> list[str]:
    """``train a2c``'s environment flags for the environment the data were recorded in, so the
    A2C agent trains, plays and is compared in the data's MDP (evaluate refuses another).
    ``cohort``: the environment the cohort is recorded in, for a plan made before it is."""
    from collector.recording import Recording, find_recordings

    files = find_recordings(data)[0] if data.exists() else []
    if files:
        with Recording(files[0]) as rec:
            cfg = rec.env_config
    elif cohort is not None:
        cfg = cohort
    else:
        return []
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


#: each training command's length flag (the others: --steps, agent steps)
LENGTH_FLAGS = {"discriminator": "--iterations", "bc": "--updates"}


def stage_train(
    p: Pipeline, name: str, algorithm: str, length: int, extra: list[str], keep: list[str] = ()
) -> Path:
    """``invaders train ALGORITHM`` into ``OUT/name``; ``keep``: flags given on ``--resume``
    too (the discriminator's ``--agent``)."""
    run = p.out / name
    params = {"length": length, "extra": [*keep, *extra]}
    if p.done(name, params):
        p.skip(name)
        return run
    resume = run_flags(run)
    flag = LENGTH_FLAGS.get(algorithm, "--steps")
    argv = ["train", algorithm, "--out", str(run), flag, str(length), "--device", p.args.device]
    # --resume takes the run's own config; only the length may be given again
    argv += [*keep, *resume] + ([] if resume == ["--resume"] else extra)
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


def a2c_flags(s: Scale) -> list[str]:
    """B.3's A2C, every setting spelled out so that the plan shows it."""
    return [
        "--num-envs",
        str(s.a2c_envs),
        "--num-steps",
        str(s.a2c_num_steps),
        "--gamma",
        "0.99",
        "--ent-coef",
        "0.01",
        "--vf-coef",
        "0.5",
    ]


def gail_flags(s: Scale, generator: str) -> list[str]:
    """B.2's TRPO-GAIL (one env of 20 steps a batch, 3 generator batches and 1 discriminator
    update per iteration: 20 * 3 = 60 pairs) or B.3's A2C-GAIL (4 envs x 20 steps, the same
    discriminator schedule: 3 * 80 = 240 pairs)."""
    trpo = generator == "trpo"
    flags = ["--generator", generator]
    flags += ["--num-envs", str(s.trpo_envs if trpo else s.gail_envs)]
    flags += ["--num-steps", str(s.trpo_num_steps if trpo else s.gail_num_steps)]
    flags += ["--g-steps", str(s.g_steps), "--d-steps", str(s.d_steps)]
    flags += ["--gamma", "0.995", "--max-kl", "0.01"] if trpo else ["--gamma", "0.99"]
    return flags


def stage_discriminator(p: Pipeline, a2c: Path, data: list[str]) -> Path:
    """The hybrid's discriminator (B.4). Without early stopping (``disc_patience`` 0, the
    thesis's way) one run of ``disc_max`` iterations; with it, chunks of iterations until the
    held-out accuracy stops improving (see the docstring), the best chunk kept."""
    s = p.scale
    best_dir, run = p.out / "disc-best", p.out / "disc"
    if s.disc_patience == 0:
        extra = [*data, "--batch-size", str(s.disc_batch)]
        extra += ["--val-every", str(s.disc_val_every), "--save-every", str(s.disc_save_every)]
        return stage_train(p, "disc", "discriminator", s.disc_max, extra, ["--agent", str(a2c)])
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
    if p.plan:
        print(
            f"[disc] (stops early after {s.disc_patience} chunks without a better held-out "
            "accuracy; the best chunk is copied to disc-best)",
            flush=True,
        )
    while it < s.disc_max and stale < s.disc_patience:
        target = min(it + s.disc_chunk, s.disc_max)
        extra = [
            *data,
            "--batch-size",
            str(s.disc_batch),
            "--val-every",
            str(s.disc_val_every),
            "--save-every",
            str(s.disc_save_every),
        ]
        resume = ["--resume"] if p.plan and it > 0 else run_flags(run)
        argv = ["train", "discriminator", "--out", str(run), "--iterations", str(target)]
        argv += ["--agent", str(a2c), "--device", p.args.device, *resume]
        if resume != ["--resume"]:
            argv += extra
        wall = entry["wall_s"]
        p.invaders("disc", params, argv)  # marks it done; undone below until the stop
        if p.plan:
            it = target
            continue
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
    named after its sources) as ``human``; the reference rows of held-out players (issue 31)
    by their names, ``human-reference`` and ``human-null``. ``shaped_score_mean/std`` are its
    shaped episode score (``episode_score``, B.1), and ``ci`` holds its 95% bootstrap
    intervals by column."""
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
            unnumbered = r["row"] is None and r["name"] not in REFERENCE_ROWS
            rows["human" if unnumbered else str(r["name"])] = r
    return rows


#: the unnumbered rows of an evaluation with held-out players besides the data itself
#: (analysis.table.HUMAN_REFERENCE, HUMAN_NULL; not imported: the report reads only CSVs)
REFERENCE_ROWS = ("human-reference", "human-null")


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


def fmt_ci(ci: tuple[float, float]) -> str:
    return f"[{ci[0]:.1f}, {ci[1]:.1f}]"


# -- the verdicts -------------------------------------------------------------------------------
# Each finding is the thesis's sentence turned into comparisons between rows of the table. A
# comparison "left is above (or below) right" is judged at ALPHA, two-sided:
#   holds               p < ALPHA and the difference has the claimed sign;
#   does not hold       p < ALPHA / m and the opposite sign (m: the finding's comparisons,
#                       Bonferroni, since one such comparison suffices to refute the finding);
#   not distinguishable otherwise.
# A finding holds when every one of its comparisons holds (an intersection-union test, level
# ALPHA without correction), does not hold when any does not, and is not distinguishable at
# n = (episodes per row) otherwise. p: the table's permutation test where the comparison is
# against the data on score or length (analysis.statistics.permutation_pvalues); else a normal
# approximation from each side's standard error: the episodes' standard deviation / sqrt(n - 1)
# for score and length, the 95% bootstrap interval's width / (2 * 1.96) for the other
# statistics. Policy likelihoods are measured on the same recorded episodes for every row, so
# their errors are positively correlated and treating them as independent is conservative.
ALPHA = 0.05
POWER = 0.8
GAUSS = NormalDist()
Z95 = GAUSS.inv_cdf(0.975)
HOLDS, FAILS, UNDECIDED = "holds", "does not hold", "not distinguishable"
MARK = {HOLDS: "✓", FAILS: "✗", UNDECIDED: "~"}
#: Per-episode standard deviation columns of the table (population moments, ddof 0).
SD_COLUMNS = {"episode_score": "episode_score_std", "length_mean": "length_std"}


def normal_p(diff: float, se: float) -> float:
    """Two-sided p of a normal test of ``diff`` with standard error ``se`` (nan: no error)."""
    if not (math.isfinite(diff) and math.isfinite(se)):
        return float("nan")
    if se <= 0:
        return 1.0 if diff == 0 else 0.0
    return 2.0 * (1.0 - GAUSS.cdf(abs(diff) / se))


def episodes_for_power(
    effect: float,
    per_episode_var: float,
    fixed_var: float = 0.0,
    alpha: float = ALPHA,
    power: float = POWER,
) -> int | None:
    """Episodes per row at which a two-sided level-``alpha`` normal (two-sample) test of a true
    difference ``effect`` has ``power``. The difference's variance at n episodes per row is
    ``per_episode_var / n + fixed_var``: ``per_episode_var`` sums the per-episode variances of
    the rollout rows that n grows (for a slope, weighted by the regression weights squared),
    ``fixed_var`` the variance that more rollouts leave (the recorded episodes'). So

        n = ceil(per_episode_var / ((|effect| / (z_{1 - alpha/2} + z_power))^2 - fixed_var))

    e.g. effect 1, two rows of standard deviation 1: n = ceil(2 x 2.8016^2) = 16. None when no
    n reaches the power (a zero effect, nothing that n grows, or the fixed variance alone too
    large)."""
    z = GAUSS.inv_cdf(1 - alpha / 2) + GAUSS.inv_cdf(power)
    room = (abs(effect) / z) ** 2 - fixed_var
    if not (math.isfinite(room) and room > 0 and per_episode_var > 0):
        return None
    return max(2, math.ceil(per_episode_var / room - 1e-9))


def _rollout_row(row: dict) -> bool:
    return row.get("row") is not None


def estimate(row: dict, column: str) -> tuple[float, float, bool]:
    """``(value, standard error, whether more rollout episodes shrink the error)`` of a row's
    ``column``. The data's own row and the policy likelihood (measured on the recorded
    episodes) do not shrink with rollouts."""
    value = row.get(column)
    n = row.get("episodes") or 0
    sd = row.get(SD_COLUMNS.get(column, ""))
    if sd is not None and n >= 2:
        se = sd / math.sqrt(n - 1)  # ddof-0 sd to the ddof-1 standard error
    elif column in row.get("ci", {}):
        low, high = row["ci"][column]
        se = (high - low) / (2 * Z95)
    else:
        se = float("nan")
    grows = _rollout_row(row) and column != "policy_likelihood"
    return (float("nan") if value is None else float(value)), se, grows


@dataclass
class Comparison:
    """One judged comparison of a finding: ``left - right`` (or a slope) against its claim."""

    label: str  # e.g. "hybrid_lam_0.400 vs a2c"
    column: str
    claim: int  # +1: left above right (a rising slope); -1: below (falling)
    diff: float
    se: float
    p: float
    test: str  # "permutation" or "normal"
    per_episode_var: float  # see episodes_for_power
    fixed_var: float
    episodes: int  # episodes per rollout row now
    pivot: tuple[str, str] | None = None  # (row, column) of the appendix's table
    rollouts: bool = True  # some side's error shrinks with more rollout episodes
    verdict: str = UNDECIDED

    def power_episodes(self) -> int | None:
        return episodes_for_power(self.diff, self.per_episode_var, self.fixed_var)


def _variances(parts: list[tuple[float, float, bool, int]]) -> tuple[float, float]:
    """``(per_episode_var, fixed_var)`` from ``(weight, se, grows, n)`` terms."""
    per_episode, fixed = 0.0, 0.0
    for w, se, grows, n in parts:
        if grows:
            per_episode += (w * se) ** 2 * n
        else:
            fixed += (w * se) ** 2
    return per_episode, fixed


def compare(left: dict, right: dict, column: str, claim: int, pivot=None) -> Comparison:
    """``left``'s ``column`` above (claim +1) or below (-1) ``right``'s."""
    lv, ls, lg = estimate(left, column)
    rv, rs, rg = estimate(right, column)
    diff, se = lv - rv, math.hypot(ls, rs)
    p, test = normal_p(diff, se), "normal"
    permutation = {"episode_score": "score_p", "length_mean": "length_p"}.get(column)
    if permutation and not _rollout_row(right) and left.get(permutation) is not None:
        p, test = float(left[permutation]), "permutation"
    n = int(left.get("episodes") or 0)
    per_episode, fixed = _variances(
        [(1.0, ls, lg, n), (1.0, rs, rg, int(right.get("episodes") or 0))]
    )
    label = f"{left['name']} vs {right['name']}"
    return Comparison(
        label, column, claim, diff, se, p, test, per_episode, fixed, n, pivot, lg or rg
    )


def trend(rows: list[dict], xs: list[float], column: str, claim: int, what: str) -> Comparison:
    """The least-squares slope of ``column`` on ``xs`` over ``rows``, rising (claim +1) or
    falling (-1); its standard error from the rows' own, taken as independent."""
    x = np.asarray(xs, dtype=np.float64)
    est = [estimate(r, column) for r in rows]
    y = np.array([v for v, _, _ in est])
    sxx = float(((x - x.mean()) ** 2).sum())
    if len(rows) < 2 or sxx == 0:
        nan = float("nan")
        return Comparison(what, column, claim, nan, nan, nan, "normal", 0.0, 0.0, 0)
    w = (x - x.mean()) / sxx
    slope = float(w @ y)
    se = math.sqrt(sum((wi * s) ** 2 for wi, (_, s, _) in zip(w, est, strict=True)))
    ns = [int(r.get("episodes") or 0) for r in rows]
    parts = [(wi, s, g, n) for wi, (_, s, g), n in zip(w, est, ns, strict=True)]
    per_episode, fixed = _variances(parts)
    n = min(ns)
    p = normal_p(slope, se)
    grows = any(g for _, _, g in est)
    return Comparison(
        what, column, claim, slope, se, p, "normal", per_episode, fixed, n, None, grows
    )


def average_against(rows: list[dict], reference: dict, column: str, claim: int, label: str):
    """The average over ``rows`` of their ``column`` against ``reference``'s, by a normal test.
    The average's error is taken as the mean of the rows' errors, as if the rows were fully
    correlated: an upper bound, so a significant result is not an artefact of the bound."""
    est = [estimate(r, column) for r in rows]
    ref, ref_se, _ = estimate(reference, column)
    diff = float(np.mean([v for v, _, _ in est])) - ref
    se_avg = float(np.mean([s for _, s, _ in est]))
    se = math.hypot(se_avg, ref_se)
    n = min(int(r.get("episodes") or 0) for r in rows)
    return Comparison(
        f"{label} vs the data's",
        column,
        claim,
        diff,
        se,
        normal_p(diff, se),
        "normal",
        se_avg**2 * n,
        ref_se**2,
        n,
    )


def judge(comparisons: list[Comparison], alpha: float = ALPHA) -> str:
    """Each comparison's verdict (set on it), and the finding's: see the rules above."""
    m = max(1, len(comparisons))
    for c in comparisons:
        right_way = math.isfinite(c.diff) and c.diff * c.claim > 0
        if math.isfinite(c.p) and c.p < alpha and right_way:
            c.verdict = HOLDS
        elif math.isfinite(c.p) and c.p < alpha / m and not right_way and c.diff != 0:
            c.verdict = FAILS
        else:
            c.verdict = UNDECIDED
    if comparisons and all(c.verdict == HOLDS for c in comparisons):
        return HOLDS
    if any(c.verdict == FAILS for c in comparisons):
        return FAILS
    return UNDECIDED


@dataclass
class Finding:
    number: int
    claim: str  # the thesis's sentence, shortened, with where it says it
    rule: str  # how the numbers here judge it, as a sentence
    verdict: str  # HOLDS, FAILS or UNDECIDED
    evidence: str
    comparisons: list[Comparison]
    episodes: int  # episodes per rollout row the verdict rests on

    def verdict_text(self) -> str:
        if self.verdict == UNDECIDED:
            return f"not distinguishable at n = {self.episodes}"
        return self.verdict

    def power_text(self) -> str:
        """For an undecided finding: the episodes per row that give each undecided comparison
        80% power at the effect seen here (:func:`episodes_for_power`)."""
        if self.verdict != UNDECIDED:
            return ""
        needs = [(c.power_episodes(), c) for c in self.comparisons if c.verdict == UNDECIDED]
        reachable = [(k, c) for k, c in needs if k is not None]
        recorded = sum(1 for k, c in needs if k is None and not c.rollouts)
        noisy = sum(1 for k, c in needs if k is None and c.rollouts)
        parts = []
        if reachable:
            k, c = max(reachable, key=lambda t: t[0])
            parts.append(
                f"{k:,} episodes per row give {100 * POWER:.0f}% power to each of "
                f"{_comparisons(len(reachable))} that more rollouts can decide "
                f"(the largest need: {c.label}, {c.column}, difference {c.diff:+.3g})"
            )
        if recorded:
            parts.append(
                f"{_comparisons(recorded)} measured on the recorded episodes alone, which more "
                "rollouts do not change"
            )
        if noisy:
            parts.append(
                f"no number of rollouts gives {_comparisons(noisy)} that power (at the effect "
                "and spread seen, the recorded episodes' own noise alone is too large, or the "
                "rollouts show no spread to scale)"
            )
        if not parts:  # nothing measurable: no estimate of the effect or of its error
            return (
                "Episodes for 80% power: not computable (no estimate of the effect or its error)."
            )
        return (
            "Episodes for 80% power (two-sample normal approximation, two-sided 5%, at the "
            "effect seen): " + "; ".join(parts) + "."
        )


def _comparisons(k: int) -> str:
    return "1 undecided comparison" if k == 1 else f"{k} undecided comparisons"


def fmt_p(p: float) -> str:
    if not math.isfinite(p):
        return "p n/a"
    return "p < 0.001" if p < 0.001 else f"p {p:.3f}"


def _count(comparisons: list[Comparison]) -> str:
    n = {v: sum(c.verdict == v for c in comparisons) for v in (HOLDS, FAILS, UNDECIDED)}
    return (
        f"of {len(comparisons)} comparisons {n[HOLDS]} hold, {n[FAILS]} do not, "
        f"{n[UNDECIDED]} are not distinguishable"
    )


def _line(c: Comparison, digits: int = 3) -> str:
    return f"{c.label}: {c.diff:+.{digits}f} ({fmt_p(c.p)}, {c.verdict})"


def findings(rows: dict, betas: tuple[float, ...]) -> list[Finding]:
    """The thesis's findings judged on ``rows`` (:func:`read_table`): see the rules above."""
    human, a2c = rows["human"], rows["a2c"]
    gails = [r for name, r in rows.items() if name.startswith("gail-")]
    hyb = sorted((r for r in rows.values() if r.get("lam") is not None), key=lambda r: r["lam"])
    lams = [r["lam"] for r in hyb]
    n = min((int(r["episodes"]) for r in rows.values() if _rollout_row(r)), default=0)
    out = []

    def finding(number, claim, rule, comparisons, evidence, verdict=None):
        """``evidence``: a function, called once the comparisons are judged."""
        v = judge(comparisons) if verdict is None else verdict
        out.append(Finding(number, claim, rule, v, evidence(), comparisons, n))

    # 1. Table 5.1, 5.5.1
    sup = compare(a2c, human, "episode_score", +1)
    sub = compare(rows["gail-a2c"], human, "episode_score", -1)
    finding(
        1,
        "A2C plays at a superhuman level and A2C-GAIL below the human level (5.5.1, Table 5.1)",
        "A2C's mean shaped score is above the data's, and A2C-GAIL's below it.",
        [sup, sub],
        lambda: f"data {human['episode_score']:.2f}; {_line(sup, 2)}; {_line(sub, 2)}",
    )

    # 2. 5.5.2, fig. 5.3
    mixed = [(b, rows[f"gail-beta{b:g}"]) for b in betas]
    rising = trend(
        [r for _, r in mixed],
        [math.log10(b) for b, _ in mixed],
        "episode_score",
        +1,
        "slope of score on log10(beta)",
    )
    above = [compare(r, rows["gail-a2c"], "episode_score", +1) for _, r in mixed]
    below = [compare(r, human, "episode_score", -1) for _, r in mixed]
    finding(
        2,
        "a higher beta gives a higher score, mixing in the game reward scores above GAIL alone, "
        "and no beta reaches the human level (5.5.2, fig. 5.3)",
        "The score rises with log10(beta) (least-squares slope over the mixed-reward runs), "
        "every mixed-reward run scores above A2C-GAIL (beta 0), and every one below the data.",
        [rising, *above, *below],
        lambda: f"{_line(rising, 2)} per decade; " + "; ".join(_line(c, 2) for c in above + below),
    )

    # 3. fig. 5.5
    ll = [
        compare(h, o, "policy_likelihood", +1, (f"{h['lam']:.2f}", o["name"]))
        for h in hyb
        for o in [a2c, *gails]
    ]
    falls = trend(hyb, lams, "policy_likelihood", -1, "slope of the hybrids' likelihood on lambda")
    comps = [*ll, falls]
    finding(
        3,
        "for every lambda the hybrids' policy likelihood is significantly higher than GAIL's "
        "and A2C's, and it falls with lambda (fig. 5.5)",
        "Every hybrid's policy likelihood of the data is above A2C's and above every GAIL "
        "run's (A2C and TRPO generators, mixed reward), and its least-squares slope on lambda "
        "is negative.",
        comps,
        lambda: (
            f"{_count(ll)} (every hybrid against A2C and {len(gails)} GAIL runs; all in the "
            f"appendix); hybrids {min(r['policy_likelihood'] for r in hyb):.3f} to "
            f"{max(r['policy_likelihood'] for r in hyb):.3f}, A2C {a2c['policy_likelihood']:.3f}, "
            "GAIL runs "
            + ", ".join(f"{g['name']} {g['policy_likelihood']:.3f}" for g in gails)
            + f"; {_line(falls)} per unit lambda"
        ),
    )

    # 4. fig. 5.7: centred on the human mean, a claim of no difference.
    h_score = estimate(human, "episode_score")[0]
    scores = [estimate(r, "episode_score") for r in hyb]
    centre = average_against(hyb, human, "episode_score", 0, "the hybrids' average score")
    n_above = sum(v > h_score for v, _, _ in scores)
    n_below = sum(v < h_score for v, _, _ in scores)
    each = [
        compare(h, human, "episode_score", 0, (f"{h['lam']:.2f}", "score vs the data")) for h in hyb
    ]
    for c in each:  # the appendix's rows: below / above the data, or not distinguishable
        c.verdict = UNDECIDED if c.p >= ALPHA else ("below" if c.diff < 0 else "above")
    if centre.p < ALPHA:
        centre.verdict = v4 = FAILS
    elif n_above and n_below:
        centre.verdict = v4 = HOLDS
    else:
        centre.verdict, v4 = UNDECIDED, UNDECIDED
    same = [c.pivot[0] for c in each if c.verdict == UNDECIDED]
    finding(
        4,
        "the hybrids' mean episode score is centred on the human mean, with some variance "
        "(fig. 5.7)",
        "The hybrid rows' mean scores lie on both sides of the data's mean, and their average "
        "is not significantly off it (normal test; the average's error taken as the mean of "
        "the rows' errors, as if the rows were fully correlated, which can only widen it). "
        "Significantly off: does not hold; all on one side but not significantly off: not "
        "distinguishable.",
        [centre],
        lambda: (
            f"data {h_score:.2f}; the {len(hyb)} hybrids' means {min(v for v, _, _ in scores):.2f} "
            f"to {max(v for v, _, _ in scores):.2f}, {n_above} above and {n_below} below it; "
            f"{_line(centre, 2)}. Each row alone ("
            + " / ".join(sorted({c.test for c in each}))
            + " test against the data, a different claim from the thesis's): "
            + f"{len(same)} of {len(hyb)} not distinguishable from the data"
            + (f" (lambda {', '.join(same)})" if same else "")
            + f", {sum(c.verdict == 'below' for c in each)} significantly below, "
            f"{sum(c.verdict == 'above' for c in each)} significantly above"
        ),
        verdict=v4,
    )
    out[-1].comparisons = [centre, *each]

    # 5. fig. 5.9
    low = [h for h in hyb if h["lam"] < 1.5]
    kl = [
        compare(h, o, "action_pair_kl", -1, (f"{h['lam']:.2f}", o["name"]))
        for h in low
        for o in [a2c, *gails]
    ]
    rises = trend(hyb, lams, "action_pair_kl", +1, "slope of the hybrids' action-pair KL on lambda")
    finding(
        5,
        "the hybrids' action-pair KL rises with lambda and is lower than GAIL's and A2C's "
        "for lambda < 1.5 (fig. 5.9)",
        "Every hybrid with lambda < 1.5 has an action-pair KL below A2C's and below every "
        "GAIL run's, and the KL's least-squares slope on lambda (all hybrids) is positive.",
        [*kl, rises],
        lambda: (
            f"{_count(kl)} ({len(low)} hybrids against A2C and {len(gails)} GAIL runs; all in "
            f"the appendix); hybrids {min(r['action_pair_kl'] for r in hyb):.3f} to "
            f"{max(r['action_pair_kl'] for r in hyb):.3f}, A2C {a2c['action_pair_kl']:.3f}, GAIL "
            "runs "
            + ", ".join(f"{g['name']} {g['action_pair_kl']:.3f}" for g in gails)
            + f"; {_line(rises)} per unit lambda"
        ),
    )

    # 6. fig. 5.6
    dr = [
        compare(h, o, "discriminator_reward", +1, (f"{h['lam']:.2f}", o["name"]))
        for h in hyb
        for o in [a2c, *gails]
    ]
    finding(
        6,
        "the hybrids achieve a much higher mean discriminator reward than GAIL and A2C (fig. 5.6)",
        "Every hybrid's mean discriminator reward is above A2C's and above every GAIL run's.",
        dr,
        lambda: (
            f"{_count(dr)} (every hybrid against A2C and {len(gails)} GAIL runs; all in the "
            f"appendix); hybrids {min(r['discriminator_reward'] for r in hyb):.3f} to "
            f"{max(r['discriminator_reward'] for r in hyb):.3f}, A2C "
            f"{a2c['discriminator_reward']:.4f}, GAIL runs "
            + ", ".join(f"{g['name']} {g['discriminator_reward']:.3f}" for g in gails)
            + f"; the data itself {human['discriminator_reward']:.3f} (thesis: hybrids 3.3-6.8, "
            "A2C 0.0023)"
        ),
    )

    # 7. fig. 5.10
    lengths = [estimate(r, "length_mean") for r in hyb]
    h_len = estimate(human, "length_mean")[0]
    shorter = average_against(hyb, human, "length_mean", -1, "the hybrids' average length")
    finding(
        7,
        "the hybrids tend to have shorter episodes than the human data (fig. 5.10)",
        "The average of the hybrid rows' mean lengths is below the data's mean length (normal "
        "test, the average's error as in finding 4).",
        [shorter],
        lambda: (
            f"data {h_len:.0f} agent steps; hybrids {min(v for v, _, _ in lengths):.0f} to "
            f"{max(v for v, _, _ in lengths):.0f}; {_line(shorter, 0)}"
        ),
    )
    return out


def findings_appendix(found: list[Finding]) -> list[str]:
    """Every comparison each finding was judged on: a table per finding, hybrids by lambda
    against each comparator where the finding compares rows, a list otherwise."""
    lines = [
        "## Appendix: every comparison the findings are judged on",
        "",
        f"Cells: difference (left minus right), its two-sided p, and {MARK[HOLDS]} holds, "
        f"{MARK[FAILS]} does not hold (the other way at p < {ALPHA:g} / m, m the finding's "
        f"comparisons), {MARK[UNDECIDED]} not distinguishable (finding 4's rows: below / above "
        "the data at p < 0.05, or ~).",
    ]
    for f in found:
        lines += ["", f"### Finding {f.number}", ""]
        pivoted = [c for c in f.comparisons if c.pivot]
        listed = [c for c in f.comparisons if not c.pivot]
        for c in listed:
            lines.append(
                f"- {c.label} ({c.column}, {c.test}): {c.diff:+.4g}, se {c.se:.3g}, "
                f"{fmt_p(c.p)}: {c.verdict}"
            )
        if pivoted:
            cols = list(dict.fromkeys(c.pivot[1] for c in pivoted))
            by_row: dict[str, dict[str, Comparison]] = {}
            for c in pivoted:
                by_row.setdefault(c.pivot[0], {})[c.pivot[1]] = c
            lines += [
                *([""] if listed else []),
                f"{pivoted[0].column}: each hybrid (by lambda) minus each row named above it",
                "",
                "| lambda | " + " | ".join(cols) + " |",
                "|---|" + "---|" * len(cols),
            ]
            for lam, cells in by_row.items():
                text = []
                for col in cols:
                    c = cells.get(col)
                    if c is None:
                        text.append("")
                        continue
                    mark = MARK.get(c.verdict, c.verdict)
                    text.append(f"{c.diff:+.3g} ({fmt_p(c.p)}) {mark}")
                lines.append(f"| {lam} | " + " | ".join(text) + " |")
    return lines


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


# issue 20's stages that --thesis-only skips (bc stays: the thesis's evaluation has its row)
NOT_THESIS_STAGES = ("disc-bc", "evaluate-bc", "heldout-*")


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
        "",
        "## Settings against the thesis's",
        "",
        "Every setting of this run that is not the thesis's, or that the thesis does not state "
        "(generated from the script's presets and the training commands' defaults; "
        "`--print-plan` prints each stage's command):",
        "",
        *settings_table(
            settings_rows(
                s,
                p.args.scale,
                set(p.state.get("_scale", {}).get("overridden", [])),
                ("cohort" if sources == ["scripted:cohort"] else True) if scripted else False,
            )
        ),
        "",
        "Scores are the shaped return of B.1 (+1 per alien, -5 per life lost), as in the thesis's "
        "tables; lengths are agent steps. Intervals are the table's 95% bootstrap intervals "
        "(normal intervals of the mean where it has none).",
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
    if p.args.thesis_only:
        lines += [
            "",
            f"Not run (`--thesis-only`): {', '.join(f'`{n}`' for n in NOT_THESIS_STAGES)}, "
            "so issue 20's in-sample c2st table and its held-out tables are not here.",
        ]
    lines += issue_20_sections(p, results)
    found = findings(rows, s.betas)
    lines += [
        "",
        "## The thesis's findings",
        "",
        f"Each finding: the thesis's claim, the rule that judges it here, and the verdict: "
        f"holds (every comparison significant at {ALPHA:g} in the claimed direction), does not "
        f"hold (a comparison significant the other way at {ALPHA:g} / m, m the finding's "
        "comparisons), or not distinguishable at n episodes per row. GAIL means every GAIL run "
        "of the table (A2C and TRPO generators, mixed reward). Every comparison is listed in "
        "the appendix.",
        "",
    ]
    for f in found:
        lines.append(
            f"- **{f.number}. {f.claim}: {f.verdict_text()}.** Rule: {f.rule} "
            f"Here: {f.evidence}. {f.power_text()}".rstrip()
        )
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
    lines += ["", *projection(p), "", *findings_appendix(found)]
    report = p.out / "report.md"
    report.write_text("\n".join(lines) + "\n")
    return report


def issue_20_sections(p: Pipeline, results: Path) -> list[str]:
    """The report's tables of issue 20 (not from the thesis), where their evaluations exist:
    every row with its ``in_sample`` column and classifier two-sample test, in-sample (the
    rows above, the uniform and BC rows, the BC-hybrid) and on the held-out players; the
    held-out c2st figure is written to ``OUT/c2st-heldout.png``."""
    hl = human_likeness()
    lines = []
    intro = (
        "Not from the thesis (issues 20, 31). `c2st accuracy`: a classifier's held-out accuracy "
        "at telling the row's clips from the data's (`analysis.c2st`), with its 95% interval "
        "and permutation p; `behaviour c2st` the same on actions and the ship's track at like "
        "game phases. On held-out players each row is read against `human-reference` (the "
        "other players' own recordings: what a perfect imitator of the training players "
        "scores) and `human-null` (the scored episodes against each other: chance at this "
        "sample size), not against 0.5. `a2c-hybrid_lam_X` is the thesis's hybrid, "
        "`bc-hybrid_lam_X` the same eq. 5.1 on the BC agent, with a discriminator trained "
        "against BC."
    )
    if (p.out / "evaluate-bc" / "table.csv").exists():
        rows = hl.merged_rows(results, p.out / "evaluate-bc")
        lines += ["", *hl.table_lines(rows, "## Reference rows and the c2st (in-sample)")]
        lines += ["", intro + " Every trained row here saw the data it is scored on."]
    heldout = [p.out / f"{HELDOUT}evaluate-{base}" for base in ("a2c", "bc")]
    if all((r / "table.csv").exists() for r in heldout):
        rows = hl.merged_rows(*heldout, prefix=HELDOUT)
        players = " ".join(p.args.holdout_players or [])
        lines += ["", *hl.table_lines(rows, f"## Held-out players ({players})")]
        lines += [
            "",
            intro + f" Every component was trained without {players} (`--exclude-player`) "
            "and the rows are scored on their recordings alone; figure: `c2st-heldout.png`.",
        ]
        hl.plot_c2st(rows, p.out / "c2st-heldout.png")
    return lines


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
    if sel_path.exists():  # early stopping: the chunks done
        disc_its = json.loads(sel_path.read_text())["history"][-1]["iterations"]
    elif (p.out / "disc" / "metrics.csv").exists():  # one run: its last logged iteration
        disc_its = max((int(r["steps"]) for r in read_metrics(p.out / "disc")), default=0)
    else:
        disc_its = 0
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


def human_likeness():
    """``benchmarks/human_likeness.py``, which builds issue 20's rows from this module's
    stages; this module is registered first so that it imports this one, not a second copy."""
    sys.modules.setdefault("reproduce_thesis", sys.modules[__name__])
    here = str(Path(__file__).resolve().parent)
    if here not in sys.path:
        sys.path.insert(0, here)
    import human_likeness

    return human_likeness


#: the stage (and folder) prefix of the held-out components and evaluations
HELDOUT = "heldout-"


def issue_20_preset(scale: Scale, name: str):
    """The budgets of issue 20's stages (benchmarks/human_likeness.py) at this scale: the
    thesis's rows' budgets, the discriminators as one run of ``disc_max`` iterations."""
    return human_likeness().Preset(
        bc_updates=scale.bc_updates,
        a2c_steps=scale.a2c_steps,
        disc_iterations=scale.disc_max,
        gail_steps=scale.gail_steps,
        lambdas=scale.bc_lambdas,
        episodes=scale.episodes,
        envs=scale.envs,
        disc_val_every=scale.disc_val_every,
        disc_batch=scale.disc_batch,
        reason=f"reproduce_thesis.py --scale {name}",
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="folder for every run, the results and report")
    ap.add_argument("--data", default=None, help="recordings folder (default: the cohort)")
    ap.add_argument("--source", nargs="+", default=None, help="only these sources in --data")
    ap.add_argument("--player", nargs="+", default=None, help="only these players in --data")
    ap.add_argument(
        "--holdout-players",
        nargs="+",
        default=None,
        metavar="PLAYER",
        help="players every held-out component leaves out (train --exclude-player) and the "
        "held-out evaluations score (default with the cohort: P03 P07 P11; without it, --data "
        "gets no held-out stages)",
    )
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
    ap.add_argument(
        "--thesis-only",
        action="store_true",
        help="only the thesis's stages (and bc, for the evaluation's BC row): skip disc-bc, "
        "evaluate-bc and the held-out stages (the report names them as not run)",
    )
    ap.add_argument(
        "--print-plan",
        action="store_true",
        help="print every stage's command (from OUT's current state) and the settings against "
        "the thesis's, and run nothing",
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
    if args.data is not None and not Path(args.data).exists():
        raise SystemExit(f"--data {args.data} does not exist")
    hl = human_likeness()

    if args.holdout_players is None and args.data is None:
        args.holdout_players = list(hl.COHORT_HOLDOUT)
    out = Path(args.out)
    if not args.print_plan:
        out.mkdir(parents=True, exist_ok=True)
    p = Pipeline(out, scale, args, plan=args.print_plan)
    p.state.setdefault("_scale", {"wall_s": 0.0})["params"] = asdict(scale)
    p.state["_scale"]["done"] = True
    p.state["_scale"]["overridden"] = sorted(overrides)
    start = time.monotonic()
    if args.print_plan:
        print(
            f"# plan: --scale {args.scale}"
            + (
                " with --jobs 2: lane 1 (a2c, disc) runs beside lane 2 (gail-*)"
                if args.jobs == 2
                else ""
            )
            + "; nothing is run",
            flush=True,
        )
    data = stage_cohort(p) if args.data is None else Path(args.data)
    dflags = data_flags(args, data)
    from collector.env import EnvConfig

    cohort_env = None
    if args.data is None:  # the environment `invaders cohort` records in
        cohort_env = EnvConfig(
            **({"max_episode_frames": scale.max_frames} if scale.max_frames else {})
        )
    train_a2c_flags = [*a2c_flags(scale), *env_flags(data, cohort_env)]

    def hybrid_lane() -> tuple[Path, Path]:
        a2c = stage_train(p, "a2c", "a2c", scale.a2c_steps, train_a2c_flags)
        return a2c, stage_discriminator(p, a2c, dflags)

    def gail_lane() -> list[Path]:
        a2c_gen = [*dflags, *gail_flags(scale, "a2c")]
        gail = stage_train(p, "gail-a2c", "gail", scale.gail_steps, a2c_gen)
        n = scale.gail_steps
        betas = [
            stage_train(p, f"gail-beta{b:g}", "gail", n, [*a2c_gen, "--beta", f"{b:g}"])
            for b in scale.betas
        ]
        trpo_flags = [*dflags, *gail_flags(scale, "trpo")]
        trpo = stage_train(p, "gail-trpo", "gail", scale.trpo_steps, trpo_flags)
        return [gail, trpo, *betas]  # the evaluation's order

    checks = issue_20_preset(scale, args.scale)

    def issue_20_stages(a2c: Path, disc: Path, gails: list[Path]) -> None:
        """Issue 20's rows (not from the thesis): in-sample, the uniform and BC rows beside
        the thesis's and the BC-hybrid (its discriminator trained against BC: A2C's has seen
        nothing of BC's play); held out, every component retrained without the held-out
        players (A2C reads no recordings and is reused) and scored on them alone."""
        train_disc = [*dflags, "--batch-size", str(scale.disc_batch)]
        train_disc += ["--val-every", str(scale.disc_val_every)]
        train_disc += ["--save-every", str(scale.disc_save_every)]
        bc = stage_train(p, "bc", "bc", scale.bc_updates, dflags)
        if args.thesis_only:
            stage_evaluate(p, dflags, [a2c, *gails, "uniform", bc], (a2c, disc))
            print(f"[{', '.join(NOT_THESIS_STAGES)}] --thesis-only: not run", flush=True)
            return
        disc_bc = stage_train(
            p, "disc-bc", "discriminator", scale.disc_max, train_disc, ["--agent", str(bc)]
        )
        stage_evaluate(p, dflags, [a2c, *gails, "uniform", bc], (a2c, disc))
        hl.evaluate(p, "evaluate-bc", checks, dflags, [], [], (bc, disc_bc))
        if not args.holdout_players:
            print("[heldout-*] no --holdout-players: no held-out stages", flush=True)
            return
        runs = hl.train_rows(
            p, checks, dflags, args.holdout_players, [], HELDOUT, a2c=a2c, jobs=args.jobs
        )
        hl.evaluate_rows(p, checks, dflags, args.holdout_players, runs, HELDOUT)

    # The GAIL runs need neither the A2C agent nor the discriminator: with --jobs 2 they train
    # beside them, each child with its share of the cores.
    if args.print_plan:
        p.lanes = args.jobs
        (a2c, disc), gails = hybrid_lane(), gail_lane()
        p.lanes = 1
        issue_20_stages(a2c, disc, gails)
        synthetic = "cohort" if args.data is None else None
        print(f"[report] {out / 'report.md'}\n\n## Settings against the thesis's\n")
        print(
            "\n".join(settings_table(settings_rows(scale, args.scale, set(overrides), synthetic)))
        )
        return 0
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
    p.lanes = 1
    issue_20_stages(a2c, disc, gails)
    report = write_report(p, data, p.out / "results")
    print(f"wrote {report} ({time.monotonic() - start:.0f} s this invocation)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
