"""The open-set identifier (issue 31): ``unknown`` for play that is none of its players', the
threshold in the checkpoint and the report, ``seen`` for its training episodes, an older
closed-set checkpoint, and the attribution rule of ``evaluate --per-player``."""

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from analysis.identify import (
    closed_set_note,
    cmd_identify_predict,
    identify_files,
)
from analysis.per_player import attribution_passes
from collector.errors import InvadersError
from collector.schema import make_header
from collector.scripted import make_policy, record_policy
from models.data import RecordingDataset
from models.identify import UNKNOWN, load_identifier
from tests.conftest import IDENTIFY_CONFIG

CONFIG = IDENTIFY_CONFIG


@pytest.fixture(scope="module")
def trained(identify_players, trained_identifier) -> tuple[Path, Path]:
    """Two scripted players who differ only in epsilon (0 and 0.3), 3 episodes each, and an
    ``identify train`` run on them (5-s clips; conftest's, shared with test_identify.py)."""
    return identify_players, trained_identifier


def _scripted(path: Path, name: str, epsilon: float, player: str) -> Path:
    header = make_header(CONFIG, f"scripted:{name}", player=player)
    policy = make_policy(name, epsilon)
    record_policy(policy, str(path), header, episodes=1, seed=90, store_frames=False)
    return path


@pytest.fixture(scope="module")
def random_play(tmp_path_factory) -> Path:
    return _scripted(tmp_path_factory.mktemp("random") / "random.h5", "random", 0.0, "someone")


def test_the_threshold_is_stored_in_the_checkpoint_reported_and_loaded(trained):
    _, run = trained
    saved = torch.load(run / "checkpoint.pt", weights_only=True)["open_set"]
    identifier = load_identifier(run)
    assert identifier.open_set.threshold == saved["threshold"] > 0
    assert identifier.open_set.keep == 0.95
    report = json.loads((run / "report.json").read_text())
    assert report["open_set"] and report["open_set_threshold"] == saved["threshold"]
    assert report["open_set_keep"] == 0.95
    # calibrated on these held-out clips: few of them are unknown, and unknown counts wrong
    assert report["unknown_rate"] <= 0.25
    assert report["open_top1_accuracy"] <= report["top1_accuracy"]
    assert report["open_top1_accuracy"] >= report["top1_accuracy"] - report["unknown_rate"] - 1e-9
    assert "open-set top-1" in (run / "report.md").read_text()


def test_play_of_none_of_its_players_is_unknown(trained, random_play, tmp_path, capsys):
    data_dir, run = trained
    # the command itself (in this process: a second one would import torch again)
    args = argparse.Namespace(run=str(run), files=[str(random_play)], device="cpu", json=False)
    assert cmd_identify_predict(argparse.Namespace(**vars(args), clips=True)) == 0
    answers = [line.split("\t")[3] for line in capsys.readouterr().out.strip().splitlines()]
    assert len(answers) >= 4 and answers.count(UNKNOWN) > len(answers) / 2, answers
    # another scripted player, and the known players' own episodes for contrast
    identifier = load_identifier(run)
    stranger = _scripted(tmp_path / "mts.h5", "move_to_shield", 0.0, "stranger")
    clips = [c for a in identify_files(identifier, [str(stranger)]) for c in a.clip_answers]
    assert clips.count(UNKNOWN) > len(clips) / 2, clips
    for player in ("steady", "noisy"):
        (answer, *_) = identify_files(identifier, [str(data_dir / f"{player}.h5")])
        assert answer.player == player


def test_episodes_it_was_trained_on_are_seen(trained):
    data_dir, run = trained
    split = json.loads((run / "data.json").read_text())["split"]
    trained_on = {(Path(e["path"]).name, e["episode"]) for e in split["train"]}
    answers = identify_files(load_identifier(run), [str(data_dir)])
    assert len(answers) == 6
    for a in answers:
        assert a.seen == ((Path(a.file).name, a.episode) in trained_on)
    assert sum(a.seen for a in answers) == 4  # one held-out episode of each player


def test_an_identifier_from_before_the_open_set_loads_closed_set(trained, tmp_path):
    data_dir, run = trained
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    old = tmp_path / "checkpoint.pt"
    torch.save({k: v for k, v in ckpt.items() if k not in ("open_set", "trained_episodes")}, old)
    identifier = load_identifier(old)
    assert identifier.open_set is None and identifier.trained is None
    assert "closed-set" in closed_set_note(identifier)
    answers = identify_files(identifier, [str(data_dir / "noisy.h5")])
    assert all(UNKNOWN not in a.clip_answers and a.seen is None for a in answers)
    # a damaged threshold is refused in one sentence, not read as closed-set
    bad = tmp_path / "bad.pt"
    torch.save({**ckpt, "open_set": {**ckpt["open_set"], "threshold": float("nan")}}, bad)
    with pytest.raises(InvadersError, match="'open_set'"):
        load_identifier(bad)


@pytest.mark.parametrize(
    "imitator, own, floor, passes",
    [
        (0.40, 0.60, 0.10, True),  # 0.40 >= 0.30 (half of own) and >= 0.20 (twice the floor)
        (0.25, 0.60, 0.10, False),  # under half the player's own share
        (0.30, 0.40, 0.20, False),  # half the own share, but under twice the floor (0.40)
        (1.00, 0.80, 1.00, False),  # the closed-set failure: uniform play all named the player
        (0.00, 0.10, 0.00, False),  # a share of 0 never passes
        (0.30, 0.00, 0.00, None),  # the player's own clips never named them: undecided
        (0.50, 1.00, 0.25, True),  # exactly half and exactly twice
        (0.50, None, 0.10, None),  # no own clips: undecided
    ],
)
def test_the_attribution_rule(imitator, own, floor, passes):
    assert attribution_passes(imitator, own, floor) is passes


def test_unknown_clips_are_no_players_in_the_attribution(trained, random_play):
    from analysis.per_player import attributed_share

    _, run = trained
    identifier = load_identifier(run)
    random = RecordingDataset(random_play, val_fraction=0.0)
    episodes = random.all.episodes
    named = np.concatenate([identifier.episode_answers(e)[1] for e in episodes])
    shares = [attributed_share(identifier, episodes, p)[0] for p in identifier.players]
    assert sum(shares) == pytest.approx(np.mean(named >= 0)) and sum(shares) < 0.5
