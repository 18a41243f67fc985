"""benchmarks/dodging.py: threat steps and dodge directions on worked RAM values, as the cohort's
dodge rule reads them; on a recording of a player who always dodges, every threat step the
benchmark finds is one where the player stepped away (so it reads the RAM the decision read);
bad input ends in one sentence."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmarks import dodging
from collector.cohort import Participant, participant_header, participant_path, style_of
from collector.env import EnvConfig
from collector.objects import step_rams
from collector.recording import Recording
from collector.scripted import (
    RAM_PLAYER_X,
    RAM_SHOT_X,
    RAM_SHOT_Y,
    Style,
    StyledPlayer,
    record_policy,
)

ROOT = Path(__file__).resolve().parents[1]
NO_SHOT = 246  # a shot's height byte when there is none


def ram(ship_x: int, *shots: tuple[int, int]) -> np.ndarray:
    """RAM with the ship at ``ship_x`` and shots at (height byte, offset of the shot's column
    to the cannon's)."""
    r = np.zeros(128, dtype=np.uint8)
    r[RAM_PLAYER_X] = ship_x
    r[list(RAM_SHOT_Y)] = NO_SHOT
    for i, (y, offset) in enumerate(shots):
        r[RAM_SHOT_Y[i]] = y
        r[RAM_SHOT_X[i]] = ship_x + 2 + offset + 2  # cannon column ship_x + 2, shot x - 2
    return r


def test_threat_steps_and_directions_follow_the_dodge_rule():
    style = Style(dodge=0.5, dodge_width=16, x_range=(35, 117))
    rams = np.stack(
        [
            ram(60, (60, 10)),  # coming down 10 px right: step left
            ram(60, (60, -16)),  # at the width's edge, left: step right
            ram(60, (60, 17)),  # one px too far
            ram(60, (44, 3), (91, 3)),  # above and below the lower half's band
            ram(60, (45, 8), (90, -5)),  # both ends of the band: the nearer shot (-5) counts
            ram(39, (60, 3)),  # left would leave the track's last 4 px: turned back right
            ram(113, (60, -3)),  # the same at the right end: left
            ram(42, (60, 3)),  # left, 7 px from the track's end
            ram(60),  # no shot
        ]
    )
    threat, way = dodging.threat_steps(rams, style)
    assert threat.tolist() == [True, True, False, False, True, True, True, True, False]
    assert way.tolist() == [-1, 1, 0, 0, 1, 1, -1, -1, 0]
    # a narrower width and track: 10 and 16 px are too far; x 42 is near this track's end
    narrow = dodging.threat_steps(rams, Style(dodge=0.5, dodge_width=9, x_range=(40, 110)))
    assert narrow[0].tolist() == [False, False, False, False, True, True, True, True, False]
    assert narrow[1].tolist() == [0, 0, 0, 0, 1, 1, -1, 1, 0]
    shifted = dodging.delayed(threat, way, 2)
    assert shifted[0].tolist() == [False, False, *threat[:-2]]
    assert shifted[1].tolist() == [0, 0, *way[:-2]]


@pytest.fixture(scope="module")
def always_dodges(tmp_path_factory):
    """A cohort folder with one player who steps away whenever a shot comes near."""
    out = tmp_path_factory.mktemp("cohort")
    config = EnvConfig(max_episode_frames=1600)
    player = Participant("P01", 1, "always dodges", Style(dodge=1.0, dodge_width=20))
    path = participant_path(out, player)
    path.parent.mkdir()
    header = participant_header(player, config, 3)
    record_policy(StyledPlayer(player.style), str(path), header, episodes=1, seed=3,
                  store_frames=False)  # fmt: skip
    return out, path


def test_a_player_who_always_dodges_steps_away_on_every_threat_step(always_dodges):
    _, path = always_dodges
    row = dodging.measure([path])
    assert row["threat_steps"] >= 50, row
    assert row["players_away"] == 1.0 and row["players_toward"] == 0.0
    assert row["players_base"] < 0.6
    assert dodging.measure([path], reaction_delay=True) == row  # its reaction is 0 steps
    # one step off the RAM the decision read and it is no longer every threat step
    with Recording(path) as rec:
        ep = rec.episodes[0]
        rams = step_rams(ep.reset_ram, ep.ram, rec.env_config.frame_skip)
        threat, way = dodging.delayed(*dodging.threat_steps(rams, style_of(rec)), 1)
        acts = ep.agent_view().actions
    moved_away = np.where(way > 0, np.isin(acts, dodging.RIGHTS), np.isin(acts, dodging.LEFTS))
    assert moved_away[threat].mean() < 0.95


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "benchmarks/dodging.py"), *args],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )


def test_the_table_and_bad_input(always_dodges, tmp_path, capsys):
    data, _ = always_dodges
    assert dodging.main(["--data", str(data), "--players", "P01"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("| players | steps | threat | players: away |")
    assert lines[2].startswith("| P01 | 400 | ") and "| 1.000 | 0.000 |" in lines[2]
    assert dodging.main(["--data", str(data), "--players", "P01", "P02"]) == 2
    assert capsys.readouterr().err == f"error: {data} holds no recording of player P02\n"
    done = run("--data", str(tmp_path / "nowhere"))
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert done.stderr == f"error: {tmp_path / 'nowhere'}: no such file or folder\n"
