import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

# pygame runs headless in every test (and in the CLI processes the tests start).
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

# A suite started in the background without job control (`pytest &` in a script) inherits
# SIGINT ignored, and so would every command it starts, which then never sees the Ctrl-C that
# the interruption tests send. A handler here is reset to the default in each child on exec.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

from collector.env import EnvConfig
from collector.scripted import record_scripted

# Short episodes keep the suite fast; truncation is part of what is recorded and replayed.
SHORT = EnvConfig(max_episode_frames=700)


@pytest.fixture(scope="session")
def short_config() -> EnvConfig:
    return SHORT


@pytest.fixture(scope="session")
def recording_path(tmp_path_factory) -> Path:
    """Two short shield_shoot episodes with frames (read-only: copy before changing)."""
    path = tmp_path_factory.mktemp("rec") / "shield_shoot.h5"
    record_scripted("shield_shoot", str(path), episodes=2, epsilon=0.1, seed=7, config=SHORT)
    return path


@pytest.fixture(scope="session")
def noframes_path(tmp_path_factory) -> Path:
    """The same session as ``recording_path`` recorded without frames."""
    path = tmp_path_factory.mktemp("rec") / "shield_shoot_noframes.h5"
    record_scripted(
        "shield_shoot", str(path), episodes=2, epsilon=0.1, seed=7, config=SHORT, store_frames=False
    )
    return path


def load_benchmark(name: str):
    """The script ``benchmarks/<name>.py`` as a module (its dataclasses need it registered)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        name, Path(__file__).parents[1] / "benchmarks" / f"{name}.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def run_cli(
    *args: str, cwd: Path | None = None, timeout: float = 120, env: dict | None = None
) -> subprocess.CompletedProcess:
    """Run ``invaders ARGS`` in a fresh process, as a user would (``env`` adds variables; a
    ``None`` value removes one)."""
    env = {**os.environ, "PYTHONWARNINGS": "ignore", **(env or {})}
    env = {k: v for k, v in env.items() if v is not None}
    return subprocess.run(
        [sys.executable, "-m", "invaders", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        env=env,
        timeout=timeout,
    )


def marked_env() -> dict[str, str]:
    """An environment variable that every process a test starts inherits, down to grandchildren
    (a viewer started by a wrapper script), so that :func:`processes_left` can find them."""
    import uuid

    return {"INVADERS_TEST_MARK": uuid.uuid4().hex}


def processes_left(env: dict[str, str], grace_s: float = 20.0) -> list[str]:
    """Command lines of running processes (not zombies) that carry ``env``'s mark, after waiting
    up to ``grace_s`` for them to go."""
    import time

    mark = f"INVADERS_TEST_MARK={env['INVADERS_TEST_MARK']}".encode()
    deadline = time.monotonic() + grace_s
    while True:
        left = []
        for proc in Path("/proc").glob("[0-9]*"):
            try:
                if mark in (proc / "environ").read_bytes().split(b"\0"):
                    state = (proc / "stat").read_text().rsplit(")", 1)[1].split()[0]
                    if state != "Z":
                        left.append((proc / "cmdline").read_bytes().replace(b"\0", b" ").decode())
            except OSError:
                continue
        if not left or time.monotonic() > deadline:
            return left
        time.sleep(0.2)


# -- a trained player identifier, shared by the identify tests (test_identify*.py) -------------
#: 600 agent steps an episode at most: 8 clips of 5 s (75 steps)
IDENTIFY_CONFIG = EnvConfig(max_episode_frames=2400)


def record_player(path: Path, player: str, epsilon: float, episodes: int, seed: int, config=None):
    """``episodes`` of shield_shoot at ``epsilon``, recorded as ``player`` (no frames)."""
    from collector.schema import make_header
    from collector.scripted import make_policy, record_policy

    config = config or IDENTIFY_CONFIG
    header = make_header(config, "scripted:test", player=player)
    policy = make_policy("shield_shoot", epsilon)
    record_policy(policy, str(path), header, episodes=episodes, seed=seed, store_frames=False)


@pytest.fixture(scope="session")
def identify_players(tmp_path_factory) -> Path:
    """Two scripted players who differ only in epsilon (0 and 0.3), 3 episodes each."""
    d = tmp_path_factory.mktemp("two-players")
    record_player(d / "steady.h5", "steady", 0.0, 3, seed=11)
    record_player(d / "noisy.h5", "noisy", 0.3, 3, seed=11)
    return d


@pytest.fixture(scope="session")
def trained_identifier(tmp_path_factory, identify_players) -> Path:
    """``identify train`` on ``identify_players`` (5-s clips, 150 updates): the run folder."""
    run = tmp_path_factory.mktemp("id") / "run"
    r = run_cli(
        "identify", "train", "--data", str(identify_players), "--out", str(run), "--device",
        "cpu", "--clip-seconds", "5", "--stride-seconds", "2.5", "--updates", "150", timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "held-out top-1" in r.stdout
    return run


def abandoned_session(
    path: Path, frames: int, episodes: int = 2, source: str = "scripted:test", player: str = "t"
) -> Path:
    """A session of random keys killed after ``episodes`` episodes of at most ``frames`` frames
    (the env config truncates them there), frames stored: returns the journal it left."""
    import numpy as np

    from collector.journal import journal_path
    from collector.recorder import EpisodeRecorder
    from collector.recording import RecordingWriter
    from collector.schema import make_header

    config = EnvConfig(max_episode_frames=frames)
    w = RecordingWriter(path, make_header(config, source, player), store_frames=True)
    rec = EpisodeRecorder(w)
    rng = np.random.default_rng(0)
    try:
        for e in range(episodes):
            rec.begin(e)
            done = False
            while not done:
                _, term, trunc = rec.step(int(rng.integers(0, 6)), 0, rec.frames / 60)
                done = term or trunc
            rec.end(term, trunc)
    finally:
        rec.close()
    w.abandon()
    return journal_path(path)
