"""The real play loop, driven headless by posted key events (SDL dummy drivers)."""

import os
import signal

import numpy as np
import pygame
import pytest

from collector.env import FIRE, LEFT, LEFTFIRE, NOOP, RIGHT, RIGHTFIRE, EnvConfig
from collector.play import (
    KEY_A,
    KEY_D,
    KEY_LEFT,
    KEY_RIGHT,
    KEY_SPACE,
    PlaySession,
    action_from_keys,
)
from collector.recording import Recording

from .conftest import run_cli
from .play_driver import Driver, at_frame, in_state, key


def session(tmp_path, *steps, **kwargs):
    kwargs.setdefault("player", "tester")
    kwargs.setdefault("seed", 40)
    s = PlaySession(out_dir=tmp_path, fps=None, on_tick=Driver(*steps), **kwargs)
    return s, s.run()


START = (in_state("start"), [key(pygame.K_RETURN)])
CLOSE_SUMMARY = (in_state("summary"), [key(pygame.K_SPACE)])


def test_key_mapping():
    assert action_from_keys(0) == NOOP
    assert action_from_keys(KEY_SPACE) == FIRE
    assert action_from_keys(KEY_RIGHT) == action_from_keys(KEY_D) == RIGHT
    assert action_from_keys(KEY_LEFT) == action_from_keys(KEY_A) == LEFT
    assert action_from_keys(KEY_RIGHT | KEY_SPACE) == RIGHTFIRE
    assert action_from_keys(KEY_A | KEY_SPACE) == LEFTFIRE
    assert action_from_keys(KEY_LEFT | KEY_D) == NOOP  # both directions: no move
    assert action_from_keys(KEY_LEFT | KEY_RIGHT | KEY_SPACE) == FIRE


def expected_actions(presses: dict[int, list[tuple[int, bool]]], n: int, interval: int = 4):
    """Independent model of the rules: held keys per frame; on decision frames the action
    comes from the held keys plus any key pressed since the previous decision."""
    held, tapped, action = 0, 0, NOOP
    keys, actions = [], []
    for f in range(n):
        for bit, down in presses.get(f, []):
            if down:
                held |= bit
                tapped |= bit
            else:
                held &= ~bit
        if f % interval == 0:
            action = action_from_keys(held | tapped)
            tapped = 0
        keys.append(held)
        actions.append(action)
    return np.array(actions), np.array(keys)


BITS = {
    pygame.K_LEFT: KEY_LEFT,
    pygame.K_RIGHT: KEY_RIGHT,
    pygame.K_a: KEY_A,
    pygame.K_d: KEY_D,
    pygame.K_SPACE: KEY_SPACE,
}


def test_key_sequence_pause_and_escape(tmp_path):
    script = {  # frame -> [(pygame key, down)]
        0: [(pygame.K_RIGHT, True)],
        10: [(pygame.K_SPACE, True)],
        13: [(pygame.K_SPACE, False)],
        21: [(pygame.K_LEFT, True)],  # both directions held: no move
        30: [(pygame.K_RIGHT, False)],
        33: [(pygame.K_SPACE, True)],
        34: [(pygame.K_SPACE, False)],  # a 1-frame tap between decisions still fires once
        45: [(pygame.K_a, True), (pygame.K_LEFT, False)],
        60: [(pygame.K_d, True)],
        70: [(pygame.K_a, False), (pygame.K_d, False)],
        101: [(pygame.K_SPACE, True)],
    }
    steps = [START]
    for f, presses in script.items():
        steps.append((at_frame(f), [key(k, down) for k, down in presses]))
        if f == 70:  # pause for 30 loop iterations at frame 80
            steps.append((at_frame(80), [key(pygame.K_p)]))
            steps.append((in_state("paused", 30), [key(pygame.K_p)]))
    steps += [(at_frame(120), [key(pygame.K_ESCAPE)]), CLOSE_SUMMARY]
    s, summary = session(tmp_path, *steps)
    assert s.state == "done" and summary.path is not None
    want_actions, want_keys = expected_actions(
        {f: [(BITS[k], d) for k, d in p] for f, p in script.items()}, 120
    )
    with Recording(summary.path) as rec:
        assert rec.source == "human" and rec.player == "tester"
        ep = rec[0]
        assert (len(rec), ep.length, ep.seed, ep.complete) == (1, 120, 40, False)
        np.testing.assert_array_equal(ep.keys, want_keys)
        np.testing.assert_array_equal(ep.actions, want_actions)
        # worked values: fire held 10-12 is seen at decision 12; both directions at 24 cancel;
        # the one-frame tap at 33 fires at decision 36, not before
        assert ep.actions[[8, 12, 24, 32, 36, 40]].tolist() == [
            RIGHT,
            RIGHTFIRE,
            NOOP,
            LEFT,
            LEFTFIRE,
            LEFT,
        ]
        # the pause produced no frames: frame numbers run on without a gap
        np.testing.assert_array_equal(ep.frame_number, np.arange(1, 121))
        assert np.all(np.diff(ep.time) > 0)
    result = run_cli("replay", str(summary.path), "--verify")
    assert result.returncode == 0, result.stdout + result.stderr


