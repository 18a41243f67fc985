"""The study server of ``invaders serve`` (aiohttp): pages, one websocket per participant.

Each participant's session (a :class:`collector.game.GameSession` or a
:class:`collector.judging.JudgeSession`) runs on its own thread with its own pacer, exactly the
loop of the pygame window: the keys that arrived, one emulator frame, what the screen shows,
the wait for the next frame's deadline. The event loop only moves messages: keys in, frames,
screens and pings out. Blocking work (finalising a recording, an fsync'd answer, seeking a
re-simulated clip) therefore stalls only its own participant.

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
import contextlib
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
from collector.game import FPS, GameSession
from collector.importers.palette import ALE_RGB
from collector.journal import episodes_begun, journal_path
from collector.judging import JudgeSession, JudgingStudy
from collector.reader import Recording
from collector.recording import RecordingWriter
from collector.schema import make_header
from collector.screens import ENTER_KEYS, TEXT, KeyInput, Overlay, PanelLine
from collector.settings import check_number
from collector.text import check_player_name, plural
from collector.web.limits import AddressLimit, RateBucket, client_address
from collector.web.protocol import (
    ALLOWED_CODES,
    FRAME_BLANK,
    FRAME_INDEXED,
    FRAME_RGB,
    MAX_MESSAGE_BYTES,
    ProtocolError,
    check_message,
    clean_user_agent,
    close_reason,
)
from collector.web.study import Study

MAX_BODY_BYTES = 2048  # POST api/session
#: Key events: a bucket of this many, refilled at KEY_RATE a second (a person mashing keys
#: makes ~20 presses, 40 events, a second).
KEY_BURST, KEY_RATE = 120, 60.0
PING_INTERVAL_S = 0.5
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
#: Sessions of one participant that may begin in the same second (each a file of its own).
MAX_SAME_SECOND = 1000
#: Frames waiting for a slow client beyond this are dropped (never recordings: the game is
#: recorded on the server whatever the client sees).
MAX_QUEUED_FRAMES = 30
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
_STOP = object()  # the websocket closed: the session ends
#: Names of new session files are chosen and created one at a time (every server of this
#: process): a name is taken by creating its journal exclusively, never by testing first.
_NAMES_LOCK = threading.Lock()

#: What a participant is told when their session could not be saved (one sentence each; never
#: a path: the log line names the files).
NOT_SAVED_KEPT = (
    "Your games could not be saved because of a problem on the study server; what you played "
    "is kept for the researchers to recover, so please tell them."
)
NOT_RECORDED = (
    "Your game could not be recorded because of a problem on the study server; please tell "
    "the researchers."
)
ANSWER_NOT_SAVED = (
    "Your last answer could not be saved because of a problem on the study server (the ones "
    "before it are saved); please tell the researchers."
)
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


@dataclass
class ServerStats:
    """What the load benchmark reads (``--stats-file``): every played frame's lateness when it
    left for its client, and when its session thread handed it over (after stepping and
    encoding it), and frame counts."""

    lateness_s: list[float] = field(default_factory=list)
    handoff_s: list[float] = field(default_factory=list)
    sent_at: list[float] = field(default_factory=list)  # when each left (time.monotonic's clock)
    frames_recorded: int = 0
    frames_sent: int = 0
    frames_dropped: int = 0
    bytes_sent: int = 0
    sessions: int = 0
    saved: int = 0  # sessions whose file (or answers) were saved
    not_saved: int = 0  # sessions that failed to save (a play session's journal is kept)
    nothing: int = 0  # sessions that recorded nothing (no game begun, no answer given)

    def as_json(self) -> dict[str, Any]:
        return {
            "lateness_ms": [round(x * 1000, 3) for x in self.lateness_s],
            "handoff_ms": [round(x * 1000, 3) for x in self.handoff_s],
            "sent_at": [round(x, 4) for x in self.sent_at],
            "frames_recorded": self.frames_recorded,
            "frames_sent": self.frames_sent,
            "frames_dropped": self.frames_dropped,
            "bytes_sent": self.bytes_sent,
            "sessions": self.sessions,
            "saved": self.saved,
            "not_saved": self.not_saved,
            "nothing": self.nothing,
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
        self.pings: dict[int, float] = {}  # ping id -> when sent (oldest first)
        # Pings sent since the last pong: counted, not timed, so that a server that was itself
        # stopped or starved (no pings sent meanwhile) does not blame its clients.
        self.unanswered = 0
        self.live = True  # the websocket is open (not yet closed by either side)
        self.dropped = False  # closed by the server: its client did not answer pings
        self.transport: Any = None  # the connection's (cut when the client does not read)
        self.session: GameSession | JudgeSession | None = None
        self.keys = RateBucket(KEY_BURST, KEY_RATE, time.monotonic())
        self.thread: threading.Thread | None = None
        self.done: asyncio.Future = self.loop.create_future()  # set when the thread has ended
        self.ended = False
        self.worker: Any = None  # the worker process running this play session (None: a thread)

    @property
    def name(self) -> str:
        who = self.participant or "?"
        return f"session {self.number} ({self.part}, {who})"

    # -- from the event loop ----------------------------------------------------------------
    def take_key(self, msg: dict[str, Any]) -> None:
        if not self.keys.take(time.monotonic()):
            raise ProtocolError(f"key events faster than {KEY_RATE:g} a second")
        key = KeyInput(msg["code"], msg["down"], msg["char"])
        if self.worker is not None:
            self.server.pool.key(self, key)
        else:
            self.inputs.put(key)

    def stop_session(self) -> None:
        """The websocket closed (or the server stops): the session ends as if its tab closed."""
        if self.worker is not None:
            self.server.pool.stop(self)
        else:
            self.inputs.put(_STOP)

    def take_pong(self, msg: dict[str, Any]) -> None:
        sent = self.pings.pop(msg["id"], None)
        if sent is None:
            raise ProtocolError(f"a pong for ping {msg['id']}, which was not sent or was answered")
        self.unanswered = 0
        if self.worker is not None:  # stored with the game it belongs to, by the worker
            self.server.pool.rtt(self, time.perf_counter() - sent)
            return
        games = getattr(self.session, "episode_starts", 0)
        self.rtts.append((games, time.perf_counter() - sent))

    def ping(self) -> dict[str, Any]:
        # A random id (exact as a JavaScript number): a pong proves the page read the ping.
        ping = secrets.randbits(48)
        if len(self.pings) > 20:  # a client that stopped answering: keep the newest
            self.pings.pop(next(iter(self.pings)))
        self.pings[ping] = time.perf_counter()
        self.unanswered += 1
        return {"t": "ping", "id": ping}

    # -- from the session thread ------------------------------------------------------------
    def send(self, item: Any, frame: bool = False) -> None:
        """Queue a message for the client (thread-safe); a frame beyond MAX_QUEUED_FRAMES
        waiting for a slow client is dropped."""
        self.loop.call_soon_threadsafe(self.deliver, item, frame)

    def deliver(self, item: Any, frame: bool = False) -> None:
        """:meth:`send` on the event loop (what a worker process sent, or a session thread)."""
        if frame:
            if self.frames_queued - self.frames_delivered >= MAX_QUEUED_FRAMES:
                self.server.count(frames_dropped=1)
                return
            self.frames_queued += 1
        self.outbox.put_nowait(item)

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


class SessionWriter(RecordingWriter):
    """A session's recording writer that knows whether its file was finished: :attr:`saved`
    only once :meth:`close` has put the checked file in place."""

    saved = False

    def __init__(self, *args: Any, journal_options: dict[str, object], **kwargs: Any):
        self.journal_options = journal_options
        super().__init__(*args, **kwargs)

    @property
    def journal_lagged(self) -> int:
        """Times the game waited for its journal's writer (a machine too busy to keep up)."""
        return self._journal.lagged

    def close(self, **attrs: object) -> Path:
        if self.closed:  # a second close (after a failure) returns without trying again
            return super().close(**attrs)
        path = super().close(**attrs)
        self.saved = True
        return path


