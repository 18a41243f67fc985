"""``invaders sweep train ALGORITHM --grid KEY=V1,V2 ... --out SWEEP_DIR [-- TRAIN FLAGS]``.

One ordinary run folder per grid point (``SWEEP_DIR/runs/<key=value,...>``), each trained by
``invaders train`` itself: here one after another, ``--parallel N`` at once as child processes
(each in its own process group, stopped with SIGINT on Ctrl-C so it saves its checkpoint), or
with ``--cluster`` as Ray tasks, each with its own CPU/GPU request (see :mod:`analysis.cluster`).

Before anything starts, the grid is bounded (:data:`MAX_GRID_POINTS`) and every point's command
line is parsed by the train command's own parser and built into its config dataclass, whose
``__post_init__`` checks each value's range (so ``--steps -5`` or a NaN learning rate is refused
and the refused sweep leaves no folder).
``SWEEP_DIR/sweep.json`` records the sweep and each run's status; running the same command
again skips finished runs, resumes interrupted ones with ``train --resume`` and retries failed
ones. ``summary.csv`` and ``summary.md`` hold each run's final metrics (the last row of its
``metrics.csv``), rewritten as runs finish. Each run's output goes to ``SWEEP_DIR/logs/``.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import itertools
import json
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from collector.errors import InvadersError
from collector.outputs import write_csv, write_json, write_text
from collector.settings import check_number

MANIFEST = "sweep.json"
MANIFEST_VERSION = 1
# Flags a sweep sets itself for every run.
_OWN_FLAGS = {"out", "resume", "overwrite", "help"}
# How long a run may take to save its checkpoint after SIGINT before its group is killed.
STOP_GRACE_S = 60.0
#: The most grid points one sweep may have: checked before any point is built, so a grid of
#: 1,000 x 1,000 values is refused at once instead of being parsed for minutes.
MAX_GRID_POINTS = 1000


@dataclass
class GridPoint:
    """One run of the sweep: ``values`` (key -> value text, in grid order), ``flags`` (the
    train flags that set them) and ``name`` (its folder under ``runs/``)."""

    name: str
    values: dict[str, str]
    flags: list[str]


# -- the grid, checked against ``invaders train``'s own settings ----------------------------------
class _Refusal(argparse.ArgumentParser):
    """An argparse parser that raises instead of printing usage and exiting."""

    def error(self, message: str):
        raise InvadersError(message)


def _train_parser(algorithm: str) -> argparse.ArgumentParser:
    """``invaders train ALGORITHM``'s arguments, as the train command adds them."""
    from models.configs import ALGORITHMS
    from models.training import add_algorithm_arguments

    if algorithm not in ALGORITHMS:
        raise InvadersError(f"sweep train takes one of {', '.join(ALGORITHMS)}, not {algorithm!r}")
    parser = _Refusal(prog=f"invaders train {algorithm}", add_help=False)
    add_algorithm_arguments(parser, algorithm)
    return parser


def parse_grid(specs: list[str]) -> list[tuple[str, list[str]]]:
    """``["seed=0,1", "beta=0,0.1"]`` -> ``[("seed", ["0", "1"]), ("beta", ["0", "0.1"])]``."""
    grid: list[tuple[str, list[str]]] = []
    for spec in specs:
        key, sep, values = spec.partition("=")
        key = key.strip().removeprefix("--").replace("-", "_")
        items = [v.strip() for v in values.split(",")]
        if not sep or not key or not all(items):
            raise InvadersError(f"--grid takes KEY=VALUE,VALUE,... (e.g. seed=0,1,2), not {spec!r}")
        if any(k == key for k, _ in grid):
            raise InvadersError(f"--grid gives {key} twice; list all its values in one --grid")
        if len(set(items)) != len(items):
            raise InvadersError(f"--grid {spec!r} repeats a value")
        grid.append((key, items))
    if not grid:
        raise InvadersError("give at least one --grid KEY=VALUE,VALUE,...")
    return grid


def _folder_name(values: dict[str, str]) -> str:
    text = ",".join(f"{k}={v}" for k, v in values.items())
    return re.sub(r"[^\w.=,\-]+", "_", text)


