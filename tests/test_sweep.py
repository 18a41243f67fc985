"""``invaders sweep train``: the grid is checked before anything starts; runs train in parallel
child processes, stop with their process groups on Ctrl-C, resume with ``train --resume`` and
end in a summary of their final metrics."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from analysis.sweep import MAX_GRID_POINTS, _resume_flags, parse_grid, sweep_eta
from collector.errors import InvadersError
from invaders.cli import main

from .conftest import marked_env, processes_left

SAMPLE = str(Path("recordings/sample").resolve())
# Tiny BC runs: a checkpoint every 2 updates, so a run can be stopped early and resumed.
TINY = ["--data", SAMPLE, "--updates", "40", "--batch-size", "8", "--val-every", "1000"]
TINY += ["--val-max-steps", "32", "--save-every", "2"]


def test_parse_grid():
    assert parse_grid(["seed=0,1,2", "--learning-rate=1e-3,3e-4"]) == [
        ("seed", ["0", "1", "2"]),
        ("learning_rate", ["1e-3", "3e-4"]),
    ]
    for bad in (["seed"], ["seed="], ["=1"], ["seed=0,,1"], ["seed=0,0"], ["seed=0", "seed=1"]):
        with pytest.raises(InvadersError):
            parse_grid(bad)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--grid", "foo=1"], "train bc has no flag --foo (it has: batch_size, data,"),
        (["--grid", "seed=0,x"], "--grid point seed=x does not parse: argument --seed: invalid"),
        (["--grid", "resume=1"], "--grid cannot set --resume: the sweep sets it"),
        (["--grid", "seed=0", "--", "--bogus", "1"], "the train flags after -- do not parse"),
        (["--grid", "seed=0", "--", "--out", "x"], "the train flags after -- cannot hold --out"),
    ],
)
def test_a_bad_grid_is_one_sentence_before_anything_starts(tmp_path, capsys, argv, message):
    out = tmp_path / "sw"
    if "--" in argv:
        i = argv.index("--")
        argv = [*argv[:i], "--out", str(out), *argv[i:]]
    else:
        argv = [*argv, "--out", str(out), "--", "--data", SAMPLE]
    assert main(["sweep", "train", "bc", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"invaders: error: {message}") and "\n" not in err
    assert not out.exists()


@pytest.mark.parametrize(
    ("grid", "message"),
    [
        (
            ["updates=40,-5"],
            "--grid point updates=-5 is refused: --updates must be at least 1, not -5",
        ),
        (["batch-size=0"], "--grid point batch_size=0 is refused: --batch-size must be at least 1"),
        (["learning-rate=nan"], "is refused: --learning-rate must be a finite number, not nan"),
    ],
)
def test_an_out_of_range_value_is_refused_before_anything_starts(tmp_path, capsys, grid, message):
    """Each point's config dataclass is built (its own range checks) before any run starts, and
    the refused sweep leaves no folder."""
    out = tmp_path / "sw"
    argv = ["sweep", "train", "bc", *(f"--grid={g}" for g in grid), "--out", str(out)]
    assert main([*argv, "--", "--data", SAMPLE]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err
    assert not out.exists()


def test_an_a2c_point_with_a_bad_environment_is_refused(tmp_path, capsys):
    out = tmp_path / "sw"
    assert main(["sweep", "train", "a2c", "--grid", "sticky=0,2", "--out", str(out)]) == 2
    assert (
        "--grid point sticky=2 is refused: --sticky must be below 1, not 2"
        in capsys.readouterr().err
    )
    assert not out.exists()


def test_a_huge_grid_is_refused_at_once(tmp_path, capsys):
    values = ",".join(str(i) for i in range(1000))
    out = tmp_path / "sw"
    argv = ["sweep", "train", "bc", "--grid", f"seed={values}", "--grid", f"batch-size={values}"]
    t0 = time.process_time()
    assert main([*argv, "--out", str(out), "--", "--data", SAMPLE]) == 2
    assert time.process_time() - t0 < 30  # a generous bound: it used to run for minutes
    err = capsys.readouterr().err
    assert (
        f"the grid has 1,000,000 points (1000 x 1000); a sweep takes at most {MAX_GRID_POINTS:,}"
        in err
    )
    assert not out.exists()


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--run-cpus", "-1"], "--run-cpus size each Ray task; they need --cluster"),
        (["--run-gpus", "1"], "--run-gpus size each Ray task; they need --cluster"),
        (["--run-cpus", "2", "--run-gpus", "1"], "--run-cpus and --run-gpus size each Ray task"),
        (["--parallel", "0"], "--parallel must be at least 1, not 0"),
        (["--cluster", "local", "--parallel", "2"], "with --cluster, Ray decides"),
        (["--cluster", "local", "--run-cpus", "-1"], "--run-cpus must be above 0, not -1"),
        (
            ["--cluster", "local", "--run-gpus", "nan"],
            "--run-gpus must be a finite number, not nan",
        ),
    ],
)
def test_a_flag_that_would_be_ignored_or_out_of_range_is_refused(tmp_path, capsys, flags, message):
    out = tmp_path / "sw"
    argv = ["sweep", "train", "bc", "--grid", "seed=0", "--out", str(out), *flags]
    assert main([*argv, "--", "--data", SAMPLE]) == 2  # refused before Ray is even imported
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err
    assert not out.exists()


def test_the_eta_counts_the_runs_that_train_at_once():
    # 4 runs of 10 s, 2 at a time: when the first two finish, 2 are left, one wave of 10 s
    assert sweep_eta([10.0, 10.0], 2, [], 2) == pytest.approx(10.0)
    # the first finishes at 10 s while the second has run 10 s too: 3 left, 30 - 10 s of work
    # over 2 lanes
    assert sweep_eta([10.0], 3, [10.0], 2) == pytest.approx(10.0)
    # one at a time: the old formula (mean x runs left), less what the running one has done
    assert sweep_eta([10.0, 20.0], 3, [5.0], 1) == pytest.approx(40.0)
    # a running run is counted at most at the mean, and more lanes than runs do not help
    assert sweep_eta([10.0], 1, [25.0], 4) == 0.0
    assert sweep_eta([10.0], 2, [], 8) == pytest.approx(10.0)
    assert sweep_eta([10.0], 0, [], 2) == 0.0


def test_a_bc_sweep_needs_data(tmp_path, capsys):
    assert main(["sweep", "train", "bc", "--grid", "seed=0", "--out", str(tmp_path / "s")]) == 2
    assert "needs its recordings" in capsys.readouterr().err


def test_resume_keeps_the_run_length_and_drops_the_hyperparameters():
    argv = ["--data", "a.h5", "b.h5", "--updates", "9", "--seed=3", "--batch-size", "8"]
    assert _resume_flags("bc", argv) == ["--data", "a.h5", "b.h5", "--updates", "9"]


def _wait_for(condition, what: str, timeout: float = 180) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.1)


@pytest.mark.slow  # CI time: 30 s; Ctrl-C and resume of one run stay (test_training.py)
def test_ctrl_c_stops_the_runs_and_the_same_command_resumes_them(tmp_path):
    out = tmp_path / "sw"
    argv = [sys.executable, "-m", "invaders", "sweep", "train", "bc", "--grid", "seed=0,1"]
    argv += ["--parallel", "2", "--out", str(out), "--", *TINY]
    env = {**os.environ, "PYTHONWARNINGS": "ignore", **marked_env()}
    sweep = subprocess.Popen(
        argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        start_new_session=True,
    )  # fmt: skip
    try:
        runs = [out / "runs" / "seed=0", out / "runs" / "seed=1"]
        _wait_for(lambda: all((r / "checkpoint.pt").exists() for r in runs), "two checkpoints")
        os.killpg(sweep.pid, signal.SIGINT)  # Ctrl-C in the terminal reaches the sweep's group
        _, err = sweep.communicate(timeout=120)
    finally:
        if sweep.poll() is None:
            os.killpg(sweep.pid, signal.SIGKILL)
            sweep.wait()
    assert sweep.returncode == 130, err
    assert "run the same command to resume" in err
    assert processes_left(env) == []  # the sweep and each run's process group have ended
    status = json.loads((out / "sweep.json").read_text())["runs"]
    assert {k: v["status"] for k, v in status.items()} == {
        "seed=0": "interrupted",
        "seed=1": "interrupted",
    }
    # the same command again: each run resumes from its checkpoint and finishes
    done = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "2 of 2 runs done" in done.stdout
    for seed in (0, 1):
        log = (out / "logs" / f"seed={seed}.log").read_text()
        assert f"train bc --out {out}/runs/seed={seed} --resume --data {SAMPLE} --updates 40" in log
        with open(out / "runs" / f"seed={seed}" / "metrics.csv") as fh:
            steps = [int(r["steps"]) for r in csv.DictReader(fh)]
        assert steps == list(range(1, 41))  # continued, not restarted
    with open(out / "summary.csv") as fh:
        summary = list(csv.DictReader(fh))
    assert [(r["run"], r["seed"], r["status"], r["steps"]) for r in summary] == [
        ("seed=0", "0", "done", "40"),
        ("seed=1", "1", "done", "40"),
    ]
    for r, seed in zip(summary, (0, 1), strict=True):  # final metrics = last metrics.csv row
        with open(out / "runs" / f"seed={seed}" / "metrics.csv") as fh:
            assert r["loss"] == list(csv.DictReader(fh))[-1]["loss"]
    assert (out / "summary.md").read_text().startswith("| run | seed | status | seconds |")
    # and once more: nothing left to do
    again = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=120)
    assert again.returncode == 0 and "2 of 2 runs already finished; skipped" in again.stderr
    # another grid in the same folder is refused
    other = [*argv[: argv.index("seed=0,1")], "seed=5", *argv[argv.index("seed=0,1") + 1 :]]
    r = subprocess.run(other, capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 2 and "holds a sweep with other arguments" in r.stderr
