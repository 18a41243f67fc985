"""Crash safety with a real SIGKILL of a real recording process, then `invaders recover`."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from collector.errors import InvadersError
from collector.journal import journal_path, read_journal
from collector.recording import Recording
from collector.schema import CHUNK_FRAMES

from .conftest import run_cli

FPS = 60  # paced like a person playing, so "one second" means 60 frames
EPISODE_FRAMES = 120


def _journal_frames(journal: Path) -> list[int]:
    """Frames per episode that have reached the journal of a live session ([] before any)."""
    try:
        return [ep.length for ep in read_journal(journal).episodes]
    except InvadersError:  # not yet past its header
        return []


def _wait_for(condition, what: str, deadline_s: float = 120.0, child=None) -> None:
    deadline = time.monotonic() + deadline_s
    while not condition():
        assert child is None or child.poll() is None, f"the child ended before {what}"
        assert time.monotonic() < deadline, f"no {what} within {deadline_s:g} s"
        time.sleep(0.02)


def test_sigkill_of_the_cli_keeps_what_reached_the_journal(tmp_path, on_disk=2 * CHUNK_FRAMES):
    """`invaders scripted` killed mid-episode: `recover` rebuilds the finished episodes and the
    interrupted one up to at least what was on disk, and every episode replays exactly."""
    out = tmp_path / "session.h5"
    cmd = [sys.executable, "-m", "invaders", "scripted", "random", "--episodes", "50"]
    cmd += ["--fps", str(FPS), "--max-frames", str(EPISODE_FRAMES), "--seed", "3"]
    child = subprocess.Popen(
        [*cmd, "--out", str(out)], stderr=subprocess.DEVNULL, start_new_session=True
    )
    journal = journal_path(out)
    try:
        # Two finished episodes and the third under way, with `on_disk` of its frames written.
        _wait_for(
            lambda: (n := _journal_frames(journal))[2:] and n[2] >= on_disk,
            f"third episode with {on_disk} frames in the journal",
            child=child,
        )
        seen = _journal_frames(journal)
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=60)
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGKILL)
            child.wait()
    assert child.returncode == -signal.SIGKILL
    assert not out.exists() and journal.exists()

    result = run_cli("recover", str(out))
    assert result.returncode == 0, result.stderr
    assert "(1 interrupted" in result.stdout
    assert not journal.exists()
    with Recording(out) as rec:
        assert [ep.complete for ep in rec] == [True] * (len(rec) - 1) + [False]
        assert [ep.length for ep in rec[:2]] == [EPISODE_FRAMES] * 2
        assert rec[2].length >= seen[2] >= on_disk  # nothing that reached the disk is lost
        assert rec.metadata["finalised"] == "recovered"
    verify = run_cli("replay", str(out), "--verify")
    assert verify.returncode == 0, verify.stdout + verify.stderr


def _record_until_killed(path: str, played) -> None:
    """A paced recording session that counts, in shared memory, every frame it has recorded."""
    from collector.env import EnvConfig
    from collector.recorder import EpisodeRecorder, Pacer
    from collector.recording import RecordingWriter
    from collector.schema import make_header

    writer = RecordingWriter(
        Path(path), make_header(EnvConfig(max_episode_frames=100_000), "scripted:noop", "noop")
    )
    rec = EpisodeRecorder(writer)
    rec.begin(0)
    pacer = Pacer(FPS)
    while True:
        rec.step(0, 0, played.value / FPS)
        played.value += 1
        pacer.wait()


@pytest.mark.parametrize("kill_at", [20, 100])
def test_sigkill_loses_at_most_the_last_second(tmp_path, kill_at):
    """A real SIGKILL of a real recording process: against the exact count of frames it had
    recorded (kept in shared memory), the recovered episode lacks at most one second's worth."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    played = ctx.Value("q", 0, lock=False)
    out = tmp_path / "session.h5"
    child = ctx.Process(target=_record_until_killed, args=(str(out), played), daemon=True)
    child.start()
    try:
        _wait_for(lambda: played.value >= kill_at, f"{kill_at} frames recorded")
        os.kill(child.pid, signal.SIGKILL)
        child.join(60)
    finally:
        if child.is_alive():
            child.kill()
            child.join()
    assert child.exitcode == -signal.SIGKILL
    assert run_cli("recover", str(out)).returncode == 0
    with Recording(out) as rec:
        kept = rec[0].length
    assert 0 <= played.value - kept <= FPS, (played.value, kept)
    assert kept % CHUNK_FRAMES == 0  # whole blocks: what was written is whole


def test_a_torn_last_write_costs_only_that_record(tmp_path):
    """A crash mid-write leaves a partial record at the end of the journal."""
    from collector.env import EnvConfig
    from collector.recorder import EpisodeRecorder
    from collector.recording import RecordingWriter
    from collector.schema import make_header

    path = tmp_path / "torn.h5"
    writer = RecordingWriter(path, make_header(EnvConfig(), "scripted:noop", "noop"))
    rec = EpisodeRecorder(writer)
    rec.begin(0)
    for i in range(100):
        rec.step(0, 0, i / 60)
    writer.abandon()
    rec.close()
    j = journal_path(path)
    whole = read_journal(j)
    assert whole.episodes[0].length == 96  # three full 32-frame blocks; 4 frames were in memory
    j.write_bytes(j.read_bytes()[:-1000])
    torn = read_journal(j)
    assert torn.episodes[0].length == 64 and torn.damaged_bytes > 0
    result = run_cli("recover", str(j))
    assert result.returncode == 0 and "torn last write" in result.stdout
    with Recording(path) as r:
        assert r[0].length == 64 and not r[0].complete
    assert run_cli("replay", str(path)).returncode == 0


def test_recover_after_a_kill_between_rename_and_journal_delete(tmp_path, short_config):
    """The finished file is in place and the closed journal is still there: recover tidies up."""
    import shutil

    from collector.recorder import EpisodeRecorder
    from collector.recording import RecordingWriter, finalise
    from collector.schema import make_header

    out = tmp_path / "s.h5"
    w = RecordingWriter(out, make_header(short_config, "scripted:noop", "noop"))
    r = EpisodeRecorder(w)
    r.begin(0)
    terminated = truncated = False
    while not (terminated or truncated):
        _, terminated, truncated = r.step(0, 0, 0.0)
    r.end(terminated, truncated)
    r.close()
    w._journal.close()  # what RecordingWriter.close does first ...
    j = journal_path(out)
    shutil.copy(j, tmp_path / "journal.bak")
    finalise(j, out, overwrite=False, how="clean")  # ... then this, which deletes the journal
    shutil.copy(tmp_path / "journal.bak", j)  # as if killed just before that delete
    before = out.read_bytes()
    result = run_cli("recover", str(out))
    assert result.returncode == 0, result.stderr
    assert "closed cleanly" in result.stdout
    assert not j.exists() and out.read_bytes() == before
