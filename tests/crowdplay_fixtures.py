"""Small CrowdPlay Atari datasets in the release's exact layout, for tests, the fuzz run and the
docs: ``dataset.sqlite`` written with :mod:`sqlite3` in the schema CrowdPlay's SQLAlchemy models
create (keyword values pickled, as ``PickleType`` stores them), and one ``<episode_id>.pickle``
(``.gz``, ``.bz2``) per episode, a pickled list of steps shaped as CrowdPlay's ``EnvProcess``
appends them. The games are played by this project's scripted players in ale-py (frame skip 1,
no sticky actions, one step per frame, ALE's minimal action set), so screens and RAM are real.
"""

from __future__ import annotations

import bz2
import collections
import datetime as dt
import gzip
import pickle
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from collector.env import FrameStepper
from collector.importers.common import IMPORT_CONFIG
from collector.importers.crowdplay import DEFAULT_AGENT
from collector.importers.crowdplay_database import TASK_DEFINITIONS
from collector.scripted import make_policy

SECOND_AGENT = "game_0>player_1"

#: The tables as CrowdPlay's ``dataset.py`` models create them (``Base.metadata.create_all``).
SCHEMA = """
CREATE TABLE environments (
    environment_id VARCHAR(255) NOT NULL, task_id VARCHAR(255) NOT NULL,
    PRIMARY KEY (environment_id));
CREATE TABLE episodes (
    episode_id VARCHAR(255) NOT NULL, environment_id VARCHAR(255) NOT NULL,
    PRIMARY KEY (episode_id),
    FOREIGN KEY(environment_id) REFERENCES environments (environment_id));
CREATE TABLE environmentkeyworddata (
    environment_id VARCHAR(255) NOT NULL, agent_id VARCHAR(255) NOT NULL,
    "key" VARCHAR(255) NOT NULL, value BLOB NOT NULL,
    PRIMARY KEY (environment_id, agent_id, "key"),
    FOREIGN KEY(environment_id) REFERENCES environments (environment_id));
CREATE TABLE episodekeyworddata (
    episode_id VARCHAR(255) NOT NULL, agent_id VARCHAR(255) NOT NULL,
    "key" VARCHAR(255) NOT NULL, value BLOB NOT NULL,
    PRIMARY KEY (episode_id, agent_id, "key"),
    FOREIGN KEY(episode_id) REFERENCES episodes (episode_id));
CREATE TABLE users (
    user_id VARCHAR(255) NOT NULL, permanent_user_id VARCHAR(255) NOT NULL,
    task_id VARCHAR(255) NOT NULL, environment_id VARCHAR(255) NOT NULL,
    agent_id VARCHAR(255) NOT NULL, PRIMARY KEY (user_id),
    FOREIGN KEY(environment_id) REFERENCES environments (environment_id));
"""


@dataclass
class Played:
    """One game as ale-py played it, per frame: the screen before, the action, what followed."""

    screens: list[np.ndarray]
    actions: np.ndarray
    rewards: np.ndarray
    ram: np.ndarray  # (N, 128) after each frame
    lives: np.ndarray
    done: np.ndarray


def play(policy: str, frames: int, seed: int, epsilon: float = 0.1) -> Played:
    """``frames`` frames of a scripted player (deciding every 4 frames, as it does) from reset."""
    stepper = FrameStepper(IMPORT_CONFIG)
    try:
        stepper.reset(0)
        player = make_policy(policy, epsilon)
        player.reset()
        rng = np.random.default_rng(seed)
        screens, actions, rewards, ram, lives, done = [], [], [], [], [], []
        action = 0
        for t in range(frames):
            if t % 4 == 0:
                action = player.act(stepper.ram, stepper.lives, rng)
            screens.append(stepper.screen().copy())
            reward, terminated, _ = stepper.step(action)
            actions.append(action)
            rewards.append(reward)
            ram.append(stepper.ram.copy())
            lives.append(stepper.lives)
            done.append(terminated)
            if terminated:
                break
    finally:
        stepper.close()
    return Played(screens, np.array(actions), np.array(rewards), np.array(ram),
                  np.array(lives), np.array(done))  # fmt: skip


