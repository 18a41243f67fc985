"""The front's side of ``invaders serve``'s worker processes (collector/web/workers.py): it
starts them (forked from a forkserver that imported what they run), hands each play session
to the least busy one (its socket too, on Linux: collector/web/handoff.py), spreads every
session's frames over the 60 Hz period, delivers what the workers send back, tells the pages
of a worker that died and replaces it, and stops them all when the server stops.
"""

from __future__ import annotations

import asyncio
import atexit
import contextlib
import dataclasses
import json
import multiprocessing
import select
import socket
import time
from pathlib import Path
from typing import Any

from collector.errors import InvadersError
from collector.settings import check_number
from collector.web.handoff import channel_socket, handoff_supported, send_socket
from collector.web.workers import seeds_ahead, widest_gap_middle, worker_main

#: What a participant is told when the process running their game ended (one sentence).
WORKER_DIED_KEPT = (
    "Your game stopped because of a problem on the study server; what you played is kept for "
    "the researchers to recover, so please tell them."
)
#: How long the front waits for its workers to finalise their sessions and exit when stopping.
STOP_WAIT_S = 60.0
#: How long a session waits for a worker to be ready (they start with the server: seconds).
START_WAIT_S = 120.0
#: What a worker runs, imported once by the forkserver that each worker is forked from (where
#: there is one): a spawned worker imports them itself, ~1 s of CPU each (8 workers: 8 s of
#: CPU before the address is given on two cores, and again for each worker that replaces one).
WORKER_PRELOAD = (
    "collector.web.workers", "collector.web.server", "collector.web.page_sessions",
    "collector.start_states", "collector.env", "collector.game", "ale_py", "gymnasium",
    "collector.web.worker_forkserver",  # last: the forkserver outlives a SIGTERM to the group
)  # fmt: skip
NO_WORKER = (
    "The study server cannot run games right now because of a problem on it; please tell the "
    "researchers."
)
#: How long the server waits for its workers to be warm (:meth:`WorkerPool.warm`) before it
#: says its address anyway (a worker still warming takes sessions: they wait in its pipe).
WARM_WAIT_S = 60.0


