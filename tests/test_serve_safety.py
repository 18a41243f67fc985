"""`invaders serve` under a crowd (issue 33): sessions that end together, tabs of one id that
start together, a SIGTERM while many play, a full disk; each leaves only verified files or
journals that ``recover`` turns into verified files, and the page is told what happened. Then
the protocol's limits: tokens, heartbeat, header and body timeouts, the message limit, close
reasons, and the judging ready screen's timing whatever the clip's source.

Most tests run the server in this process (its timeouts shortened), driven by the websocket
clients of tests/test_serve.py; the SIGTERM test runs the real command."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import re
import signal
import socket
import threading
import time
from pathlib import Path
from typing import NamedTuple

import pytest

from collector.env import EnvConfig
from collector.errors import InvadersError
from collector.journal import journal_path
from collector.recording import Recording
from collector.screens import KeyInput
from collector.web.endings import NOT_RECORDED, NOT_SAVED_KEPT
from collector.web.handoff import HANDOFF_ENV
from collector.web.page_sessions import WebGameSession
from collector.web.study import Judging, Study

from .conftest import run_cli
from .test_full_disk import disk, fill, small_disk  # noqa: F401 (fixtures)
from .test_judge import agent_path  # noqa: F401 (the fixture)
from .test_serve import DEADLINE_S, Participant, serving, study_file

aiohttp = pytest.importorskip("aiohttp", reason="the server needs the extra 'web' (aiohttp)")

from collector.web import limits, protocol  # noqa: E402 (after the skip)
from collector.web import server as web  # noqa: E402 (after the skip: it imports aiohttp)
from collector.web.serving import serve  # noqa: E402


# -- the harness ------------------------------------------------------------------------------
class Local(NamedTuple):
    url: str
    server: web.StudyServer
    log: list[str]


@contextlib.contextmanager
def local_server(out: Path, study: Study, **options):
    """A :class:`web.StudyServer` on a free loopback port, its event loop on a thread of this
    process; stopped as SIGTERM stops the command (every session finalised first)."""
    log: list[str] = []
    out.mkdir(parents=True, exist_ok=True)  # as the command does
    server = web.StudyServer(study, out, log=log.append, allow_slow=True, **options)
    sock = web.bind("127.0.0.1", 0)
    port = sock.getsockname()[1]
    ready, box, errors = threading.Event(), {}, []

    def run_loop():
        async def main():
            box["loop"], box["stop"] = asyncio.get_running_loop(), asyncio.Event()
            ready.set()
            await serve(server, sock, box["stop"])

        try:
            asyncio.run(main())
        except BaseException as exc:  # reported by the test
            errors.append(exc)

    thread = threading.Thread(target=run_loop, daemon=True)
    thread.start()
    assert ready.wait(30)
    try:
        yield Local(f"http://127.0.0.1:{port}/", server, log)
    finally:
        box["loop"].call_soon_threadsafe(box["stop"].set)
        thread.join(DEADLINE_S)
        assert not thread.is_alive() and not errors, errors


@pytest.fixture
def thread_errors(monkeypatch) -> list[str]:
    """What would have been an "Exception in thread" traceback, from any thread."""
    caught: list[str] = []
    monkeypatch.setattr(threading, "excepthook", lambda a: caught.append(f"{a.thread}: {a!r}"))
    return caught


def verified(*paths: Path) -> bool:
    """``replay --verify`` in this process: every episode of every file re-simulates to its RAM,
    rewards and stored frames (one emulator for all: making one takes most of a second)."""
    from collector.env import FrameStepper
    from collector.replay import replay_episode

    stepper = None
    try:
        for path in paths:
            with Recording(path) as rec:
                rec.check_rom()
                stepper = stepper or FrameStepper(rec.env_config)
                if not len(rec) or not all(
                    replay_episode(ep, stepper, check_frames=True).ok for ep in rec.episodes
                ):
                    return False
        return bool(paths)
    finally:
        if stepper is not None:
            stepper.close()


def files_and_journals(out: Path) -> tuple[list[Path], list[Path]]:
    return sorted(out.rglob("*.h5")), sorted(out.rglob("*.journal"))


def run_all(*participants_and_scripts, deadline_s: float = DEADLINE_S):
    async def main():
        async with aiohttp.ClientSession() as http:
            return await asyncio.gather(
                *(p.run(s, http, deadline_s) for p, s in participants_and_scripts)
            )

    return asyncio.run(main())


def together(n: int, at_frames: int, key: str = "Escape"):
    """Scripts for ``n`` players: Enter at the start; once every one of them has ``at_frames``
    game frames, each presses ``key`` in the same instant; any key on the summary."""
    everyone = asyncio.Event()
    arrived: set[int] = set()

    def script_for(i: int):
        pressed = set()

        async def script(p: Participant):
            if p.state == "start" and "start" not in pressed:
                pressed.add("start")
                await p.press("Enter")
            elif p.state == "playing" and p.frames >= at_frames and "key" not in pressed:
                arrived.add(i)
                if len(arrived) == n:
                    everyone.set()
                if everyone.is_set():
                    pressed.add("key")
                    await p.press(key)
            elif p.state == "summary" and "summary" not in pressed:
                pressed.add("summary")
                await p.press("Space", " ")

        return script

    return [script_for(i) for i in range(n)]


PLAY = Study(games=1, env=EnvConfig(max_episode_frames=5000))
KEY_ENTER = {"t": "key", "code": "Enter", "down": True, "char": ""}


# -- nothing lost, the truth told ---------------------------------------------------------------
@pytest.mark.slow  # eight emulators: ~15 s on the shared machine (the tabs below end at once too)
def test_eight_sessions_ending_at_once_are_each_saved_and_told_so(tmp_path, thread_errors):
    out = tmp_path / "sessions"
    with local_server(out, PLAY) as local:
        scripts = together(8, at_frames=30)
        players = [Participant(local.url, participant=f"P{i}") for i in range(8)]
        run_all(*zip(players, scripts, strict=True))
        log = list(local.log)
        stats = local.server.stats
    files, journals = files_and_journals(out)
    assert len(files) == 8 and journals == [], (files, journals, log)
    assert verified(*files)
    for p in players:
        assert p.end["outcome"] == "saved" and p.end["summary"][-1] == "Saved", p.end
        assert "summary" in p.states  # the summary screen came, after the file was in place
    assert sorted(line.split(": saved ")[1] for line in log if ": saved " in line) == [
        str(f) for f in files
    ]
    assert stats.saved == 8 and stats.not_saved == 0 and thread_errors == []


@pytest.mark.parametrize(
    "tabs",
    [4, pytest.param(16, marks=pytest.mark.slow)],  # 16: ~25 s on the shared machine
)
def test_tabs_of_one_id_opened_at_once_play_one_at_a_time(tmp_path, thread_errors, tabs):
    """Tabs of P01 whose websockets open in the same instant: one plays (its file verified),
    each other is told in one sentence that the id plays in another page, and records
    nothing (two at once would each be given the games left); a token asked for meanwhile is
    refused (409). Once that tab has closed, a new one goes on at once, its games counted with
    the first's (the study's one game is played: nothing more is recorded)."""
    out = tmp_path / "sessions"
    with local_server(out, PLAY) as local:

        async def main():
            async with aiohttp.ClientSession() as http:
                pages = [Participant(local.url, participant="P01") for _ in range(tabs)]
                tokens = [await p.token(http) for p in pages]  # before any websocket opens
                scripts = [together(1, at_frames=120)[0] for _ in pages]

                async def meanwhile():
                    async with asyncio.timeout(60):
                        while not any(c.live for c in list(local.server.connections)):
                            await asyncio.sleep(0.02)
                    return await post_session(http, local.url, "P01")

                refused_token, *_ = await asyncio.gather(
                    meanwhile(),
                    *(p.run(s, http, DEADLINE_S, t) for p, s, t in zip(pages, scripts, tokens,
                                                                         strict=True)),
                )  # fmt: skip
                again = Participant(local.url, participant="P01")
                await again.run(together(1, at_frames=30)[0], http)
                return pages, refused_token, again

        pages, refused_token, again = asyncio.run(main())
        log = list(local.log)
    played = [p for p in pages if p.end is not None]
    refused = [p for p in pages if p.end is None]
    assert len(played) == 1 and played[0].end["outcome"] == "saved", [p.texts[:1] for p in pages]
    for p in refused:
        assert json.loads(p.texts[0]) == {"t": "error", "text": web.ALREADY_PLAYING}
        assert p.close_code == 1008 and p.frames == 0
    assert refused_token == (409, {"error": web.ALREADY_PLAYING})
    assert again.states == ["summary"] and again.end["outcome"] == "nothing"
    files, journals = files_and_journals(out)
    assert len(files) == 1 and journals == [], (files, journals, log)
    assert files[0].parent.name == "P01" and verified(*files) and thread_errors == []


def test_a_name_taken_by_another_process_is_skipped_never_overwritten(tmp_path):
    """The journal of a live session elsewhere (locked) and a finished file of the same second
    each push a new session to the next suffix; both are left as they were."""
    import fcntl

    out = tmp_path / "sessions"
    stamp = time.strftime("%Y-%m-%dT%H-%M-%SZ", time.gmtime())
    folder = out / "P01"
    folder.mkdir(parents=True)
    (folder / f"{stamp}.h5").write_bytes(b"a finished file")
    live = journal_path(folder / f"{stamp}-2.h5")
    live.write_bytes(b"a journal being written")
    holder = open(live, "rb")  # noqa: SIM115 (closed below)
    fcntl.flock(holder.fileno(), fcntl.LOCK_EX)
    try:
        server = web.StudyServer(PLAY, out, log=lambda line: None)
        session = WebGameSession(server, player="P01", out_dir=out, fps=None)
        session.step([KeyInput("Enter")])
        session.step([])
        if time.strftime("%Y-%m-%dT%H-%M-%SZ", time.gmtime()) == stamp:  # same second
            assert session.writer.path.name == f"{stamp}-3.h5"
        session.request_stop()
        session.step([])
        assert session.writer.saved and verified(session.writer.path)
    finally:
        holder.close()
    assert (folder / f"{stamp}.h5").read_bytes() == b"a finished file"
    assert live.read_bytes() == b"a journal being written"


@pytest.mark.slow  # a server process and eight games: about 15 s on the shared 2-core machine
def test_sigterm_with_eight_playing_saves_each_and_tells_each_page(tmp_path):
    study = study_file(tmp_path, "[play]\ngames = 1\nmax_episode_frames = 5000\n")
    with serving(tmp_path, study) as served:
        stopped = {}

        def script_for(i: int, players: list[Participant]):
            async def script(p: Participant):
                if p.state == "start" and not p.screens[:-1]:
                    await p.press("Enter")
                if all(q.frames >= 30 for q in players) and not stopped:
                    stopped["at"] = time.monotonic()
                    # The whole group, as a service manager or `kill -- -PGID` does: the
                    # workers' forkserver gets it too (and must outlive it).
                    os.killpg(served.process.pid, signal.SIGTERM)

            return script

        players = [Participant(served.url, participant=f"S{i}") for i in range(8)]
        run_all(*((p, script_for(i, players)) for i, p in enumerate(players)))
        served.process.wait(timeout=DEADLINE_S)
        last_line = served.process.stdout.read().strip().splitlines()[-1]
        log = served.log()
    assert served.process.returncode == 0, log
    assert last_line == "the study server stopped; every session is saved (8 saved)", last_line
    for p in players:
        assert p.end["outcome"] == "saved" and p.end["stopping"] is True, p.end
        assert p.close_code == 1001 and p.close_reason == "the study server is stopping"
    files, journals = files_and_journals(tmp_path / "sessions")
    assert len(files) == 8 and journals == [] and "Traceback" not in log
    assert verified(*files)
    # The front heard every worker to its end: their last words count the 8 games' starts.
    starts = re.findall(r"start state made off its loop (\d+), reset on its loop (\d+)", log)
    assert sum(int(a) + int(b) for a, b in starts) == 8, log


def test_a_full_disk_is_one_sentence_to_the_page_and_the_journal_recovers(
    disk,  # noqa: F811 (the fixture)
    thread_errors,
):
    """The disk fills mid-game: that participant is told their game is kept for recovery (no
    "Saved"), the next one that nothing could be recorded; the log names the journal, no
    traceback; once there is room, ``recover`` makes the journal a verified file."""
    out = disk / "sessions"
    with local_server(out, PLAY) as local:
        filled = {}

        async def fill_then_end(p: Participant):
            if p.state == "start" and "start" not in filled:
                filled["start"] = True
                await p.press("Enter")
            elif p.state == "playing" and p.frames >= 80 and "disk" not in filled:
                filled["disk"] = True
                fill(disk)  # a block of 64 frames is in the journal
            elif p.state == "playing" and p.frames >= 140 and "end" not in filled:
                filled["end"] = True
                await p.press("Escape")

        (first,) = run_all((Participant(local.url, participant="F1"), fill_then_end))
        scripts = together(1, at_frames=0)
        (second,) = run_all((Participant(local.url, participant="F2"), scripts[0]))
        log = "\n".join(local.log)
        exit_line = local.server.stats.exit_line()
    assert first.end["outcome"] == "failed" and first.end["text"] == NOT_SAVED_KEPT
    assert "Saved" not in first.end["summary"] and first.end["summary"][-1] == NOT_SAVED_KEPT
    assert second.end["outcome"] == "failed" and second.end["text"] == NOT_RECORDED
    assert "No space left on device" in log and ": saved " not in log
    (journal,) = [j for j in out.rglob("*.journal")]
    assert "F1): NOT saved: " in log and str(journal) in log
    assert "2 sessions NOT saved" in exit_line and thread_errors == []
    assert "Traceback" not in log and "Exception in thread" not in log
    assert not list(out.rglob("*.h5")) and not list(out.rglob(".*.tmp*"))  # no half file
    (disk / "filler").unlink()
    r = run_cli("recover", str(journal))
    assert r.returncode == 0, r.stderr
    recovered = journal.with_name(journal.name.removesuffix(".journal"))
    with Recording(recovered) as rec:
        assert rec[0].length >= 64  # the block written before the disk filled
    assert verified(recovered)


# -- the protocol -------------------------------------------------------------------------------
async def post_session(http, url: str, participant: str | None = "P1"):
    query = f"?participant={participant}" if participant else ""
    async with http.post(
        url + "api/session" + query, json={"part": "play", "participant": participant}
    ) as r:
        return r.status, await r.json()


def test_tokens_hold_no_place_expire_and_are_limited_per_address(tmp_path):
    with local_server(tmp_path / "out", PLAY, max_sessions=1, token_ttl_s=1.0) as local:

        async def main():
            got = {}
            async with aiohttp.ClientSession() as http:
                unused = [
                    await post_session(http, local.url) for _ in range(web.MAX_TOKENS_PER_ADDRESS)
                ]
                got["unused"] = {s for s, _ in unused}
                got["one more"] = await post_session(http, local.url)  # 429: too many at once
                await asyncio.sleep(1.1)  # they expire
                status, body = await post_session(http, local.url)
                got["after expiry"] = status
                async with http.get(local.url + "ws/" + unused[0][1]["token"]) as r:
                    got["expired token"] = r.status
                # a place is taken by the websocket only: the unused tokens above held none
                _, early = await post_session(http, local.url)
                async with http.ws_connect(local.url + "ws/" + body["token"]) as ws:
                    msg = await ws.receive()  # its first screen: the session runs
                    got["first"] = (
                        json.loads(msg.data)["t"]
                        if msg.type == aiohttp.WSMsgType.TEXT
                        else msg.type
                    )
                    got["while full"] = await post_session(http, local.url)
                    async with http.ws_connect(local.url + "ws/" + early["token"]) as late:
                        texts = []
                        async for m in late:
                            texts.append(m.data)
                        got["late"] = (late.close_code, texts)
            return got

        got = asyncio.run(main())
    assert got["unused"] == {200}
    assert got["one more"][0] == 429 and "too many sessions" in got["one more"][1]["error"]
    assert got["after expiry"] == 200 and got["expired token"] == 404
    assert got["first"] in ("screen", "ping") or got["first"] == aiohttp.WSMsgType.BINARY
    assert got["while full"] == (503, {"error": web.STUDY_FULL})
    code, texts = got["late"]
    assert code == 1013 and json.loads(texts[0]) == {"t": "error", "text": web.STUDY_FULL}


async def silent_page(local: Local, opened, query: str = "") -> tuple[float, int]:
    """A websocket that neither reads nor sends: how long after ``opened()`` first held the
    server took to close it, and the status of the next session's request (its place free)."""
    async with aiohttp.ClientSession() as http:
        _, body = await post_session(http, local.url)
        ws = await http.ws_connect(local.url + "ws/" + body["token"] + query, autoping=False)
        deadline = time.monotonic() + DEADLINE_S
        while not opened():
            assert time.monotonic() < deadline, local.log
            await asyncio.sleep(0.02)
        since = time.monotonic()
        while local.server.connections and time.monotonic() - since < 30:
            await asyncio.sleep(0.05)  # never reading: no pong is ever sent
        closed_after = time.monotonic() - since
        await ws.close()
        status, _ = await post_session(http, local.url)  # its place is free
        return closed_after, status


