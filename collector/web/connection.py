"""One participant's websocket and the session behind it (on a thread of this process, or in a
worker process): keys and pongs in, checked and rate-limited; frames, screens and pings out,
frames dropped for a client too slow to read them; a client that stops reading is cut off."""

from __future__ import annotations

import asyncio
import contextlib
import json
import queue
import secrets
import socket
import threading
import time
from typing import Any

import numpy as np
from aiohttp import WSMsgType, web

from collector.game import GameSession
from collector.judging import JudgeSession
from collector.screens import KeyInput
from collector.web.limits import RateBucket
from collector.web.protocol import MAX_MESSAGE_BYTES, ProtocolError, check_message, close_reason

#: Key events: a bucket of this many, refilled at KEY_RATE a second (a person mashing keys
#: makes ~20 presses, 40 events, a second).
KEY_BURST, KEY_RATE = 120, 60.0
#: Each page is pinged this often: the round-trip times stored with its games, and the proof
#: that it reads what it is sent (PONG_TIMEOUT_S in server.py).
PING_INTERVAL_S = 0.5
#: Frames waiting for a slow client beyond this are dropped (never recordings: the game is
#: recorded on the server whatever the client sees).
MAX_QUEUED_FRAMES = 30
_STOP = object()  # the websocket closed: the session ends


class Connection:
    """One participant's websocket and the session thread behind it."""

    def __init__(self, server: Any, number: int, part: str, participant: str | None,
                 ws: web.WebSocketResponse, user_agent: str):  # fmt: skip
        self.server = server  # the StudyServer: its worker pool, counters, log and settings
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
        #: its socket is to be handed to the worker (collector/web/handoff.py): aiohttp's own
        #: pings, pongs and close replies are off
        self.handoff = False
        self.handed = False  # the worker has the socket: only it writes to it meanwhile
        self.cut = False  # the worker could not write its last messages: the stream is cut
        self.violation: str | None = None  # why it is closed with 1008 once the worker is done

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

    # -- the websocket's loops (on the event loop) ------------------------------------------
    async def receive_loop(self) -> str | None:
        """Read the client's messages until it goes; returns why it was closed, if it broke
        the protocol."""
        try:
            async for msg in self.ws:
                if msg.type == WSMsgType.TEXT:
                    m = check_message(msg.data)
                    if m["t"] == "key":
                        self.take_key(m)
                    else:
                        self.take_pong(m)
                elif msg.type == WSMsgType.BINARY:
                    raise ProtocolError("a binary message (the page sends only text)")
                elif msg.type == WSMsgType.ERROR:  # aiohttp has closed it (1009 if too big)
                    if getattr(msg.data, "code", None) == 1009:
                        return f"a message of more than {MAX_MESSAGE_BYTES} bytes"
                    if isinstance(msg.data, TimeoutError):  # the heartbeat's pong never came
                        return (
                            f"silent for {self.server.heartbeat_s * 1.5:g} s (no answer to the "
                            "heartbeat); its place is free"
                        )
                    return f"an unreadable message ({msg.data})"
        except ProtocolError as exc:
            return str(exc)
        if self.ws.close_code == 1009:
            return f"a message of more than {MAX_MESSAGE_BYTES} bytes"
        return None

    async def send_loop(self) -> None:
        stats = self.server.stats
        while True:
            item = await self.outbox.get()
            if item is _STOP:
                break
            if self.ws.closed:
                continue
            try:
                if isinstance(item, str):
                    await self.ws.send_str(item)
                    stats.bytes_sent += len(item)
                elif isinstance(item, bytes):
                    await self.ws.send_bytes(item)
                    stats.bytes_sent += len(item)
                else:
                    payload, due, handed = item
                    self.frames_delivered += 1
                    if due is not None and stats.timings:
                        stats.lateness_s.append(time.perf_counter() - due)
                        stats.handoff_s.append(handed - due)
                        stats.sent_at.append(time.monotonic())
                    await self.ws.send_bytes(payload)
                    stats.frames_sent += 1
                    stats.bytes_sent += len(payload)
            except (ConnectionError, RuntimeError):
                continue  # the client went: the receive loop ends the session
        if not self.ws.closed:
            await self.close_websocket()

    async def close_websocket(self) -> None:
        """Close the websocket when its session has ended (1001 if the server stops; 1008 with
        the reason if it broke the protocol while its worker had the socket)."""
        if self.cut:  # half a frame went out: no close frame can follow it
            if self.transport is not None:
                self.transport.abort()
        elif self.violation is not None:
            await self.ws.close(code=1008, message=close_reason(self.violation))
        elif self.server.stopping:
            await self.ws.close(code=1001, message=close_reason("the study server is stopping"))
        else:
            await self.ws.close()

    async def ping_loop(self) -> None:
        while not self.ws.closed:
            await asyncio.sleep(PING_INTERVAL_S)
            if self.unanswered * PING_INTERVAL_S >= self.server.pong_timeout_s:
                await self.drop(
                    f"no answer to {self.server.pong_timeout_s:g} s of pings (the "
                    "page does not read what it is sent); its place is free",
                )
                return
            self.send(json.dumps(self.ping()))

    async def drop(self, reason: str) -> None:
        """Close a websocket whose client does not read: a close frame if it goes out within a
        second, else the connection is cut (a close waits for a write the client never reads),
        so that its sends end and its place is freed; the session ends as if its tab closed."""
        self.dropped = True
        self.server.log(f"{self.name}: connection closed: {reason}")
        if self.handed:  # the worker writes to it: cut for both (its writes fail, it ends)
            sock = self.transport.get_extra_info("socket") if self.transport else None
            with contextlib.suppress(OSError, AttributeError):
                sock.shutdown(socket.SHUT_RDWR)
            if self.transport is not None:
                self.transport.abort()
            return
        try:
            async with asyncio.timeout(1.0):
                await self.ws.close(code=1008, message=close_reason(reason))
        except TimeoutError:
            pass
        if self.transport is not None:
            self.transport.abort()

    # -- from the session thread ------------------------------------------------------------
    def send(self, item: Any, frame: bool = False) -> None:
        """Queue a message for the client (thread-safe); a frame beyond MAX_QUEUED_FRAMES
        waiting for a slow client is dropped."""
        self.loop.call_soon_threadsafe(self.deliver, item, frame)

    def deliver(self, item: Any, frame: bool = False) -> None:
        """:meth:`send` on the event loop (what a worker process sent, or a session thread);
        while the worker has the socket, through the worker."""
        if self.handed:
            self.server.pool.write(self, item)
            return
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


def _settle(done: asyncio.Future) -> None:
    """Mark a session ended (``Connection.done``), once (on the event loop)."""
    if not done.done():
        done.set_result(None)
