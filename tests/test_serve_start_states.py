"""A served session's games start from start states made off the worker's loop (issue 33), on
an emulator its worker kept, and its file verifies; a state that does not come in time, or a
bad one, is reset on the loop the blocking way, counted and logged in one sentence."""

from __future__ import annotations

import json
import socket
import time
import zlib
from multiprocessing.connection import Connection
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("aiohttp", reason="the server needs the extra 'web' (aiohttp)")

from collector.env import EnvConfig, FrameStepper
from collector.screens import KeyInput
from collector.web import workers
from collector.web.stats import ServerStats
from collector.web.study import Study

from .test_serve_safety import verified
from .test_serve_workers import FakePipe

DEADLINE_S = 120.0
#: Short games, sticky actions and no-op starts: every part of a start a state must carry.
CONFIG = EnvConfig(max_episode_frames=100, repeat_action_probability=0.25, noop_max=30)


def a_worker(tmp_path, start_states: bool):
    from collector.web import server as web

    study = Study(games=2, env=CONFIG)
    options = web.StudyServer(study, tmp_path).play_options(SimpleNamespace(participant="P01"))
    options["fps"] = None  # unthrottled: each tick one frame at once
    pipe = FakePipe()
    return workers.Worker(
        pipe, study, str(tmp_path), None, True, start_states=start_states
    ), options


def until(worker, done, what: str) -> None:
    """Tick (and take what the maker sent) until ``done()``."""
    deadline = time.monotonic() + DEADLINE_S
    while not done():
        assert time.monotonic() < deadline, f"no {what}"
        worker.read(0.005)  # the maker's answers; the front sends nothing here
        worker.tick()


def first_frame_indices(worker, since: int) -> np.ndarray:
    """The palette indices of the first game frame queued for the page after ``since``."""
    for item in worker.outgoing[since:]:
        if item[0] == "out" and item[3]:
            return np.frombuffer(zlib.decompress(item[2][0][1:]), np.uint8).reshape(210, 160)
    raise AssertionError("no game frame was sent")


def play_session(worker, options, number: int) -> tuple:
    """A session of two games, Enter pressed the moment it opens (before any state can have
    come): each game's first frame sent to the page, then its end told."""
    participant = f"P0{number}"  # a participant's games are counted: each a fresh one
    worker.take(("open", number, participant, "test", {**options, "player": participant}))
    conn = worker.sessions[number]
    shown = []
    for _game in range(2):
        conn.keys += [KeyInput("Enter", True, ""), KeyInput("Enter", False, "")]
        since = len(worker.outgoing)
        until(worker, lambda: conn.session.state == "playing", "game")
        shown.append((conn.session.base_seed + conn.session.episode_index,
                      first_frame_indices(worker, since)))  # fmt: skip
        until(worker, lambda: conn.session.state == "game_over", "game over")
    conn.keys.append(KeyInput("Enter", True, ""))  # no game left: the file is finished
    until(worker, lambda: conn.session.state == "summary", "summary")
    conn.keys.append(KeyInput("Space", True, " "))
    until(worker, lambda: number not in worker.sessions, "end")
    return conn.session.summary.path, shown


def reset_screens(seeds) -> list[np.ndarray]:
    """Each seed's screen after the blocking ``reset(seed)``, as palette indices."""
    stepper = FrameStepper(CONFIG)
    try:
        return [stepper.reset(seed) or stepper.ale.getScreen() for seed in seeds]
    finally:
        stepper.close()