def test_a_silent_websocket_and_idle_sockets_are_closed(tmp_path):
    """A websocket that neither reads nor sends is closed by the heartbeat and frees its place;
    a TCP socket that sends nothing, or headers that never end, or a body that never comes, is
    closed after the header timeout. (The defaults: 10 s heartbeat, 10 s timeouts.)"""
    options = {"max_sessions": 1, "heartbeat_s": 0.4, "header_timeout_s": 0.5}
    with local_server(tmp_path / "out", PLAY, **options) as local:
        port = int(local.url.rsplit(":", 1)[1].strip("/"))

        closed_after, status = asyncio.run(silent_page(local, lambda: local.server.connections))
        assert closed_after < 0.4 * 1.5 + 2.0 and status == 200, closed_after
        assert any("silent for 0.6 s" in line for line in local.log), local.log

        def closed_by_server(sent: bytes) -> tuple[float, bytes]:
            with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
                s.sendall(sent)
                start, got = time.monotonic(), b""
                while b"\r\n\r\n" not in got and (chunk := s.recv(4096)):
                    got += chunk  # until closed, or an answer's headers came
                return time.monotonic() - start, got

        idle, nothing = closed_by_server(b"")
        assert idle < 5 and nothing == b""
        slow_headers, nothing = closed_by_server(b"GET / HTTP/1.1\r\nHost: x\r\n")
        assert slow_headers < 5 and nothing == b""
        head = (
            b"POST /api/session HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b'Content-Length: 100\r\nConnection: close\r\n\r\n{"part"'
        )
        slow_body, answer = closed_by_server(head)
        assert slow_body < 5 and answer.startswith(b"HTTP/1.1 408"), answer[:200]


