"""Capacity of ``invaders serve`` (issue 33, round 6): sessions spread over every worker, even
those still starting; served journals write in the background with their lag bounded and told;
``--frame-compression`` writes the same format at another zlib level."""

from __future__ import annotations

import asyncio
import os
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np
import pytest

from collector.journal import BLOCK, MAGIC, JournalWriter, _records, encode_frames_chunk

from .conftest import run_cli
from .test_serve import DEADLINE_S
from .test_serve_workers import FakePipe


def test_sessions_arriving_while_a_worker_starts_are_spread_over_every_worker():
    """A crowd that arrives with the server: one worker is ready, the other still starting.
    Every session used to go to the ready one (16 of 16 on one worker of two); now a starting
    worker takes its share (its messages wait in its pipe)."""
    from collector.web.workers import WorkerHandle, WorkerPool

    server = SimpleNamespace(play_options=lambda conn: {})
    pool = WorkerPool(server, 2)
    pipes = [SentPipe(), SentPipe()]
    pool.workers = [WorkerHandle(0, None, pipes[0], ready=True),
                    WorkerHandle(1, None, pipes[1], ready=False)]  # fmt: skip

    async def arrive() -> None:
        for number in range(16):
            conn = SimpleNamespace(number=number, participant=f"B{number:02d}", user_agent="")
            await pool.open(conn)

    asyncio.run(arrive())
    assert [len(w.sessions) for w in pool.workers] == [8, 8]
    assert [len(p.sent) for p in pipes] == [8, 8]  # an "open" each, waiting in its pipe
    assert all(msg[0] == "open" for p in pipes for msg in p.sent)


def test_the_pool_grows_as_participants_arrive_up_to_its_limit():
    """With the default --workers, a worker is added whenever every worker has GROW_AT
    sessions, up to ``grow_to``; a few participants never start more than the first ones."""
    from collector.web.workers import GROW_AT, WorkerHandle, WorkerPool

    pool = WorkerPool(SimpleNamespace(play_options=lambda conn: {}), 2, grow_to=8)
    pool._start_one = lambda index: WorkerHandle(index, None, SentPipe(), ready=False)
    pool.workers = [pool._start_one(0), pool._start_one(1)]
    pool.workers[0].ready = True
    counts = []

    async def arrive(first: int, last: int) -> None:
        for number in range(first, last):
            conn = SimpleNamespace(number=number, participant=f"B{number:02d}", user_agent="")
            await pool.open(conn)
            counts.append(len(pool.workers))

    asyncio.run(arrive(0, 2 * GROW_AT))
    assert len(pool.workers) == 2  # 4 participants: the first two workers
    asyncio.run(arrive(2 * GROW_AT, 32))
    assert len(pool.workers) == 8 and counts[-1] == 8
    assert sorted(len(w.sessions) for w in pool.workers) == [4] * 8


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
            assert held.wait(DEADLINE_S)
        return real_write(self, kind, payload)

    monkeypatch.setattr(journal.JournalWriter, "_write_record", slow_write)
    before = _thread_nice(threading.get_native_id())
    w = JournalWriter(tmp_path / "x.h5.journal", {"player": "P01"}, background=True)
    try:
        deadline = time.monotonic() + DEADLINE_S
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
        assert taken.wait(DEADLINE_S)
        w.put_json(journal.BEGIN, {"n": 1})  # waits in the queue (one may)
        assert w.lagged == 0
        third = threading.Thread(target=w.put_json, args=(journal.BEGIN, {"n": 2}))
        third.start()  # the queue is full: this put waits for the writer
        deadline = time.monotonic() + DEADLINE_S
        while w.lagged != 1:
            assert time.monotonic() < deadline, "a put into a full queue was not counted"
            time.sleep(0.01)
        assert third.is_alive()
        held.set()
        third.join(DEADLINE_S)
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
        deadline = time.monotonic() + DEADLINE_S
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
