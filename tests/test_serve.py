"""`invaders serve`: a real server process, driven by websocket clients on loopback that press
keys like a person (the page's own protocol); safety against bad messages; a closed connection
and a SIGKILL; judging. tests/test_serve_browser.py drives the real page in Chromium."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest

from collector.recording import Recording
from collector.web.study import load_study

from .conftest import marked_env, processes_left, run_cli
from .test_judge import agent_path  # noqa: F401 (the fixture)

aiohttp = pytest.importorskip("aiohttp", reason="the server needs the extra 'web' (aiohttp)")

ROOT = Path(__file__).resolve().parent.parent
DEADLINE_S = 120.0
SHORT_GAME = 240  # frames: a game of 4 s


def study_file(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "study.toml"
    path.write_text(textwrap.dedent(text))
    return path


PLAY_STUDY = f"""
title = "Test study"
[play]
games = 1
max_episode_frames = {SHORT_GAME}
"""


class Served(NamedTuple):
    url: str
    process: subprocess.Popen
    log: Callable[[], str]  # what the server wrote to stderr so far


@contextlib.contextmanager
def serving(tmp_path: Path, study: Path, *flags: str):
    """``invaders serve`` on a free loopback port in its own process group (:class:`Served`).
    Stopped with its whole group; the test checks that no process is left."""
    env = {**os.environ, **marked_env(), "PYTHONWARNINGS": "ignore"}
    out = tmp_path / "sessions"
    log_path = tmp_path / "server.log"
    log_file = open(log_path, "w")  # noqa: SIM115 (closed below)
    child = subprocess.Popen(
        [sys.executable, "-m", "invaders", "serve", "--out", str(out), "--port", "0",
         "--study", str(study), "--allow-slow", *flags],
        stdout=subprocess.PIPE, stderr=log_file, text=True, cwd=ROOT, env=env,
        start_new_session=True,
    )  # fmt: skip
    try:
        line = child.stdout.readline()
        found = re.search(r"at (http://127\.0\.0\.1:\d+/)", line)
        assert found, line + log_path.read_text()
        yield Served(found.group(1), child, log_path.read_text)
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGTERM)
            try:
                child.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(child.pid, signal.SIGKILL)
                child.wait()
        child.stdout.close()
        log_file.close()
        assert processes_left(env) == []


def wait_for(condition, what: str, deadline_s: float = DEADLINE_S):
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        value = condition()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


class Participant:
    """A websocket client that plays like a person: it answers pings, and calls ``script(p)``
    on every message (``p.state`` is the screen's state, ``p.frames`` the frames received)."""

    def __init__(self, url: str, part: str = "play", participant: str | None = "P01"):
        self.url, self.part, self.participant = url, part, participant
        # added to each request, as the page's are: what a proxy routes by, which the server
        # requires of a request naming a participant
        self.query = f"?participant={participant}" if participant else ""
        self.state = None
        self.states: list[str] = []
        self.screens: list[dict] = []
        self.texts: list[str] = []  # every text message, as sent
        self.frames = 0
        self.frame_bytes = 0
        self.end: dict | None = None
        self.close_code = None
        self.close_reason = ""
        self.ws = None

    async def key(self, code: str, down: bool = True, char: str = "") -> None:
        await self.ws.send_str(json.dumps({"t": "key", "code": code, "down": down, "char": char}))

    async def press(self, code: str, char: str = "") -> None:
        await self.key(code, True, char)
        await self.key(code, False)

    async def token(self, http) -> str:
        r = await http.post(
            self.url + "api/session" + self.query,
            json={"part": self.part, "participant": self.participant},
        )
        body = await r.json()
        assert r.status == 200, body
        return body["token"]

    async def run(self, script, http, deadline_s: float = DEADLINE_S, token: str | None = None):
        """Play with ``script`` (with ``token`` from :meth:`token`, or a new one)."""
        token = token or await self.token(http)
        async with http.ws_connect(self.url + "ws/" + token + self.query) as ws:
            self.ws = ws
            async with asyncio.timeout(deadline_s):
                while True:
                    msg = await ws.receive()
                    if msg.type == aiohttp.WSMsgType.BINARY:
                        self.frames += 1
                        self.frame_bytes += len(msg.data)
                    elif msg.type == aiohttp.WSMsgType.TEXT:
                        self.texts.append(msg.data)
                        m = json.loads(msg.data)
                        if m["t"] == "ping":
                            await ws.send_str(json.dumps({"t": "pong", "id": m["id"]}))
                        elif m["t"] == "screen":
                            self.screens.append(m)
                            if m["state"] != self.state:
                                self.states.append(m["state"])
                            self.state = m["state"]
                        elif m["t"] == "end":
                            self.end = m
                    else:  # closed: the reason is the close frame's text
                        if msg.type == aiohttp.WSMsgType.CLOSE:
                            self.close_reason = msg.extra or ""
                        break
                    if await script(self) is False:
                        break
            self.close_code = ws.close_code
        return self


def play_one_game(moves=("ArrowRight", "Space")):
    """A script: Enter at the start, hold ``moves`` while playing, Enter at game over, any key
    on the summary."""
    done = set()

    async def script(p: Participant):
        key = (p.state, len(p.states))
        if key in done:
            return
        if p.state == "start":
            done.add(key)
            await p.press("Enter")
        elif p.state == "playing" and p.frames > 20:
            done.add(key)
            for code in moves:
                await p.key(code, True, " " if code == "Space" else "")
        elif p.state == "game_over":
            done.add(key)
            for code in moves:
                await p.key(code, False)
            await p.press("Enter")
        elif p.state == "summary":
            done.add(key)
            await p.press("Space", " ")

    return script


def run(*participants_and_scripts, timeout=DEADLINE_S):
    async def main():
        async with aiohttp.ClientSession() as http:
            return await asyncio.gather(
                *(p.run(s, http, timeout) for p, s in participants_and_scripts)
            )

    return asyncio.run(main())


def sessions(tmp_path: Path) -> list[Path]:
    return sorted((tmp_path / "sessions").rglob("*.h5"))


# -- the command ------------------------------------------------------------------------------
def test_serve_help_imports_no_server_stack():
    probe = (
        "import sys\nfrom invaders.cli import main\n"
        "try:\n    main(['serve', '--help'])\nexcept SystemExit:\n    pass\n"
        "heavy = ('aiohttp', 'pygame', 'torch', 'rerun', 'matplotlib')\n"
        "print('HEAVY', sorted(m for m in sys.modules if m.split('.')[0] in heavy))\n"
    )
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=ROOT)
    assert "--study STUDY.toml" in r.stdout and "--host" in r.stdout, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "HEAVY []", r.stdout