@pytest.mark.parametrize("runs", ["thread", "worker, socket handed", "worker, forwarded"])
def test_a_websocket_that_sends_but_never_reads_is_closed_and_its_session_saved(
    tmp_path, monkeypatch, runs
):
    """Keys every 0.1 s keep aiohttp's heartbeat from ever pinging; the server's own pings (a
    random id each) go unanswered by a client that reads nothing, so after pong_timeout_s the
    connection is closed, its place freed and its game saved. (The default: 20 s.) Whether the
    game runs on a thread, or in a worker process that writes to the socket itself
    (collector/web/handoff.py: the front cuts the socket for both) or sends through the front."""
    if runs == "worker, forwarded":
        monkeypatch.setenv(HANDOFF_ENV, "0")
    workers = 0 if runs == "thread" else 1
    with local_server(
        tmp_path / "out", PLAY, max_sessions=1, pong_timeout_s=3.0, workers=workers
    ) as local:

        async def deaf():
            async with aiohttp.ClientSession() as http:
                _, body = await post_session(http, local.url)
                ws = await http.ws_connect(
                    local.url + "ws/" + body["token"] + "?participant=P1", autoping=False
                )
                frames = 0  # first as a page: pongs, Enter, until the game has 30 frames
                async for msg in ws:
                    if msg.type == aiohttp.WSMsgType.BINARY:
                        frames += 1
                        if frames == 30:
                            break  # (a game under way: the connection answered until now)
                        continue
                    m = json.loads(msg.data)
                    if m["t"] == "ping":
                        await ws.send_str(json.dumps({"t": "pong", "id": m["id"]}))
                    elif m["t"] == "screen" and m["state"] == "start":
                        await ws.send_str(json.dumps(KEY_ENTER))
                assert frames == 30 and not ws.closed, local.log
                handed = [c.handed for c in local.server.connections]
                assert handed == [runs == "worker, socket handed"], handed
                deaf_from = time.monotonic()  # then keys only, nothing read
                with contextlib.suppress(ConnectionError):  # once the server has cut it
                    for _ in range(300):  # (Enter does nothing in a game)
                        if not local.server.connections:
                            break
                        await ws.send_str(json.dumps(KEY_ENTER))
                        await asyncio.sleep(0.1)
                closed_after = time.monotonic() - deaf_from
                async with asyncio.timeout(30):  # its game is saved, then its place freed
                    while local.server.connections:
                        await asyncio.sleep(0.05)
                await ws.close()
                status, _ = await post_session(http, local.url)  # its place is free
                return closed_after, status

        closed_after, status = asyncio.run(deaf())
        log = list(local.log)
    assert 2.0 <= closed_after < 15 and status == 200, closed_after
    assert any("no answer to 3 s of pings (the page does not read" in line for line in log), log
    files, journals = files_and_journals(tmp_path / "out")
    assert len(files) == 1 and journals == [] and verified(*files), log


