"""The Ray backend (analysis.cluster): an evaluation on Ray writes the same table, byte for
byte, as one played here; tasks are retried; files come back checked; a sweep trains on Ray;
nothing of the cluster is left running. Everything stays on this machine (a local
``ray.init(num_cpus=2)``)."""

import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from analysis.cluster import (
    INSTALL_HINT,
    RayRollouts,
    RolloutJob,
    ray_available,
    remote,
    write_files,
)
from analysis.evaluate import evaluate
from analysis.rollout import RolloutOptions, ScriptedAgent, ScriptedSpec, rollout
from analysis.sweep import sweep_train
from collector.errors import InvadersError
from collector.recording import Recording

from . import test_evaluate
from .conftest import SHORT, run_cli

SAMPLE = "recordings/sample"
checkpoints = test_evaluate.checkpoints  # the fixture: an untrained A2C and discriminator
needs_ray = pytest.mark.skipif(not ray_available(), reason="Ray (the cluster extra) is missing")


@pytest.fixture(scope="module")
def ray_local():
    """One local Ray node for the module, on this machine only; stopped at the end, and its
    session folder (Ray's default is /tmp/ray, kept) removed."""
    import ray

    # short: Ray's sockets live under it, and a socket's path may not exceed 107 bytes
    temp = tempfile.mkdtemp(prefix="ray-", dir="/tmp")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, _temp_dir=temp)
    session = Path(ray._private.worker._global_node.get_session_dir_path()).name
    yield ray, session
    ray.shutdown()
    shutil.rmtree(temp, ignore_errors=True)


def _session_processes(session: str) -> list[str]:
    """Command lines of the processes of this Ray session (raylet, gcs, ray:: workers)."""
    found = []
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            cmd = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if session in cmd:
            found.append(cmd)
    return found


def test_files_from_a_worker_are_checked(tmp_path):
    out = tmp_path / "out"
    for bad in ([("../x.h5", b"1")], [("a/b.h5", b"1")], [("x.h5", "text")], "x", [("..", b"")]):
        with pytest.raises(InvadersError):
            write_files(out, bad)
    with pytest.raises(InvadersError, match="unexpected"):
        write_files(out, [("other.h5", b"1")], allowed={"a-env00.h5"})
    assert not out.exists() or not any(out.iterdir())  # nothing written before all checked
    (out / "x.h5").parent.mkdir(parents=True, exist_ok=True)
    (out / "x.h5").write_bytes(b"old")
    with pytest.raises(InvadersError, match="already exists"):
        write_files(out, [("x.h5", b"new")])
    assert (out / "x.h5").read_bytes() == b"old"
    (out / "d.h5").mkdir()
    with pytest.raises(InvadersError, match="not a regular file"):
        write_files(out, [("d.h5", b"new")], overwrite=True)
    assert write_files(out, [("x.h5", b"new")], overwrite=True) == [out / "x.h5"]
    assert (out / "x.h5").read_bytes() == b"new"


def test_cluster_without_ray_says_how_to_install_it(tmp_path):
    """A --cluster command on an install without the extra: one sentence, exit 2."""
    shadow = tmp_path / "noray"
    (shadow / "ray").mkdir(parents=True)
    (shadow / "ray" / "__init__.py").write_text("raise ImportError('no ray here')\n")
    path = os.pathsep.join([str(shadow), os.environ.get("PYTHONPATH", "")])
    r = run_cli(
        *("rollout", "--scripted", "random", "--episodes", "1", "--out", str(tmp_path / "r")),
        *("--cluster", "auto"),
        env={"PYTHONPATH": path},
    )
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip() == f"invaders: error: {INSTALL_HINT}"
    assert not (tmp_path / "r").exists()


def test_episodes_per_task_is_checked_before_anything_runs(tmp_path):
    out = tmp_path / "r"
    base = ["rollout", "--scripted", "random", "--episodes", "2", "--out", str(out)]
    r = run_cli(*base, "--episodes-per-task", "1")
    assert r.returncode == 2 and "give --cluster" in r.stderr and "Traceback" not in r.stderr
    r = run_cli(*base, "--cluster", "local", "--episodes-per-task", "0")
    assert r.returncode == 2 and "--episodes-per-task must be" in r.stderr
    assert not out.exists()


