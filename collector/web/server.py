"""The study server of ``invaders serve`` (aiohttp): the pages and the API, the single-use tokens
that open a session's websocket, and where each session runs.

Each participant's session (a :class:`collector.game.GameSession` or a
:class:`collector.judging.JudgeSession`) runs on its own thread (:mod:`collector.web.threaded`)
or, for play with ``--workers``, in a worker process (:mod:`collector.web.workers`). The event
loop only moves messages over each websocket (:mod:`collector.web.connection`): keys in, frames,
screens (:mod:`collector.web.screen`) and pings out.

Nothing lost, the truth told: each session file is created exclusively (a ``-2``, ``-3`` suffix
when another session of the same participant began in the same second); the page is told
"Saved", and the log says "saved", only once the finished file is in place; any failure is one
sentence to the participant and one line in the log naming the journal kept for ``invaders
recover``, and the server's last line counts them.

Safety (docs/online-studies.md): a session is reached only through a random single-use token
from ``POST api/session``; nothing a client sends names a path or file; every message is
size-limited and checked against its schema; key events are rate-limited; a message that breaks
any rule closes that one connection, with the reason logged; the judging page gets only frames
and texts that are the same for a human's and an agent's clip.
"""

from __future__ import annotations

import asyncio
import json
import secrets
import socket
import threading
import time
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Any

from aiohttp import web

from collector.errors import InvadersError
from collector.game import FPS, GameSession
from collector.judging import JudgingStudy
from collector.recording import RecordingWriter
from collector.settings import check_number
from collector.text import check_player_name
from collector.web.connection import Connection
from collector.web.limits import AddressLimit, client_address
from collector.web.page_sessions import JudgeClaims
from collector.web.protocol import ALLOWED_CODES, MAX_MESSAGE_BYTES, clean_user_agent, close_reason
from collector.web.recordings import games_played, open_session_file
from collector.web.stats import ServerStats
from collector.web.study import Study
from collector.web.threaded import new_session, run_session

MAX_BODY_BYTES = 2048  # POST api/session
#: A token not used by a websocket within this is forgotten (the page opens its websocket at
#: once). Tokens never hold a place: the study's capacity counts open websockets only.
TOKEN_TTL_S = 10.0
#: Unused tokens one address may hold at once (behind a proxy every participant shares the
#: proxy's address; a page holds one for a few milliseconds), and all addresses together.
MAX_TOKENS_PER_ADDRESS = 16
MAX_TOKENS = 1024
#: aiohttp pings a websocket that sent nothing for this long and closes it when no pong comes
#: within half of it: a silent connection is closed, and its place freed, within 15 s.
HEARTBEAT_S = 10.0
#: A client that sends (keys) but does not read what it is sent resets aiohttp's heartbeat for
#: ever: a websocket whose page has answered none of the server's pings (every 0.5 s, each with
#: a random id, so only a page that read the ping can answer it) for this long (counted in
#: pings sent: 40) is closed, and its place freed (a page in a background tab still answers:
#: websocket messages reach it).
PONG_TIMEOUT_S = 20.0
#: ``GET api/participant`` (it reads the participant's folder): a bucket of this many requests
#: per client address, refilled at this many a second (a page asks once or twice).
PARTICIPANT_BURST, PARTICIPANT_RATE = 20, 2.0
#: An HTTP connection that has not sent a whole request (its headers) within this is closed;
#: a request whose body has not arrived within it is refused (408).
HEADER_TIMEOUT_S = 10.0
#: The zlib level of a served session's frames (``--frame-compression``): 3, not the format's
#: FRAME_COMPRESSION_LEVEL (4, what ``invaders play`` writes): 0.29 ms of CPU a frame against
#: 4's 0.65, for files 1.32x as large (1.50 against 1.14 KB a frame), the same format. A
#: server steps many games: on 2 cores, 32 participants held 58-60 frames/s at 3, 50-57 at 4
#: (benchmarks/RESULTS.md, "Serve capacity, round 6").
SERVE_FRAME_LEVEL = 3
STATIC = {"app.js": "text/javascript", "style.css": "text/css"}
SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; object-src 'none'; "
    "base-uri 'none'; frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",  # a link's participant id stays on this site
    "Cache-Control": "no-store",
}
STUDY_FULL = "The study is full right now; please try again in a few minutes."
#: A link whose participant id breaks the rule of ids (told before consent, in these words).
BAD_ID = (
    "The participant id in your link cannot be used in this study; please open the link "
    "exactly as you were given it, or tell the researchers."
)
STOPPING = "The study server is stopping; please try again later."
TOO_MANY = "Too many requests came from your address at once; please try again in a few seconds."
#: A second play session of a participant while one is open (on this server: behind the proxy
#: a participant always reaches the same one). Two at once would each count the games left.
ALREADY_PLAYING = (
    "You are already playing this study in another page; please go on there (or, if you "
    "closed it a moment ago, try again in half a minute)."
)
#: A request about a participant must carry ?participant=ID (the page's requests do): that is
#: what a proxy in front of several servers routes by.
UNROUTED = "a request about a participant must name them in its address (?participant=ID)"