def test_client_addresses_are_the_peer_unless_it_is_a_proxy_named_trusted():
    from multidict import CIMultiDict

    trusted = limits.parse_trusted_proxies(["127.0.0.1", "10.1.0.0/16"])

    def of(remote, *headers):
        return limits.client_address(remote, CIMultiDict(headers), trusted)

    xff = "X-Forwarded-For"
    assert of("127.0.0.1") == "127.0.0.1"  # no header: the proxy itself
    assert of("127.0.0.1", (xff, "203.0.113.7")) == "203.0.113.7"
    # What a client wrote itself is left of what the proxies appended: never reached.
    assert of("127.0.0.1", (xff, "198.51.100.1, 203.0.113.7, 10.1.2.3")) == "203.0.113.7"
    assert of("127.0.0.1", (xff, "198.51.100.1"), (xff, "203.0.113.7")) == "203.0.113.7"
    assert of("127.0.0.1", ("X-Real-IP", "203.0.113.8")) == "203.0.113.8"
    assert of("127.0.0.1", (xff, "not-an-address")) == "127.0.0.1"
    assert of("192.0.2.9", (xff, "203.0.113.7")) == "192.0.2.9"  # not trusted: its own
    untrusting = limits.client_address("127.0.0.1", CIMultiDict([(xff, "203.0.113.7")]), ())
    assert untrusting == "127.0.0.1"  # no proxy named: the header is not believed
    with pytest.raises(InvadersError, match=r"^--trusted-proxy 'proxy' is not an IP"):
        limits.parse_trusted_proxies(["proxy"])


