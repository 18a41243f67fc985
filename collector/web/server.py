"""The study server of ``invaders serve`` (aiohttp): pages, one websocket per participant.

Each participant's session (a :class:`collector.play.GameSession` or a
:class:`collector.judge.JudgeSession`) runs on its own thread with its own pacer, exactly the
loop of the pygame window: the keys that arrived, one emulator frame, what the screen shows,
the wait for the next frame's deadline. The event loop only moves messages: keys in, frames,
screens and pings out. Blocking work (finalising a recording, an fsync'd answer, seeking a
re-simulated clip) therefore stalls only its own participant.

Safety (docs/online-studies.md): a session is reached only through a random single-use token
from ``POST api/session``; nothing a client sends names a path or file; every message is
size-limited and checked against its schema; key events are rate-limited; a message that breaks
any rule closes that one connection, with the reason logged; the judging page gets only frames
and texts that are the same for a human's and an agent's clip.
"""

from __future__ import annotations

import asyncio
import json
import queue
import secrets
import socket
import threading
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from aiohttp import WSMsgType, web

from collector.errors import InvadersError
from collector.judge import JudgeSession, JudgingStudy
from collector.play import FPS, KEY_BITS, GameSession, KeyInput, check_player_name
from collector.web.study import Study

#: Key codes the page may send (``KeyboardEvent.code``): the game's, the screens', and what a
#: name may be typed with (a character that cannot be in a name is refused by the name screen).
ALLOWED_CODES = frozenset(
    [*KEY_BITS, "Enter", "NumpadEnter", "Escape", "Backspace"]
    + [f"Key{c}" for c in "ABCDEFGHIJKLMNOPQRSTUVWXYZ"]
    + [f"Digit{d}" for d in "0123456789"]
    + [f"Numpad{d}" for d in "0123456789"]
    + ["Minus", "Period", "Comma", "Slash", "Semicolon", "Quote", "Equal", "Backquote"]
    + ["BracketLeft", "BracketRight", "Backslash"]
)
MAX_MESSAGE_BYTES = 256  # a client message is one small JSON object
MAX_BODY_BYTES = 2048  # POST api/session
#: Key events: a bucket of this many, refilled at KEY_RATE a second (a person mashing keys
#: makes ~20 presses, 40 events, a second).
KEY_BURST, KEY_RATE = 120, 60.0
PING_INTERVAL_S = 0.5
TOKEN_TTL_S = 60.0  # a token not used by a websocket within this is forgotten
#: Frames waiting for a slow client beyond this are dropped (never recordings: the game is
#: recorded on the server whatever the client sees).
MAX_QUEUED_FRAMES = 30
USER_AGENT_CHARS = 300
FRAME_BLANK, FRAME_INDEXED, FRAME_RGB = 0, 1, 2
STATIC = {"app.js": "text/javascript", "style.css": "text/css"}
SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; object-src 'none'; "
    "base-uri 'none'; frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",  # a link's participant id stays on this site
    "Cache-Control": "no-store",
}
_STOP = object()  # the websocket closed: the session ends


class ProtocolError(Exception):
    """A client message that breaks the protocol: its connection is closed with this reason."""


def check_message(raw: str) -> dict[str, Any]:
    """A client text message, checked against its schema (:class:`ProtocolError` if not)."""
    if len(raw.encode()) > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"a message of more than {MAX_MESSAGE_BYTES} bytes")
    try:
        msg = json.loads(raw)
    except ValueError:
        raise ProtocolError("a message that is not JSON") from None
    if not isinstance(msg, dict) or not isinstance(msg.get("t"), str):
        raise ProtocolError("a message that is not a JSON object with a type 't'")
    kind = msg["t"]
    if kind == "key":
        if set(msg) != {"t", "code", "down", "char"}:
            raise ProtocolError("a key message without exactly code, down and char")
        code, down, char = msg["code"], msg["down"], msg["char"]
        if not isinstance(code, str) or code not in ALLOWED_CODES:
            raise ProtocolError(f"a key code that is not one of the page's: {str(code)[:30]!r}")
        if not isinstance(down, bool):
            raise ProtocolError("a key message whose 'down' is not true or false")
        if not isinstance(char, str) or len(char) > 1 or (char and not char.isprintable()):
            raise ProtocolError("a key message whose 'char' is not one printable character")
        return msg
    if kind == "pong":
        if set(msg) != {"t", "id"} or type(msg["id"]) is not int:
            raise ProtocolError("a pong message without exactly an integer id")
        return msg
    raise ProtocolError(f"a message of unknown type {kind[:20]!r}")