def steps(games: dict[str, Played], control: dict[str, np.ndarray] | None = None) -> list[dict]:
    """CrowdPlay's trajectory: one dict per step, keyed by agent, as ``EnvProcess`` appends it
    (``prev_obs`` an OrderedDict with the screen, RAM a list, rewards numpy integers).

    ``games[agent]`` gives each agent's actions; the screens, RAM and rewards are the first
    agent's game (the lab's emulator runs one player). ``control[agent]`` is its ``user_type``
    per step (1 human, 2 AI; all human by default)."""
    first = next(iter(games.values()))
    n = len(first.actions)
    agents = list(games)
    control = control or {}
    score = dict.fromkeys(agents, 0)
    out = []
    for i in range(n):
        for a in agents:
            score[a] += int(first.rewards[i])
        obs = collections.OrderedDict(image=first.screens[i])
        done = {a: bool(first.done[i]) for a in agents}
        done["__all__"] = bool(first.done[i])
        out.append(
            {
                "prev_obs": {a: obs for a in agents},
                "action": {a: {"game": int(games[a].actions[i])} for a in agents},
                "action_step_iter": {a: i for a in agents},
                "reward": {a: np.int64(first.rewards[i]) for a in agents},
                "done": done,
                "info": {
                    a: {"ale.lives": int(first.lives[i]), "RAM": first.ram[i].tolist()}
                    for a in agents
                },
                "step_iter": i + 1,
                "user_type": {a: int(control[a][i]) if a in control else 1 for a in agents},
                "task_callables": {
                    "Score": dict(score),
                    "Time played": {a: dt.timedelta(seconds=i // 60) for a in agents},
                },
                "episode_callables": {"Score": dict(score)},
            }
        )
    return out


@dataclass
class FixtureEpisode:
    episode_id: str
    environment_id: str
    task_id: str
    steps: list[dict] | bytes  # bytes: a trajectory file's content as it is
    compression: str = "gz"  # "gz", "bz2" or "" (a plain .pickle)
    #: agent -> permanent_user_id (no entry: no user row, e.g. an AI partner)
    users: dict[str, str] = field(default_factory=lambda: {DEFAULT_AGENT: "0" * 40})
    score: int | None = None


def trajectory_bytes(ep: FixtureEpisode) -> bytes:
    data = ep.steps if isinstance(ep.steps, bytes) else pickle.dumps(ep.steps)
    if ep.compression == "gz":
        return gzip.compress(data, compresslevel=1)
    if ep.compression == "bz2":
        return bz2.compress(data, compresslevel=1)
    return data


def trajectory_name(ep: FixtureEpisode) -> str:
    return f"{ep.episode_id}.pickle" + (f".{ep.compression}" if ep.compression else "")


def database(episodes: list[FixtureEpisode], path: Path) -> None:
    """``dataset.sqlite`` for ``episodes``, as ``dump_db.py`` fills it."""

    def blob(value) -> bytes:
        return pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)  # SQLAlchemy's PickleType

    conn = sqlite3.connect(path)
    try:
        conn.executescript(SCHEMA)
        envs = {}
        for ep in episodes:
            envs[ep.environment_id] = ep.task_id
            conn.execute("INSERT INTO episodes VALUES (?, ?)", (ep.episode_id, ep.environment_id))
            kw = [("all", "created_on", dt.datetime(2021, 6, 1, 12, 0))]
            n = len(ep.steps) if isinstance(ep.steps, list) else 0
            score = ep.score if ep.score is not None else 0
            for agent in ep.users:
                kw += [(agent, "Score", score), (agent, "Active playtime",
                                                  dt.timedelta(seconds=n // 60))]  # fmt: skip
            for agent, key, value in kw:
                conn.execute("INSERT INTO episodekeyworddata VALUES (?, ?, ?, ?)",
                             (ep.episode_id, agent, key, blob(value)))  # fmt: skip
            for k, (agent, permanent) in enumerate(ep.users.items()):
                conn.execute("INSERT OR IGNORE INTO users VALUES (?, ?, ?, ?, ?)",
                             (f"visit-{ep.environment_id}-{k}", permanent, ep.task_id,
                              ep.environment_id, agent))  # fmt: skip
        for env_id, task_id in envs.items():
            conn.execute("INSERT INTO environments VALUES (?, ?)", (env_id, task_id))
            game, task, source = TASK_DEFINITIONS.get(task_id, ("breakout", "plain", "mturk"))
            kw = {"game": game, "task": task, "source": source,
                  "created_on": dt.datetime(2021, 6, 1, 11, 0)}  # fmt: skip
            for key, value in kw.items():
                conn.execute("INSERT INTO environmentkeyworddata VALUES (?, ?, ?, ?)",
                             (env_id, "all", key, blob(value)))  # fmt: skip
        conn.commit()
    finally:
        conn.close()


def write_crowdplay(root: Path, episodes: list[FixtureEpisode]) -> Path:
    """The dataset folder ``root`` (created): the database and the trajectory files."""
    root.mkdir(parents=True, exist_ok=True)
    database(episodes, root / "dataset.sqlite")
    for ep in episodes:
        (root / trajectory_name(ep)).write_bytes(trajectory_bytes(ep))
    return root
