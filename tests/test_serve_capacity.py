"""Capacity of ``invaders serve`` (issue 33, rounds 6 and 8): the address given once every
worker is warm; sessions spread over every worker, warm ones first, even those still starting;
served journals write in the background with their lag bounded and told; ``--frame-compression``
writes the same format at another zlib level."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np
import pytest

from collector.journal import BLOCK, MAGIC, JournalWriter, _records, encode_frames_chunk

from . import test_serve as ts
from .conftest import marked_env, processes_left, run_cli
from .test_serve_workers import FakePipe, process_children, worker_pids


def test_sessions_arriving_while_a_worker_starts_are_spread_over_every_worker():
    """A crowd that arrives with the server: one worker is ready, the other still starting.
    Every session used to go to the ready one (16 of 16 on one worker of two); now a starting
    worker takes its share (its messages wait in its pipe)."""
    from collector.web.pool import WorkerHandle, WorkerPool

    server = SimpleNamespace(play_options=lambda conn: {})
    pool = WorkerPool(server, 2)
    pipes = [SentPipe(), SentPipe()]
    pool.workers = [WorkerHandle(0, None, pipes[0], ready=True),
                    WorkerHandle(1, None, pipes[1], ready=False)]  # fmt: skip

    async def arrive() -> None:
        for number in range(16):
            conn = SimpleNamespace(
                number=number, participant=f"B{number:02d}", user_agent="", handoff=False
            )
            await pool.open(conn)

    asyncio.run(arrive())
    assert [len(w.sessions) for w in pool.workers] == [8, 8]
    assert [len(p.sent) for p in pipes] == [8, 8]  # an "open" each, waiting in its pipe
    assert all(msg[0] == "open" for p in pipes for msg in p.sent)


def test_sessions_frames_are_spread_over_the_period_across_every_worker():
    """The front gives each play session a phase of the 60 Hz period, the middle of the widest
    gap between all its sessions' (whichever worker plays them), freed when the session ends;
    a worker starts that session's schedule at that phase of the machine's clock."""
    from collector.web.pool import WorkerHandle, WorkerPool
    from collector.web.workers import Worker, WorkerConnection

    pool = WorkerPool(SimpleNamespace(play_options=lambda conn: {}), 2)
    pool.workers = [WorkerHandle(i, None, SentPipe(), ready=True, warm=True) for i in range(2)]

    async def arrive(numbers) -> None:
        for number in numbers:
            conn = SimpleNamespace(number=number, participant="B", user_agent="", handoff=False)
            conn.done = SimpleNamespace(done=lambda: True)  # settled already
            conn.deliver = lambda item: None
            await pool.open(conn)

    asyncio.run(arrive(range(4)))
    sent = {m[1]: m[5] for w in pool.workers for m in w.pipe.sent}
    assert sent == {0: 0.0, 1: 0.5, 2: 0.75, 3: 0.25}  # two workers, one spread
    pool._deliver(pool.workers[1], ("done", 1))  # session 1 ends: its phase is free
    asyncio.run(arrive([4]))
    assert pool.workers[1].pipe.sent[-1][5] == 0.5 and 1 not in pool.phases

    period = 1 / 60
    worker = SimpleNamespace(sessions={})
    conn = WorkerConnection(SimpleNamespace(), 7, "B", "", phase=0.25)
    for _ in range(3):
        start = Worker.phase_start(worker, conn, period)
        assert 0 <= start - time.perf_counter() <= period
        assert abs(start % period - 0.25 * period) < 1e-6


def test_the_address_waits_for_every_worker_to_be_warm_and_sessions_go_to_warm_ones_first():
    """A crowd arriving at once used to find workers still being made (the pool grew while it
    arrived: their emulators and first start states made on the cores its games needed). Now
    :meth:`WorkerPool.warm` returns only when every worker is warm (or gone), and a session
    goes to the least busy worker, a warm one before a cold one."""
    from collector.web.pool import WorkerHandle, WorkerPool

    pool = WorkerPool(SimpleNamespace(play_options=lambda conn: {}), 3)
    pool.workers = [WorkerHandle(i, None, SentPipe(), ready=True) for i in range(3)]
    pool.workers[2].gone = True  # a worker that died does not hold the address back

    async def scenario() -> list:
        waiting = asyncio.ensure_future(pool.warm(within=30))
        await asyncio.sleep(0.1)
        seen = [waiting.done()]  # nobody warm yet: still waiting
        pool._deliver(pool.workers[1], ("warm",))
        await asyncio.sleep(0.1)
        seen.append(waiting.done())  # one of two live workers warm: still waiting
        conn = SimpleNamespace(number=0, participant="B00", user_agent="", handoff=False)
        await pool.open(conn)  # meanwhile a participant comes: the warm worker takes it
        seen.append(conn.worker.index)
        pool._deliver(pool.workers[0], ("warm",))
        seen.append(await asyncio.wait_for(waiting, 5))  # how many are warm
        return seen

    assert asyncio.run(scenario()) == [False, False, 1, 2]

    cold = WorkerPool(SimpleNamespace(), 1)
    cold.workers = [WorkerHandle(0, None, SentPipe(), ready=True)]
    assert asyncio.run(cold.warm(within=0.2)) == 0  # never warm: given up after ``within``


def test_each_worker_draws_ahead_the_first_games_of_its_share_of_the_sessions():
    """A crowd of --max-sessions arriving at once finds every first game's start state made:
    each worker draws its share ahead (at least SEEDS_AHEAD, at most SEEDS_AHEAD_MAX)."""
    from collector.web.workers import SEEDS_AHEAD, SEEDS_AHEAD_MAX, seeds_ahead

    assert seeds_ahead(32, 8) == 4 and seeds_ahead(36, 8) == 5 and seeds_ahead(33, 8) == 5
    assert seeds_ahead(3, 3) == SEEDS_AHEAD == 2
    assert seeds_ahead(1000, 1) == SEEDS_AHEAD_MAX == 8


def test_a_worker_says_it_is_warm_once_its_spares_and_first_start_states_are_made(tmp_path):
    """A real worker (its maker forked, in this process's child): it tells the front "warm"
    after "ready", once it holds SPARES_IDLE spare emulators and every start state it asked
    for (its SEEDS_AHEAD sessions' first games) has come, and only once."""
    import multiprocessing

    from collector.start_states import SPARES_IDLE
    from collector.web.study import Study
    from collector.web.workers import SEEDS_AHEAD, Worker

    front, end = multiprocessing.Pipe(duplex=True)
    worker = Worker(end, Study(games=1), str(tmp_path), 60.0, True, start_states=True)
    thread = threading.Thread(target=worker.run, daemon=True)
    thread.start()
    got: list = []
    try:
        deadline = time.monotonic() + ts.DEADLINE_S
        while ("warm",) not in got and time.monotonic() < deadline:
            if front.poll(0.1):
                got += front.recv()
        assert ("warm",) in got, got
        assert len(worker.spares.spares) >= SPARES_IDLE
        assert len(worker.seeds) == SEEDS_AHEAD and not worker.states.asked
        assert all(worker.states.ready.get((worker.config.to_json(), s)) for s in worker.seeds)
        while front.poll(0.5):
            got += front.recv()
        assert got.count(("warm",)) == 1
    finally:
        front.close()  # the worker's front has gone: it ends
        thread.join(ts.DEADLINE_S)
        worker.states.close()
        worker.spares.close()
    assert not thread.is_alive()


def test_serve_says_its_address_once_every_worker_is_warm_and_a_first_game_waits_for_nothing(
    tmp_path,
):
    """The whole command: by default four workers a core (here --max-sessions 3: three), all
    started, each with its start-state maker, before the address is printed; the first
    participant's game then starts from a start state on a spare emulator (nothing made while
    it plays), as the stats file counts."""
    stats = tmp_path / "stats.json"
    flags = ("--max-sessions", "3", "--stats-file", str(stats))
    with ts.serving(tmp_path, ts.study_file(tmp_path, ts.PLAY_STUDY), *flags) as served:
        workers = worker_pids(served.process.pid)  # as the address was printed
        assert len(workers) == 3, workers
        children = process_children()
        assert all(children.get(pid) for pid in workers)  # each with its maker, forked already
        assert "starting 3 worker processes" in served.log()
        (p,) = ts.run((ts.Participant(served.url), ts.play_one_game()))
        assert p.end["summary"][-1] == "Saved"
        os.killpg(served.process.pid, signal.SIGINT)
        served.process.wait(timeout=60)
    counts = json.loads(stats.read_text())
    assert counts["starts_restored"] == 1 and counts["starts_on_loop"] == 0, counts
    assert counts["emulators_reused"] == 1 and counts["emulators_made_in_play"] == 0, counts


def test_ctrl_c_while_the_workers_warm_ends_the_server_cleanly_without_an_address(tmp_path):
    """Ctrl-C as the workers start (the address not yet given, on any machine but a very fast
    one): the exit line says nothing was lost, the exit status is 0, no traceback, and no
    process (worker, maker, forkserver) is left."""
    import subprocess
    import sys

    env = {**os.environ, **marked_env(), "PYTHONWARNINGS": "ignore"}
    child = subprocess.Popen(
        [sys.executable, "-m", "invaders", "serve", "--out", str(tmp_path / "out"), "--port",
         "0", "--max-sessions", "4"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ts.ROOT, env=env,
        start_new_session=True,
    )  # fmt: skip
    try:
        line = child.stderr.readline()  # said before the workers start
        assert "starting 4 worker processes" in line, line
        os.killpg(child.pid, signal.SIGINT)
        out, err = child.communicate(timeout=ts.DEADLINE_S)
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGKILL)
            child.wait()
    assert child.returncode == 0, err
    assert "every session is saved (0 saved)" in out, out
    assert "Traceback" not in err, err
    assert processes_left(env) == []


class SentPipe:
    """The front's end of a worker's pipe: each message sent is kept."""

    def __init__(self):
        self.sent: list[tuple] = []

    def send(self, msg: tuple) -> None:
        self.sent.append(msg)


def _idle_allowed() -> bool:
    """Whether this machine lets a thread make itself SCHED_IDLE (tried on a thread of its own)."""
    allowed: list[bool] = []

    def probe() -> None:
        try:
            os.sched_setscheduler(threading.get_native_id(), os.SCHED_IDLE, os.sched_param(0))
            allowed.append(True)
        except OSError:
            allowed.append(False)

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    return allowed[0]


def _thread_nice(native_id: int) -> int:
    stat = Path(f"/proc/self/task/{native_id}/stat").read_text()
    return int(stat.rsplit(")", 1)[1].split()[16])  # field 19: nice


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="per-thread nice is Linux's")
def test_a_background_journal_writes_at_a_lower_priority_and_its_lag_is_bounded_and_counted(
    tmp_path, monkeypatch
):
    """The writer thread runs at nice +BACKGROUND_NICE (this thread keeps its own); at most one
    record waits for it: the next put waits (counted in ``lagged``), and nothing is lost."""
    import collector.journal as journal

    held, taken = threading.Event(), threading.Event()
    real_write = journal.JournalWriter._write_record

    def slow_write(self, kind, payload):
        if kind == BLOCK and not held.is_set():
            taken.set()
            assert held.wait(ts.DEADLINE_S)
        return real_write(self, kind, payload)

    monkeypatch.setattr(journal.JournalWriter, "_write_record", slow_write)
    before = _thread_nice(threading.get_native_id())
    w = JournalWriter(tmp_path / "x.h5.journal", {"player": "P01"}, background=True)
    try:
        deadline = time.monotonic() + ts.DEADLINE_S
        niced = min(before + journal.BACKGROUND_NICE, 19)  # Linux's ceiling (a niced run)
        while _thread_nice(w._thread.native_id) != niced:
            assert time.monotonic() < deadline, "the writer thread was not niced"
            time.sleep(0.01)  # polling a condition
        assert _thread_nice(threading.get_native_id()) == before
        if _idle_allowed():  # a sandbox may refuse it: then the nice alone
            assert os.sched_getscheduler(w._thread.native_id) == os.SCHED_IDLE  # runs when idle
        assert os.sched_getscheduler(threading.get_native_id()) == os.SCHED_OTHER

        columns = {name: np.zeros((1, *shape), dtype=dtype)
                   for name, (dtype, shape) in journal.COLUMNS.items()}  # fmt: skip
        w.put_block(0, columns, [], None)  # taken by the writer, which is held
        assert taken.wait(ts.DEADLINE_S)
        w.put_json(journal.BEGIN, {"n": 1})  # waits in the queue (one may)
        assert w.lagged == 0
        third = threading.Thread(target=w.put_json, args=(journal.BEGIN, {"n": 2}))
        third.start()  # the queue is full: this put waits for the writer
        deadline = time.monotonic() + ts.DEADLINE_S
        while w.lagged != 1:
            assert time.monotonic() < deadline, "a put into a full queue was not counted"
            time.sleep(0.01)
        assert third.is_alive()
        held.set()
        third.join(ts.DEADLINE_S)
        assert not third.is_alive()
        w.flush()
        w.close()
    finally:
        held.set()
        w.release()
    data = (tmp_path / "x.h5.journal").read_bytes()
    kinds = [kind for _, kind, _ in _records(data, len(MAGIC))]
    assert kinds.count(BLOCK) == 1 and kinds.count(journal.BEGIN) == 2


def test_a_session_served_with_frame_compression_2_verifies_and_holds_level_2_chunks(tmp_path):
    """The worker's sessions write their frames at the server's level: the file's chunks are
    exactly zlib level 2 of the frames (not the default's; smaller than 1's; the same format),
    and it verifies."""
    from collector.env import EnvConfig
    from collector.recording import Recording
    from collector.screens import KeyInput
    from collector.web import server as web
    from collector.web.study import Study
    from collector.web.workers import Worker

    from .test_serve_safety import verified

    study = Study(games=1, env=EnvConfig(max_episode_frames=5000))
    options = web.StudyServer(study, tmp_path).play_options(SimpleNamespace(participant="P01"))
    options["fps"] = None  # unthrottled: each tick one frame
    pipe = FakePipe()
    try:
        worker = Worker(pipe, study, str(tmp_path), None, True, frame_level=2)
        worker.take(("open", 1, "P01", "test", options))
        conn = worker.sessions[1]
        conn.keys.append(KeyInput("Enter", True, ""))
        for _ in range(70):
            worker.tick()
        conn.keys.append(KeyInput("Escape", True, ""))
        deadline = time.monotonic() + ts.DEADLINE_S
        while 1 in worker.sessions and conn.session.state != "summary":
            assert time.monotonic() < deadline, "the file was not finished"
            worker.tick()
            time.sleep(0.01)  # polling a condition
        path = conn.session.writer.path
        assert conn.session.writer.saved
        # Had the game waited for its journal, its end says so in the log (one line).
        conn.session.writer._journal.lagged = 3
        conn.keys.append(KeyInput("Space", True, ""))
        while 1 in worker.sessions:
            assert time.monotonic() < deadline, "the session did not end"
            worker.tick()
        logs = [m[1] for m in worker.outgoing if m[0] == "log"]
        waited = "session 1 (play, P01): its game waited 3 times for its journal"
        assert any(line.startswith(waited) for line in logs), logs
    finally:
        pipe.close()
    assert verified(path)
    with Recording(path) as rec:
        frames = np.asarray(rec.episodes[0].frames[:32])
    with h5py.File(path, "r") as f:
        _, chunk = f["episodes/000/frames"].id.read_direct_chunk((0, 0, 0, 0))
        declared = f["episodes/000/frames"].compression_opts  # the file says what it holds
    assert declared == 2
    assert (
        chunk
        == encode_frames_chunk(frames, 2)
        != encode_frames_chunk(frames, web.SERVE_FRAME_LEVEL)
    )
    assert len(chunk) < len(encode_frames_chunk(frames, 1))


def test_frame_compression_is_checked(tmp_path):
    r = run_cli("serve", "--out", str(tmp_path / "out"), "--frame-compression", "0")
    assert r.returncode != 0 and "--frame-compression must be at least 1, not 0" in r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "out").exists()
