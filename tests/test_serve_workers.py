"""`invaders serve`'s worker processes (issue 33, item 4): sessions spread over the workers, a
worker that dies loses nothing silently (its page told in one sentence, its journal named in
the log and counted, ``recover`` makes it a verified file, a new worker takes its place), and
Ctrl-C to the whole process group saves every open session and leaves no process behind."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from collector.recording import Recording

from .conftest import run_cli
from .test_serve import DEADLINE_S, Participant, run, serving, study_file, wait_for

pytest.importorskip("aiohttp", reason="the server needs the extra 'web' (aiohttp)")

from collector.web.pool import WORKER_DIED_KEPT


def process_children() -> dict[int, list[tuple[int, bytes]]]:
    """Every live (not zombie) process's children: parent pid -> [(pid, command line)]."""
    children: dict[int, list[tuple[int, bytes]]] = {}
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            stat = (proc / "stat").read_text().rsplit(")", 1)[1].split()
            cmdline = (proc / "cmdline").read_bytes()
        except OSError:
            continue
        if stat[0] != "Z":
            children.setdefault(int(stat[1]), []).append((int(proc.name), cmdline))
    return children


def worker_pids(server_pid: int) -> list[int]:
    """The server's worker processes: the children of its forkserver (a child of the server
    running multiprocessing's forkserver), or, where workers are spawned, its own children
    running multiprocessing's spawn."""
    children = process_children()
    found = [pid for pid, cmdline in children.get(server_pid, []) if b"spawn_main" in cmdline]
    for pid, cmdline in children.get(server_pid, []):
        if b"multiprocessing.forkserver" in cmdline:
            found += [child for child, _ in children.get(pid, [])]
    return sorted(found)


def playing_until(frames: int, then):
    """Enter at the start; once ``frames`` game frames have arrived, ``then(p)`` once."""
    done = set()

    async def script(p: Participant):
        if p.state == "start" and "start" not in done:
            done.add("start")
            await p.press("Enter")
            await p.key("ArrowLeft")
        elif p.state == "playing" and p.frames >= frames and "then" not in done:
            done.add("then")
            then(p)

    return script


@pytest.mark.slow  # a server with two workers, three games, two replays: ~30 s on 2 cores
def test_a_dead_worker_is_told_counted_and_replaced_and_ctrl_c_saves_the_rest(tmp_path):
    study = study_file(tmp_path, "[play]\ngames = 1\nmax_episode_frames = 5000\n")
    with serving(tmp_path, study, "--workers", "2") as served:
        pids = wait_for(
            lambda: len(worker_pids(served.process.pid)) == 2 and worker_pids(served.process.pid),
            "two workers",
        )
        killed = {}

        def kill_its_worker(p: Participant):
            # Which worker runs it: the one whose session file's journal it holds open.
            journal = wait_for(
                lambda: list((tmp_path / "sessions").rglob("*.journal")), "a journal"
            )
            # By inode: the journal is created under a name of its own, then linked into place
            # (collector/journal.py), so the open file's path is not the journal's name.
            inode = journal[0].stat().st_ino
            for pid in pids:
                fds = Path(f"/proc/{pid}/fd")
                if any(fd.stat().st_ino == inode for fd in fds.iterdir() if fd.exists()):
                    killed["pid"] = pid
                    os.kill(pid, signal.SIGKILL)

        (first,) = run(
            (Participant(served.url, participant="W1"), playing_until(200, kill_its_worker))
        )
        assert first.end["outcome"] == "failed" and first.end["text"] == WORKER_DIED_KEPT
        assert first.end["summary"] == [WORKER_DIED_KEPT]
        replaced = wait_for(lambda: (w := worker_pids(served.process.pid)) and len(w) == 2
                            and killed["pid"] not in w and w, "a new worker")  # fmt: skip
        assert killed["pid"] not in replaced
        (journal,) = sorted((tmp_path / "sessions").rglob("*.journal"))
        log = wait_for(lambda: (text := served.log()) and str(journal) in text and text, "the log")
        assert "W1): NOT saved: its worker process ended" in log and "Traceback" not in log

        # Two more sessions play at once (one on each worker, the least busy first), then
        # Ctrl-C reaches the whole process group mid-game: both are saved, no process is left.
        def ctrl_c(p: Participant):
            if len(interrupt) == 1:
                os.killpg(served.process.pid, signal.SIGINT)
            interrupt.append(p.participant)

        interrupt: list[str] = []
        second, third = run(
            (Participant(served.url, participant="W2"), playing_until(60, ctrl_c)),
            (Participant(served.url, participant="W3"), playing_until(60, ctrl_c)),
        )
        served.process.wait(timeout=120)
        last_line = served.process.stdout.read().strip().splitlines()[-1]
    assert served.process.returncode == 1  # one session was not saved
    assert "2 saved, 1 session NOT saved" in last_line, last_line
    for p in (second, third):
        assert p.end["outcome"] == "saved" and p.end["stopping"] is True, p.end
        assert p.close_code == 1001
    saved = sorted((tmp_path / "sessions").rglob("*.h5"))
    assert [p.parent.name for p in saved] == ["W2", "W3"]
    r = run_cli("recover", str(journal))
    assert r.returncode == 0, r.stderr
    recovered = journal.with_name(journal.name.removesuffix(".journal"))
    with Recording(recovered) as rec:
        assert rec[0].length >= 64 and rec[0].attrs["client"] == "browser"
    for path in [*saved, recovered]:
        r = run_cli("replay", str(path), "--verify")
        assert r.returncode == 0, r.stdout + r.stderr