def grid_points(
    algorithm: str, grid: list[tuple[str, list[str]]], train_args: list[str]
) -> list[GridPoint]:
    """Every combination of the grid (the first key varies slowest), each checked by parsing
    its whole ``invaders train ALGORITHM`` command line with the train command's parser."""
    from models.training import train_flags

    parser = _train_parser(algorithm)
    options = train_flags(algorithm)
    for key, _ in grid:
        if key in _OWN_FLAGS:
            raise InvadersError(f"--grid cannot set --{key.replace('_', '-')}: the sweep sets it")
        if key not in options:
            known = ", ".join(sorted(k for k in options if k not in _OWN_FLAGS))
            flag = key.replace("_", "-")
            raise InvadersError(f"train {algorithm} has no flag --{flag} (it has: {known})")
    for token in train_args:
        flag = token.split("=", 1)[0].removeprefix("--").replace("-", "_")
        if token.startswith("--") and flag in _OWN_FLAGS:
            raise InvadersError(f"the train flags after -- cannot hold {token}: the sweep sets it")
    size = math.prod(len(values) for _, values in grid)
    if size > MAX_GRID_POINTS:
        shape = " x ".join(str(len(values)) for _, values in grid)
        raise InvadersError(
            f"the grid has {size:,} points ({shape}); a sweep takes at most {MAX_GRID_POINTS:,}"
        )
    try:
        parser.parse_args(["--out", "RUN", *train_args])
    except InvadersError as exc:
        raise InvadersError(f"the train flags after -- do not parse: {exc}") from None
    points, names = [], set()
    for combo in itertools.product(*(values for _, values in grid)):
        values = dict(zip((k for k, _ in grid), combo, strict=True))
        flags = []
        for key, value in values.items():
            flags += [options[key], value]
        shown = ",".join(f"{k}={v}" for k, v in values.items())
        try:
            parsed = parser.parse_args(["--out", "RUN", *train_args, *flags])
        except InvadersError as exc:
            raise InvadersError(f"--grid point {shown} does not parse: {exc}") from None
        try:
            _build_point_config(algorithm, parsed)
        except InvadersError as exc:
            raise InvadersError(f"--grid point {shown} is refused: {exc}") from None
        name = _folder_name(values)
        if name in names:
            raise InvadersError(f"two grid points share the folder name {name}")
        names.add(name)
        points.append(GridPoint(name, values, flags))
    if algorithm != "a2c" and "--data" not in train_args and "data" not in dict(grid):
        raise InvadersError(f"train {algorithm} needs its recordings: add -- --data PATH ...")
    return points


def _build_point_config(algorithm: str, parsed: argparse.Namespace) -> None:
    """Build the point's config (and, for a2c, its env config) as ``invaders train`` does:
    the settings layer checks every value's type and range."""
    from collector.env_config import env_config_from
    from models.training import build_config

    parsed.algorithm = algorithm
    build_config(parsed, None)  # resume is False here: the config is built from the flags
    if algorithm == "a2c":
        env_config_from(parsed)


def _resume_flags(algorithm: str, argv: list[str]) -> list[str]:
    """``argv`` without the hyperparameters (``train --resume`` takes the run's own), except
    the run length, which --resume may extend."""
    import dataclasses

    from collector.settings import flag_name
    from models.configs import ALGORITHMS
    from models.training import config_flags

    entry = ALGORITHMS[algorithm]
    length = next(f for f in dataclasses.fields(entry.config) if f.name == entry.length)
    dropped = config_flags(algorithm) - {flag_name(length)}
    kept, dropping = [], False
    for token in argv:
        if token.startswith("--"):
            dropping = token.split("=", 1)[0] in dropped
        if not dropping:
            kept.append(token)
    return kept