def clean_user_agent(text: str) -> str:
    """The browser's user agent as stored: printable ASCII, at most USER_AGENT_CHARS."""
    return "".join(c for c in text if " " <= c <= "~")[:USER_AGENT_CHARS]


@dataclass
class ServerStats:
    """What the load benchmark reads (``--stats-file``): every played frame's lateness when it
    left for its client, and when its session thread handed it over (after stepping and
    encoding it), and frame counts."""

    lateness_s: list[float] = field(default_factory=list)
    handoff_s: list[float] = field(default_factory=list)
    frames_recorded: int = 0
    frames_sent: int = 0
    frames_dropped: int = 0
    bytes_sent: int = 0
    sessions: int = 0

    def as_json(self) -> dict[str, Any]:
        return {
            "lateness_ms": [round(x * 1000, 3) for x in self.lateness_s],
            "handoff_ms": [round(x * 1000, 3) for x in self.handoff_s],
            "frames_recorded": self.frames_recorded,
            "frames_sent": self.frames_sent,
            "frames_dropped": self.frames_dropped,
            "bytes_sent": self.bytes_sent,
            "sessions": self.sessions,
        }


class Connection:
    """One participant's websocket and the session thread behind it."""

    def __init__(self, server: StudyServer, number: int, part: str, participant: str | None,
                 ws: web.WebSocketResponse, user_agent: str):  # fmt: skip
        self.server = server
        self.number = number
        self.part = part
        self.participant = participant
        self.ws = ws
        self.user_agent = user_agent
        self.loop = asyncio.get_running_loop()
        self.inputs: queue.SimpleQueue = queue.SimpleQueue()
        self.outbox: asyncio.Queue = asyncio.Queue()
        # Frames queued (by the session thread) and sent (by the event loop): each counter has
        # one writer, so their difference is the frames waiting without a lock.
        self.frames_queued = 0
        self.frames_delivered = 0
        self.rtts: list[tuple[int, float]] = []  # (the session's games begun, seconds)
        self.pings: dict[int, float] = {}
        self.next_ping = 0
        self.session: GameSession | JudgeSession | None = None
        self.keys_allowance = float(KEY_BURST)
        self.keys_checked = time.monotonic()
        self.thread: threading.Thread | None = None
        self.ended = False

    @property
    def name(self) -> str:
        who = self.participant or "?"
        return f"session {self.number} ({self.part}, {who})"

    # -- from the event loop ----------------------------------------------------------------
    def take_key(self, msg: dict[str, Any]) -> None:
        now = time.monotonic()
        self.keys_allowance = min(
            KEY_BURST, self.keys_allowance + (now - self.keys_checked) * KEY_RATE
        )
        self.keys_checked = now
        if self.keys_allowance < 1:
            raise ProtocolError(f"key events faster than {KEY_RATE:g} a second")
        self.keys_allowance -= 1
        self.inputs.put(KeyInput(msg["code"], msg["down"], msg["char"]))

    def take_pong(self, msg: dict[str, Any]) -> None:
        sent = self.pings.pop(msg["id"], None)
        if sent is None:
            raise ProtocolError(f"a pong for ping {msg['id']}, which was not sent or was answered")
        games = getattr(self.session, "episode_starts", 0)
        self.rtts.append((games, time.perf_counter() - sent))

    def ping(self) -> dict[str, Any]:
        self.next_ping += 1
        if len(self.pings) > 20:  # a client that stopped answering: keep the newest
            self.pings.pop(min(self.pings))
        self.pings[self.next_ping] = time.perf_counter()
        return {"t": "ping", "id": self.next_ping}

    # -- from the session thread ------------------------------------------------------------
    def send(self, item: Any, frame: bool = False) -> None:
        """Queue a message for the client (thread-safe); a frame beyond MAX_QUEUED_FRAMES
        waiting for a slow client is dropped."""
        if frame:
            if self.frames_queued - self.frames_delivered >= MAX_QUEUED_FRAMES:
                self.server.count(frames_dropped=1)
                return
            self.frames_queued += 1
        self.loop.call_soon_threadsafe(self.outbox.put_nowait, item)

    def drain_inputs(self) -> list[KeyInput]:
        keys = []
        while True:
            try:
                item = self.inputs.get_nowait()
            except queue.Empty:
                return keys
            if item is _STOP:
                self.session.request_stop()
            else:
                keys.append(item)

    def begin_attrs(self) -> dict[str, object]:
        """Stored with each episode from its start: the client and its user agent."""
        return {"client": "browser", "user_agent": self.user_agent}

    def episode_attrs(self) -> dict[str, object]:
        """Stored with each episode at its end: the round-trip times of its pings."""
        games = self.session.episode_starts
        rtts = np.array([r for g, r in self.rtts if g == games]) * 1000
        attrs: dict[str, object] = {"rtt_samples": len(rtts)}
        if len(rtts):
            attrs["rtt_median_ms"] = round(float(np.median(rtts)), 3)
            attrs["rtt_p95_ms"] = round(float(np.percentile(rtts, 95)), 3)
        return attrs


