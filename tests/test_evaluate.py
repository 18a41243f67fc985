"""`invaders evaluate`: the table is recomputable from the saved rollouts alone."""

import csv
import json

import pytest
import torch

from analysis import statistics as st
from analysis.evaluate import evaluate, parse_lambdas
from analysis.rows import summaries
from collector.env import EnvConfig
from collector.errors import InvadersError
from collector.recording import find_recordings
from models.checkpoint import save_networks
from models.networks import ActorCritic, Discriminator

from .conftest import run_cli

SAMPLE = "recordings/sample"


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """An untrained A2C policy and discriminator, saved as real checkpoints."""
    d = tmp_path_factory.mktemp("ckpt")
    torch.manual_seed(0)
    save_networks(d / "a2c.pt", "a2c", {"policy": ActorCritic()}, EnvConfig())
    save_networks(d / "disc.pt", "discriminator", {"discriminator": Discriminator()}, EnvConfig())
    return d / "a2c.pt", d / "disc.pt"


def test_parse_lambdas():
    assert parse_lambdas("0:2:51")[:3] == pytest.approx([0.0, 0.04, 0.08])
    assert len(parse_lambdas("0:2:51")) == 51 and parse_lambdas("0:2:51")[-1] == 2.0
    assert parse_lambdas("0.5,1") == [0.5, 1.0]
    with pytest.raises(InvadersError):
        parse_lambdas("a:b")
    assert parse_lambdas("1:1:1") == [1.0]


@pytest.mark.parametrize(
    ("lambdas", "says"),
    [
        ("0:2:0", "the count must be at least 1, not 0"),
        ("nan", "each lambda must be a finite number >= 0"),
        ("0,inf", "each lambda must be a finite number >= 0"),
        ("-1,1", "each lambda must be a finite number >= 0"),
        ("1,1", "gives the row hybrid_lam_1.000 twice"),
        ("0.5,0.5001", "gives the row hybrid_lam_0.500 twice"),  # one name, one folder
    ],
)
def test_bad_lambdas_are_refused_up_front(tmp_path, checkpoints, lambdas, says):
    a2c, disc = checkpoints
    out = tmp_path / "r"
    r = run_cli("evaluate", "--data", SAMPLE, "--hybrid", str(a2c), str(disc),
                f"--lambdas={lambdas}", "--episodes", "1", "--out", str(out))  # fmt: skip
    assert r.returncode == 2 and says in r.stderr, r.stderr
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr  # one sentence
    assert not out.exists()


def test_evaluate_writes_a_recomputable_table(tmp_path, checkpoints):
    a2c, disc = checkpoints
    out = tmp_path / "results"
    rows = evaluate(
        [SAMPLE],
        out,
        agents=[str(a2c)],
        hybrid=(str(a2c), str(disc)),
        lambdas=[0.0, 1.0],
        episodes=2,
        num_envs=2,
        seed=5,
    )
    # the reference row is named after the sample's source; candidates are numbered from 1
    names = ["scripted:shield_shoot", "a2c.pt", "hybrid_lam_0.000", "hybrid_lam_1.000"]
    assert [r.name for r in rows] == names
    assert [r.row for r in rows] == [None, 1, 2, 3]
    with open(out / "table.csv") as fh:
        table = list(csv.DictReader(fh))
    assert [t["name"] for t in table] == [r.name for r in rows]
    assert [t["row"] for t in table] == ["", "1", "2", "3"]
    assert (out / "table.md").read_text().startswith("| row | name | source | lam | policy_lik")
    assert sorted(p.name for p in (out / "plots").iterdir()) == sorted(
        f"{k}.png"
        for k in (
            "policy_likelihood",
            "discriminator_reward",
            "episode_score",
            "reward_score",
            "action_pair_kl",
            "length_score",
            "sweep",  # all six in one figure
        )
    )
    # recompute the hybrid row from its saved rollouts and the human recordings alone
    human = summaries(find_recordings(SAMPLE)[0])
    files, _ = find_recordings(out / "rollouts" / "hybrid_lam_1.000")
    cand = summaries(files)
    assert len(cand) == 2 and {f.name for f in files} == {
        "hybrid_lam_1.000-env00.h5",
        "hybrid_lam_1.000-env01.h5",
    }
    row = table[3]
    # Table A.1's "Reward Z-Score" and "Episode Score" are on the shaped reward (B.1)
    shaped_z = st.reward_score(cand, human, shaped=True)
    assert float(row["reward_score"]) == pytest.approx(shaped_z, rel=1e-5)
    assert float(row["raw_reward_score"]) == pytest.approx(st.reward_score(cand, human), rel=1e-5)
    assert float(row["length_score"]) == pytest.approx(st.length_score(cand, human), rel=1e-5)
    assert float(row["action_pair_kl"]) == pytest.approx(st.action_pair_kl(cand, human), rel=1e-5)
    assert float(row["episode_score"]) == pytest.approx(st.moments(cand)["shaped_score_mean"])
    assert float(row["raw_score_mean"]) == pytest.approx(st.moments(cand)["score_mean"])
    assert table[0]["policy_likelihood"] == "" and float(table[0]["action_kl"]) == 0.0
    assert float(row["policy_likelihood"]) < 0 and float(row["discriminator_reward"]) > 0