def test_the_example_study_and_bad_study_files(tmp_path):
    example = load_study(ROOT / "docs/study-example.toml")
    assert example.parts == ["play", "judge"] and example.participant == "link"
    assert example.games == 3 and example.judging.clips == 4
    assert example.judging.human == (str(ROOT / "recordings/sample"),)  # relative to the file
    assert example.judging.agent == (str(ROOT / "rollouts/random.h5"),)
    bad = {
        'participant = "url"': "participant must be 'ask' or 'link', not 'url'",
        "[play]\ngames = -1": "games must be at least 0, not -1",
        "[play]\ngamez = 2": "keys this version does not know: gamez",
        "[play]\ngames = 0": "neither games to play nor clips to judge",
        '[judging]\nhuman = 3\nagent = "x"': "human must be a recording or folder",
        "title = [": "is not a valid TOML study file",
        "[play]\ndecision_interval = 3": "not a whole number of agent steps",
    }
    for text, sentence in bad.items():
        path = study_file(tmp_path, text)
        r = run_cli("serve", "--out", str(tmp_path / "out"), "--study", str(path), "--port", "0")
        assert r.returncode == 2 and sentence in r.stderr, (text, r.stderr)
        assert "Traceback" not in r.stderr and not (tmp_path / "out").exists()


# -- playing ----------------------------------------------------------------------------------
def test_a_game_played_over_the_websocket_is_a_verified_browser_recording(tmp_path):
    with serving(tmp_path, study_file(tmp_path, PLAY_STUDY)) as server:
        (p,) = run((Participant(server.url), play_one_game()))
    assert p.states[:1] == ["start"] and "game_over" in p.states, (p.states, p.close_reason)
    assert p.end is not None
    assert p.end["participant"] == "P01" and p.end["summary"][-1] == "Saved"  # no server path
    assert p.close_code == 1000
    assert not any("sessions" in t for t in p.texts)  # the page is never told a path
    (path,) = sessions(tmp_path)
    assert path.parent.name == "P01" and re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d-\d\d-\d\dZ", path.stem)
    with Recording(path) as rec:
        assert rec.source == "human" and rec.player == "P01" and len(rec) == 1
        ep = rec[0]
        assert ep.complete and ep.length == SHORT_GAME
        assert ep.attrs["client"] == "browser" and "aiohttp" in ep.attrs["user_agent"]
        assert ep.attrs["rtt_samples"] >= 3  # pings every 0.5 s over a 4 s game
        assert 0 < ep.attrs["rtt_median_ms"] <= ep.attrs["rtt_p95_ms"] < 1000
        # the keys held from the 21st frame on: right and fire, latched at decision frames
        assert set(np.unique(ep.keys[-50:]).tolist()) == {2 | 16}
        assert 4 in set(ep.actions.tolist())  # RIGHTFIRE
    assert p.frames >= SHORT_GAME  # every frame reached the client (and the blank screens)
    r = run_cli("replay", str(path), "--verify")
    assert r.returncode == 0, r.stdout + r.stderr