def test_the_per_address_limit_refuses_past_its_burst_and_remembers_a_bounded_number(
    monkeypatch,
):
    monkeypatch.setattr(limits, "MAX_ADDRESSES", 8)
    limit = limits.AddressLimit(2, 0.0)  # never refilled
    assert [limit.take("a") for _ in range(3)] == [True, True, False]
    for i in range(100):  # many addresses, each spent: memory stays bounded
        limit.take(f"x{i}")
        limit.take(f"x{i}")
        assert len(limit.buckets) <= 8
    assert limit.take("b") and limit.take("b") and not limit.take("b")


def test_participant_queries_and_tokens_are_limited_per_client_behind_a_trusted_proxy(tmp_path):
    """``GET api/participant`` is limited per address (429 past its burst); with the proxy
    named trusted, each client it names in X-Forwarded-For has its own limits (the tokens'
    too); without, a header is not believed (everyone is the proxy's one address)."""
    trusted = limits.parse_trusted_proxies(["127.0.0.1"])

    async def asks(url: str, forwarded: str, n: int) -> list[int]:
        async with aiohttp.ClientSession(headers={"X-Forwarded-For": forwarded}) as http:
            statuses = []
            for _ in range(n):
                async with http.get(url + "api/participant", params={"id": "P1"}) as r:
                    statuses.append(r.status)
                    last = await r.json()
            return statuses, last

    async def tokens(url: str, forwarded: str, n: int) -> list[int]:
        async with aiohttp.ClientSession(headers={"X-Forwarded-For": forwarded}) as http:
            return [(await post_session(http, url, f"T{i}"))[0] for i in range(n)]

    burst = web.PARTICIPANT_BURST
    slow = {"participant_rate": 1e-3}  # refilled hardly at all while the test asks
    with local_server(tmp_path / "a", PLAY, trusted_proxies=trusted, **slow) as local:
        first, last = asyncio.run(asks(local.url, "203.0.113.1", burst + 1))
        other, _ = asyncio.run(asks(local.url, "203.0.113.2", 1))
        held = asyncio.run(tokens(local.url, "203.0.113.1", web.MAX_TOKENS_PER_ADDRESS + 1))
        held_other = asyncio.run(tokens(local.url, "203.0.113.2", 1))
    assert first == [200] * burst + [429] and last == {"error": web.TOO_MANY}
    assert other == [200]
    assert held == [200] * web.MAX_TOKENS_PER_ADDRESS + [429] and held_other == [200]
    with local_server(tmp_path / "b", PLAY, **slow) as local:  # no proxy trusted: nor the header
        first, _ = asyncio.run(asks(local.url, "203.0.113.1", burst))
        other, _ = asyncio.run(asks(local.url, "203.0.113.2", 1))
    assert first == [200] * burst and other == [429]