def games_played(out_dir: Path, participant: str) -> int:
    """The games ``participant`` has begun in the study whose sessions go to ``out_dir``: the
    episodes of their finished files and of their sessions' journals (live ones too, from the
    records' headers), so that a reload mid-game or a return does not give more games. A file
    being finalised is counted once (its ``.h5`` once in place, else its journal)."""
    folder = out_dir / participant
    try:
        names = {p.name for p in folder.iterdir()}
    except OSError:
        return 0
    stems = {n for n in names if n.endswith(".h5")}
    stems |= {n.removesuffix(".journal") for n in names if n.endswith(".h5.journal")}
    played = 0
    for stem in stems:
        path = folder / stem
        begun = 0 if path.is_file() else episodes_begun(journal_path(path))
        if not begun and path.is_file():  # in place (perhaps since the listing)
            try:
                with Recording(path) as rec:
                    begun = len(rec)
            except InvadersError:
                begun = episodes_begun(journal_path(path))  # damaged: what its journal holds
        played += begun
    return played


class WebGameSession(GameSession):
    """A :class:`GameSession` whose file is created by :meth:`StudyServer.open_recording`.

    Its games are those the participant has left of the study's ``episodes``
    (:func:`games_played` counts the others: a reload or a return resumes the budget, and one
    with none left sees a screen saying so); the HUD counts the study's games, and the last
    screen says what comes next (``next_part``), not "close"."""

    def __init__(self, server: Any, *, next_part: str | None = None, **kwargs: Any):
        self.server = server
        self.next_part = next_part
        self.study_games: int | None = kwargs.get("episodes")
        self.games_before = 0
        self.budget_spent = False
        self.identified = False  # an id typed in its name screen ends it (see _key_name)
        super().__init__(**kwargs)
        if self.player is not None:
            self._take_budget()

    def _take_budget(self) -> None:
        if self.study_games is None:
            return
        self.games_before = games_played(self.out_dir, self.player)
        left = self.study_games - self.games_before
        if left > 0:
            self.max_episodes = left
        else:
            self.budget_spent = True
            self.state = "summary"  # any key goes on

    def _key_name(self, code: str, char: str) -> None:
        super()._key_name(code, char)
        if self.state == "start":
            # The id is typed: this session ends at once, having recorded nothing, and the page
            # goes on in a new one named ?participant=ID, which a proxy in front of several
            # servers sends to the id's own server (where its games are counted and a second
            # page of the id is refused), not this one (reached by the page's ?route= key).
            self.identified = True
            self.state = "done"

    def _go_on(self) -> str:
        if self.next_part:
            return f"Press any key to go on to {self.next_part}"
        return "Press any key to finish"

    def overlay(self) -> Overlay | None:
        if self.state != "summary":
            return super().overlay()
        if self.budget_spent:
            games = plural(self.study_games, "game")
            return Overlay("ALL GAMES PLAYED", [
                f"You have played the {games} of this study already.", "", self._go_on()
            ])  # fmt: skip
        return Overlay("END OF THE GAMES", [*self.summary.lines(self.show_paths), "",
                                            self._go_on()])  # fmt: skip

    def panel_lines(self) -> list[PanelLine]:
        lines = super().panel_lines()
        if not self.games_before:
            return lines
        if self.state in ("game_over", "summary"):
            game = len(self.summary.episodes)
        else:
            game = self.episode_index + 1
        shown = f"Game  {self.games_before + max(game, 1)} of {self.study_games}"
        if self.budget_spent:
            shown = f"Games played  {self.games_before} of {self.study_games}"
        return [(shown, 28, TEXT) if t.startswith("Game  ") else (t, s, c) for t, s, c in lines]

    def _open_writer(self) -> RecordingWriter:
        return self.server.open_recording(self)