BAD_MESSAGES = {
    "not json": ("{nope", "not JSON"),
    "oversized": (json.dumps({"t": "key", "code": "KeyA", "pad": "x" * 400}), "more than 256"),
    "unknown key code": (
        json.dumps({"t": "key", "code": "F12", "down": True, "char": ""}),
        "key code that is not one of the page's",
    ),
    "a path as a key": (
        json.dumps({"t": "key", "code": "../../etc/passwd", "down": True, "char": ""}),
        "key code that is not one of the page's",
    ),
    "missing field": (json.dumps({"t": "key", "code": "KeyA"}), "without exactly code"),
    "unknown type": (json.dumps({"t": "file", "path": "/etc/passwd"}), "unknown type"),
    "a pong out of order": (json.dumps({"t": "pong", "id": 999999}), "was not sent"),
}


def test_bad_messages_close_only_their_connection(tmp_path):
    """While P01 plays a whole game, other connections send malformed, oversized, out-of-order
    and flooding messages: each is closed with its reason logged, and P01 is served on."""
    study = study_file(tmp_path, PLAY_STUDY.replace(str(SHORT_GAME), "900"))
    with serving(tmp_path, study) as server:

        def attacker(raw, binary=False, flood=False):
            async def script(p: Participant):
                if p.state == "start":
                    if flood:
                        for _ in range(400):
                            await p.key("KeyA", True, "a")
                    elif binary:
                        await p.ws.send_bytes(b"\x00" * 10)
                    else:
                        await p.ws.send_str(raw)
                    return False if flood else None

            return script

        attackers = [(Participant(server.url, participant=f"X{i}"), attacker(raw))
                     for i, (raw, _) in enumerate(BAD_MESSAGES.values())]  # fmt: skip
        attackers.append((Participant(server.url, participant="XB"), attacker(None, binary=True)))
        flood = Participant(server.url, participant="XF")
        attackers.append((flood, attacker(None, flood=True)))
        player = Participant(server.url)
        frames_when_attacked = {}

        def watched():
            script = play_one_game()

            async def s(p):
                if p.frames == 200:  # the attackers connect while P01 is in the game
                    frames_when_attacked["n"] = p.frames
                    started.set()
                return await script(p)

            return s

        async def main():
            async with aiohttp.ClientSession() as http:
                play = asyncio.create_task(player.run(watched(), http))
                await started.wait()
                done = await asyncio.gather(*(p.run(s, http) for p, s in attackers))
                frames_after_attack = player.frames
                await play
                return done, frames_after_attack

        started = asyncio.Event()
        done, frames_after_attack = asyncio.run(main())
        for p, (name, (_, reason)) in zip(done, BAD_MESSAGES.items(), strict=False):
            if name == "oversized":  # aiohttp's own close: 1009, message too big
                assert p.close_code == 1009, p.close_code
            else:
                assert p.close_code == 1008 and reason in p.close_reason, (name, p.close_reason)
        assert done[-2].close_code == 1008 and "binary" in done[-2].close_reason
        assert wait_for(lambda: "key events faster than" in server.log(), "the flood's reason")
        server_log = server.log()
        for _, reason in BAD_MESSAGES.values():
            assert reason in server_log
        assert "Traceback" not in server_log
        assert server.process.poll() is None  # the server goes on
    # P01 was served all along: a whole game, every frame, and a verified file
    assert player.end is not None and "game_over" in player.states
    assert frames_after_attack > frames_when_attacked["n"]
    p01 = [s for s in sessions(tmp_path) if s.parent.name == "P01"]
    assert len(p01) == 1
    with Recording(p01[0]) as rec:
        assert rec[0].complete and rec[0].length == 900
    assert run_cli("replay", str(p01[0]), "--verify").returncode == 0