# -- the sweep's state on disk --------------------------------------------------------------------
class SweepDir:
    """``SWEEP_DIR``: ``sweep.json`` (arguments and each run's status), ``runs/``, ``logs/``,
    ``summary.csv`` and ``summary.md``."""

    def __init__(self, path: str | Path, algorithm: str, grid, train_args: list[str], points):
        self.path = Path(path)
        self.manifest_path = self.path / MANIFEST
        self.args = {"algorithm": algorithm, "grid": grid, "train_args": list(train_args)}
        self.points = points
        self.status: dict[str, dict] = {}
        if self.manifest_path.exists():
            saved = self._read()
            if saved["args"] != json.loads(json.dumps(self.args)):
                raise InvadersError(
                    f"{self.path} holds a sweep with other arguments ({self.manifest_path}); "
                    "give the same ones to resume it, or another --out"
                )
            self.status = {
                k: v for k, v in saved["runs"].items() if isinstance(v, dict) and "status" in v
            }
        elif self.path.exists() and (not self.path.is_dir() or any(self.path.iterdir())):
            raise InvadersError(f"{self.path} exists and is not a sweep folder; give another --out")
        for p in points:
            self.status.setdefault(p.name, {"status": "pending"})
        (self.path / "runs").mkdir(parents=True, exist_ok=True)
        (self.path / "logs").mkdir(exist_ok=True)
        self.save()

    def _read(self) -> dict:
        try:
            saved = json.loads(self.manifest_path.read_text())
            if saved.get("version") != MANIFEST_VERSION or not isinstance(saved.get("runs"), dict):
                raise ValueError
            return saved
        except (OSError, ValueError, AttributeError):
            raise InvadersError(f"{self.manifest_path} is not a sweep manifest") from None

    def save(self) -> None:
        body = {"version": MANIFEST_VERSION, "args": self.args, "runs": self.status}
        write_json(self.manifest_path, body)

    def run_dir(self, point: GridPoint) -> Path:
        return self.path / "runs" / point.name

    def log_path(self, point: GridPoint) -> Path:
        return self.path / "logs" / f"{point.name}.log"

    def argv(self, point: GridPoint, run_dir: Path | str) -> list[str]:
        """The ``invaders`` arguments that train (or resume) this point into ``run_dir``."""
        algorithm = self.args["algorithm"]
        flags = [*self.args["train_args"], *point.flags]
        here = self.run_dir(point)
        if (here / "checkpoint.pt").is_file():
            flags = _resume_flags(algorithm, flags)
            return ["train", algorithm, "--out", str(run_dir), "--resume", *flags]
        # A run that died before its first checkpoint starts again.
        start = ["--overwrite"] if here.exists() and any(here.iterdir()) else []
        return ["train", algorithm, "--out", str(run_dir), *start, *flags]

    def finish(self, point: GridPoint, returncode: int, seconds: float) -> None:
        status = "done" if returncode == 0 else "interrupted" if returncode == 130 else "failed"
        self.status[point.name] = {"status": status, "returncode": returncode, "seconds": seconds}
        self.save()
        self.write_summary()

    def write_summary(self) -> list[dict]:
        """``summary.csv`` / ``summary.md``: one row per grid point, with its final metrics."""
        keys = [k for k, _ in self.args["grid"]]
        rows, metric_cols = [], []
        for p in self.points:
            final = _final_metrics(self.run_dir(p) / "metrics.csv")
            metric_cols += [c for c in final if c not in metric_cols]
            rows.append({"run": p.name, **p.values, **self.status[p.name], **final})
        columns = ["run", *keys, "status", "seconds", *metric_cols]
        write_csv(
            self.path / "summary.csv", [columns, *([r.get(c, "") for c in columns] for r in rows)]
        )
        lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
        for r in rows:
            lines.append("| " + " | ".join(_cell(r.get(c)) for c in columns) + " |")
        write_text(self.path / "summary.md", "\n".join(lines) + "\n")
        return rows


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.1f}"
    return str(v)


def _final_metrics(path: Path) -> dict[str, str]:
    """The last row of a run's ``metrics.csv`` (empty if it has none or cannot be read)."""
    try:
        with open(path, newline="") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError, csv.Error):
        return {}
    if len(rows) < 2 or len(rows[-1]) != len(rows[0]):
        return {}
    return dict(zip(rows[0], rows[-1], strict=True))


