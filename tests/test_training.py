"""Every algorithm trains end to end through the CLI on tiny budgets; resume, Ctrl-C and the
clear errors that users hit."""

import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from collector.errors import InvadersError
from collector.recording import Recording
from models.bc import BCConfig
from models.bc import train as train_bc
from models.checkpoint import load_checkpoint, save_checkpoint
from models.common import RunDir
from models.data import RecordingDataset
from models.policy import CheckpointRef, HybridSpec, build, load_discriminator, load_policy

from .conftest import run_cli

SAMPLE = "recordings/sample"


class NotAllowed:
    """An arbitrary pickled object: checkpoints must never unpickle one."""


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    path = tmp_path_factory.mktemp("cache")
    os.environ["XDG_CACHE_HOME"] = str(path)  # the CLI processes share this dataset cache
    return path


@pytest.fixture(scope="module")
def a2c_run(tmp_path_factory, cache):
    run = tmp_path_factory.mktemp("runs") / "a2c"
    r = run_cli("train", "a2c", "--out", str(run), "--steps", "160", "--device", "cpu")
    assert r.returncode == 0, r.stderr
    return run


def test_a2c_trains_resumes_and_loads(a2c_run):
    ckpt = load_checkpoint(a2c_run, "a2c", (4, 84, 84))
    assert ckpt["step"] == 160  # 4 envs x 20 steps x 2 updates
    r = run_cli("train", "a2c", "--out", str(a2c_run), "--resume", "--steps", "320")
    assert r.returncode == 0, r.stderr
    assert load_checkpoint(a2c_run, "a2c")["step"] == 320
    rows = (a2c_run / "metrics.csv").read_text().strip().splitlines()
    assert rows[0].startswith("update,steps,fps,loss") and len(rows) == 1 + 4
    assert [int(r.split(",")[1]) for r in rows[1:]] == [80, 160, 240, 320]
    policy = load_policy(a2c_run)
    p = policy.probabilities(np.zeros((2, 4, 84, 84), np.uint8))
    np.testing.assert_allclose(p.sum(1), 1.0, rtol=1e-6)


@pytest.mark.parametrize(
    ("generator", "extra"), [("a2c", []), ("trpo", []), ("trpo", ["--critic", "own"])]
)
def test_gail_trains_with_either_generator(tmp_path, cache, generator, extra):
    run = tmp_path / "gail"
    r = run_cli(
        "train",
        "gail",
        "--data",
        SAMPLE,
        "--out",
        str(run),
        "--generator",
        generator,
        "--steps",
        "80",
        "--g-steps",
        "1",
        "--val-every",
        "1",
        "--beta",
        "0.5",
        *extra,
    )
    assert r.returncode == 0, r.stderr
    ckpt = load_checkpoint(run, "gail")
    assert ckpt["generator"] == generator and ckpt["step"] == 80
    row = (run / "metrics.csv").read_text().splitlines()
    assert "val_loglik" in row[0] and "disc_loss" in row[0] and len(row) == 2
    load_policy(run)
    load_discriminator(run)
    assert (run / "data.json").exists()
    if generator == "trpo":
        assert ckpt["trpo"]["critic"] == (extra[-1] if extra else "shared")
    if not extra:
        return
    # (once:) how the discriminator's passes run may change on resume; what is computed may not
    r = run_cli(
        "train", "gail", "--out", str(run), "--resume", "--steps", "160", "--critic", "shared"
    )
    assert r.returncode == 2 and "drop --critic" in r.stderr, r.stderr
    r = run_cli(
        "train", "gail", "--out", str(run), "--resume", "--steps", "160", "--disc-overlap", "off"
    )
    assert r.returncode == 0, r.stderr
    assert len((run / "metrics.csv").read_text().splitlines()) == 3
    assert load_checkpoint(run, "gail")["trpo"]["critic"] == "own"