@needs_ray
def test_evaluate_on_ray_writes_the_same_table(tmp_path, checkpoints, ray_local):
    ray, _ = ray_local
    a2c, disc = checkpoints
    args = dict(
        agents=[str(a2c)],
        hybrid=(str(a2c), str(disc)),
        lambdas=[0.5],
        episodes=2,
        num_envs=2,
        seed=3,
        bootstrap=100,
    )
    evaluate([SAMPLE], tmp_path / "here", **args)
    executor = RayRollouts(ray)
    evaluate([SAMPLE], tmp_path / "ray", executor=executor, **args)
    for name in ("table.csv", "table.md"):
        assert (tmp_path / "ray" / name).read_bytes() == (tmp_path / "here" / name).read_bytes()
    # the rollouts came back as recordings, one file per env, like a local row's
    assert sorted(p.name for p in (tmp_path / "ray" / "rollouts" / "a2c.pt").iterdir()) == [
        "a2c.pt-env00.h5",
        "a2c.pt-env01.h5",
    ]
    # --resume on Ray: a lost row is played again, the table is the same
    table = (tmp_path / "ray" / "table.csv").read_bytes()
    shutil.rmtree(tmp_path / "ray" / "rollouts" / "hybrid_lam_0.500")
    (tmp_path / "ray" / "table.csv").unlink()
    evaluate([SAMPLE], tmp_path / "ray", resume=True, executor=RayRollouts(ray), **args)
    assert (tmp_path / "ray" / "table.csv").read_bytes() == table


@needs_ray
@pytest.mark.slow  # CI time: 60 s; test_evaluate_on_ray_writes_the_same_table stays
def test_rows_split_into_chunks_of_episodes_write_the_same_table(tmp_path, checkpoints, ray_local):
    """--episodes-per-task: a row's episodes as several Ray tasks (episodes k.., own files);
    the table equals one played here, and a resume with another chunking replaces the row's
    files of the old layout."""
    ray, _ = ray_local
    a2c, disc = checkpoints
    args = dict(
        hybrid=(str(a2c), str(disc)), lambdas=[0.5, 1.0], episodes=3, num_envs=2, seed=4,
        bootstrap=100,
    )  # fmt: skip
    evaluate([SAMPLE], tmp_path / "here", **args)
    evaluate([SAMPLE], tmp_path / "ray", executor=RayRollouts(ray, episodes_per_task=2), **args)
    table = (tmp_path / "here" / "table.csv").read_bytes()
    assert (tmp_path / "ray" / "table.csv").read_bytes() == table
    row = tmp_path / "ray" / "rollouts" / "hybrid_lam_0.500"
    assert sorted(p.name for p in row.iterdir()) == [
        "hybrid_lam_0.500-ep00000-env00.h5",
        "hybrid_lam_0.500-ep00000-env01.h5",
        "hybrid_lam_0.500-ep00002-env00.h5",
    ]
    (row / "hybrid_lam_0.500-ep00002-env00.h5").unlink()  # a chunk lost
    (tmp_path / "ray" / "table.csv").unlink()
    evaluate(
        [SAMPLE], tmp_path / "ray", resume=True,
        executor=RayRollouts(ray, episodes_per_task=1), **args,
    )  # fmt: skip
    assert (tmp_path / "ray" / "table.csv").read_bytes() == table
    assert sorted(p.name for p in row.iterdir()) == [
        f"hybrid_lam_0.500-ep{k:05d}-env00.h5" for k in range(3)
    ]
    with pytest.raises(InvadersError, match="at least 1"):
        RayRollouts(ray, episodes_per_task=0)


