"""Reference rows and held-out players (issue 20): the table says which rows were trained on the
data they are compared with, and evaluate can score only players a run never saw."""

import csv
import json
import math

import pytest

from collector.scripted import record_scripted

from .conftest import SHORT, run_cli


@pytest.fixture(scope="module")
def two_players(tmp_path_factory):
    """Two scripted players (the recordings' ``player`` is the policy's name), short episodes."""
    d = tmp_path_factory.mktemp("players")
    for policy in ("shield_shoot", "move_to_shield"):
        record_scripted(policy, str(d / f"{policy}.h5"), episodes=2, epsilon=0.1, seed=3,
                        config=SHORT, store_frames=False)  # fmt: skip
    bc = d / "bc"
    r = run_cli("train", "bc", "--data", str(d / "shield_shoot.h5"), "--out", str(bc),
                "--updates", "2", "--val-every", "1", "--device", "cpu", timeout=600)  # fmt: skip
    assert r.returncode == 0, r.stderr
    return d, bc


def _table(out):
    with open(out / "table.csv") as fh:
        return {row["name"]: row for row in csv.DictReader(fh)}


def test_in_sample_rows_are_marked_and_held_out_players_are_not(tmp_path, two_players):
    d, bc = two_players
    common = ["--agent", str(bc), "--agent", "uniform", "--episodes", "1", "--envs", "1",
              "--bootstrap", "0", "--device", "cpu"]  # fmt: skip
    seen = run_cli("evaluate", "--data", str(d), "--player", "shield_shoot", *common,
                   "--out", str(tmp_path / "seen"), timeout=900)  # fmt: skip
    assert seen.returncode == 0, seen.stderr
    rows = _table(tmp_path / "seen")
    assert rows["bc"]["in_sample"] == "yes"  # trained on shield_shoot's episodes
    assert rows["uniform"]["in_sample"] == ""  # not a trained row
    # ln(1/6) (the CSV has 6 significant digits)
    assert float(rows["uniform"]["policy_likelihood"]) == pytest.approx(-math.log(6), abs=1e-5)
    held = run_cli("evaluate", "--data", str(d), "--holdout-players", "move_to_shield",
                   *common, "--out", str(tmp_path / "held"), timeout=900)  # fmt: skip
    assert held.returncode == 0, held.stderr
    rows = _table(tmp_path / "held")
    assert rows["bc"]["in_sample"] == "no"
    assert rows["scripted:move_to_shield"]["episodes"] == "2"  # only the held-out player scored
    both = run_cli("evaluate", "--data", str(d), "--holdout-players", "move_to_shield", "--player",
                   "shield_shoot", *common, "--out", str(tmp_path / "both"))  # fmt: skip
    assert both.returncode == 2 and "give it or --player, not both" in both.stderr


def test_the_table_has_a_c2st_column_that_tells_random_play_from_a_scripted_player(tmp_path):
    """End to end: the c2st column of a uniform random row against the shipped sample (a
    scripted shield_shoot player) is far above chance, with its interval; --no-c2st drops it."""
    out = tmp_path / "e"
    flags = ["--data", "recordings/sample", "--agent", "uniform", "--episodes", "4",
             "--envs", "2", "--bootstrap", "0", "--device", "cpu"]  # fmt: skip
    r = run_cli("evaluate", *flags, "--out", str(out), timeout=900)
    assert r.returncode == 0, r.stderr
    row = _table(out)["uniform"]
    assert float(row["c2st_accuracy"]) >= 0.9, row
    low, high = float(row["c2st_accuracy_low"]), float(row["c2st_accuracy_high"])
    assert low <= float(row["c2st_accuracy"]) <= high
    # 2 human and 4 row episodes: 15 relabellings of the groups, so p cannot go below 1/15
    assert 0 < float(row["c2st_p"]) < 0.1
    assert "c2st_accuracy" in (out / "table.md").read_text()
    off = run_cli("evaluate", *flags, "--no-c2st", "--out", str(tmp_path / "off"), timeout=900)
    assert off.returncode == 0, off.stderr
    assert _table(tmp_path / "off")["uniform"]["c2st_accuracy"] == ""


def test_a_run_that_left_players_out_resumes_from_its_own_data_json(tmp_path, two_players):
    d, _ = two_players
    run = tmp_path / "bc"
    first = run_cli("train", "bc", "--data", str(d), "--exclude-player", "move_to_shield", "--out",
                    str(run), "--updates", "2", "--device", "cpu", timeout=600)  # fmt: skip
    assert first.returncode == 0, first.stderr
    again = run_cli("train", "bc", "--out", str(run), "--resume", "--updates", "4",
                    "--device", "cpu", timeout=600)  # fmt: skip
    assert again.returncode == 0, again.stderr
    saved = json.loads((run / "data.json").read_text())
    assert saved["exclude_players"] == ["move_to_shield"]
    assert {f["player"] for f in saved["files"]} == {"shield_shoot"}
