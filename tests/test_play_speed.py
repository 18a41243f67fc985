"""The speed test plays the game loop itself, and what a slow machine's screen says.

The first tests use the SDL dummy driver; the last ones open a real X window on an Xvfb server
that a fixture starts in its own process group, and read the screen back from Xvfb's own
framebuffer (``-fbdir``: the X server's pixels, not pygame's) besides the lines of text the
window drew.
"""

import contextlib
import os
import select
import shutil
import signal
import subprocess
import tempfile
import time

import numpy as np
import pygame
import pytest

from collector.display import WARN, GameWindow
from collector.game import SLOW_FRACTION
from collector.play import PlaySession
from collector.recorder import Pacer
from collector.writer import RecordingWriter

from .play_driver import Driver, in_state, key

SLOW_S = 0.02  # an iteration this much longer cannot reach 57 frames/s (at most 50)


def speed_tested(tmp_path, on_tick, **kwargs) -> PlaySession:
    """A session that runs a short speed test (recording anyway), then ends at its start."""
    driver = Driver((in_state("start"), [key(pygame.K_ESCAPE)]))

    def tick(s):
        on_tick(s)
        driver(s)

    kwargs = {"self_test_frames": 12, "speed_test_warm_up": 3, "allow_slow": True, **kwargs}
    s = PlaySession(player="p1", out_dir=tmp_path / "out", fps=60, on_tick=tick, **kwargs)
    s.run()
    return s


def test_the_speed_test_runs_the_game_loop_body(tmp_path, monkeypatch):
    """Every frame of the speed test is a frame of the game loop: an emulator frame recorded,
    the game's drawing (the scaled frame, the HUD, the flip) and the pacer's wait."""
    calls: dict[str, int] = {}
    parts = [
        (GameWindow, "draw_frame"),
        (GameWindow, "panel"),
        (GameWindow, "flip"),
        (RecordingWriter, "add_frame"),  # the speed test before issue 35 recorded nothing
        (Pacer, "wait"),
    ]
    for cls, name in parts:
        original = getattr(cls, name)

        def counted(*args, _name=name, _original=original, **kwargs):
            calls[_name] = calls.get(_name, 0) + 1
            return _original(*args, **kwargs)

        monkeypatch.setattr(cls, name, counted)
    after_test = {}

    def note(s):
        if s.state == "start" and not after_test:
            after_test.update(calls)

    speed_tested(tmp_path, note)
    assert after_test == dict.fromkeys(("draw_frame", "panel", "flip", "add_frame", "wait"), 15)


def test_a_slow_recording_fails_the_speed_test(tmp_path, monkeypatch):
    add_frame = RecordingWriter.add_frame

    def slow(*args):
        time.sleep(SLOW_S)
        return add_frame(*args)

    monkeypatch.setattr(RecordingWriter, "add_frame", slow)
    s = speed_tested(tmp_path, lambda s: None)
    assert s.summary.self_test_fps < SLOW_FRACTION * 60  # at most 50 with the recording slow


