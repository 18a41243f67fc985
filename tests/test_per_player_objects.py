"""``evaluate --per-player`` on object-state runs of every per-player recipe (issue 32, item
5): per-player BC fine-tuned from the pooled run, KL-regularised A2C toward a player's BC
(whose player and held-out episodes are its ``--kl-to`` run's) and BC-anchored GAIL."""

import csv
import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from analysis.per_player import data_run, player_of_run, split_episodes, trained_on
from collector.errors import InvadersError
from collector.outputs import write_json
from models.a2c import train as train_a2c
from models.bc import BCConfig
from models.bc import train as train_bc
from models.common import RunDir, file_sha256
from models.configs import A2CConfig
from models.data import RecordingDataset

from .conftest import IDENTIFY_CONFIG, run_cli

CPU = torch.device("cpu")
#: a tiny A2C: 2 envs x 5 steps an update, 2 updates
TINY_A2C = {"steps": 10, "num_envs": 2, "num_steps": 5, "save_every": 1000}


@pytest.fixture(scope="module")
def runs(identify_players, tmp_path_factory) -> SimpleNamespace:
    """Objects runs on the two scripted players, made in-process as ``invaders train`` makes
    them (with its data.json): a pooled BC (``--val-per-player``), steady's BC fine-tuned from
    it, a KL-A2C toward steady's BC, one toward the pooled BC, and a plain A2C."""
    root = tmp_path_factory.mktemp("pp-objects")

    def bc(name: str, players=None, init_from=None):
        data = RecordingDataset(
            identify_players, players=players, split_by_player=True, observation="objects"
        )
        cfg = BCConfig(updates=2, batch_size=16, val_every=2, val_max_steps=200)
        cfg = cfg.replace(observation="objects")
        cfg = cfg.replace(init_from=str(init_from) if init_from else None)
        train_bc(cfg, data, RunDir(root / name, resume=False), CPU)
        write_json(root / name / "data.json", data.describe())
        return root / name

    def like(run, name: str, **change):
        """A copy of A2C ``run`` whose config.json says it was trained with ``change``: what
        ``train a2c`` records, without the seconds of another run (the slow test trains them)."""
        (root / name).mkdir()
        shutil.copy(run / "checkpoint.pt", root / name / "checkpoint.pt")
        saved = json.loads((run / "config.json").read_text())
        for key, value in change.items():
            saved["config"][key] = value
            if key == "kl_coef":
                continue
            if value is None:
                saved.pop(f"{key}_sha256", None)
            else:
                saved[f"{key}_sha256"] = file_sha256(Path(value) / "checkpoint.pt")
        (root / name / "config.json").write_text(json.dumps(saved))
        return root / name

    pooled = bc("pooled")
    steady = bc("bc-steady", ["steady"], pooled)
    kl_steady = root / "kl-steady"
    cfg = A2CConfig(**TINY_A2C, observation="objects")
    cfg = cfg.replace(init_from=str(pooled), kl_to=str(steady), kl_coef=0.1)
    train_a2c(cfg, RunDir(kl_steady, resume=False), CPU, env_config=IDENTIFY_CONFIG)
    return SimpleNamespace(
        root=root,
        pooled=pooled,
        steady=steady,
        kl_steady=kl_steady,
        kl_pooled=like(kl_steady, "kl-pooled", kl_to=str(pooled)),
        plain=like(kl_steady, "plain", init_from=None, kl_to=None, kl_coef=0.0),
    )


def test_a_kl_a2c_run_imitates_its_kl_to_runs_player_on_its_held_out_episodes(runs):
    """A KL-A2C run reads no recordings: its player, split and held-out episodes are its
    --kl-to bc run's, and what its --init-from and --kl-to runs trained on is never held out."""
    assert player_of_run(runs.steady) == "steady"
    assert player_of_run(runs.kl_steady) == "steady"
    assert player_of_run(runs.kl_steady / "checkpoint.pt") == "steady"
    assert data_run(runs.kl_steady) == runs.steady
    held = split_episodes(data_run(runs.kl_steady), "val") - trained_on(runs.kl_steady)
    # steady's one held-out episode: the same one the pooled run held out (--val-per-player)
    pooled_val = split_episodes(runs.pooled, "val")
    assert len(held) == 1 and held <= pooled_val
    assert trained_on(runs.kl_steady) == split_episodes(runs.pooled, "train")
    assert not held & trained_on(runs.pooled)