def test_the_message_limit_is_256_bytes_and_close_reasons_fit_a_close_frame(tmp_path):
    def padded(code: str, size: int) -> str:
        text = json.dumps({"t": "key", "code": code, "down": True, "char": ""})
        return text[:-1] + " " * (size - len(text)) + "}"  # whitespace is JSON too

    assert len(padded("Enter", 256).encode()) == 256
    assert protocol.check_message(padded("Enter", 256))["code"] == "Enter"
    with pytest.raises(protocol.ProtocolError, match="more than 256 bytes"):
        protocol.check_message(padded("Enter", 257))
    assert protocol.close_reason("é" * 100) == ("é" * 61).encode()  # 122 bytes: no half character
    assert protocol.close_reason("x" * 200) == b"x" * 123

    with local_server(tmp_path / "out", PLAY) as local:

        def sends(raw: str):
            async def script(p: Participant):
                if p.state == "start" and not hasattr(p, "sent"):
                    p.sent = True
                    await p.ws.send_str(raw)
                elif p.state == "playing":
                    return False  # the 256-byte Enter started the game

            return script

        emoji = {"t": "key", "code": "\U0001f600" * 30, "down": True, "char": ""}
        emoji = json.dumps(emoji, ensure_ascii=False)  # as a browser sends it: 184 bytes
        exact, over, emojis = run_all(
            (Participant(local.url, participant="M1"), sends(padded("Enter", 256))),
            (Participant(local.url, participant="M2"), sends(padded("Enter", 257))),
            (Participant(local.url, participant="M3"), sends(emoji)),
        )
    assert "playing" in exact.states  # accepted, and acted on
    assert over.close_code == 1009 and "playing" not in over.states
    assert emojis.close_code == 1008 and emojis.close_reason.startswith("a key code that is not")
    assert len(emojis.close_reason.encode()) <= protocol.MAX_CLOSE_REASON_BYTES