def test_the_warm_up_is_not_timed_and_the_trial_leaves_nothing(tmp_path, monkeypatch):
    """Only the warm-up is slow: timed, its 4 x 0.25 s would hold the rate under 15 frames/s.
    During the test the window shows the game's HUD, saying that it is the speed test, and a
    throwaway journal is written; after it nothing is left of it."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    seen = {"ticks": 0}

    def tick(s):
        if s.state != "speed_test":
            return
        seen["ticks"] += 1
        if seen["ticks"] <= 4:
            time.sleep(0.25)
        if seen["ticks"] == 8:
            seen["text"] = list(s.window.shown_text)
            seen["journals"] = list((tmp_path / "tmp").rglob("*.journal"))

    s = speed_tested(tmp_path, tick, self_test_frames=15, speed_test_warm_up=4)
    assert seen["ticks"] == 19
    assert s.summary.self_test_fps > 20
    text = seen["text"]
    assert "Speed test: one moment" in text and "not recorded" in text
    assert any(t.startswith("Score ") for t in text)
    assert any(t.startswith("Game time ") for t in text)
    assert not any(t.startswith("REC") for t in text)
    assert len(seen["journals"]) == 1
    assert not any((tmp_path / "tmp").iterdir()) and not (tmp_path / "out").exists()


def test_closing_the_window_during_the_speed_test_ends_the_session(tmp_path):
    ticks = []

    def close(s):
        ticks.append(s.state)
        if s.state == "speed_test":
            pygame.event.post(pygame.event.Event(pygame.QUIT))

    s = PlaySession(player="p1", out_dir=tmp_path, fps=60, on_tick=close)
    summary = s.run()
    assert s.state == "done" and summary.path is None and summary.self_test_fps is None
    assert ticks == ["speed_test", "start"]  # not the rest of the test, nor a session
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize(("scale", "names"), [(4, "--scale 2"), (3, "--scale 2"), (2, "--scale 1")])
def test_the_slow_screen_names_a_smaller_scale_that_exists(scale, names):
    remedies = PlaySession(player="p1", scale=scale)._slow_remedies()
    assert any(names in line for line in remedies)
    assert "invaders play --allow-slow" in remedies
    assert not any("--scale" in line for line in PlaySession(scale=1)._slow_remedies())


# -- a real window on Xvfb ------------------------------------------------------------------------
class XvfbScreen:
    """An Xvfb server in its own process group, its framebuffer mapped to a file (XWD), on a
    black root window (``-br``). ``-noreset``: by default an X server resets when its last
    client leaves, and a window opened during the reset falls back to SDL's offscreen driver."""

    def __init__(self, folder):
        read_fd, write_fd = os.pipe()
        self.fbdir = folder
        self.process = subprocess.Popen(
            ["Xvfb", "-displayfd", str(write_fd), "-screen", "0", "1024x900x24",
             "-br", "-noreset", "-nolisten", "tcp", "-fbdir", str(folder)],
            pass_fds=(write_fd,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            start_new_session=True,
        )  # fmt: skip
        os.close(write_fd)
        # Xvfb writes its display number, then a newline, once it accepts clients; it stops
        # if the pipe is closed before the newline.
        number, deadline = b"", time.monotonic() + 30
        try:
            while not number.endswith(b"\n") and time.monotonic() < deadline:
                ready, _, _ = select.select([read_fd], [], [], deadline - time.monotonic())
                chunk = os.read(read_fd, 16) if ready else b""
                if not chunk:
                    break
                number += chunk
        finally:
            os.close(read_fd)
        number = number.decode().strip()
        if not number.isdigit():
            self.stop()
            raise AssertionError(f"Xvfb did not start (exit status {self.process.poll()})")
        self.display = f":{number}"

    def pixels(self) -> np.ndarray:
        """The X server's screen as RGB ``(height, width, 3)``, from its XWD framebuffer file."""
        data = (self.fbdir / "Xvfb_screen0").read_bytes()
        header = np.frombuffer(data, ">u4", 25, 0)
        header_size, width, height, bits, line, ncolours = (
            header[i] for i in (0, 4, 5, 11, 12, 19)
        )
        assert bits == 32 and header[7] == 0  # 32-bit pixels, least significant byte first
        start = int(header_size + 12 * ncolours)
        rows = np.frombuffer(data, np.uint8, int(line * height), start).reshape(height, line)
        return rows[:, : width * 4].reshape(height, width, 4)[..., 2::-1]  # BGRX -> RGB

    def stop(self) -> None:
        pgid = self.process.pid
        with contextlib.suppress(ProcessLookupError):
            os.killpg(pgid, signal.SIGTERM)
        try:
            self.process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(pgid, signal.SIGKILL)
            self.process.wait()
        with contextlib.suppress(ProcessLookupError):  # nothing of the group is left
            os.killpg(pgid, 0)
            raise AssertionError("a process of Xvfb's group outlived it")


@pytest.fixture(scope="module")
def xvfb(tmp_path_factory):
    if shutil.which("Xvfb") is None:
        pytest.skip("Xvfb is not installed (Debian: apt-get install xvfb)")
    screen = XvfbScreen(tmp_path_factory.mktemp("xvfb"))
    yield screen
    screen.stop()


@pytest.fixture
def x_window(xvfb, monkeypatch):
    """Sessions in this test open their window on the Xvfb server."""
    pygame.display.quit()
    monkeypatch.setenv("DISPLAY", xvfb.display)
    monkeypatch.delenv("SDL_VIDEODRIVER", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    yield xvfb
    pygame.display.quit()  # the next test's window uses the dummy driver again


def on_the_x_screen(screen: XvfbScreen, window: GameWindow) -> np.ndarray:
    """The window's area of the X server's screen. SDL places the window itself; on the black
    root, the panel's background down the window's whole right side marks its bottom-right."""
    assert pygame.display.get_driver() == "x11"
    pixels = screen.pixels()
    w, h = window.surface.get_size()
    rows, columns = np.nonzero(pixels.any(axis=-1))
    assert rows.size, "the X screen is black: the window is not shown"
    bottom, right = rows.max() + 1, columns.max() + 1
    return pixels[max(bottom - h, 0) : bottom, max(right - w, 0) : right]


def drawn(window: GameWindow) -> np.ndarray:
    """What the window drew before its last flip, as RGB ``(height, width, 3)``."""
    return pygame.surfarray.array3d(window.surface).transpose(1, 0, 2)


def test_a_game_that_runs_slow_on_a_real_window_names_the_remedies(tmp_path, x_window):
    seen = {}

    def look(s):
        seen["text"] = list(s.window.shown_text)
        seen["x"], seen["drawn"] = on_the_x_screen(x_window, s.window), drawn(s.window)

    def slow_game(s):
        if s.state == "playing" and s.recorder.frames > 5:
            time.sleep(SLOW_S)
        driver(s)

    driver = Driver(
        (in_state("start"), [key(pygame.K_RETURN)]),
        (in_state("paused", 2), look),
        (in_state("paused"), [key(pygame.K_ESCAPE)]),
        (in_state("summary", 2), [key(pygame.K_SPACE)]),
    )
    # self_test_frames=0: the game turns slow after a speed test that passed (as on the busy
    # machine of issue 35); the tests above check the speed test, this one the screen after it.
    s = PlaySession(
        player="p1", out_dir=tmp_path, seed=5, fps=60, self_test_frames=0, scale=3,
        on_tick=slow_game,
    )  # fmt: skip
    s.run()
    text = seen["text"]
    assert "RUNNING SLOW" in text, text
    said = " ".join(text)
    assert "--scale 2" in said and "--allow-slow" in said
    assert "Esc: end session    P: go on anyway" in text
    assert np.array_equal(seen["x"], seen["drawn"])  # the X screen shows what was drawn
    assert np.all(seen["x"] == WARN, axis=-1).sum() > 200  # the warning title, in its colour


def test_the_name_hint_stays_on_a_real_window_until_a_separator(tmp_path, x_window):
    hints = []

    def hint(s):
        hints.append([t for t in s.window.shown_text if t.startswith("No spaces")])
        assert np.array_equal(on_the_x_screen(x_window, s.window), drawn(s.window))

    def typed(*keys):  # handled, drawn and shown by the time the next step looks
        return [(in_state("name"), [key(k) for k in keys]), (in_state("name", 3), hint)]

    s = PlaySession(
        player=None, out_dir=tmp_path, fps=None,
        on_tick=Driver(
            *typed(pygame.K_a, pygame.K_SPACE), *typed(pygame.K_b), *typed(pygame.K_c),
            *typed(pygame.K_MINUS), (in_state("name"), [key(pygame.K_ESCAPE)]),
        ),
    )  # fmt: skip
    s.run()
    # a letter after the refused space does not hide the hint; the separator it suggests does
    assert hints == [["No spaces: use _ . or -"]] * 3 + [[]]
    assert s.name_entry.buffer == "abc-" and not any(tmp_path.iterdir())