def test_discriminator_and_hybrid(tmp_path, cache, a2c_run):
    run = tmp_path / "disc"
    r = run_cli(
        "train",
        "discriminator",
        "--data",
        SAMPLE,
        "--agent",
        str(a2c_run),
        "--out",
        str(run),
        "--iterations",
        "3",
        "--batch-size",
        "24",
        "--val-every",
        "3",
    )
    assert r.returncode == 0, r.stderr
    rows = (run / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("steps,loss,accuracy") and len(rows) == 4
    recorded = json.loads((run / "config.json").read_text())
    assert recorded["agent"] == str(a2c_run.resolve())  # which agent it learned against
    assert load_checkpoint(run, "discriminator")["agent"] == str(a2c_run.resolve())
    hybrid = build(HybridSpec(CheckpointRef.of(a2c_run), CheckpointRef.of(run), lam=1.0))
    p = hybrid.probabilities(np.zeros((3, 4, 84, 84), np.uint8))
    np.testing.assert_allclose(p.sum(1), 1.0, rtol=1e-6)


def test_bc_learns_and_resume_continues_exactly(tmp_path, cache):
    data = RecordingDataset(SAMPLE, val_fraction=0.5)
    straight = RunDir(tmp_path / "straight", resume=False)
    cfg = BCConfig(updates=150, val_every=150, batch_size=32)
    train_bc(cfg, data, straight, torch.device("cpu"))
    rows = [r.split(",") for r in straight.metrics_path.read_text().splitlines()]
    first_loss = np.mean([float(r[1]) for r in rows[1:11]])
    last_loss = np.mean([float(r[1]) for r in rows[-10:]])
    assert first_loss > 1.5 and last_loss < 0.9  # ln 6 = 1.79 at the start
    train_acc = np.mean([float(r[2]) for r in rows[-20:]])
    assert train_acc > 0.7  # chance is 1/6
    assert float(rows[-1][3]) > -math.log(6) + 0.5  # held-out episode: better than uniform

    ckpt = load_checkpoint(straight.checkpoint, "bc")
    assert ckpt["best_step"] == 150 and ckpt["best_val_loglik"] == pytest.approx(
        float(rows[-1][3]), abs=1e-5
    )  # early stopping keeps the best validation weights

    split = RunDir(tmp_path / "split", resume=False)
    train_bc(BCConfig(updates=80, val_every=150, batch_size=32), data, split, torch.device("cpu"))
    train_bc(cfg, data, RunDir(tmp_path / "split", resume=True), torch.device("cpu"), resume=True)
    a = load_checkpoint(straight.checkpoint, "bc")["policy"]
    b = load_checkpoint(split.checkpoint, "bc")["policy"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)  # bit for bit


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path, cache):
    data = RecordingDataset(SAMPLE, val_fraction=0.5)
    run = RunDir(tmp_path / "nan", resume=False)
    with pytest.raises(InvadersError, match=r"became nan at step .* last good checkpoint"):
        train_bc(
            BCConfig(updates=400, learning_rate=1e12, save_every=1, val_every=1000),
            data,
            run,
            torch.device("cpu"),
        )
    ckpt = load_checkpoint(run.checkpoint, "bc")
    assert all(torch.isfinite(v).all() for v in ckpt["policy"].values())


def test_ctrl_c_saves_and_resume_continues(tmp_path, cache):
    run = tmp_path / "a2c"
    child = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "invaders",
            "train",
            "a2c",
            "--out",
            str(run),
            "--steps",
            "10000000",
            "--save-every",
            "100000",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 60
    while (
        not (run / "metrics.csv").exists()
        or len((run / "metrics.csv").read_text().splitlines()) < 4
    ):
        assert time.time() < deadline and child.poll() is None
        time.sleep(0.2)
    child.send_signal(signal.SIGINT)
    _out, err = child.communicate(timeout=60)
    assert child.returncode == 130
    assert "--resume" in err and "Traceback" not in err
    step = load_checkpoint(run, "a2c")["step"]
    assert step >= 240 and step % 80 == 0