def test_the_http_side_refuses_what_it_does_not_know(tmp_path):
    with serving(tmp_path, study_file(tmp_path, PLAY_STUDY)) as server:

        async def main():
            got = {}
            async with aiohttp.ClientSession() as http:
                for name, target in {
                    "static path": "static/..%2F..%2Fpyproject.toml",
                    "unknown static": "static/server.py",
                    "unknown token": "ws/" + "A" * 43,
                }.items():
                    async with http.get(server.url + target) as r:
                        got[name] = r.status
                for name, body in {
                    "path as id": {"part": "play", "participant": "../../etc"},
                    "extra field": {"part": "play", "participant": "P1", "file": "/x"},
                    "no such part": {"part": "judge", "participant": "P1"},
                }.items():
                    async with http.post(server.url + "api/session", json=body) as r:
                        got[name] = (r.status, (await r.json())["error"])
                big = {"data": "x" * 5000, "headers": {"Content-Type": "application/json"}}
                async with http.post(server.url + "api/session", **big) as r:
                    got["too big"] = r.status
                unrouted = {"part": "play", "participant": "P1"}  # without ?participant=P1
                async with http.post(server.url + "api/session", json=unrouted) as r:
                    got["unrouted"] = (r.status, (await r.json())["error"])
                async with http.post(
                    server.url + "api/session?participant=P1",
                    json={"part": "play", "participant": "P1"},
                ) as r:
                    token = (await r.json())["token"]
                assert len(token) >= 40
                async with http.ws_connect(server.url + "ws/" + token) as ws:
                    await ws.close()
                async with http.get(server.url + "ws/" + token) as r:  # a token is used once
                    got["reused token"] = r.status
                async with http.get(server.url) as r:
                    got["csp"] = r.headers["Content-Security-Policy"]
            return got

        got = asyncio.run(main())
    assert got["static path"] == got["unknown static"] == got["unknown token"] == 404
    assert got["path as id"][0] == 400 and "names a folder" in got["path as id"][1]
    assert got["extra field"][0] == 400 and got["no such part"][0] == 400
    assert got["too big"] == 413 and got["reused token"] == 404
    assert got["unrouted"][0] == 400 and "?participant=ID" in got["unrouted"][1]
    assert "default-src 'self'" in got["csp"]
    assert not sessions(tmp_path)


def test_a_closed_tab_leaves_a_finalised_file(tmp_path):
    study = study_file(tmp_path, PLAY_STUDY.replace(str(SHORT_GAME), "3000"))
    with serving(tmp_path, study) as server:

        async def leave(p: Participant):
            if p.state == "start" and p.frames == 0:
                await p.press("Enter")
            if p.state == "playing" and p.frames >= 150:
                return False  # the tab closes mid-game

        run((Participant(server.url), leave))
        path = wait_for(
            lambda: [s for s in sessions(tmp_path) if not Path(f"{s}.journal").exists()],
            "the finalised file",
        )[0]
        assert server.process.poll() is None
    with Recording(path) as rec:
        ep = rec[0]
        assert not ep.complete and ep.length >= 140 and ep.attrs["client"] == "browser"
        assert rec.metadata["finalised"] == "clean"
    assert run_cli("replay", str(path), "--verify").returncode == 0


def test_sigkill_leaves_journals_that_recover_turns_into_verified_files(tmp_path):
    study = study_file(tmp_path, PLAY_STUDY.replace(str(SHORT_GAME), "5000"))
    with serving(tmp_path, study) as server:
        killed = {}

        async def play_then_kill(p: Participant):
            if p.state == "start" and p.frames == 0:
                await p.press("Enter")
                await p.key("ArrowLeft")
            if p.state == "playing" and p.frames >= 400 and not killed:
                killed["frames"] = p.frames
                os.killpg(server.process.pid, signal.SIGKILL)

        run((Participant(server.url), play_then_kill))
        server.process.wait(timeout=60)
    assert server.process.returncode == -signal.SIGKILL
    journals = sorted((tmp_path / "sessions").rglob("*.h5.journal"))
    assert len(journals) == 1 and not sessions(tmp_path)
    r = run_cli("recover", str(journals[0]))
    assert r.returncode == 0, r.stderr
    (path,) = sessions(tmp_path)
    with Recording(path) as rec:
        # at most the last unsaved block (64 frames) and a queue's worth are lost
        assert 0 < rec[0].length <= killed["frames"] and rec[0].length >= 256
        # stored at the episode's start, so kept although it never ended
        assert rec[0].attrs["client"] == "browser" and "aiohttp" in rec[0].attrs["user_agent"]
    r = run_cli("replay", str(path), "--verify")
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.slow  # trains a BC model for 2 steps (torch import: ~20 s)
def test_a_browser_recording_trains_bc(tmp_path):
    with serving(tmp_path, study_file(tmp_path, PLAY_STUDY)) as server:
        run((Participant(server.url), play_one_game()))
    r = run_cli("train", "bc", "--data", str(tmp_path / "sessions"), "--updates", "2",
                "--val-fraction", "0", "--out", str(tmp_path / "bc"), timeout=600)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert any((tmp_path / "bc").rglob("*.safetensors")) or any((tmp_path / "bc").rglob("*.pt"))