class Screen:
    """Turns what a session shows into messages, sending each only when it changed."""

    def __init__(self, conn: Connection):
        self.conn = conn
        self.last_screen = ""
        self.last_frame: object = None
        self.palette = np.zeros(256, dtype=bool)
        self.indices = np.zeros((210, 160), dtype=np.uint8)

    def texts(self, session, state: str) -> None:
        box = session.overlay()
        screen = json.dumps(
            {
                "t": "screen",
                "state": state,
                "overlay": None if box is None else [box.title, box.lines, box.warn],
                "panel": session.panel_lines(),
                "rec": bool(getattr(session, "recording", False)),
            }
        )
        if screen != self.last_screen:
            self.last_screen = screen
            self.conn.send(screen)

    def game_frame(self, session: GameSession, due: float) -> None:
        """The game's screen as ALE palette indices (a third of RGB's bytes), each colour's RGB
        sent once, the first time it appears."""
        key = (session.episode_starts, session.recorder.frames) if session.shows_game else None
        if key == self.last_frame:
            return
        self.last_frame = key
        if key is None:
            self.conn.send(bytes([FRAME_BLANK]), frame=False)
            return
        stepper = session.recorder.stepper
        stepper.ale.getScreen(self.indices)
        flat = self.indices.ravel()
        new = np.flatnonzero((np.bincount(flat, minlength=256) > 0) & ~self.palette)
        if new.size:
            rgb = session.screen().reshape(-1, 3)
            entries = [[int(v), *map(int, rgb[int(np.argmax(flat == v))])] for v in new]
            self.palette[new] = True
            self.conn.send(json.dumps({"t": "palette", "entries": entries}))
        payload = bytes([FRAME_INDEXED]) + zlib.compress(flat.data, 1)
        if session.state == "playing":  # a played frame: its lateness is measured
            self.conn.send((payload, due, time.perf_counter()), frame=True)
        else:
            self.conn.send((payload, None, None), frame=True)

    def clip_frame(self, session: JudgeSession) -> None:
        """A clip's frame as RGB: the same bytes whether stored in the file or re-simulated."""
        showing = session.frame() is not None
        key = (session.index, session.replayed, session.shown) if showing else None
        if key == self.last_frame:
            return
        self.last_frame = key
        if key is None:
            self.conn.send(bytes([FRAME_BLANK]))
            return
        rgb = np.ascontiguousarray(session.frame())
        self.conn.send((bytes([FRAME_RGB]) + zlib.compress(rgb.data, 1), None, None), frame=True)


