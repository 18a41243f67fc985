"""The pipeline's stages: :class:`Pipeline` (the shared state in ``OUT/stages.json``, each
stage the project's own command run as a child process, resume, ``--print-plan``, the lanes
of ``--jobs 2``), and the stages both experiments use: the cohort, a training run, the
early-stopped discriminator and an evaluation.

A stage is skipped when ``stages.json`` says it finished with the same parameters, continued
with ``--resume`` when it was interrupted, and with ``plan`` only printed: nothing is run and
nothing is written."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from analysis.pipeline.results import fmt, read_metrics
from collector.outputs import write_json

if TYPE_CHECKING:
    from analysis.pipeline.presets import Scale
    from collector.env import EnvConfig

#: the project's root, put on the children's PYTHONPATH
ROOT = Path(__file__).resolve().parents[2]
#: the stage (and folder) prefix of the held-out components and evaluations
HELDOUT = "heldout-"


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
            write_json(self.state_path, self.state)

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

    def two_lanes(self, first, second, jobs: int):
        """``(first(), second())``: one after the other with ``jobs`` 1 or in a plan (which
        shows each child's share of the cores all the same), else side by side from two
        threads; the stages after them get every core again."""
        if jobs == 1 or self.plan:
            self.lanes = jobs
            results = first(), second()
        else:
            self.lanes = 2
            pool = ThreadPoolExecutor(max_workers=2)
            lanes = pool.submit(self.lane, first), pool.submit(self.lane, second)
            try:
                results = lanes[0].result(), lanes[1].result()
            except KeyboardInterrupt:  # the children got it too: each saves and stops
                pool.shutdown(wait=True)
                raise SystemExit("\ninterrupted; rerun the same command to resume") from None
            finally:
                pool.shutdown(wait=True)
        self.lanes = 1
        return results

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
        write_json(sel_path, sel)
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
