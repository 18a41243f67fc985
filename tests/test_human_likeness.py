"""Issue 20's pieces outside the two-sample test: players left out of training
(``--exclude-player``), the action-aware discriminator (NOT from the thesis) and the spread of
``r`` across actions."""

import json

import pytest

from collector.errors import InvadersError
from collector.scripted import record_scripted
from models.data import RecordingDataset

from .conftest import SHORT, run_cli


@pytest.fixture(scope="module")
def two_players(tmp_path_factory):
    """Two short recordings of two players: ``shield_shoot`` (2 episodes) and ``random`` (1)."""
    folder = tmp_path_factory.mktemp("players")
    record_scripted(
        "shield_shoot",
        str(folder / "a.h5"),
        episodes=2,
        epsilon=0.1,
        store_frames=False,
        config=SHORT,
    )
    record_scripted("random", str(folder / "b.h5"), episodes=1, store_frames=False, config=SHORT)
    return folder


def test_exclude_players_leaves_them_out_and_says_so(two_players, tmp_path):
    data = RecordingDataset(
        two_players, exclude_players=["random"], val_fraction=0.0, cache_dir=tmp_path
    )
    assert {f["player"] for f in data.files} == {"shield_shoot"}
    assert {e.path.name for e in data.all.episodes} == {"a.h5"}
    assert len(data.all.episodes) == 2
    described = data.describe()
    assert described["exclude_players"] == ["random"]
    assert (
        RecordingDataset(two_players, val_fraction=0.0, cache_dir=tmp_path).describe()[
            "exclude_players"
        ]
        == []
    )


@pytest.mark.parametrize(
    ("kwargs", "want"),
    [
        (
            {"players": ["random", "shield_shoot"], "exclude_players": ["random"]},
            "--player and --exclude-player both name random",
        ),
        ({"exclude_players": ["random", "shield_shoot"]}, "leaves out every player"),
        ({"exclude_players": ["P99"]}, "--exclude-player P99: no matching recording"),
    ],
)
def test_exclude_players_refuses_what_cannot_be_meant(two_players, tmp_path, kwargs, want):
    with pytest.raises(InvadersError, match=want):
        RecordingDataset(two_players, cache_dir=tmp_path, **kwargs)


def test_train_exclude_player_is_recorded_in_data_json_and_refused_with_player(
    two_players, tmp_path
):
    env = {"XDG_CACHE_HOME": str(tmp_path / "cache")}
    run = tmp_path / "bc"
    common = ("--steps", "2", "--batch-size", "4", "--val-every", "1", "--val-fraction", "0")
    r = run_cli(
        "train", "bc", "--data", str(two_players), "--exclude-player", "random",
        "--out", str(run), *common, env=env, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    saved = json.loads((run / "data.json").read_text())
    assert saved["exclude_players"] == ["random"]
    assert {f["player"] for f in saved["files"]} == {"shield_shoot"}
    # a resume keeps the run's own players left out, and refuses others
    r = run_cli(
        "train", "bc", "--out", str(run), "--resume", "--exclude-player", "shield_shoot",
        "--steps", "3", env=env, timeout=300,
    )  # fmt: skip
    assert r.returncode == 2 and "resume with the same players left out" in r.stderr, r.stderr
    r = run_cli(
        "train", "bc", "--data", str(two_players), "--player", "random", "--exclude-player",
        "random", "--out", str(tmp_path / "both"), *common, env=env,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("invaders: error: --player and --exclude-player both name random")
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "both").exists()  # a refused run leaves no folder