class WebJudgeSession(JudgeSession):
    """A :class:`JudgeSession` in a page: Esc pauses judging, and the end screen says what
    comes next. (Its ready screen's timing is :class:`JudgeSession`'s: the wait counts from
    :meth:`JudgeSession.screen_shown`, called once the page was handed the screen.)"""

    #: what comes after judging (set by the server; None: the study ends)
    next_part: str | None = None
    #: the id typed in its name screen: it then ends, and the page goes on under ?participant=
    identified: str | None = None

    def handle(self, key: KeyInput) -> None:
        """As the window's, but Esc pauses judging in the page: on its screen Enter goes on
        with the clips left (any other key finishes)."""
        if self.state == "name" and key.code != "Escape":  # as a game's (WebGameSession)
            if (name := self.name_entry.key(key.code, key.char)) is not None:
                self.identified, self.state = name, "done"
            return
        summary = self.summary
        if self.state == "summary" and key.code in ENTER_KEYS and summary and summary.remaining:
            self._start_judge()
            return
        super().handle(key)

    def overlay(self) -> Overlay | None:
        if self.state != "summary":
            return super().overlay()
        s = self.summary
        lines = [f"{s.total_answered} of {s.clips} clips judged"]
        if s.stopped:
            lines.append(f"{plural(s.stopped, 'clip')} stopped before an answer (not shown again)")
        if s.total_answered:
            lines.append("Your answers are saved")
        if s.remaining:
            return Overlay("JUDGING PAUSED", [*lines, f"{plural(s.remaining, 'clip')} to go", "",
                                              "Enter: go on judging    Space: finish"])  # fmt: skip
        finish = f"go on to {self.next_part}" if self.next_part else "finish"
        return Overlay("ALL CLIPS JUDGED", [*lines, "", f"Press any key to {finish}"])


