"""Worker processes of ``invaders serve``: every core steps games.

One process with a thread per session holds one GIL: the server never used more than one core.
Here the aiohttp front (:class:`collector.web.server.StudyServer`) keeps the websockets, the
tokens and the judging, and hands each play session to one of ``--workers`` processes (the
least busy; the front's side is collector/web/pool.py). A worker steps ALL of its sessions from
one loop, paced by the project's deadline pacer (:class:`collector.recorder.Pacer`'s schedule
and late-frame rule, one per session, each with its own phase spread over the 60 Hz period):
it sleeps until the earliest
deadline (or a message from the front), then, for each session whose frame is due, the keys that
arrived, one emulator frame, what the screen shows, sent at once. The session is the same
:class:`collector.web.page_sessions.WebGameSession` (its recording, file names and endings
unchanged); its ending is told by the same code (:func:`collector.web.endings.end_play`).

Between the front and a worker, one pipe: keys, round-trip times, stops and the front's own
texts in; counts and log lines out. The participant's socket is the worker's (Linux:
collector/web/handoff.py), which writes each pass's compressed frames and texts to it; else they
go to the front in the pass's one message. The recording is written and finalised in the
worker; a session's finalising runs on a thread of its worker, so the other sessions' ticks go
on. A worker that dies loses nothing silently: its sessions' journals stay for ``invaders
recover``, each page is told in one sentence, the log names each journal, the exit line counts
them, and a new worker takes its place. Workers ignore SIGINT and SIGTERM (Ctrl-C reaches the
whole process group): the front tells them to stop, they finalise every session and exit, and
the front waits for them; a worker whose front has gone (its pipe closed) does the same.

No ROM is loaded on a worker's loop: its games start from start states made by a process
forked from it, on emulators it keeps between sessions (collector/start_states.py).
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import gc
import os
import secrets
import select
import signal
import sys
import threading
import time
from typing import Any

from collector.errors import InvadersError
from collector.recorder import Pacer
from collector.schema import package_version
from collector.start_states import SpareSteppers, StartStates
from collector.web.handoff import (
    RELEASE_WAIT_S,
    HandedSocket,
    channel_socket,
    receive_socket,
)

#: A worker's GIL switch interval (see worker_main): N = 16, p99 lateness 16 -> 11 ms.
SWITCH_INTERVAL_S = 0.0005
#: How often a worker looks whether a session's file, finished on its thread, is done.
FINALISER_POLL_S = 0.01
#: How long a game about to begin (Enter on the start or game-over screen) waits for its start
#: state (from when it was asked for, or the maker became ready); after that it is reset on the
#: loop (the ROM loaded: ~0.2 s holding the GIL, every other game of the worker waits). The
#: keys wait meanwhile (in order): only the screen before the game shows a little longer. 1 s
#: was too short when a crowd arrives with the server: 8 makers then make 16 states at once on
#: 2 cores (>= 1.6 s), and half the first games were reset on their loops.
STATE_WAIT_S = 2.0
#: Base seeds a worker draws ahead (at its start, and again while it has no session), their
#: first games' start states made before anyone comes: at least this many, and as many as the
#: sessions it may hold at once (``--max-sessions`` over the workers, :func:`seeds_ahead`), so
#: that a crowd arriving at once needs no state made while it arrives.
SEEDS_AHEAD = 2
#: At most this many drawn ahead (each a state made at the start: ~0.2 s of CPU, ~14 KB).
SEEDS_AHEAD_MAX = 8
#: Set to 0 in a server's environment: no start states (every game reset on the loop), to
#: measure what they change (benchmarks/RESULTS.md).
START_STATES_ENV = "INVADERS_SERVE_START_STATES"


#: By default the server starts this many workers per core (one per session at most), all
#: before it says its address: fewer sessions a worker means less waiting for its one tick
#: thread and GIL. On 2 cores, 16 participants: p99 lateness 13 ms with 2 workers, 6-9 with
#: 4, 4.4-5.8 with 8; each worker ~73 MB and a little more CPU a frame (benchmarks/RESULTS.md,
#: "Serve capacity, round 6"). Until round 8 one per core started and more as participants
#: came: a crowd arriving at once then waited for workers being made (RESULTS, "Serve: warm
#: before the address is given").
WORKERS_PER_CORE = 4
#: How long an idle worker (no session, its spares and first start states made) sleeps at most:
#: a message from the front or its maker wakes it at once, so this only bounds a wait that
#: nothing ends (woken four times a second, an idle server's eight workers took 0.33% of a
#: core, 10 ticks in 30 s: at one participant 0.06 ms of each frame; now none in 30 s).
IDLE_WAIT_S = 5.0
#: How often a worker tells the front how many frames its sessions recorded and sent (the
#: stats' counts), and the sent frames' timings.
COUNTS_EVERY_S = 0.5
#: The counts told every COUNTS_EVERY_S (any other, a session saved or not, is told at once).
PERIODIC_COUNTS = frozenset({"frames_recorded", "frames_sent", "bytes_sent", "frames_dropped"})


def cores() -> int:
    """The cores this process may use."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except (AttributeError, OSError):
        return max(os.cpu_count() or 1, 1)


