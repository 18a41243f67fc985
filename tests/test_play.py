"""The real play loop, driven headless by posted key events (SDL dummy drivers)."""

import os
import re
import signal
import time

import numpy as np
import pygame
import pytest

from collector.env import FIRE, LEFT, LEFTFIRE, NOOP, RIGHT, RIGHTFIRE, EnvConfig
from collector.game import action_from_keys
from collector.play import PlaySession
from collector.recording import Recording
from collector.screens import KEY_A, KEY_D, KEY_LEFT, KEY_RIGHT, KEY_SPACE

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
    errors = []

    def note_error(s):
        errors.append(s.name_entry.error)

    s, summary = session(
        tmp_path,
        (in_state("name"), [key(pygame.K_a), key(pygame.K_SPACE)]),
        (in_state("name", 2), note_error),
        (in_state("name", 3), [key(pygame.K_SLASH)]),
        (in_state("name", 4), note_error),
        (in_state("name", 5), [key(pygame.K_b)]),
        (in_state("name", 6), note_error),
        (in_state("name", 7), [key(pygame.K_MINUS)]),
        (in_state("name", 8), note_error),
        (in_state("name", 9), [key(pygame.K_c), key(pygame.K_KP_ENTER)]),  # keypad Enter too
        START,
        (at_frame(10), [key(pygame.K_ESCAPE)]),
        CLOSE_SUMMARY,
        player=None,
    )
    # a space or a character that cannot name a folder is not taken, and the screen says why
    # until the person types a separator it suggests (a letter after it does not hide it)
    refused = "'/' cannot be in a name: letters, digits, _ . or -"
    assert errors == ["No spaces: use _ . or -", refused, refused, ""]
    assert s.player == "ab-c"
    assert summary.path.parent == tmp_path / "ab-c"


@pytest.mark.parametrize("display", ["", ":97"])
def test_play_without_a_display_refuses_in_one_sentence(tmp_path, display):
    """SDL would fall back to its invisible offscreen driver and run a game nobody sees."""
    assert not os.path.exists(f"/tmp/.X11-unix/X{display[1:]}")
    r = run_cli(
        "play", "--player", "p1", "--out", str(tmp_path), timeout=60,
        env={"SDL_VIDEODRIVER": None, "DISPLAY": display, "WAYLAND_DISPLAY": ""},
    )  # fmt: skip
    assert r.returncode == 2, r.stdout + r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert "no display for the game window" in last and "Xvfb" in last
    assert "Traceback" not in r.stderr and not any(tmp_path.rglob("*"))


def test_a_session_without_play_writes_nothing(tmp_path):
    _s, summary = session(tmp_path, (in_state("start", 5), [key(pygame.K_ESCAPE)]))
    assert summary.path is None and summary.episodes == []
    assert not any(tmp_path.rglob("*"))