def test_served_games_start_from_states_made_off_the_loop_on_kept_emulators(tmp_path):
    worker, options = a_worker(tmp_path, start_states=True)
    maker = worker.states.process
    try:
        first, shown = play_session(worker, options, 1)
        second, shown2 = play_session(worker, options, 2)
        # Every game began from a state (its keys waited for it), the second session on the
        # emulator the first one gave back; the page saw each game's reset screen first.
        assert worker.states.counts == {"restored": 4, "blocking": 0, "refused": 0}
        assert worker.spares.counts == {"spare": 2, "made_in_play": 0, "made_idle": 1}
        seeds, indices = zip(*shown, *shown2, strict=True)
        for seed, screen, reset in zip(seeds, indices, reset_screens(seeds), strict=True):
            assert np.array_equal(screen, reset), seed
        worker.flush()
        sent = [m[2] for m in worker.pipe.sent if m[0] == "out" and isinstance(m[2], str)]
        ends = [m for m in map(json.loads, sent) if m["t"] == "end"]
        assert [m["outcome"] for m in ends] == ["saved", "saved"]
        assert verified(first, second)
        assert "start state made off its loop 4, reset on its loop 0" in worker.summary_line()
        # What the worker tells the front at its exit: fields of the server's --stats-file.
        counts = worker.start_counts()
        assert counts == {
            "starts_restored": 4, "starts_on_loop": 0, "states_refused": 0,
            "emulators_reused": 2, "emulators_made_in_play": 0, "emulators_made_idle": 1,
        }  # fmt: skip
        assert {name: ServerStats(**counts).as_json()[name] for name in counts} == counts
    finally:
        worker.states.close()
        worker.spares.close()
        worker.pipe.close()
    assert maker.poll() is not None  # the maker ended with its socket


def test_a_state_not_come_in_time_or_refused_is_reset_on_the_loop_counted(tmp_path, monkeypatch):
    monkeypatch.setattr(workers, "STATE_WAIT_S", 0.2)
    worker, options = a_worker(tmp_path, start_states=False)
    ours, silent = socket.socketpair()  # a maker that never answers
    worker.states.pipe = Connection(ours.detach())
    maker = Connection(silent.detach())
    maker.send("ready")
    try:
        worker.take(("open", 1, "P01", "test", options))
        conn = worker.sessions[1]
        conn.keys += [KeyInput("Enter", True, ""), KeyInput("Enter", False, "")]
        worker.tick()
        assert conn.session.state == "start"  # Enter waits for the state...
        until(worker, lambda: conn.session.state == "playing", "game")  # ...0.2 s at most
        assert worker.states.counts == {"restored": 0, "blocking": 1, "refused": 0}
        # The first game's state comes, but broken: refused in one sentence.
        key = maker.recv()
        assert key == (CONFIG.to_json(), conn.session.base_seed)  # the first game's, unanswered
        maker.send((*key, (b"x", b"", b"")))
        until(worker, lambda: worker.states.counts["refused"] == 1, "refusal")
        until(worker, lambda: conn.session.state == "game_over", "game over")
        key = maker.recv()  # the next game's, asked for once the first has ended
        assert key[1] == conn.session.base_seed + 1
        maker.send((*key, "making a start state failed: a test"))
        until(worker, lambda: worker.states.counts["refused"] == 2, "refusal")
        conn.keys.append(KeyInput("Enter", True, ""))
        until(worker, lambda: conn.session.state == "playing", "second game")
        assert worker.states.counts == {"restored": 0, "blocking": 2, "refused": 2}
        logs = [m[1] for m in worker.outgoing if m[0] == "log"]
        assert logs == [
            f"a start state was refused: the start state of seed {key[1] - 1} has 1 bytes, "
            "outside the 1,000-64,000 an emulator state has",
            "a start state was refused: making a start state failed: a test",
        ]
        until(worker, lambda: conn.session.state == "game_over", "game over")
        conn.keys.append(KeyInput("Enter", True, ""))
        until(worker, lambda: conn.session.state == "summary", "summary")
        conn.keys.append(KeyInput("Space", True, " "))
        until(worker, lambda: 1 not in worker.sessions, "end")
        assert verified(conn.session.summary.path)
        assert "reset on its loop 2 (their state had not come), states refused 2" in (
            worker.summary_line()
        )
        counts = worker.start_counts()
        assert (counts["starts_on_loop"], counts["states_refused"]) == (2, 2)
    finally:
        worker.states.close()
        worker.spares.close()
        worker.pipe.close()
        maker.close()