def test_runs_that_imitate_no_one_player_are_refused_in_one_sentence(runs, tmp_path):
    with pytest.raises(InvadersError, match=r"no data\.json and no --kl-to run") as e:
        player_of_run(runs.plain)
    assert "\n" not in str(e.value)
    with pytest.raises(InvadersError, match=r"the --kl-to run of .* was trained on 2 players"):
        player_of_run(runs.kl_pooled)
    # a --kl-to run changed since: the player the run imitates is unknown
    copy = tmp_path / "kl-changed"
    copy.mkdir()
    saved = json.loads((runs.kl_steady / "config.json").read_text())
    saved["kl_to_sha256"] = "0" * 64
    (copy / "config.json").write_text(json.dumps(saved))
    (copy / "checkpoint.pt").write_bytes((runs.kl_steady / "checkpoint.pt").read_bytes())
    with pytest.raises(InvadersError, match="has changed since kl-changed was trained"):
        player_of_run(copy)
    # a run that started from a run that is gone: what it trained on is unknown
    saved["config"]["init_from"] = str(tmp_path / "gone")
    (copy / "config.json").write_text(json.dumps(saved))
    with pytest.raises(InvadersError, match="which is gone"):
        trained_on(copy)


@pytest.mark.slow
def test_evaluate_per_player_takes_objects_runs_of_every_recipe(
    runs, identify_players, trained_identifier, tmp_path
):
    """evaluate --per-player with an objects BC imitator of steady and an objects KL-A2C
    imitator of noisy (from noisy's BC), against the pooled objects BC and the pooled KL-A2C,
    with the attribution test; then an objects BC-anchored GAIL imitator as the CLI trains it."""
    common = ["--data", str(identify_players), "--val-per-player", "--observation", "objects"]
    device = ["--device", "cpu"]
    noisy, kl_noisy, gail = (tmp_path / n for n in ("bc-noisy", "kl-noisy", "gail-steady"))
    r = run_cli(
        "train", "bc", *common, "--player", "noisy", "--init-from", str(runs.pooled), "--out",
        str(noisy), "--updates", "5", *device, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    r = run_cli(
        "train", "a2c", "--observation", "objects", "--max-frames", "2400", "--init-from",
        str(noisy), "--kl-to", str(noisy), "--kl-coef", "1", "--out", str(kl_noisy), "--steps",
        "20", "--num-envs", "2", "--num-steps", "5", *device, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    out = tmp_path / "pp"
    r = run_cli(
        "evaluate", "--data", str(identify_players), "--per-player", str(runs.steady),
        str(kl_noisy), "--agent", str(runs.pooled), "--agent", str(runs.kl_pooled),
        "--identifier", str(trained_identifier), "--episodes", "2", "--envs", "2",
        "--bootstrap", "0", "--out", str(out), "--workers", "1", timeout=900,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    with open(out / "per_player.csv") as fh:
        rows = {row["player"]: row for row in csv.DictReader(fh)}
    assert {p: r["imitator"] for p, r in rows.items()} == {
        "steady": "bc-steady",
        "noisy": "kl-noisy",
    }
    for row in rows.values():
        assert row["held_out_episodes"] == "1"
        assert float(row["imitator_loglik"]) < 0 and float(row["pooled_loglik"]) < 0
        assert float(row["kl-pooled_loglik"]) < 0
        for column in ("attributed_own", "attributed_imitator", "attribution_floor"):
            assert 0.0 <= float(row[column]) <= 1.0
    # the KL-A2C row's held-out episode is its --kl-to run's (noisy's), not in any training
    assert split_episodes(noisy, "val") - trained_on(kl_noisy) - trained_on(runs.pooled)
    # BC-anchored GAIL for one player, as the CLI trains it, is an imitator of that player
    r = run_cli(
        "train", "gail", *common, "--player", "steady", "--init-from", str(runs.steady),
        "--bc-coef", "1", "--out", str(gail), "--steps", "20", "--num-envs", "2",
        "--num-steps", "5", *device, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    r = run_cli(
        "evaluate", "--data", str(identify_players), "--per-player", str(gail), "--agent",
        str(runs.pooled), "--episodes", "2", "--envs", "2", "--bootstrap", "0", "--out",
        str(tmp_path / "pp-gail"), "--workers", "1", timeout=900,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    with open(tmp_path / "pp-gail" / "per_player.csv") as fh:
        (row,) = csv.DictReader(fh)
    assert row["player"] == "steady" and row["imitator"] == "gail-steady"
    # a plain A2C run imitates no one: one sentence, exit 2, nothing written
    r = run_cli(
        "evaluate", "--data", str(identify_players), "--per-player", str(runs.plain), "--agent",
        str(runs.pooled), "--out", str(tmp_path / "refused"), timeout=600,
    )  # fmt: skip
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "no --kl-to run" in r.stderr and not (tmp_path / "refused").exists()