def test_evaluate_refuses_to_clobber(tmp_path, checkpoints):
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "table.csv").write_text("keep me")
    r = run_cli(
        "evaluate",
        "--data",
        SAMPLE,
        "--agent",
        str(checkpoints[0]),
        "--out",
        str(tmp_path / "r"),
        "--episodes",
        "1",
    )
    assert r.returncode == 2 and "already holds results" in r.stderr
    assert (tmp_path / "r" / "table.csv").read_text() == "keep me"


def test_the_sweep_likelihood_shortcut_equals_the_hybrid_policy(checkpoints):
    """Reusing pi and r across lambdas gives exactly the hybrid policy's log-likelihood."""
    import numpy as np

    from analysis.rows import _pi_and_r, _split_pi_r_a
    from models.policy import (
        HybridPolicy,
        hybrid_log_likelihood,
        load_discriminator,
        load_policy,
    )

    rng = np.random.default_rng(0)
    obs = rng.integers(0, 256, (7, 4, 84, 84), dtype=np.uint8)
    actions = rng.integers(0, 6, 7)
    for temperature in (1.0, 3.0):  # 3: the remedy NOT from the thesis, in the shortcut too
        policy, disc = load_policy(checkpoints[0]), load_discriminator(checkpoints[1])
        hybrid = HybridPolicy(policy, disc, 0.0, temperature)
        with torch.inference_mode():
            parts = _pi_and_r(hybrid)(obs, actions)
        for lam in (0.0, 0.7, 2.0):
            at_lam = HybridPolicy(policy, disc, lam, temperature)
            np.testing.assert_allclose(
                hybrid_log_likelihood(*_split_pi_r_a(parts), lam),
                at_lam.log_likelihood(obs, actions),
                rtol=1e-5,
            )
    assert not np.allclose(_pi_and_r(HybridPolicy(policy, disc, 0.0))(obs, actions), parts)


@pytest.mark.slow  # CI time: 28 s; the temperature formula and its rollout stay (test_remedies.py)
def test_hybrid_temperature_names_its_rows_and_is_kept_for_resume(tmp_path, checkpoints):
    out = tmp_path / "t"
    args = ["evaluate", "--data", SAMPLE, "--hybrid", str(checkpoints[0]), str(checkpoints[1])]
    args += ["--lambdas", "0,1", "--episodes", "2", "--envs", "2", "--bootstrap", "0"]
    r = run_cli(*args, "--hybrid-temperature", "2", "--out", str(out), timeout=600)
    assert r.returncode == 0, r.stderr
    names = [row["name"] for row in csv.DictReader((out / "table.csv").open())]
    assert "hybrid_lam_0.000_T_2" in names and "hybrid_lam_1.000_T_2" in names
    assert json.loads((out / "evaluate.json").read_text())["args"]["hybrid_temperature"] == 2.0
    r = run_cli("evaluate", "--out", str(out), "--resume", "--hybrid-temperature", "3")
    assert r.returncode == 2 and "drop --hybrid-temperature" in r.stderr
    r = run_cli(*args, "--hybrid-temperature", "0", "--out", str(tmp_path / "u"))
    assert r.returncode == 2 and "--hybrid-temperature must be above 0, not 0" in r.stderr