class StudyServer:
    """The study's web application.

    Args:
        study: the study (:func:`collector.web.study.load_study`).
        out_dir: sessions land in ``out_dir/<participant>/<UTC time>.h5``; judging answers in
            ``out_dir/judgements.jsonl``.
        max_sessions: participants at once (more are told the study is full).
        allow_slow: do not pause a game that runs slow (see :class:`collector.game.GameSession`).
        fps: frames per second of every game (None: unthrottled, for tests).
        log: where the server's lines go (closed connections and their reasons).
        ready_min_s: the judging ready screen's shortest wait (None: judging.py's).
        heartbeat_s, pong_timeout_s, token_ttl_s, header_timeout_s: see HEARTBEAT_S,
            PONG_TIMEOUT_S, TOKEN_TTL_S and HEADER_TIMEOUT_S (the body's timeout too); tests
            shorten them.
        workers: worker processes for the play sessions (0: threads of this process).
        trusted_proxies: networks (:func:`limits.parse_trusted_proxies`) whose requests name their
            client in X-Forwarded-For / X-Real-IP (the per-address limits count that client).
        participant_rate: PARTICIPANT_RATE (tests slow it, so that a burst is exact).
        frame_level: the zlib level of the recordings' frames (``--frame-compression``;
            SERVE_FRAME_LEVEL by default; any level is the same format).
    """

    def __init__(self, study: Study, out_dir: str | Path, *, max_sessions: int = 32,
                 fps: float | None = FPS, allow_slow: bool = False,
                 log: Callable[[str], None] = print,
                 ready_min_s: float | None = None, heartbeat_s: float = HEARTBEAT_S,
                 pong_timeout_s: float = PONG_TIMEOUT_S, token_ttl_s: float = TOKEN_TTL_S,
                 header_timeout_s: float = HEADER_TIMEOUT_S, workers: int = 0,
                 trusted_proxies: tuple = (),
                 participant_rate: float = PARTICIPANT_RATE,
                 frame_level: int = SERVE_FRAME_LEVEL):  # fmt: skip
        check_number(max_sessions, "--max-sessions", minimum=1, maximum=1000)
        check_number(frame_level, "--frame-compression", minimum=1, maximum=9)
        self.frame_level = frame_level
        self.study = study
        self.out_dir = Path(out_dir)
        self.max_sessions = max_sessions
        self.fps = fps
        self.allow_slow = allow_slow
        self.log = log
        self.ready_min_s = ready_min_s
        self.heartbeat_s = heartbeat_s
        self.pong_timeout_s = pong_timeout_s
        self.token_ttl_s = token_ttl_s
        self.trusted_proxies = tuple(trusted_proxies)
        self.participant_queries = AddressLimit(PARTICIPANT_BURST, participant_rate)
        self.header_timeout_s = header_timeout_s
        #: play sessions run in this many worker processes (collector.web.workers; 0: each on
        #: a thread of this process); judging always runs here, beside its answers file
        self.workers = workers
        self.pool: Any = None
        self.stopping = False
        self.stats = ServerStats()
        self._stats_lock = threading.Lock()
        #: token -> (part, participant, when issued, the requesting address)
        self.tokens: dict[str, tuple[str, str | None, float, str]] = {}
        self.connections: set[Connection] = set()
        self.judges = JudgeClaims()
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
                matched=list(j.matched),
                design=j.design,
                names={
                    k: f"judging.{k}"
                    for k in ("clips", "clip_seconds", "human", "agent", "matched", "design")
                },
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
        app.router.add_get("/api/participant", self.participant_info)
        app.router.add_post("/api/session", self.new_session)
        app.router.add_get("/ws/{token}", self.websocket)
        app.on_shutdown.append(self._shutdown)
        return app

    def playing(self, participant: str) -> bool:
        """Whether ``participant`` has a play session whose websocket is open here (one that
        is closing, its file being finished, counts its games already, from its journal)."""
        return any(
            c.live and c.part == "play" and c.participant == participant for c in self.connections
        )

    def address(self, request: web.Request) -> str:
        """The client's address, as the per-address limits count it (:func:`client_address`)."""
        return client_address(request.remote, request.headers, self.trusted_proxies)

    async def page(self, request: web.Request) -> web.Response:
        return web.Response(body=self.index_html, content_type="text/html", charset="utf-8")

    async def static_file(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]  # a key into a fixed table, never a path
        if name not in self.static:
            raise web.HTTPNotFound()
        return web.Response(body=self.static[name], content_type=STATIC[name], charset="utf-8")

    async def study_info(self, request: web.Request) -> web.Response:
        return web.json_response({**self.study.public(), "keys": sorted(ALLOWED_CODES)})

    async def participant_info(self, request: web.Request) -> web.Response:
        """``?id=ID`` -> ``{"participant", "games_played", "games_left"}`` (None: unlimited),
        so the page resumes a participant's games after a reload or on a return, or, for an id
        that breaks the rule, 400 with the sentence the participant reads before consent;
        429 past PARTICIPANT_BURST requests from one address (each reads a folder)."""
        if not self.participant_queries.take(self.address(request)):
            return _refuse(429, TOO_MANY)
        try:
            participant = check_player_name(request.query.get("id", ""))
        except InvadersError:
            return _refuse(400, BAD_ID)
        played = await asyncio.get_running_loop().run_in_executor(
            None, games_played, self.out_dir, participant
        )
        games = self.study.games
        left = None if games is None else max(games - played, 0)
        return web.json_response(
            {"participant": participant, "games_played": played, "games_left": left}
        )

    async def new_session(self, request: web.Request) -> web.Response:
        """``{"part": "play"|"judge", "participant": ID or null}`` -> ``{"token": ...}``."""
        if request.content_type != "application/json":
            return _refuse(415, "the request must be JSON")
        try:
            async with asyncio.timeout(self.header_timeout_s):
                body = await request.json()
        except web.HTTPRequestEntityTooLarge:
            return _refuse(413, f"the request is larger than {MAX_BODY_BYTES} bytes")
        except TimeoutError:
            return _refuse(
                408, f"the request's body did not arrive within {self.header_timeout_s:g} s"
            )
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
                checked = check_player_name(participant)
            except InvadersError as exc:
                return _refuse(400, str(exc))
            if request.query.get("participant") != participant:
                return _refuse(400, UNROUTED)
            participant = checked
        elif self.study.participant == "link":
            return _refuse(400, "this study takes the participant id from the link you were given")
        if self.stopping:
            return _refuse(503, STOPPING)
        if len(self.connections) >= self.max_sessions:
            return _refuse(503, STUDY_FULL)
        if part == "play" and participant is not None and self.playing(participant):
            return _refuse(409, ALREADY_PLAYING)  # (the websocket checks again, for certain)
        now = time.monotonic()
        self.tokens = {t: v for t, v in self.tokens.items() if now - v[2] < self.token_ttl_s}
        address = self.address(request)
        if sum(v[3] == address for v in self.tokens.values()) >= MAX_TOKENS_PER_ADDRESS:
            return _refuse(429, "too many sessions were asked for at once from your address; "
                                "please try again in a few seconds")  # fmt: skip
        if len(self.tokens) >= MAX_TOKENS:
            return _refuse(503, STUDY_FULL)
        token = secrets.token_urlsafe(32)
        self.tokens[token] = (part, participant, now, address)
        return web.json_response({"token": token})

    async def websocket(self, request: web.Request) -> web.StreamResponse:
        entry = self.tokens.pop(request.match_info["token"], None)  # single use
        if entry is None or time.monotonic() - entry[2] >= self.token_ttl_s:
            raise web.HTTPNotFound()
        origin = request.headers.get("Origin")
        if origin is not None and origin.split("://", 1)[-1] != request.host:
            raise web.HTTPForbidden(text="a page of another site may not open a session")
        part, participant = entry[:2]
        # A play session's socket is handed to its worker, which alone writes to it until the
        # session ends (collector/web/handoff.py): aiohttp's pings, pongs and close replies
        # would write between its frames, so they are off (a silent page is closed by the
        # server's own pings: PONG_TIMEOUT_S).
        handoff = part == "play" and self.pool is not None and self.pool.handoff
        # aiohttp refuses a message of max_msg_size bytes or more: one more than ours. No
        # permessage-deflate: frames are compressed already, and a limit is on what arrives.
        ws = web.WebSocketResponse(
            max_msg_size=MAX_MESSAGE_BYTES + 1, compress=False,
            heartbeat=None if handoff else self.heartbeat_s,
            autoping=not handoff, autoclose=not handoff,
        )  # fmt: skip
        await ws.prepare(request)
        # A place is taken only here (no await between the check and the taking).
        refused = STOPPING if self.stopping else STUDY_FULL
        if self.stopping or len(self.connections) >= self.max_sessions:
            await ws.send_str(json.dumps({"t": "error", "text": refused}))
            await ws.close(code=1013, message=close_reason(refused))
            return ws
        if part == "play" and participant is not None and self.playing(participant):
            await ws.send_str(json.dumps({"t": "error", "text": ALREADY_PLAYING}))
            await ws.close(code=1008, message=close_reason(ALREADY_PLAYING))
            return ws
        self.number += 1
        user_agent = clean_user_agent(request.headers.get("User-Agent", ""))
        conn = Connection(self, self.number, part, participant, ws, user_agent)
        conn.transport = request.transport
        conn.handoff = handoff
        self.connections.add(conn)
        self.stats.sessions += 1
        # (For a socket to be handed, nothing of the front's may be written before it is.)
        tasks = [] if handoff else [asyncio.create_task(conn.send_loop()),
                                    asyncio.create_task(conn.ping_loop())]  # fmt: skip
        try:
            if self.pool is not None and part == "play":
                await self.pool.open(conn)  # the session runs in a worker process
            else:
                conn.session = await asyncio.get_running_loop().run_in_executor(
                    None, new_session, self, conn
                )
        except InvadersError as exc:
            await ws.send_str(json.dumps({"t": "error", "text": str(exc)}))
            await ws.close()
            self.connections.discard(conn)
            for task in tasks:
                task.cancel()
            conn.done.set_result(None)
            return ws
        if handoff:
            tasks = [asyncio.create_task(conn.send_loop()), asyncio.create_task(conn.ping_loop())]
        sender, pinger = tasks
        if conn.worker is None:
            conn.thread = threading.Thread(
                target=run_session, args=(self, conn), name=conn.name, daemon=True
            )
            conn.thread.start()
        reason = await conn.receive_loop()
        conn.live = False
        conn.stop_session()
        if reason and not conn.dropped:  # (one the ping loop closed, it logged)
            self.log(f"{conn.name}: connection closed: {reason}")
            if conn.handed:  # closed with it once the worker has given the socket back
                conn.violation = reason
            else:
                await ws.close(code=1008, message=close_reason(reason))
        await asyncio.shield(conn.done)  # the session is finalised (no executor thread held)
        pinger.cancel()
        await sender
        self.connections.discard(conn)
        return ws

    # -- sessions ---------------------------------------------------------------------------
    def play_options(self, conn: Connection) -> dict[str, Any]:
        """A play session's :class:`WebGameSession` arguments but its server, begin_attrs and
        episode_attrs (a worker process makes the session from these)."""
        return {
            "player": conn.participant,
            "out_dir": self.out_dir,
            "episodes": self.study.games,
            "store_frames": self.study.store_frames,
            "config": self.study.env,
            "fps": self.fps,
            "allow_slow": self.allow_slow,
            "spin": False,
            "show_paths": False,
            "next_part": "judging clips" if "judge" in self.study.parts else None,
        }

    def open_recording(self, session: GameSession) -> RecordingWriter:
        """A new file for a play session of this server (:func:`open_session_file`)."""
        return open_session_file(self.out_dir, session, self.frame_level)

    async def _shutdown(self, app: web.Application) -> None:
        """Every session still open ends as if its tab closed: recordings are finalised, and
        each page is told what happened and that the server is stopping."""
        self.stopping = True
        for conn in list(self.connections):  # each page says so at once, before the saving
            conn.send(json.dumps({"t": "stopping"}))
        if self.pool is not None:
            self.pool.stopping()
        for conn in list(self.connections):
            conn.stop_session()
        for conn in list(self.connections):
            await asyncio.shield(conn.done)
            await conn.close_websocket()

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