def test_checkpoint_errors_are_one_sentence(tmp_path, a2c_run):
    with pytest.raises(InvadersError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt", "a2c")
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(os.urandom(500))
    with pytest.raises(InvadersError, match="not a readable checkpoint"):
        load_checkpoint(bad, "a2c")
    with pytest.raises(InvadersError, match="of kind 'a2c', but this needs 'discriminator'"):
        load_discriminator(a2c_run)
    odd = tmp_path / "odd.pt"
    ckpt = load_checkpoint(a2c_run, "a2c")
    save_checkpoint(
        odd,
        "a2c",
        {k: v for k, v in ckpt.items() if k not in ("format", "version", "kind")}
        | {"obs_shape": [1, 2]},
    )
    with pytest.raises(InvadersError, match="observations of shape"):
        load_policy(odd)

    evil = tmp_path / "evil.pt"
    torch.save({"format": "invaders-lab checkpoint", "x": NotAllowed()}, evil)
    with pytest.raises(InvadersError, match="not a readable checkpoint"):
        load_checkpoint(evil, "a2c")


@pytest.mark.parametrize(
    "case",
    ["no_recordings", "cuda", "existing_run", "resume_flags", "other_env_config", "wrong_agent"],
)
def test_training_bad_input(tmp_path, cache, a2c_run, case):
    if case == "no_recordings":
        (tmp_path / "empty").mkdir()
        argv = ["train", "bc", "--data", str(tmp_path / "empty"), "--out", str(tmp_path / "r")]
        want = "holds no recordings"
    elif case == "cuda":
        argv = ["train", "a2c", "--out", str(tmp_path / "r"), "--device", "cuda"]
        want = "no CUDA GPU" if not torch.cuda.is_available() else None
    elif case == "existing_run":
        argv = ["train", "a2c", "--out", str(a2c_run), "--steps", "80"]
        want = "already holds a run; pass --resume"
    elif case == "resume_flags":
        argv = ["train", "a2c", "--out", str(a2c_run), "--resume", "--gamma", "0.5"]
        want = "drop --gamma"
    elif case == "other_env_config":
        other = tmp_path / "sticky.h5"
        r = run_cli(
            "scripted",
            "random",
            "--out",
            str(other),
            "--sticky",
            "0.25",
            "--max-frames",
            "200",
            "--no-frames",
        )
        assert r.returncode == 0
        argv = ["train", "bc", "--data", SAMPLE, str(other), "--out", str(tmp_path / "r")]
        want = "another environment config"
    else:
        argv = [
            "train",
            "discriminator",
            "--data",
            SAMPLE,
            "--agent",
            str(tmp_path),
            "--out",
            str(tmp_path / "r"),
            "--iterations",
            "1",
        ]
        want = "no such checkpoint"
    if want is None:
        pytest.skip("this machine has a GPU")
    r = run_cli(*argv)
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert lines[-1].startswith("invaders: error: ") and want in lines[-1], r.stderr
    assert "Traceback" not in r.stderr


def _rows(path) -> int:
    return len(path.read_text().splitlines()) - 1 if path.exists() else 0


def test_bc_resumes_bit_for_bit_after_a_real_ctrl_c_at_a_random_moment(tmp_path, cache):
    """SIGINT lands wherever the loop is (between drawing a batch and counting the step, in a
    validation pass, in a save); the run saves only between updates, so a resumed run's
    metrics and weights equal an uninterrupted run's exactly."""
    argv = ["train", "bc", "--data", SAMPLE, "--updates", "160", "--batch-size", "16"]
    argv += ["--val-every", "25", "--save-every", "40", "--val-fraction", "0.5", "--device", "cpu"]
    straight = tmp_path / "straight"
    r = run_cli(*argv, "--out", str(straight), timeout=600)
    assert r.returncode == 0, r.stderr
    want_rows = (straight / "metrics.csv").read_text()
    assert len(want_rows.splitlines()) == 161
    rng = np.random.default_rng()
    run = tmp_path / "split"
    at = int(rng.integers(3, 80))  # a random row count, then wherever the loop is
    child = subprocess.Popen(
        [sys.executable, "-m", "invaders", *argv, "--out", str(run)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 300
    while _rows(run / "metrics.csv") < at:
        assert time.time() < deadline and child.poll() is None, child.stderr.read()
        time.sleep(0.01)
    child.send_signal(signal.SIGINT)
    _out, err = child.communicate(timeout=120)
    assert child.returncode == 130, err
    assert "saved" in err and "Traceback" not in err
    stopped = load_checkpoint(run, "bc")["step"]
    assert at <= stopped < 160 and _rows(run / "metrics.csv") == stopped
    r = run_cli(*argv, "--out", str(run), "--resume", timeout=600)
    assert r.returncode == 0, r.stderr
    assert (run / "metrics.csv").read_text() == want_rows, f"stopped at {stopped}"
    a = load_checkpoint(straight, "bc")
    b = load_checkpoint(run, "bc")
    for key in ("policy", "best_policy"):
        for k in a[key]:
            torch.testing.assert_close(a[key][k], b[key][k], rtol=0, atol=0)
    assert a["best_val_loglik"] == b["best_val_loglik"]


def test_a_checkpoint_carries_its_env_and_rollout_and_evaluate_play_in_it(tmp_path, cache):
    run = tmp_path / "a2c400"
    r = run_cli("train", "a2c", "--out", str(run), "--steps", "80", "--max-frames", "400")
    assert r.returncode == 0, r.stderr
    assert "score not yet" in r.stderr and "nan" not in r.stderr  # no episode has ended
    assert "[####################] 80/80 steps" in r.stderr and "done: 80 steps" in r.stdout
    policy = load_policy(run)
    assert policy.env_config.max_episode_frames == 400
    config = json.loads((run / "config.json").read_text())
    assert config["env_config"]["max_episode_frames"] == 400
    r = run_cli("rollout", "--agent", str(run), "--episodes", "1", "--out", str(tmp_path / "ro"))
    assert r.returncode == 0, r.stderr
    with Recording(next((tmp_path / "ro").glob("*.h5"))) as rec:
        assert rec.env_config.max_episode_frames == 400
        assert rec.episodes[0].length <= 400
    argv = ["evaluate", "--data", SAMPLE, "--agent", str(run), "--episodes", "1"]
    r = run_cli(*argv, "--out", str(tmp_path / "refused"))
    assert r.returncode == 2 and not (tmp_path / "refused").exists()
    last = r.stderr.strip().splitlines()[-1]
    assert "another environment" in last and "max_episode_frames 400 (not 108000)" in last
    assert "--allow-other-env" in last
    r = run_cli(*argv, "--out", str(tmp_path / "allowed"), "--allow-other-env", timeout=300)
    assert r.returncode == 0, r.stderr
    table = (tmp_path / "allowed" / "table.md").read_text()
    assert "max_episode_frames 400 (not 108000)" in table and "--allow-other-env" in table
    manifest = json.loads((tmp_path / "allowed" / "evaluate.json").read_text())
    assert manifest["args"]["allow_other_env"] is True
    assert "2 rows (" in r.stdout  # evaluate's summary


class _CountingAlgorithm:
    """A minimal Algorithm whose third update is hit by a real SIGINT halfway through."""

    kind, unit, steps_per_update, figures = "bc", "updates", 1, ("value",)
    finished = False

    def __init__(self, rng):
        self.rng, self.updates, self.value = rng, 0, 0.0

    def start(self, game_seed):
        pass

    def update(self):
        self.value += float(self.rng.random())  # the random stream moves first...
        if self.updates == 2:
            os.kill(os.getpid(), signal.SIGINT)
        self.updates += 1  # ...and the count after: a save in between would be inconsistent
        return {"steps": self.updates, "value": self.value}

    optimizers = {}  # noqa: RUF012 - read only

    def state_dict(self):
        return {"total": self.value}

    def published(self):
        return {}  # no network: nothing for a user to load

    def load_state_dict(self, state):
        self.value, self.updates = state["total"], state["update"]

    def close(self):
        pass


def test_fit_holds_ctrl_c_until_the_update_ends_and_a_second_one_stops_at_once(tmp_path):
    from collector.env import EnvConfig
    from models.configs import BCConfig
    from models.loop import Interrupted, _HeldInterrupt, fit

    run = RunDir(tmp_path / "run", resume=False)
    with pytest.raises(Interrupted) as stop:
        fit(_CountingAlgorithm, run, config=BCConfig(), total=10, env_config=EnvConfig())
    assert stop.value.saved
    ckpt = load_checkpoint(run.checkpoint, "bc")
    assert ckpt["update"] == 3 and len(run.metrics_path.read_text().splitlines()) == 1 + 3
    straight = RunDir(tmp_path / "straight", resume=False)
    fit(_NoSignal, straight, config=BCConfig(), total=10, env_config=EnvConfig())
    fit(
        _NoSignal,
        RunDir(tmp_path / "run", resume=True),
        config=BCConfig(),
        total=10,
        env_config=EnvConfig(),
        resume=True,
    )
    assert run.metrics_path.read_text() == straight.metrics_path.read_text()

    with _HeldInterrupt() as held:
        os.kill(os.getpid(), signal.SIGINT)
        assert held.pending
        with pytest.raises(Interrupted) as hard:
            os.kill(os.getpid(), signal.SIGINT)
    assert not hard.value.saved


class _NoSignal(_CountingAlgorithm):
    def update(self):
        self.value += float(self.rng.random())
        self.updates += 1
        return {"steps": self.updates, "value": self.value}
