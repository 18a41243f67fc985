import os
import subprocess
import sys
from pathlib import Path

import pytest

# pygame runs headless in every test (and in the CLI processes the tests start).
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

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


def run_cli(
    *args: str, cwd: Path | None = None, timeout: float = 120, env: dict | None = None
) -> subprocess.CompletedProcess:
    """Run ``invaders ARGS`` in a fresh process, as a user would (``env`` adds variables)."""
    env = {**os.environ, "PYTHONWARNINGS": "ignore", **(env or {})}
    return subprocess.run(
        [sys.executable, "-m", "collector.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        env=env,
        timeout=timeout,
    )


def processes_naming(text: str) -> list[str]:
    """Command lines of the live processes whose command line contains ``text``."""
    found = []
    for pid in os.listdir("/proc"):
        if pid.isdigit() and int(pid) != os.getpid():
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if text in cmd:
                found.append(cmd)
    return found