# -- judging ------------------------------------------------------------------------------------
def test_the_ready_screen_lasts_the_same_for_stored_and_resimulated_clips(
    tmp_path,
    recording_path,
    noframes_path,
    agent_path,  # noqa: F811 (the fixture)
):
    """Human clips from a file with frames and from one without, agent clips re-simulated: each
    ready screen lasts the shortest wait to within 20 ms, seen from the page."""
    judging = Judging(
        human=(str(recording_path), str(noframes_path)),
        agent=(str(agent_path),),
        clips=4,
        clip_seconds=0.1,
        seed=3,
    )
    study = Study(games=0, judging=judging)
    # A leak is systematic (a re-simulated clip's seek counted in its wait shortened it by
    # 0.1-0.5 s, every time); a busy machine's scheduling is not. So one of up to three rounds
    # must hold all four within 20 ms, and every ready screen lasts the shortest wait.
    rounds = []
    for attempt in range(3):
        with local_server(tmp_path / f"out{attempt}", study, ready_min_s=0.5) as local:
            durations = asyncio.run(timed_judging(local.url))
        assert len(durations) == 4, durations
        # seen from the page: a ready screen delivered a few ms later than it was sent (a busy
        # machine) looks that much shorter, so the floor allows 10 ms of delivery jitter
        assert min(durations) >= 0.5 - 0.010, durations
        rounds.append(durations)
        if max(durations) - min(durations) <= 0.020:
            break
    else:
        raise AssertionError(f"ready screens differ by more than 20 ms in every round: {rounds}")