@needs_ray
def test_a_rollout_on_ray_plays_the_same_episodes(tmp_path, ray_local):
    ray, _ = ray_local
    options = dict(episodes=3, num_envs=2, seed=11, config=SHORT, name="rnd")
    here = rollout(ScriptedAgent("random", 0.0), tmp_path / "here", progress=False, **options)
    executor = RayRollouts(ray)
    job = RolloutJob(ScriptedSpec("random"), tmp_path / "ray", RolloutOptions(**options))
    there = executor.result(executor.submit(job))
    assert [p.name for p in there] == [p.name for p in here]
    for a, b in zip(here, there, strict=True):
        with Recording(a) as ra, Recording(b) as rb:
            assert [e.seed for e in ra] == [e.seed for e in rb]
            for ea, eb in zip(ra, rb, strict=True):
                assert np.array_equal(ea.actions, eb.actions)
    # a second rollout into the same folder is refused before anything is played
    with pytest.raises(InvadersError, match="already holds"):
        executor.submit(job)


def _dies_once(marker: str, how: str) -> int:
    """A task that fails on its first try (its worker exits, or it raises), then succeeds."""
    path = Path(marker)
    tries = int(path.read_text()) + 1 if path.exists() else 1
    path.write_text(str(tries))
    if tries == 1 and how == "exit":
        os._exit(1)  # the worker dies, as on a lost node
    if tries == 1 and how == "oserror":
        raise OSError("a disk hiccup")
    if how == "bad-input":
        raise InvadersError("a bad checkpoint")
    return tries


@needs_ray
def test_failed_tasks_are_retried_and_bad_input_is_not(tmp_path, ray_local):
    ray, _ = ray_local
    task = remote(ray, _dies_once)
    assert ray.get(task.remote(str(tmp_path / "exit"), "exit")) == 2
    assert ray.get(task.remote(str(tmp_path / "os"), "oserror")) == 2
    executor = RayRollouts(ray)
    with pytest.raises(InvadersError, match=r"^a bad checkpoint$"):
        executor._get(task.remote(str(tmp_path / "bad"), "bad-input"))
    assert (tmp_path / "bad").read_text() == "1"  # bad input is not retried


@needs_ray
def test_a_sweep_trains_on_ray(tmp_path, ray_local):
    ray, _ = ray_local
    flags = ["--data", str(Path(SAMPLE).resolve()), "--updates", "3", "--batch-size", "8"]
    flags += ["--val-every", "3", "--val-max-steps", "32"]
    rows = sweep_train("bc", ["seed=0,1"], tmp_path / "sw", flags, ray=ray)
    assert [(r["run"], r["status"], r["steps"]) for r in rows] == [
        ("seed=0", "done", "3"),
        ("seed=1", "done", "3"),
    ]
    for seed in (0, 1):
        run = tmp_path / "sw" / "runs" / f"seed={seed}"
        assert {p.name for p in run.iterdir()} >= {"checkpoint.pt", "metrics.csv", "config.json"}
    assert "seed=1" in (tmp_path / "sw" / "summary.md").read_text()


@needs_ray
def test_a_cluster_that_is_not_there_is_one_sentence(tmp_path):
    r = run_cli(
        *("rollout", "--scripted", "random", "--episodes", "1", "--out", str(tmp_path / "r")),
        *("--cluster", "127.0.0.1:1"),
    )
    assert r.returncode == 2
    assert r.stderr.strip() == (
        "invaders: error: cannot connect to the Ray cluster at 127.0.0.1:1 (Connection refused)"
    )
    # bad input is found before any cluster is asked
    r = run_cli(
        *("sweep", "train", "bc", "--grid", "foo=1", "--out", str(tmp_path / "s")),
        *("--cluster", "127.0.0.1:1", "--", "--data", SAMPLE),
    )
    assert r.returncode == 2 and "train bc has no flag --foo" in r.stderr
    assert not (tmp_path / "r").exists() and not (tmp_path / "s").exists()


@needs_ray
def test_nothing_of_the_cluster_is_left(ray_local):
    """Runs last in this module: after ``ray.shutdown()`` no raylet or ray:: worker of the
    session remains."""
    ray, session = ray_local
    assert _session_processes(session)  # the check can see the cluster while it runs
    ray.shutdown()
    deadline = time.monotonic() + 60
    while _session_processes(session) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _session_processes(session) == []
