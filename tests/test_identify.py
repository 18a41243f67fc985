"""Player identification (``invaders identify``), the split by player, and per-player imitators
against their players (``evaluate --per-player``, the attribution test). Issue 21."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from collector.env import EnvConfig
from models.data import RecordingDataset, held_out_by_player
from tests.conftest import IDENTIFY_CONFIG, record_player, run_cli

CONFIG = IDENTIFY_CONFIG
_record = record_player


@pytest.fixture(scope="module")
def two_players(identify_players) -> Path:
    """Two scripted players who differ only in epsilon (0 and 0.3), 3 episodes each (shared
    with the other identify tests: conftest's ``identify_players``)."""
    return identify_players


@pytest.fixture(scope="module")
def identifier(trained_identifier) -> Path:
    """``identify train`` on them (conftest's ``trained_identifier``)."""
    return trained_identifier


def test_the_split_by_player_holds_out_each_players_episodes_the_same_whoever_else_is_kept():
    players = ["a", "b", "a", "c", "b", "a", "b"]
    held = held_out_by_player(players, 0.1, seed=0)
    # each of a and b (2+ episodes) keeps exactly one out; c (one episode) keeps it in training
    assert sorted(players[i] for i in held) == ["a", "b"]
    # a's held-out episode depends on a's episodes alone: drop b and c, and it is the same one
    a_only = [i for i, p in enumerate(players) if p == "a"]
    (alone,) = held_out_by_player(["a"] * 3, 0.1, seed=0)
    assert a_only[alone] in held
    # the seed chooses which
    assert len({frozenset(held_out_by_player(players, 0.1, seed=s)) for s in range(10)}) > 1
    assert held_out_by_player(players, 0.0, seed=0) == set()
    assert len(held_out_by_player(["a"] * 10, 0.3, seed=0)) == 3


def test_a_dataset_split_by_player_never_trains_on_a_held_out_episode(two_players):
    data = RecordingDataset(two_players, val_fraction=0.1, split_by_player=True)
    train = {(str(e.path), e.index) for e in data.train.episodes}
    val = {(str(e.path), e.index) for e in data.val.episodes}
    assert not train & val and len(train | val) == 6
    by_episode = dict(zip(map(id, data.all.episodes), data.episode_players, strict=True))
    assert sorted(by_episode[id(e)] for e in data.val.episodes) == ["noisy", "steady"]
    # one player's run holds out the same episode of that player as the run on both
    steady = RecordingDataset(
        two_players, players=["steady"], val_fraction=0.1, split_by_player=True
    )
    assert {(str(e.path), e.index) for e in steady.val.episodes} <= val
    assert data.describe()["split_by"] == "player"


def test_identify_tells_apart_two_players_who_differ_only_in_epsilon(identifier, two_players):
    report = json.loads((identifier / "report.json").read_text())
    assert report["players"] == 2 and report["chance"] == 0.5
    assert report["episodes"] == 2  # one held-out episode of each player
    assert report["clips"] >= 8
    lo, hi = report["top1_interval"]
    assert lo <= report["top1_accuracy"] <= hi
    assert report["top1_accuracy"] >= 0.8  # far above chance (0.5)
    assert report["top3_accuracy"] == 1.0  # two players: always in the top 3
    assert sum(map(sum, report["confusion"])) == report["clips"]
    assert (identifier / "confusion.png").stat().st_size > 1000
    assert "confusion.png" in (identifier / "report.md").read_text()
    # the held-out episodes are not among the training clips: data.json's split says so
    split = json.loads((identifier / "data.json").read_text())["split"]
    train = {(e["path"], e["episode"]) for e in split["train"]}
    assert not train & {(e["path"], e["episode"]) for e in split["val"]}
    assert len(split["val"]) == 2


def test_identify_predict_names_each_episodes_player(identifier, two_players):
    r = run_cli("identify", "predict", str(identifier), str(two_players / "noisy.h5"), "--json")
    assert r.returncode == 0, r.stderr
    answers = json.loads(r.stdout)
    assert [a["episode"] for a in answers] == [0, 1, 2]
    assert all(a["player"] == "noisy" for a in answers)  # two of them it trained on
    assert all(0.5 < a["probability"] <= 1.0 and len(a["top3"]) == 2 for a in answers)
    r = run_cli("identify", "predict", str(identifier), str(two_players / "steady.h5"))
    lines = r.stdout.strip().splitlines()
    assert r.returncode == 0 and len(lines) == 3
    assert all("\tsteady\t" in line and "top 3:" in line for line in lines)


def test_identify_predict_refuses_a_file_of_another_environment(identifier, tmp_path):
    other = tmp_path / "sticky.h5"
    _record(
        other,
        "steady",
        0.0,
        1,
        seed=1,
        config=EnvConfig(max_episode_frames=2400, repeat_action_probability=0.25),
    )
    r = run_cli("identify", "predict", str(identifier), str(other))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "another environment" in lines[0], r.stderr


def test_identify_refuses_a_checkpoint_of_another_kind_or_a_damaged_one(tmp_path, two_players):
    bad = tmp_path / "checkpoint.pt"
    bad.write_bytes(b"not a checkpoint")
    r = run_cli("identify", "predict", str(bad), str(two_players))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    r = run_cli(
        "identify", "train", "--data", str(two_players / "steady.h5"), "--out",
        str(tmp_path / "one"), "--updates", "5",
    )  # fmt: skip
    assert r.returncode == 2 and "at least two players" in r.stderr
    assert not (tmp_path / "one").exists()  # a refused run leaves no folder


def test_identify_train_resumes_exactly(tmp_path, two_players):
    common = [
        "--data",
        str(two_players),
        "--device",
        "cpu",
        "--clip-seconds",
        "5",
        "--stride-seconds",
        "5",
    ]
    straight, split = tmp_path / "straight", tmp_path / "split"
    assert (
        run_cli("identify", "train", *common, "--out", str(straight), "--updates", "60").returncode
        == 0
    )
    assert (
        run_cli("identify", "train", *common, "--out", str(split), "--updates", "25").returncode
        == 0
    )
    r = run_cli("identify", "train", "--out", str(split), "--resume", "--updates", "60")
    assert r.returncode == 0, r.stderr
    a = torch.load(straight / "checkpoint.pt", weights_only=True)["slots"]["identifier"]["state"]
    b = torch.load(split / "checkpoint.pt", weights_only=True)["slots"]["identifier"]["state"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    r = run_cli("identify", "train", "--out", str(split), "--resume", "--val-fraction", "0.5")
    assert r.returncode == 2 and "--val-fraction" in r.stderr


@pytest.mark.slow
def test_per_player_imitators_are_compared_with_their_players_and_attributed(
    tmp_path, two_players, identifier
):
    """evaluate --per-player: each player's BC against its held-out episode and the pooled BC,
    with the identifier's attribution of every row's clips."""
    bc = ["--data", str(two_players), "--val-per-player", "--updates", "30", "--device", "cpu"]
    runs = {}
    for name, extra in (("pooled", []), ("steady", ["--player", "steady"]),
                        ("noisy", ["--player", "noisy"])):  # fmt: skip
        runs[name] = tmp_path / f"bc-{name}"
        r = run_cli("train", "bc", *bc, *extra, "--out", str(runs[name]), timeout=600)
        assert r.returncode == 0, r.stderr
    out = tmp_path / "pp"
    r = run_cli(
        "evaluate", "--data", str(two_players), "--per-player", str(runs["steady"]),
        str(runs["noisy"]), "--agent", str(runs["pooled"]), "--identifier", str(identifier),
        "--episodes", "2", "--envs", "2", "--bootstrap", "0", "--out", str(out),
        "--workers", "1", timeout=900,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    # every row is tested, but one held-out episode cannot fill a fold of each side: it says so
    assert "row steady/bc-steady: no c2st" in r.stderr and "Traceback" not in r.stderr
    # the uniform floor was played for the attribution test, though no --agent is uniform
    assert (out / "rollouts" / "uniform").is_dir()
    with open(out / "per_player.csv") as fh:
        rows = {row["player"]: row for row in csv.DictReader(fh)}
    assert sorted(rows) == ["noisy", "steady"]
    for player, row in rows.items():
        assert row["imitator"] == f"bc-{player}" and row["held_out_episodes"] == "1"
        for column in (
            "attributed_own",
            "attributed_imitator",
            "attributed_bc-pooled",
            "attribution_floor",
        ):
            assert 0.0 <= float(row[column]) <= 1.0
        imitator, own = float(row["attributed_imitator"]), float(row["attributed_own"])
        floor = float(row["attribution_floor"])
        passes = imitator > 0 and imitator >= own / 2 and imitator >= 2 * floor
        assert row["attribution_pass"] == ("yes" if passes else "no")
        assert np.isfinite(float(row["imitator_loglik"])) and float(row["imitator_loglik"]) < 0
        assert (out / "players" / player / "table.md").exists()
    assert "Attribution:" in (out / "per_player.md").read_text()
    # --resume reads the rollouts back and writes the same figures
    before = (out / "per_player.csv").read_text()
    r = run_cli("evaluate", "--out", str(out), "--resume", timeout=600)
    assert r.returncode == 0, r.stderr
    assert "playing" not in r.stderr and (out / "per_player.csv").read_text() == before
    # a run trained on both players is not a per-player imitator
    r = run_cli(
        "evaluate", "--data", str(two_players), "--per-player", str(runs["pooled"]),
        "--out", str(tmp_path / "refused"),
    )  # fmt: skip
    assert r.returncode == 2 and "trained on 2 players" in r.stderr
    assert not (tmp_path / "refused").exists()


def test_a_per_player_imitator_can_start_from_the_pooled_one(tmp_path, two_players):
    """train bc --init-from: the run starts from the other run's policy (the first best), names
    it by its absolute path, and counts what it saw as seen (in_sample)."""
    from models.policy import AgentSpec, CheckpointRef, trained_episodes

    bc = ["--data", str(two_players), "--val-per-player", "--device", "cpu"]
    pooled, tuned = tmp_path / "pooled", tmp_path / "tuned"
    assert run_cli("train", "bc", *bc, "--out", str(pooled), "--updates", "20").returncode == 0
    r = run_cli(
        "train", "bc", *bc, "--player", "steady", "--init-from", "pooled", "--out", str(tuned),
        "--updates", "1", "--learning-rate", "1e-12", cwd=tmp_path,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    config = json.loads((tuned / "config.json").read_text())["config"]
    assert config["init_from"] == str(pooled.resolve())
    start = torch.load(pooled / "checkpoint.pt", weights_only=True)["slots"]["policy"]["state"]
    end = torch.load(tuned / "checkpoint.pt", weights_only=True)["slots"]["policy"]["state"]
    assert all(torch.allclose(start[k], end[k], atol=1e-6) for k in start)
    # the tuned run saw only steady's episodes, but started from a run that saw noisy's too
    seen = trained_episodes(AgentSpec(CheckpointRef.of(tuned)))
    assert seen >= trained_episodes(AgentSpec(CheckpointRef.of(pooled)))
    r = run_cli("train", "bc", *bc, "--init-from", str(tmp_path / "nowhere"), "--out",
                str(tmp_path / "refused"), "--updates", "1")  # fmt: skip
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "refused").exists()


@pytest.mark.parametrize(
    "change, says",
    [
        ({"players": ["steady"]}, "'players'"),
        ({"players": [1, 2]}, "'players'"),
        ({"clip_steps": -3}, "'clip_steps'"),
        ({"features": ["action_NOOP"]}, "other features"),
        ({"open_set": {"threshold": -1.0}}, "'open_set'"),
        ({"trained_episodes": [["not a digest", 0]]}, "'trained_episodes'"),
    ],
)
def test_identify_refuses_a_checkpoint_whose_facts_are_damaged(identifier, tmp_path, change, says):
    from models.identify import load_identifier

    ckpt = torch.load(identifier / "checkpoint.pt", weights_only=True)
    bad = tmp_path / "checkpoint.pt"
    torch.save({**ckpt, **change}, bad)
    from collector.errors import InvadersError

    with pytest.raises(InvadersError, match=says):
        load_identifier(bad)