def test_the_cli_lists_every_command_and_play_ends_on_sigterm(tmp_path):
    import subprocess
    import sys

    help_text = run_cli("--help").stdout
    for command in ("scripted", "play", "replay", "inspect", "recover"):
        assert f"    {command}" in help_text
    # --allow-slow: a busy test machine must not fail the speed test; this is about SIGTERM.
    cmd = [sys.executable, "-m", "invaders", "play", "--player", "p1", "--allow-slow"]
    child = subprocess.Popen(
        [*cmd, "--out", str(tmp_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        # The line comes once the signal handlers are in place: it waits at the start screen.
        ready = child.stdout.readline()
        assert ready.startswith("the window is open"), ready + child.stderr.read()
        child.send_signal(signal.SIGTERM)
        out, err = child.communicate(timeout=120)
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGKILL)
            child.wait()
    assert child.returncode == 0, err
    assert "No episode was recorded" in out and "Traceback" not in err
    assert not any(tmp_path.rglob("*"))


@pytest.mark.slow  # about 11 s: three sessions and a playback; the pictures in docs/
def test_screenshot_helper_saves_what_the_window_shows(tmp_path):
    from .screenshots import save_screenshots

    shots = save_screenshots(tmp_path)
    assert [p.name for p in shots] == [
        "play-name.png",
        "play-start.png",
        "play-game.png",
        "play-game-over.png",
        "play-slow.png",
        "replay-show.png",
        "judge.png",
        "judge-answer.png",
    ]
    for p in shots:
        image = pygame.image.load(str(p))
        assert image.get_size() == (640 + 280, 840)
    game = pygame.surfarray.array3d(pygame.image.load(str(shots[1])))
    assert len(np.unique(game.reshape(-1, 3), axis=0)) > 5  # a real game frame, not a blank


def slowed(driver, delay_s: float, when=lambda s: True):
    """A machine that cannot keep up: each loop iteration (where ``when``) takes ``delay_s``
    longer. Rates are then bounded above by 1 / delay_s whatever the load, so the assertions
    below hold on a busy machine too."""
    import time

    def tick(s):
        if when(s):
            time.sleep(delay_s)
        driver(s)

    return tick


def test_a_machine_that_cannot_hold_60_fps_is_refused_before_the_session(tmp_path):
    from collector.errors import InvadersError

    s = PlaySession(
        player="p1", out_dir=tmp_path, fps=60, self_test_frames=20, speed_test_warm_up=5,
        on_tick=slowed(Driver(), 0.03),
    )  # fmt: skip
    with pytest.raises(InvadersError, match=r"held only \d+\.\d of 60 frames/s") as err:
        s.run()
    assert "--allow-slow" in str(err.value) and "slow motion" in str(err.value)
    assert s.summary.self_test_fps < 40 and not any(tmp_path.rglob("*"))


def test_allow_slow_records_the_achieved_rate_and_the_hud_says_running_slow(tmp_path, capsys):
    hud = []
    s = PlaySession(
        player="p1", out_dir=tmp_path, seed=5, fps=60, self_test_frames=20, speed_test_warm_up=5,
        allow_slow=True,
        config=EnvConfig(max_episode_frames=90),
        on_tick=slowed(
            Driver(
                START,
                (at_frame(80), lambda s: hud.extend(t for t, *_ in s.panel_lines())),
                (in_state("game_over", 2), [key(pygame.K_RETURN)]),
                CLOSE_SUMMARY,
            ),
            0.03,
        ),
        episodes=1,
    )  # fmt: skip
    summary = s.run()
    assert "warning: the game loop held only" in capsys.readouterr().err
    assert any(t.startswith("! running slow: ") and t.endswith(" fps") for t in hud), hud
    assert any(t.startswith("Game time ") for t in hud)  # game time, not wall time
    assert not any("dropped" in t for t in hud)  # nothing is dropped: the game slows down
    assert summary.slowest_fps < 40
    with Recording(summary.path) as rec:
        ep = rec[0]
        assert ep.complete and 0 < ep.attrs["achieved_fps"] < 40
        assert ep.attrs["target_fps"] == 60.0
    table = run_cli("inspect", str(summary.path))
    assert table.returncode == 0, table.stderr
    assert " fps " in table.stdout.splitlines()[0]
    assert f"  {ep.attrs['achieved_fps']:.1f}  " in table.stdout


def test_a_game_that_turns_slow_pauses_once_and_the_player_can_stop(tmp_path):
    """The speed test passes, then the machine slows down mid-game: the game pauses itself and
    says why; Esc ends the session and the stopped episode still records its rate."""
    seen = {}

    def note(s):
        seen["state"], seen["reason"] = s.state, s.pause_reason

    s = PlaySession(
        player="p1", out_dir=tmp_path, seed=5, fps=60, self_test_frames=0,  # tested above
        on_tick=slowed(
            Driver(
                START,
                (lambda s: s.state == "paused", note),
                (in_state("paused", 3), [key(pygame.K_ESCAPE)]),
                CLOSE_SUMMARY,
            ),
            0.03,
            when=lambda s: s.state == "playing" and s.recorder.frames > 5,
        ),
    )  # fmt: skip
    summary = s.run()
    assert seen == {"state": "paused", "reason": "slow"}
    with Recording(summary.path) as rec:
        ep = rec[0]
        assert not ep.complete and 0 < ep.attrs["achieved_fps"] < 57
        assert ep.attrs["paused_s"] > 0


def test_a_failed_speed_test_says_which_smaller_scale_held_the_rate(tmp_path):
    """The refusal measures the smaller scales in turn: here the machine is hopelessly slow at
    scale 3 and up, so the sentence can name only --scale 2 or 1 (with the rate it held), or,
    on a machine too busy for those too, say that none held it."""
    from collector.errors import InvadersError

    scales = set()

    def note_scale(s):
        scales.add(s.window.scale)

    s = PlaySession(
        player="p1", out_dir=tmp_path, fps=60, self_test_frames=20, speed_test_warm_up=5, scale=4,
        on_tick=slowed(note_scale, 0.03, when=lambda s: s.window.scale >= 3),
    )  # fmt: skip
    with pytest.raises(InvadersError) as err:
        s.run()
    said = str(err.value)
    assert re.search(r"--scale [12] held \d+\.\d frames/s here|no smaller --scale held it", said)
    assert "--allow-slow" in said and not any(tmp_path.rglob("*"))
    assert {4, 3, 2} <= scales
    always = PlaySession(
        player="p1", out_dir=tmp_path, fps=60, self_test_frames=10, speed_test_warm_up=5, scale=2,
        on_tick=slowed(Driver(), 0.03),
    )  # fmt: skip
    with pytest.raises(InvadersError, match="no smaller --scale held it either"):
        always.run()


def test_the_session_over_panel_counts_the_stopped_game_and_drops_stale_warnings(tmp_path):
    """Esc in game 2: the summary's panel says Game 2 beside Games played 2; a slow-game
    warning from the game does not stay on the pause or summary screens."""
    panels = {}

    def note(state):
        return lambda s: panels.setdefault(state, [t for t, *_ in s.panel_lines()])

    def went_slow(s):
        s.last_slow_at, s.slow_fps = time.perf_counter(), 40.0  # as _check_rate records it

    _s, summary = session(
        tmp_path,
        START,
        (in_state("game_over", 2), [key(pygame.K_RETURN)]),
        (at_frame(10), went_slow),
        (at_frame(11), note("playing")),
        (at_frame(12), [key(pygame.K_p)]),
        (in_state("paused", 2), note("paused")),
        (in_state("paused", 3), [key(pygame.K_ESCAPE)]),
        (in_state("summary", 2), note("summary")),
        CLOSE_SUMMARY,
        config=EnvConfig(max_episode_frames=60),
    )
    assert len(summary.episodes) == 2 and not summary.episodes[1].complete
    assert "! running slow: 40 fps" in panels["playing"]
    assert not any("running slow" in t for t in panels["paused"] + panels["summary"])
    assert "Game  2" in panels["summary"] and "Games played  2" in panels["summary"]


def test_the_start_title_fits_a_small_window_and_the_name_hint_keeps_enter(tmp_path):
    from collector.display import ACCENT, GameWindow
    from collector.screens import NameEntry

    window = GameWindow(2)
    try:
        window.clear()
        window.overlay("SPACE INVADERS", ["Press Enter to start"])
        pixels = pygame.surfarray.array3d(window.surface)[: window.game_size[0]]
        title = np.all(pixels == ACCENT, axis=-1)
        columns = np.flatnonzero(title.any(axis=1))
        assert columns.size and columns[0] > 0 and columns[-1] < window.game_size[0] - 1
    finally:
        window.close()
    entry = NameEntry()
    entry.key("KeyP", "p")
    entry.key("Space", " ")
    assert entry.lines() == ["Name: p_", "then press Enter", "No spaces: use _ . or -"]


def test_a_refused_character_hint_stays_until_the_name_is_fixed():
    from collector.screens import NameEntry

    def typed(entry, text):
        for c in text:
            entry.key("Backspace" if c == "\b" else "Enter" if c == "\r" else "Key", c)

    entry = NameEntry()
    typed(entry, "Jo Sm")  # a person typing fast sees the hint after the space too
    assert (entry.buffer, entry.error) == ("JoSm", "No spaces: use _ . or -")
    typed(entry, "\b")
    assert (entry.buffer, entry.error) == ("JoS", "")
    typed(entry, "/x")
    assert entry.error == "'/' cannot be in a name: letters, digits, _ . or -"
    typed(entry, ".")  # a separator the hint suggests
    assert (entry.buffer, entry.error) == ("JoSx.", "")
    # the other messages go with the next accepted key, as they did
    entry = NameEntry()
    typed(entry, "\r")
    assert entry.error == "Use letters, digits, _ . or -"
    typed(entry, "a")
    assert entry.error == ""
    # a name submitted after a refused space leaves no stale hint for what the caller says next
    entry = NameEntry()
    typed(entry, "a ")
    assert entry.key("Enter", "\r") == "a"
    entry.error = "a is judging in another window"  # as the judge's name screen does
    typed(entry, "b")
    assert entry.error == ""