# -- running the points ---------------------------------------------------------------------------
def _child_env(threads: int) -> dict[str, str]:
    env = dict(os.environ)
    env["OMP_NUM_THREADS"] = str(max(1, threads))
    return env


def _stop_group(proc: subprocess.Popen, grace: float = STOP_GRACE_S) -> None:
    """SIGINT to the run's process group (it saves its checkpoint), then SIGKILL if need be."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGINT)
    try:
        proc.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    with contextlib.suppress(ProcessLookupError):  # anything the run left in its group
        os.killpg(proc.pid, signal.SIGKILL)


def run_local(sweep: SweepDir, points: list[GridPoint], parallel: int, report) -> None:
    """Train ``points`` as child ``invaders train`` processes, ``parallel`` at a time."""
    threads = max(1, (os.cpu_count() or 1) // parallel)
    todo = list(points)
    running: dict[str, tuple[GridPoint, subprocess.Popen, object, float]] = {}
    try:
        while todo or running:
            while todo and len(running) < parallel:
                point = todo.pop(0)
                log = open(sweep.log_path(point), "a")  # noqa: SIM115 - closed when it ends
                argv = sweep.argv(point, sweep.run_dir(point))
                cmd = [sys.executable, "-m", "invaders", *argv]
                log.write(f"$ invaders {' '.join(cmd[3:])}\n")
                log.flush()
                proc = subprocess.Popen(
                    cmd,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL,
                    env=_child_env(threads),
                    start_new_session=True,  # its own process group, stopped by us
                )
                running[point.name] = (point, proc, log, time.perf_counter())
            time.sleep(0.2)
            for name, (point, proc, log, t0) in list(running.items()):
                if proc.poll() is not None:
                    log.close()
                    del running[name]
                    now = time.perf_counter()
                    sweep.finish(point, proc.returncode, now - t0)
                    report(point, [now - r[3] for r in running.values()], parallel)
    except BaseException:
        for point, proc, log, t0 in running.values():
            _stop_group(proc)
            log.close()
            sweep.finish(point, 130, time.perf_counter() - t0)
        raise


def train_task(argv: list[str], files: list, cwd: str, threads: int) -> tuple[int, list, str]:
    """On a Ray worker: ``invaders ARGV`` with the run folder in a temporary folder (filled
    with ``files`` first, to resume); returns (exit status, the run folder's files, output)."""
    from analysis.cluster import read_files, setup_worker, write_files

    setup_worker(threads)
    with tempfile.TemporaryDirectory(prefix="invaders-sweep-") as tmp:
        run_dir = Path(tmp) / "run"
        run_dir.mkdir()
        write_files(run_dir, files)
        argv = [str(run_dir) if a == "{RUN_DIR}" else a for a in argv]
        proc = subprocess.run(
            [sys.executable, "-m", "invaders", *argv],
            cwd=cwd if os.path.isdir(cwd) else tmp,
            env=_child_env(threads),
            capture_output=True,
            text=True,
            stdin=subprocess.DEVNULL,
        )
        names = [p.name for p in run_dir.iterdir() if p.is_file() and not p.name.startswith(".")]
        return proc.returncode, read_files(run_dir, sorted(names)), proc.stdout + proc.stderr


def run_ray(
    sweep: SweepDir, points: list[GridPoint], ray, cpus: float, gpus: float, report
) -> None:
    """Train ``points`` as Ray tasks, each asking for ``cpus`` CPUs and ``gpus`` GPUs."""
    from analysis.cluster import read_files, remote, write_files

    task = remote(ray, train_task, cpus=cpus, gpus=gpus)
    try:  # how many tasks the cluster runs at once, for the ETA
        at_once = max(1, int(ray.cluster_resources().get("CPU", 1) // cpus))
    except Exception:  # an ETA is not worth failing the sweep for
        at_once = 1
    pending = {}
    for point in points:
        here = sweep.run_dir(point)
        files = []
        if (here / "checkpoint.pt").is_file():  # resumed on the worker from the caller's files
            names = [p.name for p in here.iterdir() if p.is_file() and p.name[0] != "."]
            files = read_files(here, sorted(names))
        argv = sweep.argv(point, "{RUN_DIR}")
        argv = [a for a in argv if a != "--overwrite"]  # the worker's folder starts empty
        pending[task.remote(argv, files, os.getcwd(), max(1, int(cpus)))] = (point, time.time())
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                point, t0 = pending.pop(ref)
                try:
                    rc, files, output = ray.get(ref)
                except ray.exceptions.RayError as exc:
                    rc, files, output = 1, [], f"the task failed on the cluster: {exc}\n"
                with open(sweep.log_path(point), "a") as log:
                    log.write(f"$ invaders {' '.join(sweep.argv(point, '{RUN_DIR}'))}\n{output}")
                if files:
                    write_files(sweep.run_dir(point), files, overwrite=True)
                now = time.time()
                sweep.finish(point, rc, now - t0)
                report(point, [now - t for _, t in pending.values()], at_once)
    except BaseException:
        for ref, (point, t0) in pending.items():
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)
            sweep.finish(point, 130, time.time() - t0)
        raise


def sweep_eta(took_s: list[float], left: int, running_s: list[float], at_once: int) -> float:
    """Seconds until the sweep ends: ``left`` runs still to finish (``running_s``: how long each
    of those already running has run), each taking the mean of ``took_s`` (the finished runs'
    times), ``at_once`` at a time."""
    if left <= 0 or not took_s:
        return 0.0
    mean = sum(took_s) / len(took_s)
    work = left * mean - sum(min(s, mean) for s in running_s)
    return max(0.0, work) / max(1, min(at_once, left))


def sweep_train(
    algorithm: str,
    grid_specs: list[str],
    out: str | Path,
    train_args: list[str] = (),
    *,
    parallel: int = 1,
    ray=None,
    run_cpus: float = 1,
    run_gpus: float = 0,
) -> list[dict]:
    """Run the sweep (or what is left of it) and return the summary rows.

    ``ray`` (a connected ``ray`` module) runs the points as Ray tasks; otherwise ``parallel``
    child processes train at once here.
    """
    check_run_flags(parallel, run_cpus, run_gpus)
    train_args = list(train_args)
    grid = parse_grid(list(grid_specs))
    points = grid_points(algorithm, grid, train_args)
    sweep = SweepDir(out, algorithm, grid, train_args, points)
    todo = [p for p in points if sweep.status[p.name]["status"] != "done"]
    skipped = len(points) - len(todo)
    if skipped:
        print(f"{skipped} of {len(points)} runs already finished; skipped", file=sys.stderr)
    t0, took = time.perf_counter(), []

    def report(point: GridPoint, running_s: list[float], at_once: int) -> None:
        from models.common import format_duration

        state = sweep.status[point.name]
        took.append(state["seconds"])
        finished = len(took)
        elapsed = time.perf_counter() - t0
        left = len(todo) - finished
        eta = sweep_eta(took, left, running_s, at_once)
        eta = f", ETA {format_duration(eta)}" if left else ""
        line = f"run {finished}/{len(todo)} {point.name}: {state['status']}"
        if state["status"] == "failed":
            line += f" (exit {state['returncode']}; see {sweep.log_path(point)})"
        print(f"{line} [{format_duration(elapsed)} elapsed{eta}]", file=sys.stderr, flush=True)

    previous = signal.getsignal(signal.SIGTERM)

    def on_term(signum, frame):
        raise KeyboardInterrupt

    with contextlib.suppress(ValueError):  # not the main thread: leave SIGTERM alone
        signal.signal(signal.SIGTERM, on_term)
    try:
        if ray is not None:
            run_ray(sweep, todo, ray, run_cpus, run_gpus, report)
        else:
            run_local(sweep, todo, parallel, report)
    finally:
        with contextlib.suppress(ValueError, TypeError):
            signal.signal(signal.SIGTERM, previous)
    return sweep.write_summary()


def check_run_flags(parallel: int, run_cpus: float, run_gpus: float) -> None:
    """``--parallel`` at least 1, ``--run-cpus`` above 0, ``--run-gpus`` at least 0."""
    check_number(parallel, "--parallel", minimum=1)
    check_number(run_cpus, "--run-cpus", above=0, kind=float)
    check_number(run_gpus, "--run-gpus", minimum=0, kind=float)


# -- the command ----------------------------------------------------------------------------------
def add_sweep(p: argparse.ArgumentParser) -> None:
    from analysis.cluster import add_cluster_flag
    from models.configs import ALGORITHMS

    what = "Train one ordinary run folder per grid point (SWEEP_DIR/runs/KEY=V,...): one "
    what += "after another, --parallel N at once, or as Ray tasks with --cluster. Flags after "
    what += "-- go to every `invaders train` run. Running the same command again skips "
    what += "finished runs and resumes interrupted ones. SWEEP_DIR/summary.csv and summary.md "
    what += "hold each run's final metrics."
    p.description = what
    kinds = p.add_subparsers(dest="what", metavar="train", required=True)
    t = kinds.add_parser("train", help="sweep `invaders train ALGORITHM`", description=what)
    algos = t.add_subparsers(dest="algorithm", metavar="ALGORITHM", required=True)
    for name in ALGORITHMS:
        a = algos.add_parser(name, help=f"sweep `invaders train {name}`", description=what)
        a.add_argument(
            "--grid",
            action="append",
            required=True,
            metavar="KEY=V1,V2",
            help="a train flag and its values, e.g. seed=0,1,2 (repeat: every combination runs)",
        )
        a.add_argument("--out", required=True, metavar="SWEEP_DIR", help="the sweep's folder")
        a.add_argument("--parallel", type=int, default=None, help="runs at once here (default 1)")
        add_cluster_flag(a, "the grid points")
        a.add_argument(
            "--run-cpus", type=float, default=None, help="with --cluster: CPUs per Ray task (1)"
        )
        a.add_argument(
            "--run-gpus", type=float, default=None, help="with --cluster: GPUs per Ray task (0)"
        )
        a.add_argument("train_args", nargs="*", metavar="-- TRAIN_FLAGS", help="for every run")
        a.set_defaults(func=cmd_sweep)


def cmd_sweep(args: argparse.Namespace) -> int:
    train_args = list(args.train_args)
    # A flag the chosen backend would ignore is refused, not dropped in silence.
    if args.cluster and args.parallel is not None:
        raise InvadersError("--parallel runs child processes here; with --cluster, Ray decides")
    if not args.cluster:
        given = (("--run-cpus", args.run_cpus), ("--run-gpus", args.run_gpus))
        ignored = [flag for flag, value in given if value is not None]
        if ignored:
            raise InvadersError(f"{' and '.join(ignored)} size each Ray task; they need --cluster")
    run = dict(
        parallel=1 if args.parallel is None else args.parallel,
        run_cpus=1.0 if args.run_cpus is None else args.run_cpus,
        run_gpus=0.0 if args.run_gpus is None else args.run_gpus,
    )
    check_run_flags(**run)
    try:
        if args.cluster:
            from analysis.cluster import connect

            # bad input fails before a cluster is started
            grid_points(args.algorithm, parse_grid(args.grid), train_args)
            with connect(args.cluster) as ray:
                rows = sweep_train(args.algorithm, args.grid, args.out, train_args, ray=ray, **run)
        else:
            rows = sweep_train(args.algorithm, args.grid, args.out, train_args, **run)
    except KeyboardInterrupt:
        print(
            f"\ninterrupted: each run saved its checkpoint; run the same command to resume "
            f"the sweep in {args.out}",
            file=sys.stderr,
        )
        return 130
    print((Path(args.out) / "summary.md").read_text(), end="")
    failed = [r["run"] for r in rows if r["status"] != "done"]
    print(f"{len(rows) - len(failed)} of {len(rows)} runs done; summary in {args.out}/summary.csv")
    if failed:
        print(f"not done: {', '.join(failed)} (logs in {args.out}/logs)", file=sys.stderr)
        return 1
    return 0
