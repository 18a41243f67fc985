"""Headless replay verifies recordings both ways and rebuilds frames."""

import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from collector.recording import Recording
from collector.replay import replay_episode

from .conftest import run_cli


def test_replay_verifies_an_untouched_recording(recording_path):
    result = run_cli("replay", str(recording_path), "--verify")
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 2 and all(" ok (" in line for line in lines)


def tamper(path, dst, mutate):
    shutil.copy(path, dst)
    with h5py.File(dst, "r+") as f:
        mutate(f["episodes/001"])
    return dst


def test_a_changed_action_is_caught_at_its_frame(recording_path, tmp_path):
    with Recording(recording_path) as rec:
        actions = rec[1].actions.copy()
    k = 200  # a decision frame: change the whole agent step (frames 200-203)
    new = (actions[k] + 3) % 6

    def change(g):
        a = g["actions"][()]
        a[k : k + 4] = new
        g["actions"][...] = a

    bad = tamper(recording_path, tmp_path / "t.h5", change)
    with Recording(bad) as rec:
        r0, r1 = replay_episode(rec[0]), replay_episode(rec[1])
    assert r0.ok
    assert not r1.ok and r1.divergence.frame == k  # RAM reflects the new input at once
    result = run_cli("replay", str(bad))
    assert result.returncode == 1
    assert "episode 001  seed 8" in result.stdout and f"diverged at frame {k}" in result.stdout
    assert "1 of 2 episodes diverged" in result.stderr


def test_an_action_changed_off_the_decision_beat_is_reported(recording_path, tmp_path):
    def change(g):
        a = g["actions"][()]
        a[301] = (a[301] + 1) % 6  # frame 301 is inside agent step 75
        g["actions"][...] = a

    bad = tamper(recording_path, tmp_path / "t.h5", change)
    with Recording(bad) as rec:
        r = replay_episode(rec[1])
    assert r.divergence.frame == 301 and "decision frame" in r.divergence.what


@pytest.mark.parametrize("field", ["rewards", "lives", "ram"])
def test_a_changed_observation_is_caught_at_its_frame(recording_path, tmp_path, field):
    def change(g):
        a = g[field][()]
        a[450] = a[450] + 1
        g[field][...] = a

    bad = tamper(recording_path, tmp_path / "t.h5", change)
    with Recording(bad) as rec:
        r = replay_episode(rec[1])
    assert r.divergence.frame == 450


def test_a_changed_screen_hash_is_caught(recording_path, tmp_path):
    def change(g):
        h = g["checkpoint_hashes"][()]
        h[3, 0] ^= 0xFF
        g["checkpoint_hashes"][...] = h

    bad = tamper(recording_path, tmp_path / "t.h5", change)
    with Recording(bad) as rec:
        frame = rec[1].checkpoints[3][0]
        r = replay_episode(rec[1])
    assert r.divergence.frame == frame and "screen" in r.divergence.what


def test_verify_compares_every_stored_frame(recording_path, tmp_path):
    def change(g):
        g["frames"][10, 100, 80] = [255, 0, 255]

    bad = tamper(recording_path, tmp_path / "t.h5", change)
    assert run_cli("replay", str(bad)).returncode == 0  # frames are a cache
    result = run_cli("replay", str(bad), "--verify")
    assert result.returncode == 1 and "diverged at frame 10" in result.stdout


def test_write_frames_rebuilds_a_no_frames_recording(recording_path, noframes_path, tmp_path):
    out = tmp_path / "rebuilt.h5"
    result = run_cli("replay", str(noframes_path), "--write-frames", str(out))
    assert result.returncode == 0, result.stderr
    with Recording(out) as rebuilt, Recording(recording_path) as original:
        assert rebuilt.has_frames and len(rebuilt) == len(original)
        for a, b in zip(rebuilt, original, strict=True):
            np.testing.assert_array_equal(a.frames[:], b.frames[:])
            np.testing.assert_array_equal(a.ram, b.ram)
            assert [i for i, _ in a.checkpoints] == [i for i, _ in b.checkpoints]
    assert run_cli("replay", str(out), "--verify").returncode == 0
    again = run_cli("replay", str(noframes_path), "--write-frames", str(out))
    assert again.returncode == 2 and "already exists" in again.stderr


def test_the_shipped_sample_replays_exactly():
    """Guards the sample (and this ale-py) : `invaders replay` must confirm it frame for frame."""
    samples = sorted((Path(__file__).parents[1] / "recordings" / "sample").glob("*.h5"))
    assert samples, "recordings/sample/ must hold a sample session"
    for path in samples:
        with Recording(path) as rec:
            assert rec.source.startswith("scripted:")
        result = run_cli("replay", str(path))
        assert result.returncode == 0, result.stdout + result.stderr
