"""Crash safety with a real SIGKILL of a real recording process, then `invaders recover`."""

import os
import signal
import subprocess
import sys
import time

import pytest

from collector.journal import journal_path, read_journal
from collector.recording import Recording

from .conftest import run_cli

FPS = 60  # paced like a person playing, so "one second" means 60 frames
EPISODE_FRAMES = 120


@pytest.mark.parametrize("kill_after", [0.45, 1.6])
def test_sigkill_loses_at_most_the_last_second(tmp_path, kill_after):
    out = tmp_path / "session.h5"
    child = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "collector.cli",
            "scripted",
            "random",
            "--episodes",
            "50",
            "--fps",
            str(FPS),
            "--max-frames",
            str(EPISODE_FRAMES),
            "--seed",
            "3",
            "--out",
            str(out),
        ],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        # Each finished episode prints a line; episode 002 starts the moment 001's line appears.
        for line in child.stderr:
            if line.startswith("episode 001"):
                break
        started = time.perf_counter()
        time.sleep(kill_after)
        elapsed = time.perf_counter() - started
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == -signal.SIGKILL
    assert not out.exists() and journal_path(out).exists()

    result = run_cli("recover", str(out))
    assert result.returncode == 0, result.stderr
    assert "3 episodes (1 interrupted" in result.stdout
    assert not journal_path(out).exists()
    with Recording(out) as rec:
        assert [ep.complete for ep in rec] == [True, True, False]
        assert [ep.length for ep in rec[:2]] == [EPISODE_FRAMES] * 2
        played = int(elapsed * FPS)  # frames episode 002 had reached, at least
        assert played - rec[2].length <= FPS
        assert rec[2].length <= played + 5
        assert rec.metadata["finalised"] == "recovered"
    verify = run_cli("replay", str(out), "--verify")
    assert verify.returncode == 0, verify.stdout + verify.stderr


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