def worker_context() -> multiprocessing.context.BaseContext:
    """Workers forked from a forkserver that has imported :data:`WORKER_PRELOAD` (Linux, macOS),
    else spawned. Either way a worker shares nothing with the front but its arguments: the
    forkserver is a fresh process, not a fork of the front with its threads and sockets."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(WORKER_PRELOAD))
    return context


@dataclasses.dataclass
class WorkerHandle:
    index: int
    process: Any
    pipe: Any
    sessions: dict[int, Any] = dataclasses.field(default_factory=dict)  # number -> Connection
    journals: dict[int, str] = dataclasses.field(default_factory=dict)
    ready: bool = False
    warm: bool = False
    gone: bool = False
    poller: Any = None  # a select.poll of the pipe (whether more is waiting)
    channel: socket.socket | None = None  # where sessions' sockets are passed (handoff.py)


class WorkerPool:
    """The front's workers: it starts them, routes each play session's messages to its worker,
    delivers what comes back, and tells the pages of a worker that died."""

    def __init__(self, server, n: int):
        check_number(n, "--workers", minimum=1, maximum=256)
        self.server = server
        self.n = n
        self.context = worker_context()
        self.loop: asyncio.AbstractEventLoop | None = None
        self.workers: list[WorkerHandle] = []
        self.started = 0
        self.died = 0
        self.phases: dict[int, float] = {}  # session number -> its frames' phase in the period
        #: play sessions' websockets are handed to their workers (collector/web/handoff.py)
        self.handoff = handoff_supported()

    def _start_one(self, index: int) -> WorkerHandle:
        front_end, worker_end = self.context.Pipe(duplex=True)
        channel = worker_channel = None
        if self.handoff:
            channel, worker_channel = self.context.Pipe(duplex=True)
        s = self.server
        process = self.context.Process(
            target=worker_main, name=f"invaders serve worker {index}",
            args=(worker_end, s.study, str(s.out_dir), s.fps, s.allow_slow, s.frame_level,
                  seeds_ahead(s.max_sessions, self.n), worker_channel, s.stats.timings),
            daemon=True,
        )  # fmt: skip
        process.start()
        worker_end.close()
        if channel is not None:
            worker_channel.close()
            channel = channel_socket(channel)
        handle = WorkerHandle(index, process, front_end, poller=select.poll(), channel=channel)
        handle.poller.register(front_end.fileno(), select.POLLIN)
        self.loop.add_reader(front_end.fileno(), self._readable, handle)
        self.started += 1
        return handle

    def start(self) -> None:
        """Start the workers (on the running event loop); each says when it is ready, and when
        it is warm (:meth:`warm`)."""
        self.loop = asyncio.get_running_loop()
        self.workers = [self._start_one(i) for i in range(self.n)]
        # Should this process exit without close() (a crash), its pipes are closed first, so
        # that each worker saves its sessions and exits, before multiprocessing's exit waits
        # for them (atexit runs this before multiprocessing's own exit function).
        atexit.register(self._close_pipes)

    async def warm(self, within: float = WARM_WAIT_S) -> int:
        """Wait until every worker is warm (its spare emulators made and the start states of
        the sessions it expects first: what a crowd arriving at once would otherwise wait for,
        its frames late, on a busy machine) or gone, at most ``within`` seconds; how many are."""
        deadline = time.monotonic() + within
        while not all(w.warm or w.gone for w in self.workers) and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        return sum(w.warm and not w.gone for w in self.workers)

    def _close_pipes(self) -> None:
        for w in self.workers:
            with contextlib.suppress(Exception):
                w.pipe.close()

    async def open(self, conn) -> None:
        """Run ``conn``'s play session on the least busy worker, a warm one first (waiting for
        one to be ready). A worker still starting counts too (its messages wait in its pipe):
        else every session that arrives while the others start (a crowd arriving before they
        are warm, or while a worker that died is replaced) would stay on the first one ready
        (at 16 participants, all 16 on one worker of two)."""
        deadline = time.monotonic() + START_WAIT_S
        while not any(w.ready and not w.gone for w in self.workers):
            if all(w.gone for w in self.workers) or time.monotonic() > deadline:
                raise InvadersError(NO_WORKER)
            await asyncio.sleep(0.02)
        live = [w for w in self.workers if not w.gone]
        worker = min(live, key=lambda w: (len(w.sessions), not w.warm, not w.ready))
        conn.worker = worker
        worker.sessions[conn.number] = conn
        options = self.server.play_options(conn)
        # Frames of all the server's sessions spread evenly over the period, whichever worker
        # plays them: each worker spreading only its own, two workers' frames often came due
        # together and one waited for a core.
        phase = widest_gap_middle(list(self.phases.values()), 1.0) or 0.0
        self.phases[conn.number] = phase
        conn.handed = self._hand(worker, conn)
        self._send(worker, ("open", conn.number, conn.participant, conn.user_agent, options,
                            phase, conn.handed))  # fmt: skip

    def _hand(self, worker: WorkerHandle, conn) -> bool:
        """Pass ``conn``'s socket to ``worker`` (before the "open" that names it), if it asked
        (:attr:`Connection.handoff`) and nothing of the front's waits to be written to it."""
        if not conn.handoff or worker.channel is None or worker.gone or conn.transport is None:
            return False
        transport = conn.transport
        sock = transport.get_extra_info("socket")
        if sock is None or transport.get_write_buffer_size():
            return False
        try:
            send_socket(worker.channel, conn.number, sock.fileno())
        except OSError:
            return False
        return True

    def write(self, conn, item: Any) -> None:
        """Something the front says to a page whose socket is its worker's (a ping, an
        error): written by the worker between its frames."""
        self._send(conn.worker, ("text", conn.number, item))

    def key(self, conn, key) -> None:
        self._send(conn.worker, ("key", conn.number, key))

    def rtt(self, conn, seconds: float) -> None:
        self._send(conn.worker, ("rtt", conn.number, seconds))

    def stop(self, conn) -> None:
        self._send(conn.worker, ("stop", conn.number))

    def stopping(self) -> None:
        for w in self.workers:
            self._send(w, ("stopping",))

    def _send(self, worker: WorkerHandle, msg: tuple) -> None:
        if worker.gone:
            return
        try:
            worker.pipe.send(msg)
        except (BrokenPipeError, OSError):
            self._gone(worker)

    def _readable(self, worker: WorkerHandle) -> None:
        try:
            # Every message waiting (a poll object of its own: Connection.poll builds a
            # selector each call, ~25 us, twice a message).
            while worker.poller.poll(0):
                for item in worker.pipe.recv():
                    self._deliver(worker, item)
        except (EOFError, OSError):
            self._gone(worker)

    def _deliver(self, worker: WorkerHandle, item: tuple) -> None:
        kind, server = item[0], self.server
        if kind == "out":
            conn = worker.sessions.get(item[1])
            if conn is not None:
                conn.deliver(item[2], item[3])
        elif kind == "count":
            server.count(**item[1])
        elif kind == "timings":  # of the frames a worker wrote to handed sockets
            stats = server.stats
            stats.lateness_s += item[1]
            stats.handoff_s += item[2]
            stats.sent_at += item[3]
        elif kind == "log":
            server.log(item[1])
        elif kind == "journal":
            worker.journals[item[1]] = item[2]
        elif kind == "done" or kind == "error":
            from collector.web.connection import _STOP, _settle

            self.phases.pop(item[1], None)
            conn = worker.sessions.pop(item[1], None)
            worker.journals.pop(item[1], None)
            if conn is None:
                return
            conn.handed = False  # the socket is the front's again
            conn.cut = kind == "done" and len(item) > 2  # its last messages did not all go out
            if kind == "error":
                conn.deliver(json.dumps({"t": "error", "text": item[2]}))
            conn.deliver(_STOP)
            _settle(conn.done)
        elif kind == "ready":
            worker.ready = True
        elif kind == "warm":
            worker.warm = True

    def _gone(self, worker: WorkerHandle) -> None:
        """A worker ended (or its pipe broke) with sessions open: each page is told, each
        journal named in the log and counted; a new worker takes its place unless stopping."""
        from collector.journal import journal_path
        from collector.web.connection import _STOP, _settle
        from collector.web.endings import NOT_RECORDED

        if worker.gone:
            return
        worker.gone = True
        with contextlib.suppress(Exception):
            self.loop.remove_reader(worker.pipe.fileno())
        with contextlib.suppress(Exception):
            worker.pipe.close()
        if worker.channel is not None:
            worker.channel.close()
        worker.process.join(1.0)
        code = worker.process.exitcode
        if worker.sessions or not self.server.stopping:
            self.died += 1
            self.server.log(f"worker process {worker.index} ended (exit code {code})")
        for number, conn in list(worker.sessions.items()):
            self.phases.pop(number, None)
            conn.handed = False
            path = worker.journals.get(number)
            kept = path is not None and journal_path(Path(path)).exists()
            line = f"{conn.name}: NOT saved: its worker process ended (exit code {code})"
            if kept:
                line += f"; its journal {journal_path(Path(path))} is kept for invaders recover"
            self.server.log(line)
            text = WORKER_DIED_KEPT if kept else NOT_RECORDED
            self.server.count(not_saved=1)
            conn.deliver(json.dumps({
                "t": "end", "participant": conn.participant, "summary": [text],
                "outcome": "failed", "text": text, "stopping": self.server.stopping,
            }))  # fmt: skip
            conn.deliver(_STOP)
            _settle(conn.done)
        worker.sessions.clear()
        # A worker that never became ready is not replaced (it would fail the same way).
        if worker.ready and not self.server.stopping and self.loop.is_running():
            index = self.workers.index(worker)
            self.workers[index] = self._start_one(worker.index)

    async def close(self) -> None:
        """Tell every worker to stop (each finalises its sessions), wait for each to exit, and
        end any that does not within STOP_WAIT_S (its journals stay for recover)."""
        self.stopping()
        deadline = time.monotonic() + STOP_WAIT_S
        for w in self.workers:
            while w.process.is_alive() and time.monotonic() < deadline:
                await asyncio.sleep(0.02)
            if w.process.is_alive():
                w.process.kill()
            if not w.gone:
                self._readable(w)  # what it sent last
            self._gone(w)
            w.process.join(5.0)