def test_existing_recordings_can_be_a_row(tmp_path, short_config):
    from collector.scripted import record_scripted

    scripted = tmp_path / "random.h5"
    record_scripted("random", str(scripted), episodes=2, store_frames=False)
    rows = evaluate([SAMPLE], tmp_path / "out", compare=[str(scripted)])
    assert [r.name for r in rows] == ["scripted:shield_shoot", "random"]
    assert rows[1].source == "scripted:random"
    human = summaries(find_recordings(SAMPLE)[0])
    cand = summaries([scripted])
    assert rows[1].action_kl == pytest.approx(st.action_kl(cand, human))
    assert rows[1].policy_likelihood is None


def _group_alive(pgid: int) -> bool:
    import os

    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.slow  # CI time: 64 s; evaluate's resume checks stay (test_policy_value.py)
def test_an_interrupted_sweep_resumes_to_the_same_table(tmp_path, checkpoints):
    """Ctrl-C keeps the finished rows; --resume reads them back and plays only the rest, and
    the table equals an uninterrupted evaluation's (played in this process, all three lambdas
    together, where the interrupted one plays row by row, its envs in 2 worker processes, and
    the resumed one plays the last two rows together)."""
    import contextlib
    import os
    import queue
    import signal
    import subprocess
    import sys
    import threading
    import time

    a2c, disc = checkpoints
    flags = ["--data", SAMPLE, "--hybrid", str(a2c), str(disc), "--lambdas", "0,0.5,1"]
    flags += ["--episodes", "2", "--envs", "2", "--seed", "3"]
    reference = run_cli(
        "evaluate", *flags, "--workers", "1", "--out", str(tmp_path / "ref"), timeout=600
    )
    assert reference.returncode == 0, reference.stderr

    out = tmp_path / "res"
    # row by row (--lambda-batch 1), so that Ctrl-C lands while row 2 is played
    cmd = [sys.executable, "-m", "invaders", "evaluate", *flags, "--workers", "2"]
    cmd += ["--lambda-batch", "1", "--out", str(out)]
    proc = subprocess.Popen(
        cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, start_new_session=True
    )
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stderr], daemon=True).start()
    seen = []
    try:
        deadline = time.monotonic() + 300
        while not seen or not seen[-1].startswith("row 1/3"):  # the first hybrid row is done
            assert time.monotonic() < deadline, "".join(seen)
            try:
                seen.append(lines.get(timeout=1))
            except queue.Empty:
                assert proc.poll() is None, "".join(seen)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=300) == 130, "".join(seen)
        deadline = time.monotonic() + 60
        while _group_alive(proc.pid):  # the env workers end with it (give them time)
            assert time.monotonic() < deadline, "a process of the evaluation was left running"
            time.sleep(0.2)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    rest = []
    deadline = time.monotonic() + 60
    while "--resume" not in "".join(rest) and time.monotonic() < deadline:
        with contextlib.suppress(queue.Empty):
            rest.append(lines.get(timeout=1))
    rest = "".join(rest)
    assert "--resume" in rest and "Traceback" not in rest
    assert not (out / "table.csv").exists()
    # the interrupted row left nothing: its folder is empty or absent
    assert not list((out / "rollouts" / "hybrid_lam_0.500").glob("*"))

    # a flag may be repeated on --resume with its recorded value only
    again = run_cli("evaluate", "--out", str(out), "--episodes", "99", "--resume")
    assert again.returncode == 2 and "drop --episodes" in again.stderr
    resumed = run_cli("evaluate", "--out", str(out), "--resume", "--workers", "2", timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    assert "row 1/3 hybrid_lam_0.000" in resumed.stderr and "read back" in resumed.stderr
    assert (out / "table.csv").read_text() == (tmp_path / "ref" / "table.csv").read_text()

    disc_bytes = disc.read_bytes()  # the module's checkpoint: put back afterwards
    try:
        save_networks(disc, "discriminator", {"discriminator": Discriminator()}, EnvConfig())
        r = run_cli("evaluate", "--out", str(out), "--resume")
        assert r.returncode == 2 and "has changed since the evaluation began" in r.stderr
    finally:
        disc.write_bytes(disc_bytes)


def test_source_selects_the_human_data(tmp_path, checkpoints):
    """A recordings folder can hold scripted sessions beside people's: --source picks."""
    out = tmp_path / "r"
    args = ["evaluate", "--data", SAMPLE, "--agent", str(checkpoints[0]), "--episodes", "1"]
    none = run_cli(*args, "--source", "human", "--out", str(out))
    assert none.returncode == 2 and "no recorded episodes match" in none.stderr
    assert not out.exists()  # nothing written for bad input
    rows = evaluate([SAMPLE], tmp_path / "s", compare=[SAMPLE], sources=["scripted"])
    assert rows[0].episodes == 2
    manifest = json.loads((tmp_path / "s" / "evaluate.json").read_text())
    assert manifest["args"]["sources"] == ["scripted"]  # --resume selects the same data


@pytest.mark.slow
def test_the_table_does_not_depend_on_envs_workers_or_lambda_batching(tmp_path, checkpoints):
    """Each episode has its own action stream and the statistics order episodes by their
    index, so --envs, --workers and --lambda-batch change nothing in table.csv; a batched sweep
    still writes each row's own rollout folder."""
    a2c, disc = checkpoints
    flags = ["--data", SAMPLE, "--hybrid", str(a2c), str(disc), "--lambdas", "0,0.5,1"]
    flags += ["--episodes", "3", "--seed", "2", "--bootstrap", "100"]
    tables = []
    for tag, extra in (
        ("batched", ["--envs", "2"]),  # the default --lambda-batch plays all three together
        ("unbatched", ["--envs", "2", "--lambda-batch", "1"]),
        ("envs3", ["--envs", "3", "--lambda-batch", "2", "--workers", "2"]),
    ):
        r = run_cli("evaluate", *flags, *extra, "--out", str(tmp_path / tag), timeout=600)
        assert r.returncode == 0, r.stderr
        tables.append((tmp_path / tag / "table.csv").read_bytes())
        rows = [x for x in r.stderr.splitlines() if x.startswith("row ")]
        etas = ["ETA" in x for x in rows]
        # the ETA counts the rows played ahead in a batch: none is left after the batch
        assert etas == {"batched": [False] * 3, "unbatched": [True, True, False]}.get(tag, etas)
    assert tables[0] == tables[1] == tables[2]
    for lam in ("0.000", "0.500", "1.000"):
        row = tmp_path / "batched" / "rollouts" / f"hybrid_lam_{lam}"
        files = sorted(p.name for p in row.iterdir())
        assert files == [f"hybrid_lam_{lam}-env00.h5", f"hybrid_lam_{lam}-env01.h5"]
    r = run_cli("evaluate", *flags, "--lambda-batch", "0", "--out", str(tmp_path / "bad"))
    assert r.returncode == 2 and "--lambda-batch must be" in r.stderr
    assert not (tmp_path / "bad").exists()


def test_rollouts_leave_nothing_in_the_shared_agent_step_cache(tmp_path, checkpoints):
    cache = tmp_path / "xdg"
    args = ["evaluate", "--data", SAMPLE, "--hybrid", str(checkpoints[0]), str(checkpoints[1])]
    args += ["--lambdas", "0,1", "--episodes", "2", "--envs", "2", "--bootstrap", "0"]
    env = {"XDG_CACHE_HOME": str(cache)}
    r = run_cli(*args, "--out", str(tmp_path / "r"), env=env, timeout=600)
    assert r.returncode == 0, r.stderr
    cached = sorted(p.name for p in (cache / "invaders-lab" / "agent-steps").iterdir())
    # the sample's two episodes only: each row's rollouts were read from a temporary cache
    assert len({name.split(".")[0] for name in cached}) == 2, cached