# -- judging ----------------------------------------------------------------------------------
def judging_study(tmp_path, human, agent, participant="ask") -> Path:
    return study_file(
        tmp_path,
        f"""
        participant = "{participant}"
        [play]
        games = 0
        [judging]
        human = ["{human}"]
        agent = ["{agent}"]
        clips = 2
        clip_seconds = 0.5
        seed = 4
        """,
    )


def judge_all(answers):
    """Answer each clip with the next ``(key, confidence)`` of ``answers``."""
    done = set()
    queue = list(answers)

    async def script(p: Participant):
        title = p.screens[-1]["overlay"][0] if p.screens and p.screens[-1]["overlay"] else ""
        key = (p.state, title, len(p.states))
        if key in done:
            return
        if p.state == "ready":
            done.add(key)
            await p.press("Enter")
        elif p.state == "answer" and queue:
            done.add(key)
            choice, sure = queue.pop(0)
            await p.press(choice, choice[-1].lower())
            await p.press(f"Digit{sure}", str(sure))
        elif p.state == "summary":
            done.add(key)
            await p.press("Space", " ")

    return script


def test_a_judging_study_without_enough_clips_is_refused_and_leaves_nothing(
    tmp_path,
    recording_path,
    agent_path,  # noqa: F811 (the fixture)
):
    study = judging_study(tmp_path, recording_path, agent_path)
    study.write_text(study.read_text().replace("clips = 2", "clips = 400"))
    out = tmp_path / "out"
    r = run_cli("serve", "--out", str(out), "--study", str(study), "--port", "0")
    assert r.returncode == 2 and "ask for fewer judging.clips" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not out.exists()


def test_judging_over_the_websocket_is_the_same_study_as_the_window(
    tmp_path,
    recording_path,
    agent_path,  # noqa: F811 (the fixture)
):
    from collector.answers import read_answers
    from collector.clip_draw import draw_clips, judge_order

    study = judging_study(tmp_path, recording_path, agent_path)
    with serving(tmp_path, study) as server:
        (j,) = run((Participant(server.url, "judge", "J1"), judge_all([("KeyH", 2), ("KeyA", 1)])))
        # the same judge again: nothing left to show, nothing added
        (again,) = run((Participant(server.url, "judge", "J1"), judge_all([])))

        async def types_j2(p: Participant):  # an id typed in judging's name screen
            if p.state == "name" and not getattr(p, "typed", False):
                p.typed = True
                for code, char in (("KeyJ", "J"), ("Digit2", "2"), ("Enter", "")):
                    await p.press(code, char)

        # ends that session: the page goes on under ?participant=J2 (nothing was judged yet)
        (typed,) = run((Participant(server.url, "judge", None), types_j2))

        async def study_page():
            async with aiohttp.ClientSession() as http, http.get(server.url + "api/study") as r:
                return await r.text()

        public = asyncio.run(study_page())
    answers = read_answers(tmp_path / "sessions/judgements.jsonl")
    got = answers.answers()
    assert [(a["answer"], a["confidence"]) for a in got] == [("human", 2), ("agent", 1)]
    assert [r["kind"] for r in answers.records] == ["shown", "answer", "shown", "answer"]
    clips = draw_clips([str(recording_path)], [str(agent_path)], clips=2, clip_frames=30, seed=4)
    order = judge_order(clips, 4, "J1")
    assert [(a["file"], a["start"]) for a in got] == [(c.file, c.start) for c in order]
    assert answers.study["clip_frames"] == 30 and answers.study["seed"] == 4
    # neither the page's study nor the messages say where a clip comes from
    assert json.loads(public)["parts"] == ["judge"]
    sent = " ".join([*j.texts, public]).lower()
    for word in ("scripted", "random", "shield", "agent:", ".h5", str(tmp_path).lower()):
        assert word not in sent
    assert j.frames >= 60 and j.end["summary"][1] == "2 of 2 clips judged"
    assert "No clips left to judge" in again.end["summary"]
    assert typed.end["outcome"] == "identified" and typed.end["participant"] == "J2"
    assert typed.states == ["name"]  # no clip was shown under it
    assert read_answers(tmp_path / "sessions/judgements.jsonl").records == answers.records