async def timed_judging(url: str) -> list[float]:
    """Judge every clip, each ready screen's duration measured from the arrival of its screen
    to the arrival of the clip's first frame."""
    durations: list[float] = []
    ready_at = current = None
    answered: set[str] = set()
    async with aiohttp.ClientSession() as http:
        judge = {"part": "judge", "participant": "J1"}
        async with http.post(url + "api/session?participant=J1", json=judge) as r:
            token = (await r.json())["token"]
        async with http.ws_connect(url + "ws/" + token) as ws:

            async def press(code: str, char: str = "") -> None:
                for down in (True, False):
                    key = {"t": "key", "code": code, "down": down, "char": char if down else ""}
                    await ws.send_str(json.dumps(key))

            async with asyncio.timeout(DEADLINE_S):
                async for msg in ws:
                    now = time.perf_counter()
                    if msg.type == aiohttp.WSMsgType.BINARY:
                        if ready_at is not None and msg.data[0] == protocol.FRAME_RGB:
                            durations.append(now - ready_at)
                            ready_at = None
                        continue
                    m = json.loads(msg.data)
                    if m["t"] == "ping":
                        await ws.send_str(json.dumps({"t": "pong", "id": m["id"]}))
                    elif m["t"] == "screen" and m["state"] == "ready":
                        if m["overlay"][0] != current:  # a new clip's ready screen
                            current, ready_at = m["overlay"][0], now
                            await press("Enter")
                    elif m["t"] == "screen" and m["state"] == "answer" and current not in answered:
                        answered.add(current)
                        await press("KeyH", "h")
                        await press("Digit1", "1")
                    elif m["t"] == "screen" and m["state"] == "summary":
                        await press("Space", " ")
                    elif m["t"] == "end":
                        break
    return durations