#: A game frame's colours are checked against those sent once in this many frames (Space
#: Invaders draws only ALE_RGB's, tests/test_import.py checks; a check costs a bincount).
PALETTE_CHECK_FRAMES = 60


class Screen:
    """Turns what a session shows into messages, sending each only when it changed."""

    def __init__(self, conn: Connection):
        self.conn = conn
        self.last_texts: object = None
        self.last_frame: object = None
        self.palette = np.zeros(256, dtype=bool)
        self.indices = np.zeros((210, 160), dtype=np.uint8)
        self.frames = 0  # game frames made (every PALETTE_CHECK_FRAMES-th checks its colours)
        self.check_every_frame = False  # a colour outside ALE_RGB was drawn

    def texts(self, session, state: str) -> None:
        """The screen's texts, JSON-encoded and sent only when they changed."""
        box = session.overlay()
        # Tuples: a copy of what is shown now (a session may change its lists in place).
        texts = (
            state,
            None if box is None else (box.title, tuple(box.lines), box.warn),
            tuple(session.panel_lines()),
            bool(getattr(session, "recording", False)),
        )
        if texts != self.last_texts:
            self.last_texts = texts
            keys = ("state", "overlay", "panel", "rec")
            self.conn.send(json.dumps({"t": "screen", **dict(zip(keys, texts, strict=True))}))

    def game_frame(self, session: GameSession, due: float) -> None:
        """The game's screen as ALE palette indices (a third of RGB's bytes). The colours Space
        Invaders draws (ALE_RGB) are sent once, with the first frame; a frame's colours are
        checked for any other once a second (and then every frame), its RGB sent when new."""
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
        if not self.frames:
            entries = [[register, *rgb] for register, rgb in ALE_RGB.items()]
            self.palette[list(ALE_RGB)] = True
            self.conn.send(json.dumps({"t": "palette", "entries": entries}))
        self.frames += 1
        if self.check_every_frame or self.frames % PALETTE_CHECK_FRAMES == 1:
            new = np.flatnonzero((np.bincount(flat, minlength=256) > 0) & ~self.palette)
            self.check_every_frame = self.check_every_frame or bool(new.size)
        else:
            new = ()
        if len(new):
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
        workers_up_to: workers the pool may grow to as participants arrive
            (:func:`collector.web.workers.most_workers`; None: ``workers`` only).
    """

    def __init__(self, study: Study, out_dir: str | Path, *, max_sessions: int = 32,
                 fps: float | None = FPS, allow_slow: bool = False,
                 log: Callable[[str], None] = print,
                 ready_min_s: float | None = None, heartbeat_s: float = HEARTBEAT_S,
                 pong_timeout_s: float = PONG_TIMEOUT_S, token_ttl_s: float = TOKEN_TTL_S,
                 header_timeout_s: float = HEADER_TIMEOUT_S, workers: int = 0,
                 trusted_proxies: tuple = (),
                 participant_rate: float = PARTICIPANT_RATE,
                 frame_level: int = SERVE_FRAME_LEVEL,
                 workers_up_to: int | None = None):  # fmt: skip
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
        #: more workers may be started as participants arrive, up to this many (None: no more)
        self.workers_up_to = workers_up_to
        self.pool: Any = None
        self.stopping = False
        self.stats = ServerStats()
        self._stats_lock = threading.Lock()
        #: token -> (part, participant, when issued, the requesting address)
        self.tokens: dict[str, tuple[str, str | None, float, str]] = {}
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
        # aiohttp refuses a message of max_msg_size bytes or more: one more than ours. No
        # permessage-deflate: frames are compressed already, and a limit is on what arrives.
        ws = web.WebSocketResponse(
            max_msg_size=MAX_MESSAGE_BYTES + 1, heartbeat=self.heartbeat_s, compress=False
        )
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
        self.connections.add(conn)
        self.stats.sessions += 1
        sender = asyncio.create_task(self._send_loop(conn))
        pinger = asyncio.create_task(self._ping_loop(conn))
        try:
            if self.pool is not None and part == "play":
                await self.pool.open(conn)  # the session runs in a worker process
            else:
                conn.session = await asyncio.get_running_loop().run_in_executor(
                    None, self._new_session, conn
                )
        except InvadersError as exc:
            await ws.send_str(json.dumps({"t": "error", "text": str(exc)}))
            await ws.close()
            self.connections.discard(conn)
            sender.cancel()
            pinger.cancel()
            conn.done.set_result(None)
            return ws
        if conn.worker is None:
            conn.thread = threading.Thread(
                target=self._run_session, args=(conn,), name=conn.name, daemon=True
            )
            conn.thread.start()
        reason = await self._receive_loop(conn)
        conn.live = False
        conn.stop_session()
        if reason and not conn.dropped:  # (one the ping loop closed, it logged)
            self.log(f"{conn.name}: connection closed: {reason}")
            await ws.close(code=1008, message=close_reason(reason))
        await asyncio.shield(conn.done)  # the session is finalised (no executor thread held)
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
                    if isinstance(msg.data, TimeoutError):  # the heartbeat's pong never came
                        return (
                            f"silent for {self.heartbeat_s * 1.5:g} s (no answer to the "
                            "heartbeat); its place is free"
                        )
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
                        stats.sent_at.append(time.monotonic())
                    await conn.ws.send_bytes(payload)
                    stats.frames_sent += 1
                    stats.bytes_sent += len(payload)
            except (ConnectionError, RuntimeError):
                continue  # the client went: the receive loop ends the session
        if not conn.ws.closed:
            await self._close(conn.ws)

    async def _close(self, ws: web.WebSocketResponse) -> None:
        """Close a session's websocket when its session has ended (1001 if the server stops)."""
        if self.stopping:
            await ws.close(code=1001, message=close_reason("the study server is stopping"))
        else:
            await ws.close()

    async def _ping_loop(self, conn: Connection) -> None:
        while not conn.ws.closed:
            await asyncio.sleep(PING_INTERVAL_S)
            if conn.unanswered * PING_INTERVAL_S >= self.pong_timeout_s:
                await self._drop(
                    conn,
                    f"no answer to {self.pong_timeout_s:g} s of pings (the "
                    "page does not read what it is sent); its place is free",
                )
                return
            conn.send(json.dumps(conn.ping()))

    async def _drop(self, conn: Connection, reason: str) -> None:
        """Close a websocket whose client does not read: a close frame if it goes out within a
        second, else the connection is cut (a close waits for a write the client never reads),
        so that its sends end and its place is freed; the session ends as if its tab closed."""
        conn.dropped = True
        self.log(f"{conn.name}: connection closed: {reason}")
        try:
            async with asyncio.timeout(1.0):
                await conn.ws.close(code=1008, message=close_reason(reason))
        except TimeoutError:
            pass
        if conn.transport is not None:
            conn.transport.abort()

    # -- sessions (on their own threads) ----------------------------------------------------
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

    def _new_session(self, conn: Connection) -> GameSession | JudgeSession:
        if conn.part == "play":
            return WebGameSession(
                self,
                **self.play_options(conn),
                begin_attrs=conn.begin_attrs(),
                episode_attrs=conn.episode_attrs,
            )
        return WebJudgeSession(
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

    def open_recording(self, session: GameSession) -> RecordingWriter:
        """A new session file ``out/<participant>/<UTC second>[-n].h5`` whose name is taken by
        creating its journal exclusively (O_EXCL): a name some session holds (its journal or
        its file exists) is skipped for the next suffix, whichever server or process holds it."""
        stamp = time.strftime("%Y-%m-%dT%H-%M-%SZ", time.gmtime())
        folder = self.out_dir / session.player
        header = make_header(session.config, "human", session.player)
        header["base_seed"] = session.base_seed
        # One at a time in this process: a name is never tried by two threads at once, nor is
        # the folder's write test (its probe file is named by the process).
        with _NAMES_LOCK:
            for n in range(1, MAX_SAME_SECOND + 1):
                path = folder / (f"{stamp}.h5" if n == 1 else f"{stamp}-{n}.h5")
                try:
                    return SessionWriter(
                        path, header, store_frames=session.store_frames,
                        journal_options={"frame_level": self.frame_level, "background": True},
                    )  # fmt: skip
                except InvadersError:
                    if not (path.exists() or journal_path(path).exists()):
                        raise  # not a name taken: a full disk, a folder that cannot be made
        raise InvadersError(
            f"more than {MAX_SAME_SECOND} sessions of {session.player} began at {stamp}"
        )

    def _run_session(self, conn: Connection) -> None:
        """The loop of the pygame window, with the page as its screen; then the session is
        closed and the page and the log are told, truthfully, whether it was saved."""
        session = conn.session
        screen = Screen(conn)
        playing = isinstance(session, GameSession)
        failure: str | None = None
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
                if not playing:
                    session.screen_shown()
                session.pace()
        except InvadersError as exc:  # a full disk: the sentence says what and where
            failure = str(exc)
        except Exception as exc:  # a bug must not take the server down: end this session
            failure = f"the session failed: {exc!r}"
        try:
            session.close()  # finalises a file the loop left open
        except InvadersError as exc:
            failure = failure or str(exc)
        except Exception as exc:
            failure = failure or f"closing the session failed: {exc!r}"
        try:
            if playing:
                self._end_play(conn, session, failure)
            else:
                self._end_judge(conn, session, failure)
        finally:
            conn.send(_STOP)
            with contextlib.suppress(RuntimeError):  # the loop has closed: nobody waits
                conn.loop.call_soon_threadsafe(_settle, conn.done)

    def _end_play(self, conn: Connection, session: GameSession, failure: str | None) -> None:
        writer = session.writer
        if failure is not None and session.recorder is not None:
            with contextlib.suppress(Exception):  # end_session stopped before closing it
                session.recorder.close()
        summary = session.summary.lines(False) if session.summary is not None else []
        if writer is not None and getattr(writer, "journal_lagged", 0):
            self.log(f"{conn.name}: its game waited {plural(writer.journal_lagged, 'time')} "
                     "for its journal (the machine could not keep up)")  # fmt: skip
        if writer is not None and writer.saved:
            outcome, text = "saved", "Saved"
            self.log(f"{conn.name}: saved {writer.path}")
            if failure is not None:
                self.log(f"{conn.name}: after its file was saved: {failure}")
        elif failure is not None:
            kept = writer is not None and journal_path(writer.path).exists()
            outcome, text = "failed", NOT_SAVED_KEPT if kept else NOT_RECORDED
            line = f"{conn.name}: NOT saved: {failure}"
            if kept and str(journal_path(writer.path)) not in failure:
                line += f"; its journal {journal_path(writer.path)} is kept for invaders recover"
            self.log(line)
        elif getattr(session, "identified", False):  # the page goes on under ?participant=
            outcome, text = "identified", ""
        else:
            outcome, text = "nothing", ""
        if outcome != "saved":
            summary = [t for t in summary if t != "Saved"] + ([text] if text else [])
        self._tell(conn, session.player, summary, outcome, text)

    def _end_judge(self, conn: Connection, session: JudgeSession, failure: str | None) -> None:
        if session.judge is not None:
            with self.judges_lock:
                self.judges.discard(session.judge)
        summary = session.summary.lines(False) if session.summary is not None else []
        if failure is not None:
            outcome, text = "failed", ANSWER_NOT_SAVED
            self.log(f"{conn.name}: an answer was NOT saved: {failure}")
            summary = [*summary, text]
        elif getattr(session, "identified", None):  # the page goes on under ?participant=
            return self._tell(conn, session.identified, [], "identified", "")
        else:
            outcome, text = ("saved", "Saved") if session.answered else ("nothing", "")
        self._tell(conn, session.judge, summary, outcome, text)

    def _tell(self, conn: Connection, who: str | None, summary: list[str], outcome: str,
              text: str) -> None:  # fmt: skip
        """The page's last message: what happened (``outcome``: saved, failed or nothing, with
        ``text``, the sentence for the participant; identified: the id was typed, and the page
        goes on in a session under it), and whether the server is stopping."""
        if outcome != "identified":  # (not a session's end for the participant)
            self.count(**{"not_saved" if outcome == "failed" else outcome: 1})
        message = {"t": "end", "participant": who, "summary": summary, "outcome": outcome,
                   "text": text, "stopping": self.stopping}  # fmt: skip
        conn.send(json.dumps(message))

    def exit_line(self) -> str:
        """The server's last line: how many sessions were saved, and how many were not."""
        s = self.stats
        if not s.not_saved:
            return f"the study server stopped; every session is saved ({s.saved} saved)"
        return (
            f"the study server stopped; {s.saved} saved, {plural(s.not_saved, 'session')} NOT "
            "saved (the lines above name each one's journal; 'invaders recover FILE' finishes it)"
        )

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
            await self._close(conn.ws)

    def close(self) -> None:
        if self.judging is not None:
            self.judging.close()


@web.middleware
async def _headers(request: web.Request, handler) -> web.StreamResponse:
    response = await handler(request)
    if not isinstance(response, web.WebSocketResponse):
        response.headers.update(SECURITY_HEADERS)
    return response


def _settle(done: asyncio.Future) -> None:
    if not done.done():
        done.set_result(None)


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