class StudyServer:
    """The study's web application.

    Args:
        study: the study (:func:`collector.web.study.load_study`).
        out_dir: sessions land in ``out_dir/<participant>/<UTC time>.h5``; judging answers in
            ``out_dir/judgements.jsonl``.
        max_sessions: participants at once (more are told the study is full).
        allow_slow: do not pause a game that runs slow (see :class:`collector.play.GameSession`).
        fps: frames per second of every game (None: unthrottled, for tests).
        log: where the server's lines go (closed connections and their reasons).
        ready_min_s: the judging ready screen's shortest wait (None: judge.py's).
    """

    def __init__(self, study: Study, out_dir: str | Path, *, max_sessions: int = 32,
                 fps: float | None = FPS, allow_slow: bool = False,
                 log: Callable[[str], None] = print,
                 ready_min_s: float | None = None):  # fmt: skip
        if not 1 <= max_sessions <= 1000:
            raise InvadersError(f"--max-sessions must be from 1 to 1000, not {max_sessions}")
        self.study = study
        self.out_dir = Path(out_dir)
        self.max_sessions = max_sessions
        self.fps = fps
        self.allow_slow = allow_slow
        self.log = log
        self.ready_min_s = ready_min_s
        self.stats = ServerStats()
        self._stats_lock = threading.Lock()
        self.tokens: dict[str, tuple[str, str | None, float]] = {}
        self.connections: set[Connection] = set()
        self.judges: set[str] = set()
        self.judges_lock = threading.Lock()
        self.number = 0
        self.judging: JudgingStudy | None = None
        if study.judging is not None:
            j = study.judging
            self.judging = JudgingStudy(
                human=list(j.human),
                agent=list(j.agent),
                out=self.out_dir / "judgements.jsonl",
                clips=j.clips,
                clip_seconds=j.clip_seconds,
                seed=j.seed,
            )
        folder = resources.files("collector.web") / "static"
        self.index_html = (folder / "index.html").read_bytes()
        self.static = {name: (folder / name).read_bytes() for name in STATIC}

    def count(self, **counts: int) -> None:
        """Add to the stats' counters (from any session thread)."""
        with self._stats_lock:
            for name, n in counts.items():
                setattr(self.stats, name, getattr(self.stats, name) + n)

    # -- the application --------------------------------------------------------------------
    def app(self) -> web.Application:
        app = web.Application(client_max_size=MAX_BODY_BYTES, middlewares=[_headers])
        app.router.add_get("/", self.page)
        app.router.add_get("/static/{name}", self.static_file)
        app.router.add_get("/api/study", self.study_info)
        app.router.add_post("/api/session", self.new_session)
        app.router.add_get("/ws/{token}", self.websocket)
        app.on_shutdown.append(self._shutdown)
        return app

    async def page(self, request: web.Request) -> web.Response:
        return web.Response(body=self.index_html, content_type="text/html", charset="utf-8")

    async def static_file(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]  # a key into a fixed table, never a path
        if name not in self.static:
            raise web.HTTPNotFound()
        return web.Response(body=self.static[name], content_type=STATIC[name], charset="utf-8")

    async def study_info(self, request: web.Request) -> web.Response:
        return web.json_response({**self.study.public(), "keys": sorted(ALLOWED_CODES)})

    async def new_session(self, request: web.Request) -> web.Response:
        """``{"part": "play"|"judge", "participant": ID or null}`` -> ``{"token": ...}``."""
        if request.content_type != "application/json":
            return _refuse(415, "the request must be JSON")
        try:
            body = await request.json()
        except web.HTTPRequestEntityTooLarge:
            return _refuse(413, f"the request is larger than {MAX_BODY_BYTES} bytes")
        except ValueError:
            return _refuse(400, "the request is not JSON")
        if not isinstance(body, dict) or set(body) != {"part", "participant"}:
            return _refuse(400, "the request must have exactly part and participant")
        part, participant = body["part"], body["participant"]
        if part not in self.study.parts:
            return _refuse(400, "this study has no such part")
        if participant is not None:
            if not isinstance(participant, str):
                return _refuse(400, "the participant id must be text")
            try:
                participant = check_player_name(participant)
            except InvadersError as exc:
                return _refuse(400, str(exc))
        elif self.study.participant == "link":
            return _refuse(400, "this study takes the participant id from the link you were given")
        now = time.monotonic()
        self.tokens = {t: v for t, v in self.tokens.items() if now - v[2] < TOKEN_TTL_S}
        if len(self.connections) + len(self.tokens) >= self.max_sessions:
            return _refuse(503, "the study is full right now; please try again in a few minutes")
        token = secrets.token_urlsafe(32)
        self.tokens[token] = (part, participant, now)
        return web.json_response({"token": token})

    async def websocket(self, request: web.Request) -> web.StreamResponse:
        entry = self.tokens.pop(request.match_info["token"], None)  # single use
        if entry is None or time.monotonic() - entry[2] >= TOKEN_TTL_S:
            raise web.HTTPNotFound()
        origin = request.headers.get("Origin")
        if origin is not None and origin.split("://", 1)[-1] != request.host:
            raise web.HTTPForbidden(text="a page of another site may not open a session")
        part, participant, _ = entry
        ws = web.WebSocketResponse(max_msg_size=MAX_MESSAGE_BYTES, heartbeat=None)
        await ws.prepare(request)
        self.number += 1
        user_agent = clean_user_agent(request.headers.get("User-Agent", ""))
        conn = Connection(self, self.number, part, participant, ws, user_agent)
        self.connections.add(conn)
        self.stats.sessions += 1
        sender = asyncio.create_task(self._send_loop(conn))
        pinger = asyncio.create_task(self._ping_loop(conn))
        try:
            conn.session = await asyncio.get_running_loop().run_in_executor(
                None, self._new_session, conn
            )
        except InvadersError as exc:
            await ws.send_str(json.dumps({"t": "error", "text": str(exc)}))
            await ws.close()
            self.connections.discard(conn)
            sender.cancel()
            pinger.cancel()
            return ws
        conn.thread = threading.Thread(
            target=self._run_session, args=(conn,), name=conn.name, daemon=True
        )
        conn.thread.start()
        reason = await self._receive_loop(conn)
        conn.inputs.put(_STOP)
        if reason:
            self.log(f"{conn.name}: connection closed: {reason}")
            await ws.close(code=1008, message=reason[:120].encode())
        await asyncio.get_running_loop().run_in_executor(None, conn.thread.join)
        pinger.cancel()
        await sender
        self.connections.discard(conn)
        return ws

    async def _receive_loop(self, conn: Connection) -> str | None:
        """Read the client's messages until it goes; returns why it was closed, if it broke
        the protocol."""
        try:
            async for msg in conn.ws:
                if msg.type == WSMsgType.TEXT:
                    m = check_message(msg.data)
                    if m["t"] == "key":
                        conn.take_key(m)
                    else:
                        conn.take_pong(m)
                elif msg.type == WSMsgType.BINARY:
                    raise ProtocolError("a binary message (the page sends only text)")
                elif msg.type == WSMsgType.ERROR:  # aiohttp has closed it (1009 if too big)
                    if getattr(msg.data, "code", None) == 1009:
                        return f"a message of more than {MAX_MESSAGE_BYTES} bytes"
                    return f"an unreadable message ({msg.data})"
        except ProtocolError as exc:
            return str(exc)
        if conn.ws.close_code == 1009:
            return f"a message of more than {MAX_MESSAGE_BYTES} bytes"
        return None

    async def _send_loop(self, conn: Connection) -> None:
        stats = self.stats
        while True:
            item = await conn.outbox.get()
            if item is _STOP:
                break
            if conn.ws.closed:
                continue
            try:
                if isinstance(item, str):
                    await conn.ws.send_str(item)
                    stats.bytes_sent += len(item)
                elif isinstance(item, bytes):
                    await conn.ws.send_bytes(item)
                    stats.bytes_sent += len(item)
                else:
                    payload, due, handed = item
                    conn.frames_delivered += 1
                    if due is not None:
                        stats.lateness_s.append(time.perf_counter() - due)
                        stats.handoff_s.append(handed - due)
                    await conn.ws.send_bytes(payload)
                    stats.frames_sent += 1
                    stats.bytes_sent += len(payload)
            except (ConnectionError, RuntimeError):
                continue  # the client went: the receive loop ends the session
        if not conn.ws.closed:
            await conn.ws.close()

    async def _ping_loop(self, conn: Connection) -> None:
        while not conn.ws.closed:
            await asyncio.sleep(PING_INTERVAL_S)
            conn.send(json.dumps(conn.ping()))

    # -- sessions (on their own threads) ----------------------------------------------------
    def _new_session(self, conn: Connection) -> GameSession | JudgeSession:
        if conn.part == "play":
            return GameSession(
                player=conn.participant,
                out_dir=self.out_dir,
                episodes=self.study.games,
                store_frames=self.study.store_frames,
                config=self.study.env,
                fps=self.fps,
                allow_slow=self.allow_slow,
                begin_attrs=conn.begin_attrs(),
                episode_attrs=conn.episode_attrs,
                spin=False,
                show_paths=False,
            )
        return JudgeSession(
            study=self.judging,
            judge=conn.participant,
            fps=self.fps,
            ready_min_s=self.ready_min_s,
            suggest=False,  # a page never offers another judge's id
            claim=self._claim_judge,
            spin=False,
            show_paths=False,
        )

    def _claim_judge(self, judge: str) -> str | None:
        with self.judges_lock:
            if judge in self.judges:
                return f"{judge} is judging in another page"
            self.judges.add(judge)
        return None

    def _run_session(self, conn: Connection) -> None:
        """The loop of the pygame window, with the page as its screen."""
        session = conn.session
        screen = Screen(conn)
        playing = isinstance(session, GameSession)
        try:
            if playing:
                session.restart_clock()
            while session.state != "done":
                frames = session.recorder.frames if playing and session.recorder else 0
                session.step(conn.drain_inputs())
                if playing and session.recorder is not None:
                    self.count(frames_recorded=max(session.recorder.frames - frames, 0))
                if session.state == "done":
                    break
                if playing:
                    screen.game_frame(session, session.pacer.due)
                else:
                    screen.clip_frame(session)
                screen.texts(session, session.state)
                session.pace()
        except Exception as exc:  # a bug must not take the server down: end this session
            self.log(f"{conn.name}: the session failed: {exc!r}")
        finally:
            try:
                session.close()
            finally:
                judge = getattr(session, "judge", None) if not playing else None
                if judge is not None:
                    with self.judges_lock:
                        self.judges.discard(judge)
                who = session.player if playing else session.judge
                summary = session.summary.lines(False) if session.summary is not None else []
                conn.send(json.dumps({"t": "end", "participant": who, "summary": summary}))
                conn.send(_STOP)
                if playing and session.summary.path is not None:
                    self.log(f"{conn.name}: saved {session.summary.path}")

    async def _shutdown(self, app: web.Application) -> None:
        """Every session still open ends as if its tab closed: recordings are finalised."""
        for conn in list(self.connections):
            conn.inputs.put(_STOP)
        loop = asyncio.get_running_loop()
        for conn in list(self.connections):
            if conn.thread is not None:
                await loop.run_in_executor(None, conn.thread.join)
            await conn.ws.close(code=1001, message=b"the study server is stopping")

    def close(self) -> None:
        if self.judging is not None:
            self.judging.close()


