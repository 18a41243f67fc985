"""A play session's websocket handed to its worker process (Linux): the worker writes the
session's messages to the participant's socket itself.

Forwarded by the front, every frame woke two processes, the worker (which stepped it) and the
front (a pipe read, an aiohttp send, two turns of its event loop: ~0.35 ms of CPU a frame at one
participant, the server's CPU a frame 1.4-1.8x a bare session's). Now the front passes the
connection's socket to the worker (``SCM_RIGHTS`` over a socketpair of its own) once the
websocket is open, and from then until the session ends only the worker writes to it: each
tick's messages in one ``sendmsg``, as RFC 6455 frames (a server's frames are unmasked; no
extension is negotiated: ``compress=False``). The front keeps reading (the page's keys and pongs,
checked as before, forwarded to the worker) and sends what it has to say (pings, "stopping")
through the worker; aiohttp's own pings, pongs and close replies are off for such a websocket,
so that nothing of the front's is written between two of the worker's writes. When the session
ends the worker writes its last messages, closes its copy of the socket and tells the front,
which closes the websocket. A client too slow to read has its frames dropped once
:data:`MAX_WAITING_FRAMES` wait beyond what the kernel holds; one that cannot take the session's
last messages within :data:`RELEASE_WAIT_S` has its connection cut.

One frame of the front's can still meet one of the worker's: aiohttp answers a frame that breaks
the protocol (a message over the size limit, a bad opcode) with a close frame at once. Both are
single small writes to a socket with room (atomic), so the page that broke the protocol sees its
close; a write cut half way (the socket's buffer full) would garble only that page's stream.
"""

from __future__ import annotations

import itertools
import os
import socket
import struct
import sys
import time
from collections import deque
from typing import Any

#: Set to 0 in a server's environment: every message forwarded by the front (as on systems
#: other than Linux), to measure what the handoff changes (benchmarks/RESULTS.md).
HANDOFF_ENV = "INVADERS_SERVE_HANDOFF"
#: Frames waiting beyond the kernel's buffer (the client reads more slowly than it is sent)
#: past which a new frame is dropped (never a recording's: the game is recorded in the worker).
MAX_WAITING_FRAMES = 30
#: How long a session's last messages may take to reach a slow client before its connection is
#: cut (they cannot be dropped: a page would not learn its end).
RELEASE_WAIT_S = 5.0
#: Buffers in one sendmsg (Linux's IOV_MAX is 1024; a tick holds a few messages a session).
SENDMSG_BUFFERS = 64
OP_TEXT, OP_BINARY = 0x1, 0x2
#: The handed descriptor's message on the worker's socketpair: the session's number.
_NUMBER = struct.Struct("!I")


def handoff_supported() -> bool:
    """Whether play sessions' websockets are handed to the workers here (Linux, not turned off
    by :data:`HANDOFF_ENV`). macOS needs an acknowledgement for each descriptor passed, and
    Windows has no ``SCM_RIGHTS``: there the front forwards every message."""
    return (
        sys.platform == "linux"
        and hasattr(socket, "send_fds")
        and os.environ.get(HANDOFF_ENV, "1") != "0"
    )


def frame_header(opcode: int, length: int) -> bytes:
    """RFC 6455, 5.2: FIN, the opcode, no mask (a server's frames are never masked), the
    payload's length in 7, 7 + 16 or 7 + 64 bits."""
    if length < 126:
        return bytes([0x80 | opcode, length])
    if length < 1 << 16:
        return struct.pack("!BBH", 0x80 | opcode, 126, length)
    return struct.pack("!BBQ", 0x80 | opcode, 127, length)


def channel_socket(end: Any) -> socket.socket:
    """A socket of a multiprocessing Pipe's end (a socketpair's, on Linux), the end closed:
    what descriptors are passed over."""
    sock = socket.fromfd(end.fileno(), socket.AF_UNIX, socket.SOCK_STREAM)
    end.close()
    return sock


def send_socket(channel: socket.socket, number: int, fd: int) -> None:
    """The front's side: pass ``fd`` (a connection's socket) for session ``number``."""
    socket.send_fds(channel, [_NUMBER.pack(number)], [fd])


