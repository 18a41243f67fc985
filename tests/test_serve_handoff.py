"""A play session's websocket handed to its worker process (collector/web/handoff.py): the
frames it writes are RFC 6455's, in order; a client too slow to read loses frames, never a text;
the passed socket is the one its session's number names; and a page that never answers is
closed by the server's pings, its place freed, though aiohttp's heartbeat is off for it.

A whole game over a handed socket, read by aiohttp's client and replayed, is tests/test_serve.py's
(the command hands every play session's socket on Linux)."""

from __future__ import annotations

import asyncio
import os
import socket
import struct
import sys
import time

import pytest

from collector.web.handoff import (
    MAX_WAITING_FRAMES,
    OP_BINARY,
    OP_TEXT,
    HandedSocket,
    frame_header,
    receive_socket,
    send_socket,
)

from .test_serve_safety import PLAY, local_server, silent_page

aiohttp = pytest.importorskip("aiohttp", reason="the server needs the extra 'web' (aiohttp)")
linux_only = pytest.mark.skipif(sys.platform != "linux", reason="the handoff is Linux's")


def test_frame_headers_are_rfc_6455s_on_worked_lengths():
    assert frame_header(OP_TEXT, 5) == b"\x81\x05"
    assert frame_header(OP_BINARY, 125) == b"\x82\x7d"
    assert frame_header(OP_BINARY, 126) == b"\x82\x7e\x00\x7e"
    assert frame_header(OP_BINARY, 65535) == b"\x82\x7e\xff\xff"
    assert frame_header(OP_BINARY, 65536) == b"\x82\x7f" + (65536).to_bytes(8, "big")


def read_frames(data: bytes) -> list[tuple[int, bytes]]:
    """Unmasked frames, as a client reads them: [(opcode, payload)]."""
    frames, i = [], 0
    while i < len(data):
        first, second = data[i], data[i + 1]
        assert first & 0x80 and not second & 0x80  # FIN, no mask
        length, i = second & 0x7F, i + 2
        if length == 126:
            (length,), i = struct.unpack("!H", data[i : i + 2]), i + 2
        elif length == 127:
            (length,), i = struct.unpack("!Q", data[i : i + 8]), i + 8
        frames.append((first & 0x0F, data[i : i + length]))
        i += length
    assert i == len(data)
    return frames


def test_a_slow_reader_loses_frames_past_the_limit_never_a_text_and_the_rest_comes_in_order():
    ours, theirs = socket.socketpair()
    ours.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
    theirs.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    handed = HandedSocket(ours, timings=True)
    sent, due = [], time.perf_counter()
    for i in range(1000):  # until the kernel holds no more: the client does not read
        sent.append(bytes([i % 200]) * 700)
        handed.send((sent[-1], due, due), frame=True)
        if not handed.flush():
            break
    waiting = handed.frames_waiting
    assert 1 <= waiting < MAX_WAITING_FRAMES, "the kernel took 700 KB on a 4 KB socket"
    late = MAX_WAITING_FRAMES + 10
    for _ in range(late):
        handed.send((bytes([250]) * 700, due, due), frame=True)
    handed.send('{"t": "end"}')  # a text is never dropped
    accepted = MAX_WAITING_FRAMES - waiting
    assert handed.frames_dropped == late - accepted
    theirs.setblocking(False)
    got, deadline = b"", time.monotonic() + 30
    while not got.endswith(b'{"t": "end"}') and time.monotonic() < deadline:
        handed.flush()
        try:
            got += theirs.recv(1 << 16)
        except BlockingIOError:
            time.sleep(0.001)
    frames = read_frames(got)  # every frame whole, in order, then the text
    assert frames == [(OP_BINARY, p) for p in sent + [bytes([250]) * 700] * accepted] + [
        (OP_TEXT, b'{"t": "end"}')
    ]
    counts, (lateness, handoff, sent_at) = handed.take_stats()
    assert counts["frames_sent"] == len(sent) + accepted == len(lateness) == len(sent_at)
    assert counts["frames_dropped"] == late - accepted and handoff == [0.0] * len(lateness)
    assert counts["bytes_sent"] == 700 * (len(sent) + accepted) + len('{"t": "end"}')
    assert handed.take_stats() == ({}, ([], [], []))  # reset
    handed.close()
    theirs.close()


@linux_only
def test_the_socket_passed_is_the_one_its_session_names_and_another_is_refused():
    front, worker = socket.socketpair()
    a, b = socket.socketpair()
    send_socket(front, 7, a.fileno())
    got = receive_socket(worker, 7)
    got.sendall(b"hello")  # the same connection: its peer reads it
    assert b.recv(5) == b"hello"
    got.close()
    before = len(os.listdir("/proc/self/fd"))
    send_socket(front, 8, a.fileno())
    with pytest.raises(OSError, match="expected the socket of session 9"):
        receive_socket(worker, 9)
    assert len(os.listdir("/proc/self/fd")) == before  # the wrong one closed, not leaked
    for s in (front, worker, a, b):
        s.close()


@linux_only
def test_a_silent_page_whose_socket_is_its_workers_is_closed_by_the_servers_pings(tmp_path):
    """aiohttp's heartbeat would write between the worker's frames, so it is off for a handed
    socket: the server's own pings close a page that neither reads nor sends (its place freed
    within pong_timeout_s and a little; the default 20 s)."""
    with local_server(
        tmp_path / "out", PLAY, max_sessions=1, pong_timeout_s=2.0, workers=1
    ) as local:
        handed = lambda: any(c.handed for c in local.server.connections)  # noqa: E731
        closed_after, status = asyncio.run(silent_page(local, handed, "?participant=P1"))
        log = list(local.log)
    assert closed_after < 2.0 + 5.0 and status == 200, (closed_after, log)
    assert any("no answer to 2 s of pings" in line for line in log), log