def test_restart_discards_the_game(tmp_path):
    _s, summary = session(
        tmp_path,
        START,
        (at_frame(0), [key(pygame.K_RIGHT)]),
        (at_frame(50), [key(pygame.K_r)]),
        (at_frame(0), [key(pygame.K_RIGHT, False), key(pygame.K_LEFT)]),
        (at_frame(30), [key(pygame.K_ESCAPE)]),
        CLOSE_SUMMARY,
    )
    with Recording(summary.path) as rec:
        assert len(rec) == 1
        ep = rec[0]
        assert ep.seed == 40 and ep.length == 30  # the same game, begun again
        assert set(ep.actions.tolist()) == {LEFT}


def test_game_over_then_enter_plays_the_next_episode(tmp_path):
    config = EnvConfig(max_episode_frames=60)
    _s, summary = session(
        tmp_path,
        START,
        (in_state("game_over", 3), [key(pygame.K_RETURN)]),
        (in_state("game_over", 3), [key(pygame.K_RETURN)]),  # the last: Enter finishes
        CLOSE_SUMMARY,
        episodes=2,
        config=config,
    )
    assert [e.complete for e in summary.episodes] == [True, True]
    with Recording(summary.path) as rec:
        assert [e.seed for e in rec] == [40, 41]
        assert all(e.length == 60 and e.truncated and e.complete for e in rec)
        assert rec.env_config == config
        assert rec.metadata["finalised"] == "clean"
    assert summary.path.parent.name == "tester" and summary.path.suffix == ".h5"


@pytest.mark.parametrize("how", ["sigterm", "sigint", "window_closed"])
def test_signals_and_closing_the_window_finalise_the_file(tmp_path, how):
    def stop(_s):
        if how == "window_closed":
            pygame.event.post(pygame.event.Event(pygame.QUIT))
        else:
            os.kill(os.getpid(), signal.SIGTERM if how == "sigterm" else signal.SIGINT)

    before = signal.getsignal(signal.SIGINT)
    s, summary = session(tmp_path, START, (at_frame(75), stop))
    assert signal.getsignal(signal.SIGINT) is before  # handlers are restored
    assert s.state == "done"
    with Recording(summary.path) as rec:
        assert rec[0].length in (75, 76) and not rec[0].complete
    assert not list(tmp_path.rglob("*.journal"))


def test_name_is_asked_in_the_window(tmp_path):
    typed = [key(c) for c in (pygame.K_a, pygame.K_SLASH, pygame.K_b)]
    s, summary = session(
        tmp_path,
        (in_state("name"), [*typed, key(pygame.K_RETURN)]),
        START,
        (at_frame(10), [key(pygame.K_ESCAPE)]),
        CLOSE_SUMMARY,
        player=None,
    )
    assert s.player == "ab"  # characters that cannot name a folder are not taken
    assert summary.path.parent == tmp_path / "ab"


def test_a_session_without_play_writes_nothing(tmp_path):
    _s, summary = session(tmp_path, (in_state("start", 5), [key(pygame.K_ESCAPE)]))
    assert summary.path is None and summary.episodes == []
    assert not any(tmp_path.rglob("*"))


def test_the_cli_lists_every_command_and_play_ends_on_sigterm(tmp_path):
    import subprocess
    import sys
    import time

    help_text = run_cli("--help").stdout
    for command in ("scripted", "play", "replay", "inspect", "recover"):
        assert f"    {command}" in help_text
    child = subprocess.Popen(
        [sys.executable, "-m", "collector.cli", "play", "--player", "p1", "--out", str(tmp_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(3)  # it waits at the start screen
    child.send_signal(signal.SIGTERM)
    out, err = child.communicate(timeout=20)
    assert child.returncode == 0, err
    assert "No episode was recorded" in out and "Traceback" not in err
    assert not any(tmp_path.rglob("*"))


def test_screenshot_helper_saves_what_the_window_shows(tmp_path):
    from .screenshots import save_screenshots

    shots = save_screenshots(tmp_path)
    assert [p.name for p in shots] == [
        "play-start.png",
        "play-game.png",
        "play-game-over.png",
        "replay-show.png",
        "judge.png",
        "judge-answer.png",
    ]
    for p in shots:
        image = pygame.image.load(str(p))
        assert image.get_size() == (640 + 280, 840)
    game = pygame.surfarray.array3d(pygame.image.load(str(shots[1])))
    assert len(np.unique(game.reshape(-1, 3), axis=0)) > 5  # a real game frame, not a blank