def seeds_ahead(max_sessions: int, workers: int) -> int:
    """The base seeds each of ``workers`` draws ahead: its share of ``max_sessions``."""
    share = -(-max_sessions // max(workers, 1))
    return min(max(share, SEEDS_AHEAD), SEEDS_AHEAD_MAX)


def default_workers(max_sessions: int) -> int:
    """The default ``--workers``: :data:`WORKERS_PER_CORE` a core, no more than sessions."""
    return max(min(WORKERS_PER_CORE * cores(), max_sessions), 1)


# -- the worker process ---------------------------------------------------------------------------
class TickPacer(Pacer):
    """A session's pacer in a worker: frame ``i`` due at ``start + i / fps`` and a late frame
    counted exactly as :class:`Pacer` does, but :meth:`wait` never sleeps: the worker sleeps
    until the earliest deadline of its sessions, then steps each session whose frame is due.
    Each session's schedule has its own phase, spread over the period, so that a worker's
    sessions are not all due (and all late but the first) at the same instant."""

    def __init__(self, fps: float, start: float):
        super().__init__(fps, spin=False)
        self.start = self.due = start

    def wait(self) -> None:
        self.advance()  # the worker's loop does the sleeping


def widest_gap_middle(phases: list[float], period: float) -> float | None:
    """The middle of the largest gap between ``phases`` on a circle of ``period`` (None: none)."""
    if not phases:
        return None
    phases = sorted(phases)
    gaps = [(b - a, a) for a, b in zip(phases, [*phases[1:], phases[0] + period], strict=True)]
    width, after = max(gaps)
    return (after + width / 2) % period


class WorkerConnection:
    """A session's side of its connection in a worker: what
    :func:`~collector.web.endings.end_play`, the :class:`Screen` and the session's attributes
    need of a :class:`Connection`."""

    def __init__(self, worker: Worker, number: int, participant: str | None, user_agent: str,
                 phase: float | None = None):  # fmt: skip
        from collector.web.connection import Connection

        self.worker = worker
        self.number = number
        self.phase = phase  # of the frame period, in [0, 1), as the front spread it (or None)
        self.part = "play"
        self.participant = participant
        self.user_agent = user_agent
        self.rtts: list[tuple[int, float]] = []
        self.keys: list[Any] = []
        self.session: Any = None
        self.screen: Any = None
        self.finaliser: threading.Thread | None = None
        self.next_asked = -1  # the game whose next one's start state was asked for
        self.handed: HandedSocket | None = None  # its websocket's socket, written here
        self.inline = False  # end_session runs in line (the session is being closed)
        self.finalise_error: BaseException | None = None
        self._name = Connection.name
        self.begin_attrs = Connection.begin_attrs.__get__(self)
        self.episode_attrs = Connection.episode_attrs.__get__(self)

    @property
    def name(self) -> str:
        return self._name.fget(self)

    def send(self, item: Any, frame: bool = False) -> None:
        """Queued for the participant's socket when it was handed here (written at the end of
        the tick), else for this tick's message to the front (which drops frames for a slow
        client)."""
        if self.handed is not None:
            self.handed.send(item, frame)
        else:
            self.worker.outgoing.append(("out", self.number, item, frame))

    def drain_inputs(self) -> list[Any]:
        keys, self.keys = self.keys, []
        return keys


def _worker_session_class():
    from collector.web.page_sessions import WebGameSession

    class WorkerGameSession(WebGameSession):
        """A :class:`WebGameSession` paced by its worker's tick, whose finalising (the file
        closed and checked) runs on a thread of the worker while the other sessions play."""

        conn: WorkerConnection

        def _new_pacer(self) -> Pacer:
            fps = self.fps or 60.0
            return TickPacer(fps, self.conn.worker.phase_start(self.conn, 1.0 / fps))

        def _new_recorder(self):
            from collector.recorder import EpisodeRecorder

            worker = self.conn.worker
            stepper = worker.spares.take(self.config, worker.states.provider(self.config))
            return EpisodeRecorder(self.writer, stepper=stepper)

        def _open_writer(self):
            writer = super()._open_writer()
            self.server.outgoing.append(("journal", self.conn.number, str(writer.path)))
            return writer

        # While its file is finished on the finaliser's thread, the rest of the step that
        # began it (keys after Esc in the same tick, the frame it would play) does nothing: the
        # thread alone touches the recording.
        def _finalising(self) -> bool:
            return self.conn.finaliser is not None and not self.conn.inline

        def handle(self, key) -> None:
            if not self._finalising():
                super().handle(key)

        def _play_frame(self) -> None:
            if not self._finalising():
                super()._play_frame()

        def end_session(self) -> None:
            conn = self.conn
            if conn.inline:  # closed by the worker after a failure, or its last finalising
                return super().end_session()
            if conn.finaliser is not None:
                return  # already being finished

            def finalise() -> None:
                try:
                    super(WorkerGameSession, self).end_session()
                except BaseException as exc:  # re-raised in the tick loop: a failure told
                    conn.finalise_error = exc

            conn.finaliser = threading.Thread(target=finalise, name=conn.name, daemon=True)
            conn.finaliser.start()

    return WorkerGameSession


class Worker:
    """One worker process's sessions and tick loop (``host`` is a StudyServer without judging
    whose count and log go to the front)."""

    def __init__(self, pipe, study, out_dir: str, fps: float | None, allow_slow: bool,
                 frame_level: int | None = None, start_states: bool = False,
                 seeds: int = SEEDS_AHEAD, channel: Any = None,
                 timings: bool = True):  # fmt: skip
        from collector.web.server import SERVE_FRAME_LEVEL, StudyServer

        self.pipe = pipe
        self.pipe_fd = pipe.fileno()
        self.channel = channel  # where the front passes the sockets of handed sessions
        self.timings = timings  # each sent frame's lateness kept for the stats
        self.sent_timings: tuple[list[float], list[float], list[float]] = ([], [], [])
        # Sessions ended whose last messages are still being written to their sockets.
        self.releasing: dict[int, tuple[WorkerConnection, float]] = {}
        self.fps = fps
        self.outgoing: list[tuple] = []
        self.counts: dict[str, int] = {}
        self.counts_due = 0.0  # when frames recorded are next told (flush)
        self.sessions: dict[int, WorkerConnection] = {}
        self.session_class = _worker_session_class()
        self.config = study.env
        # Emulators kept between sessions, and games' start states made off this loop by a
        # process of this worker's own (collector/start_states.py): no ROM load on the loop.
        self.spares = SpareSteppers()
        self.spares_failed = False
        self.states = StartStates(log=lambda line: self.outgoing.append(("log", line)))
        # Base seeds drawn ahead (as GameSession draws one), their first games' states asked for
        # now: a session that arrives takes one, its first game's start already made.
        self.seeds: collections.deque[int] = collections.deque()
        self.seeds_ahead = seeds
        for package in ("invaders-lab", "ale-py", "gymnasium"):  # read now, not as a file opens
            with contextlib.suppress(Exception):
                package_version(package)
        if start_states:
            # The maker, forked, makes its states with its own copy of this first spare.
            self.make_spare()
            spare = self.spares.spares[0] if self.spares.spares else None
            self.states.start(self.config, stepper=spare)
            for _ in range(self.seeds_ahead):
                self.draw_seed()
        worker = self

        class Host(StudyServer):
            def count(self, **counts: int) -> None:
                for name, n in counts.items():
                    worker.counts[name] = worker.counts.get(name, 0) + n

        self.host = Host(
            dataclasses.replace(study, judging=None), out_dir, fps=fps, allow_slow=allow_slow,
            log=lambda line: self.outgoing.append(("log", line)),
            frame_level=SERVE_FRAME_LEVEL if frame_level is None else frame_level,
        )  # fmt: skip
        self.host.outgoing = self.outgoing
        self.exiting = False
        self.warm = False  # told the front, once, that it has made what a crowd's arrival needs

    # -- messages from the front --------------------------------------------------------------
    def take(self, msg: tuple) -> None:
        kind = msg[0]
        if kind == "open":
            self.open(*msg[1:])
        elif kind == "key":
            conn = self.sessions.get(msg[1])
            if conn is not None:
                conn.keys.append(msg[2])
        elif kind == "rtt":
            conn = self.sessions.get(msg[1])
            if conn is not None and conn.session is not None:
                conn.rtts.append((conn.session.episode_starts, msg[2]))
        elif kind == "stop":
            conn = self.sessions.get(msg[1])
            if conn is not None:
                conn.session.request_stop()
        elif kind == "text":  # the front's (a ping, "stopping") for a handed socket
            conn = self.sessions.get(msg[1]) or self.releasing.get(msg[1], (None,))[0]
            if conn is not None and conn.handed is not None:
                conn.handed.send(msg[2])
        elif kind == "stopping":  # the server stops: every session ends as if its tab closed
            self.host.stopping = True
            self.exiting = True
            for conn in self.sessions.values():
                conn.session.request_stop()

    def draw_seed(self) -> None:
        seed = secrets.randbelow(2**31)  # as GameSession draws a base seed
        self.seeds.append(seed)
        self.states.want(self.config, seed)

    def open(self, number: int, participant: str | None, user_agent: str, options: dict,
             phase: float | None = None, handed: bool = False) -> None:  # fmt: skip
        from collector.web.endings import NOT_RECORDED
        from collector.web.screen import Screen

        conn = WorkerConnection(self, number, participant, user_agent, phase)
        if handed:
            try:
                conn.handed = HandedSocket(receive_socket(self.channel, number), self.timings)
            except (OSError, AttributeError) as exc:
                self.outgoing.append(("log", f"{conn.name}: its socket did not come: {exc}"))
                self.outgoing.append(("error", number, NOT_RECORDED))
                return
        if options.get("seed") is None and self.seeds:
            options = {**options, "seed": self.seeds.popleft()}  # its first game's state asked
        try:
            session = self.session_class.__new__(self.session_class)
            session.conn = conn
            session.__init__(
                self.host, **options, begin_attrs=conn.begin_attrs(),
                episode_attrs=conn.episode_attrs,
            )  # fmt: skip
        except InvadersError as exc:
            self.refuse(conn, str(exc))
            return
        except Exception as exc:  # a bug: this session is refused, the worker goes on
            self.outgoing.append(("log", f"{conn.name}: the session failed to start: {exc!r}"))
            self.refuse(conn, NOT_RECORDED)
            return
        conn.session, conn.screen = session, Screen(conn)
        self.sessions[number] = conn
        self.states.want(session.config, session.base_seed, urgent=True)  # its first game's

    def refuse(self, conn: WorkerConnection, text: str) -> None:
        """A session that did not start: its socket given back untouched, the front tells."""
        if conn.handed is not None:
            conn.handed.close()
        self.outgoing.append(("error", conn.number, text))

    def handed_sockets(self) -> list[HandedSocket]:
        conns = [*self.sessions.values(), *(c for c, _ in self.releasing.values())]
        return [c.handed for c in conns if c.handed is not None]

    def waiting(self, timeout: float) -> bool:
        """Whether the front has sent something, waiting up to ``timeout`` s for it: select's
        microseconds (a worker has few descriptors). Connection.poll waits in whole
        milliseconds rounded up, a frame late by up to 1 ms, and builds a selector each call
        (~25 us, several times a frame)."""
        maker = self.states.fileno()
        fds = [self.pipe_fd] if maker is None else [self.pipe_fd, maker]
        behind = [h for h in self.handed_sockets() if h.waiting]  # a slow client's rest
        ready, writable, _ = select.select(fds, behind, [], timeout)
        if maker is not None and maker in ready:
            self.states.receive()
        for handed in writable:
            handed.flush()
        return self.pipe_fd in ready

    def read(self, timeout: float) -> bool:
        """Take every message waiting (waiting up to ``timeout`` for the first); False once the
        front has gone."""
        try:
            if not self.waiting(timeout):
                return True
            while True:
                self.take(self.pipe.recv())
                if not self.waiting(0):
                    return True
        except (EOFError, OSError):
            return False

    # -- the tick -----------------------------------------------------------------------------
    def phase_start(self, new: WorkerConnection, period: float) -> float:
        """When a session's (re)started schedule begins: within one period from now, at the
        phase the front gave it (spread over every session of the server: the clock is the
        machine's), else in the middle of the largest gap between this worker's sessions'."""
        now = time.perf_counter()
        if new.phase is not None:
            target = new.phase * period
        else:
            target = widest_gap_middle(
                [c.session.pacer.due % period for c in self.sessions.values()
                 if c is not new and c.session is not None
                 and isinstance(c.session.pacer, TickPacer)], period,
            )  # fmt: skip
            if target is None:
                return now
        return now + (target - now % period) % period

    def tick(self) -> None:
        """Step every session whose frame is due (unthrottled: every session)."""
        now = time.perf_counter()
        for conn in list(self.sessions.values()):
            due = conn.session.pacer.due
            if self.fps is None or due <= now:
                self.step(conn, due)

    def next_due(self) -> float:
        return min(c.session.pacer.due for c in self.sessions.values())

    def step(self, conn: WorkerConnection, due: float) -> None:
        session = conn.session
        failure: str | None = None
        try:
            if conn.finaliser is not None:
                if conn.finaliser.is_alive():  # its file is being finished; the others play on
                    session.pacer.due = time.perf_counter() + FINALISER_POLL_S
                    return
                conn.finaliser = None
                if conn.finalise_error is not None:
                    raise conn.finalise_error
            if session.state != "done":
                frames = session.recorder.frames if session.recorder else 0
                session.step(self.inputs(conn))
                if session.recorder is not None:
                    self.host.count(frames_recorded=max(session.recorder.frames - frames, 0))
                if conn.finaliser is not None or session.state == "done":
                    return  # told at the next tick, once the file is finished
                if session.state == "game_over" and conn.next_asked != session.episode_index:
                    self.ask_next(conn)
                conn.screen.game_frame(session, due)
                conn.screen.texts(session, session.state)
                session.pace()  # a TickPacer: counts a late frame, never sleeps
                return
        except InvadersError as exc:  # a full disk: the sentence says what and where
            failure = str(exc)
        except Exception as exc:  # a bug ends this session, not the worker
            failure = f"the session failed: {exc!r}"
        self.finish(conn, failure)

    def inputs(self, conn: WorkerConnection) -> list[Any]:
        """The keys that came for a session; none yet while the game they may begin (on the
        start or game-over screen) waits for its start state, up to STATE_WAIT_S after it was
        asked for (then it is reset on the loop, counted)."""
        s = conn.session
        seed = s.base_seed + s.episode_index
        if (
            conn.keys
            and s.state in ("start", "game_over")
            and self.states.waiting(s.config, seed, STATE_WAIT_S)
        ):
            self.states.hurry(s.config, seed)
            return []
        return conn.drain_inputs()

    def ask_next(self, conn: WorkerConnection) -> None:
        """A game just ended: the next one's start state, made while its score shows (asked
        earlier, it would be made during play: CPU the games then want, for a game that may
        never come)."""
        s = conn.session
        conn.next_asked = s.episode_index
        if s.max_episodes is None or s.episode_index < s.max_episodes:
            self.states.want(s.config, s.base_seed + s.episode_index, urgent=True)

    def make_spare(self) -> None:
        """One spare emulator more, while no game is stepped (it takes ~0.2 s)."""
        try:
            self.spares.make_one(self.config)
        except Exception as exc:  # sessions make their own (and fail, told, if they must)
            self.spares_failed = True
            self.outgoing.append(("log", f"making a spare emulator failed: {exc!r}"))

    def start_counts(self) -> dict[str, int]:
        """The worker's start states and emulators, as the server's stats count them."""
        st, sp = self.states.counts, self.spares.counts
        return {
            "starts_restored": st["restored"], "starts_on_loop": st["blocking"],
            "states_refused": st["refused"], "emulators_reused": sp["spare"],
            "emulators_made_in_play": sp["made_in_play"], "emulators_made_idle": sp["made_idle"],
        }  # fmt: skip

    def summary_line(self) -> str:
        """The worker's start states and emulators, for the server's log (at its exit)."""
        st, sp = self.states.counts, self.spares.counts
        return (
            f"worker process {os.getpid()}: games started from a start state made off its "
            f"loop {st['restored']}, reset on its loop {st['blocking']} (their state had not "
            f"come), states refused {st['refused']}; emulators from the spares {sp['spare']}, made "
            f"for a game {sp['made_in_play']}, made while idle {sp['made_idle']}"
        )

    def finish(self, conn: WorkerConnection, failure: str | None) -> None:
        """As the thread of a session ends in :func:`collector.web.threaded.run_session`."""
        session = conn.session
        conn.inline = True
        try:
            session.close()
        except InvadersError as exc:
            failure = failure or str(exc)
        except Exception as exc:
            failure = failure or f"closing the session failed: {exc!r}"
        try:
            from collector.web.endings import end_play

            end_play(self.host, conn, session, failure)
        except Exception as exc:  # still the end of the session: the front settles it
            self.outgoing.append(("log", f"{conn.name}: telling its end failed: {exc!r}"))
        if conn.handed is not None:  # "done" once its last messages are written
            self.releasing[conn.number] = (conn, time.monotonic() + RELEASE_WAIT_S)
        else:
            self.outgoing.append(("done", conn.number))
        self.counts_due = 0.0  # every count told with the session's end
        del self.sessions[conn.number]

    def write_sockets(self) -> None:
        """Write what this tick queued for the handed sockets; give back (tell the front:
        "done") those of ended sessions once their last messages are written, or cut them
        (their client does not read) after RELEASE_WAIT_S."""
        for conn in self.sessions.values():
            if conn.handed is not None and conn.handed.waiting:
                conn.handed.flush()
        now = time.monotonic()
        for number, (conn, deadline) in list(self.releasing.items()):
            written = conn.handed.flush()
            if written or now >= deadline:
                self.take_sent(conn.handed)
                conn.handed.close()
                del self.releasing[number]
                self.outgoing.append(("done", number) if written else ("done", number, "cut"))

    def take_sent(self, handed: HandedSocket) -> None:
        counts, timings = handed.take_stats()
        self.host.count(**counts)
        for mine, its in zip(self.sent_timings, timings, strict=True):
            mine += its

    def flush(self) -> bool:
        # Frames recorded are told at most every COUNTS_EVERY_S (a message and the front's
        # lock each tick otherwise); any other count (a session saved or not) at once, and all
        # with a session's end.
        now = time.monotonic()
        if now >= self.counts_due:
            for handed in self.handed_sockets():
                self.take_sent(handed)
        if self.counts and (now >= self.counts_due or not self.counts.keys() <= PERIODIC_COUNTS):
            self.outgoing.append(("count", self.counts))
            if self.sent_timings[0]:
                self.outgoing.append(("timings", *self.sent_timings))
                self.sent_timings = ([], [], [])
            self.counts = {}
            self.counts_due = now + COUNTS_EVERY_S
        if not self.outgoing:
            return True
        batch, self.outgoing[:] = list(self.outgoing), []
        try:
            self.pipe.send(batch)
        except (BrokenPipeError, OSError):
            return False
        return True

    def run(self) -> None:
        front = True
        while True:
            if not self.sessions and not self.releasing:
                if self.exiting or not front:
                    break
                if self.states.pipe is not None and len(self.seeds) < self.seeds_ahead:
                    self.draw_seed()  # for the next session to come
                if not self.spares_failed and self.spares.short(self.config):
                    self.make_spare()  # no game to stall
                    front = self.read(0)
                else:
                    if not self.warm and not self.states.asked:
                        self.warm = True  # its emulators and its first games' starts are made
                        self.outgoing.append(("warm",))
                        front = self.flush()
                    front = front and self.read(IDLE_WAIT_S)  # woken by the front or maker
                continue
            # Until the earliest deadline, woken at once by a message from the front.
            if not self.sessions:  # only sockets being given back: their client is slow
                wait = FINALISER_POLL_S
            elif self.fps is None:
                wait = 0.0
            else:
                wait = max(self.next_due() - time.perf_counter(), 0.0)
            if front:
                front = self.read(wait)
            else:
                time.sleep(wait)
            if not front and not self.exiting:  # the front has gone: save every session
                self.exiting = True
                # Pages whose socket is this worker's hear it from here: saved, the study over.
                self.host.stopping = True
                for conn in self.sessions.values():
                    conn.session.request_stop()
            self.tick()
            self.write_sockets()
            if front:
                front = self.flush()
            else:
                self.outgoing.clear()
        self.counts_due = 0.0  # every count told
        self.outgoing += [("count", self.start_counts()), ("log", self.summary_line())]
        if front:
            self.flush()


def worker_main(pipe, study, out_dir: str, fps: float | None, allow_slow: bool,
                frame_level: int | None = None, seeds: int = SEEDS_AHEAD, channel: Any = None,
                timings: bool = True) -> None:  # fmt: skip
    """A worker process: ignores Ctrl-C and SIGTERM (its front stops it), runs its sessions."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # The tick thread shares the GIL with its sessions' journal writers: one holding it makes
    # the tick wait up to the switch interval (5 ms by default) for a frame due now.
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    start_states = os.environ.get(START_STATES_ENV, "1") != "0"
    if channel is not None:  # a socketpair's end (a Connection): the passed sockets' way
        channel = channel_socket(channel)
    worker = Worker(pipe, study, out_dir, fps, allow_slow, frame_level, start_states, seeds,
                    channel, timings)  # fmt: skip
    try:
        if not start_states:
            worker.make_spare()  # for the first session (with them, made already); more idle
        # What start-up made (modules, the emulator's tables) is never garbage: frozen, so that
        # a collection walks only what the sessions make (a full one took 73-85 ms, all late).
        gc.collect()
        gc.freeze()
        try:
            pipe.send([("ready",)])
        except OSError:
            return
        worker.run()
    finally:
        worker.states.close()
        worker.spares.close()
