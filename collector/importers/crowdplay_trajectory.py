"""One CrowdPlay trajectory file (``<episode_id>.pickle[.gz|.bz2]``), as one agent's steps: the
screen before each step, its action, reward, done flag and RAM after it, lives where logged, and
who was in control of each agent (``user_type``); every field of every step checked."""

from __future__ import annotations

import bz2
import gzip
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from collector.env import ACTION_NAMES, RAM_SIZE, SCREEN_SHAPE
from collector.errors import InvadersError
from collector.importers.common import INT16
from collector.importers.crowdplay_pickle import PickledArray, describe_value, safe_load
from collector.inputs import open_regular_file

#: The trajectory file names the release uses, in the order its loader tries them.
SUFFIXES = (".pickle", ".pickle.gz", ".pickle.bz2")
#: An agent of a CrowdPlay game: the keys of a step's fields.
AGENT_NAME = re.compile(r"game_\d{1,3}>player_\d{1,3}")
#: A trajectory file as stored, and what it decompresses to: a step holds a 100,800-byte
#: screen, so 4 GiB is about 11 minutes of one game at 60 steps a second.
MAX_TRAJECTORY_FILE_BYTES = 4 << 30
MAX_TRAJECTORY_BYTES = 4 << 30
#: The most steps one trajectory may hold (about 4.6 hours at 60 steps a second).
MAX_STEPS = 1_000_000


@dataclass
class Trajectory:
    """One agent's view of a trajectory file: ``R`` steps."""

    path: Path
    agents: list[str]
    screens: list[np.ndarray]  # (210, 160, 3) uint8: the screen before each step
    actions: np.ndarray  # int64 (R,): index into the 6 actions
    rewards: np.ndarray  # int64 (R,)
    done: np.ndarray  # bool (R,)
    ram: np.ndarray  # uint8 (R, 128): after each step
    lives: np.ndarray | None  # int8 (R,): info["ale.lives"] after each step, where logged
    control: dict[str, np.ndarray]  # agent -> uint8 (R,) user_type (0 where none was given)


def find_trajectory(root: Path, episode_id: str) -> Path:
    for suffix in SUFFIXES:
        path = root / f"{episode_id}{suffix}"
        if os.path.lexists(path):
            return path
    raise InvadersError(
        f"{root} has no trajectory of episode {episode_id} ({episode_id}.pickle, .pickle.gz or "
        ".pickle.bz2)"
    )


def load_trajectory_file(path: Path) -> object:
    """The unpickled content of a trajectory file, through the bounded, restricted reader."""
    with open_regular_file(path, MAX_TRAJECTORY_FILE_BYTES) as fh:
        name = path.name
        try:
            if name.endswith(".gz"):
                raw = gzip.GzipFile(fileobj=fh, mode="rb")
            elif name.endswith(".bz2"):
                raw = bz2.BZ2File(fh, mode="rb")
            else:
                raw = fh
        except (OSError, ValueError) as exc:
            raise InvadersError(f"{path} is not a readable compressed file ({exc})") from None
        with raw:
            return safe_load(raw, str(path), MAX_TRAJECTORY_BYTES)


def _field(container: object, key: str, where: str, what: str) -> object:
    if not isinstance(container, dict):
        raise InvadersError(f"{where}: {what} is {describe_value(container)}, not a dict")
    if key not in container:
        raise InvadersError(f"{where}: {what} has no {key!r}")
    return container[key]


def _int(value: object, where: str, what: str, lo: int, hi: int) -> int:
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if type(value) is bool:
        value = int(value)
    if type(value) is not int or not lo <= value <= hi:
        raise InvadersError(
            f"{where}: {what} is {describe_value(value)}, not an integer {lo} to {hi}"
        )
    return value


def _screen(value: object, where: str) -> np.ndarray:
    arr = value.array if isinstance(value, PickledArray) else value
    if not isinstance(arr, np.ndarray) or arr.dtype != np.uint8 or arr.shape != SCREEN_SHAPE:
        raise InvadersError(
            f"{where}: the screen is {describe_value(arr)}, not a 210x160x3 uint8 Atari screen"
        )
    return arr