@web.middleware
async def _headers(request: web.Request, handler) -> web.StreamResponse:
    response = await handler(request)
    if not isinstance(response, web.WebSocketResponse):
        response.headers.update(SECURITY_HEADERS)
    return response


def _refuse(status: int, text: str) -> web.Response:
    return web.json_response({"error": text}, status=status)


def bind(host: str, port: int) -> socket.socket:
    """A listening socket (port 0: any free one), or one sentence why not."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise InvadersError(f"cannot find the address --host {host} ({exc.strerror})") from None
    family, kind, proto, _, address = infos[0]
    sock = socket.socket(family, kind, proto)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(address)
    except OSError as exc:
        sock.close()
        raise InvadersError(f"cannot listen on {host} port {port}: {exc.strerror}") from None
    sock.listen(128)
    sock.setblocking(False)
    return sock


def is_loopback(host: str) -> bool:
    import ipaddress

    try:
        addresses = {info[4][0] for info in socket.getaddrinfo(host, None)}
        return all(ipaddress.ip_address(a.split("%")[0]).is_loopback for a in addresses)
    except (socket.gaierror, ValueError):
        return False


async def serve(server: StudyServer, sock: socket.socket, stop: asyncio.Event) -> None:
    """Serve on ``sock`` until ``stop`` is set, then end every session cleanly."""
    runner = web.AppRunner(server.app(), handle_signals=False, access_log=None)
    await runner.setup()
    site = web.SockSite(runner, sock, shutdown_timeout=5.0)
    await site.start()
    try:
        await stop.wait()
    finally:
        await runner.cleanup()
        server.close()