def test_workers_is_checked(tmp_path):
    r = run_cli("serve", "--out", str(tmp_path / "out"), "--workers", "-1")
    assert r.returncode != 0 and "--workers must be at least 0, not -1" in r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "out").exists()


class FakePipe:
    """The worker's end of its pipe, in this process: what it sends is kept."""

    def __init__(self):
        self.sent: list = []
        self.quiet, self.unused = os.pipe()  # what the worker waits on: nothing comes

    def send(self, batch) -> None:
        self.sent += batch

    def poll(self, timeout: float = 0) -> bool:
        return False

    def fileno(self) -> int:
        return self.quiet

    def close(self) -> None:
        os.close(self.quiet)
        os.close(self.unused)


def test_a_session_finished_on_its_thread_plays_no_frame_after_esc(tmp_path, monkeypatch):
    """Esc mid-game starts the file's finishing on a thread of the worker; the rest of that
    tick's step (a key after Esc, the frame it would play) must not touch the recording, and
    the ticks go on for the others meanwhile. The file holds exactly the frames played before
    Esc, and verifies."""
    from types import SimpleNamespace

    from collector.env import EnvConfig
    from collector.screens import KeyInput
    from collector.web import server as web
    from collector.web.recordings import SessionWriter
    from collector.web.study import Study
    from collector.web.workers import Worker

    from .test_serve_safety import verified

    study = Study(games=1, env=EnvConfig(max_episode_frames=5000))
    options = web.StudyServer(study, tmp_path).play_options(SimpleNamespace(participant="P01"))
    options["fps"] = None  # unthrottled: each tick one frame at once
    pipe = FakePipe()
    worker = Worker(pipe, study, str(tmp_path), None, True)
    worker.take(("open", 1, "P01", "test", options))
    conn = worker.sessions[1]
    conn.keys.append(KeyInput("Enter", True, ""))
    for _ in range(101):
        worker.tick()
    session = conn.session
    played = session.recorder.frames
    assert session.state == "playing" and played == 100

    slow_close, closing, go_on = SessionWriter.close, [], threading.Event()

    def close(self, **attrs):
        closing.append(True)
        assert go_on.wait(DEADLINE_S)  # held until the worker has ticked on meanwhile
        return slow_close(self, **attrs)

    monkeypatch.setattr(SessionWriter, "close", close)
    conn.keys += [KeyInput("Escape", True, ""), KeyInput("ArrowLeft", True, "")]
    worker.tick()
    ticks, deadline = 0, time.monotonic() + DEADLINE_S
    while conn.finaliser is not None and conn.finaliser.is_alive():
        assert time.monotonic() < deadline, "the file was not finished"
        worker.tick()
        ticks += 1
        if closing and ticks >= 10:
            go_on.set()
        time.sleep(0.01)  # a polling interval, not a wait for an outcome
    assert closing and ticks >= 10  # the file was finished while the worker ticked
    worker.tick()
    assert session.state == "summary" and session.writer.saved
    conn.keys.append(KeyInput("Space", True, " "))
    worker.tick()
    worker.tick()
    assert worker.sessions == {}
    worker.flush()
    ends = [json.loads(m[2]) for m in pipe.sent if m[0] == "out" and isinstance(m[2], str)]
    ends = [m for m in ends if m["t"] == "end"]
    assert [m["outcome"] for m in ends] == ["saved"] and ("done", 1) in pipe.sent
    (path,) = sorted(tmp_path.rglob("*.h5"))
    with Recording(path) as rec:
        assert rec[0].length == played
    assert verified(path)
    pipe.close()


def test_sigterm_to_the_group_leaves_the_workers_their_last_word(tmp_path):
    """SIGTERM to the server's whole process group (a service manager's stop) reaches the
    workers' forkserver too; it must outlive it, or the front takes the workers for dead
    (multiprocessing learns a forked worker's exit from its forkserver) and closes their pipes
    before they have said their last (each worker's count of its games' starts)."""
    study = study_file(tmp_path, "[play]\ngames = 1\n")
    with serving(tmp_path, study, "--workers", "2") as served:
        wait_for(lambda: len(worker_pids(served.process.pid)) == 2, "two workers")
        os.killpg(served.process.pid, signal.SIGTERM)
        served.process.wait(timeout=DEADLINE_S)
        log = served.log()
    assert served.process.returncode == 0, log
    assert log.count("games started from a start state made off its loop") == 2, log