def _ram(value: object, where: str) -> np.ndarray:
    if isinstance(value, PickledArray):
        value = value.array
    if isinstance(value, np.ndarray):
        if (
            value.shape == (RAM_SIZE,)
            and value.dtype.kind in "ui"
            and value.min(initial=0) >= 0
            and value.max(initial=0) <= 255
        ):
            return value.astype(np.uint8)
    elif (
        isinstance(value, list | tuple)
        and len(value) == RAM_SIZE
        and all(type(b) is int and 0 <= b <= 255 for b in value)
    ):
        return np.array(value, dtype=np.uint8)
    raise InvadersError(f"{where}: RAM is {describe_value(value)}, not the emulator's 128 bytes")


class NoSuchAgent(Exception):
    """The trajectory has no step of the agent asked for (the message: the agents it has)."""


def read_trajectory(path: Path, agent: str) -> Trajectory:
    """``agent``'s steps of the trajectory file ``path``, each field checked; one sentence for
    anything that is not CrowdPlay's layout."""
    steps = load_trajectory_file(path)
    if not isinstance(steps, list):
        raise InvadersError(f"{path} holds {describe_value(steps)}, not CrowdPlay's list of steps")
    if not 1 <= len(steps) <= MAX_STEPS:
        raise InvadersError(f"{path} holds {len(steps):,} steps, not 1 to {MAX_STEPS:,}")
    first = _field(steps[0], "action", f"{path} step 0", "the step")
    if not isinstance(first, dict) or not first:
        raise InvadersError(f"{path} step 0: its actions are {describe_value(first)}, not a dict")
    agents = [a for a in first if isinstance(a, str) and AGENT_NAME.fullmatch(a)]
    if agent not in agents:
        raise NoSuchAgent(", ".join(agents) or "none")
    n = len(steps)
    screens: list[np.ndarray] = []
    actions = np.empty(n, np.int64)
    rewards = np.empty(n, np.int64)
    done = np.empty(n, bool)
    ram = np.empty((n, RAM_SIZE), np.uint8)
    lives = np.empty(n, np.int8)
    has_lives = True
    control = {a: np.zeros(n, np.uint8) for a in agents}
    for i, step in enumerate(steps):
        where = f"{path} step {i}"
        obs = _field(_field(step, "prev_obs", where, "the step"), agent, where, "prev_obs")
        screens.append(_screen(_field(obs, "image", where, f"prev_obs[{agent!r}]"), where))
        act = _field(_field(step, "action", where, "the step"), agent, where, "action")
        if isinstance(act, dict):
            act = _field(act, "game", where, f"action[{agent!r}]")
        actions[i] = _int(act, where, "the action", -(2**31), 2**31 - 1)
        if not 0 <= actions[i] < len(ACTION_NAMES):
            raise InvadersError(
                f"{where}: action {actions[i]} has no counterpart in this environment's "
                f"{len(ACTION_NAMES)} Space Invaders actions (CrowdPlay logs indices 0-5 of "
                "ALE's minimal set)"
            )
        reward = _field(_field(step, "reward", where, "the step"), agent, where, "reward")
        rewards[i] = _int(reward, where, "the reward", *INT16)
        flag = _field(_field(step, "done", where, "the step"), agent, where, "done")
        done[i] = bool(_int(flag, where, "done", 0, 1))
        info = _field(_field(step, "info", where, "the step"), agent, where, "info")
        ram[i] = _ram(_field(info, "RAM", where, f"info[{agent!r}]"), where)
        if has_lives and isinstance(info, dict) and "ale.lives" in info:
            lives[i] = _int(info["ale.lives"], where, "ale.lives", -1, 127)
        else:
            has_lives = False
        types = step.get("user_type", {})
        if not isinstance(types, dict):
            raise InvadersError(f"{where}: user_type is {describe_value(types)}, not a dict")
        for a in agents:
            kind = types.get(a)
            control[a][i] = 0 if kind is None else _int(kind, where, f"user_type of {a}", 0, 255)
    steps.clear()  # the screens are kept; everything else of the pickle can go
    return Trajectory(path, agents, screens, actions, rewards, done, ram,
                      lives if has_lives else None, control)  # fmt: skip