def receive_socket(channel: socket.socket, number: int) -> socket.socket:
    """The worker's side: the socket the front passed for session ``number`` (OSError if what
    arrives is anything else: the front and the worker disagree, and the session is refused)."""
    data, fds, _flags, _addr = socket.recv_fds(channel, _NUMBER.size, 2)
    if len(data) != _NUMBER.size or len(fds) != 1 or _NUMBER.unpack(data)[0] != number:
        for fd in fds:
            os.close(fd)
        raise OSError(f"expected the socket of session {number}, got {data!r} with {len(fds)}")
    sock = socket.socket(fileno=fds[0])
    if sock.type != socket.SOCK_STREAM:
        sock.close()
        raise OSError("the passed descriptor is not a stream socket")
    return sock


class HandedSocket:
    """A worker's side of one participant's websocket: messages queued by the session, written
    by :meth:`flush` (one ``sendmsg`` for all of them as a rule), frames dropped for a client
    too slow to read, and what a frame's sending measured (``timings``: lateness, handoff,
    sent at) for the server's stats."""

    def __init__(self, sock: socket.socket, timings: bool):
        sock.setblocking(False)
        self.sock = sock
        self.timings = timings
        # Messages not yet (wholly) written, oldest first: [bytes left, frame?, due, handed,
        # the payload's size].
        self.waiting: deque[list[Any]] = deque()
        self.frames_waiting = 0
        self.broken = False  # the connection failed (its client went): nothing more is written
        self.frames_sent = self.bytes_sent = self.frames_dropped = 0
        self.lateness: list[float] = []
        self.handoff: list[float] = []
        self.sent_at: list[float] = []

    def fileno(self) -> int:
        return self.sock.fileno()

    def send(self, item: Any, frame: bool = False) -> None:
        """Queue ``item`` (a text, bytes, or a frame's (payload, due, handed)) as one message."""
        if self.broken:
            return
        if frame and self.frames_waiting >= MAX_WAITING_FRAMES:
            self.frames_dropped += 1
            return
        due = handed = None
        if isinstance(item, str):
            opcode, payload = OP_TEXT, item.encode()
        elif isinstance(item, bytes):
            opcode, payload = OP_BINARY, item
        else:
            (payload, due, handed), opcode = item, OP_BINARY
        message = memoryview(frame_header(opcode, len(payload)) + payload)
        self.waiting.append([message, frame, due, handed, len(payload)])
        self.frames_waiting += frame

    def flush(self) -> bool:
        """Write what waits, as far as the kernel takes it; True once nothing waits."""
        while self.waiting and not self.broken:
            buffers = [m[0] for m in itertools.islice(self.waiting, SENDMSG_BUFFERS)]
            try:
                n = self.sock.sendmsg(buffers)
            except (BlockingIOError, InterruptedError):
                return False
            except OSError:  # the client went: its receive loop in the front ends the session
                self.broken = True
                self.waiting.clear()
                self.frames_waiting = 0
                return True
            now = time.perf_counter()
            while n and self.waiting:
                message = self.waiting[0]
                if n < len(message[0]):
                    message[0] = message[0][n:]
                    return False  # the kernel's buffer is full: the rest when it is writable
                n -= len(message[0])
                self.waiting.popleft()
                self._sent(message, now)
        return not self.waiting

    def _sent(self, message: list[Any], now: float) -> None:
        _, frame, due, handed, size = message
        self.bytes_sent += size
        if not frame:
            return
        self.frames_waiting -= 1
        self.frames_sent += 1
        if due is not None and self.timings:
            self.lateness.append(now - due)
            self.handoff.append(handed - due)
            self.sent_at.append(time.monotonic())

    def take_stats(self) -> tuple[dict[str, int], tuple[list[float], list[float], list[float]]]:
        """The counts and timings since the last call (then reset)."""
        counts = {
            "frames_sent": self.frames_sent,
            "bytes_sent": self.bytes_sent,
            "frames_dropped": self.frames_dropped,
        }
        timings = (self.lateness, self.handoff, self.sent_at)
        self.frames_sent = self.bytes_sent = self.frames_dropped = 0
        self.lateness, self.handoff, self.sent_at = [], [], []
        return {k: v for k, v in counts.items() if v}, timings

    def close(self) -> None:
        """Close this process's copy of the socket (the front's stays open)."""
        self.sock.close()
