"""CrowdPlay's ``dataset.sqlite``: its episodes, each with its environment (game, task,
recruitment source), the users who played each agent, and its keyword data (unread until an
import keeps it). The file is read whole through the bounded reader into a read-only in-memory
database whose queries have a deadline; every value is checked before it is used."""

from __future__ import annotations

import collections
import re
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

from collector.errors import InvadersError
from collector.importers.crowdplay_pickle import describe_value, safe_loads
from collector.inputs import read_regular_file

DATABASE = "dataset.sqlite"
#: ``task_id`` -> (game, task, recruitment source), from ``dump_db/dump_db.py``: what the
#: environment's keyword data says, used where an environment lacks it.
TASK_DEFINITIONS: dict[str, tuple[str, str, str]] = {
    "space_invaders_2p_competitive_email": ("space_invaders_2p", "competitive", "email"),
    "space_invaders_2p_competitive_mturk": ("space_invaders_2p", "competitive", "mturk"),
    "space_invaders_2p_cooperative_email": ("space_invaders_2p", "cooperative", "email"),
    "space_invaders_2p_cooperative_mturk": ("space_invaders_2p", "cooperative", "mturk"),
    "spaceinvaders_cooperative_socialmedia": ("space_invaders_2p", "cooperative", "socialmedia"),
    "space_invaders_ai_competitive_email": ("space_invaders_ai", "competitive", "email"),
    "space_invaders_ai_competitive_mturk": ("space_invaders_ai", "competitive", "mturk"),
    "space_invaders_ai_competitive_socialmedia": ("space_invaders_ai", "competitive",
                                                  "socialmedia"),
    "space_invaders_ai_cooperative_email": ("space_invaders_ai", "cooperative", "email"),
    "space_invaders_ai_cooperative_mturk": ("space_invaders_ai", "cooperative", "mturk"),
    "space_invaders_ai_cooperative_socialmedia": ("space_invaders_ai", "cooperative",
                                                  "socialmedia"),
    "space_invaders_email": ("space_invaders", "plain", "email"),
    "space_invaders_insideout": ("space_invaders", "insideout", "mturk"),
    "space_invaders_insideout_activetime": ("space_invaders", "insideout_incentives", "mturk"),
    "space_invaders_insideout_allincentives": ("space_invaders", "insideout_incentives", "mturk"),
    "space_invaders_insideout_bonusonly": ("space_invaders", "insideout_incentives", "mturk"),
    "space_invaders_insideout_email": ("space_invaders", "insideout", "email"),
    "space_invaders_insideout_socialmedia": ("space_invaders", "insideout", "socialmedia"),
    "space_invaders_insideout_stricter": ("space_invaders", "insideout", "mturk"),
    "space_invaders_insideout_taskrequirement": ("space_invaders", "insideout_incentives", "mturk"),
    "space_invaders_insideout_timeonly": ("space_invaders", "insideout_incentives", "mturk"),
    "space_invaders_left": ("space_invaders", "left", "mturk"),
    "space_invaders_left_stricter": ("space_invaders", "left", "mturk"),
    "space_invaders_mturk": ("space_invaders", "plain", "mturk"),
    "space_invaders_outsidein": ("space_invaders", "outsidein", "mturk"),
    "space_invaders_outsidein_stricter": ("space_invaders", "outsidein", "mturk"),
    "space_invaders_right": ("space_invaders", "right", "mturk"),
    "space_invaders_right_stricter": ("space_invaders", "right", "mturk"),
    "space_invaders_rowbyrow": ("space_invaders", "rowbyrow", "mturk"),
    "space_invaders_rowbyrow_socialmedia": ("space_invaders", "rowbyrow", "socialmedia"),
    "space_invaders_rowbyrow_stricter": ("space_invaders", "rowbyrow", "mturk"),
    "space_invaders_socialmedia": ("space_invaders", "plain", "socialmedia"),
}  # fmt: skip
#: ``dataset.sqlite`` is read whole (the release's is tens of MB).
MAX_DATABASE_BYTES = 1 << 30
#: One pickled keyword value (a number, a string, a date).
MAX_KEYWORD_BYTES = 1 << 16
#: Reading the database may take this long before it is refused as damaged.
DATABASE_SECONDS = 30.0
#: An episode id names its trajectory file.
_EPISODE_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_\-]{0,127}")


@dataclass
class Environment:
    environment_id: str
    task_id: str
    game: str
    task: str
    recruitment: str
    keywords: dict[str, dict[str, object]]  # agent_id (or "all") -> key -> value


@dataclass
class Episode:
    episode_id: str
    environment: Environment
    #: agent_id -> permanent_user_ids of the users who played it
    users: dict[str, list[str]]
    keyword_rows: list[tuple[str, str, bytes]]  # (agent_id, key, pickled value), unread


@dataclass
class Database:
    path: Path
    episodes: list[Episode]


def _connect(path: Path) -> sqlite3.Connection:
    """``path`` read through the bounded reader, opened as a read-only in-memory database."""
    data = read_regular_file(path, MAX_DATABASE_BYTES)
    if not data.startswith(b"SQLite format 3\x00"):
        raise InvadersError(f"{path} is not an SQLite database")
    conn = sqlite3.connect(":memory:")
    try:
        conn.deserialize(data)
        conn.execute("PRAGMA query_only = ON")
    except sqlite3.Error as exc:
        conn.close()
        raise InvadersError(f"{path} is not a readable SQLite database ({exc})") from None
    deadline = time.monotonic() + DATABASE_SECONDS
    # a damaged or crafted file cannot keep a query running: abort past the deadline
    conn.set_progress_handler(lambda: int(time.monotonic() > deadline), 10_000)
    return conn


def _rows(conn: sqlite3.Connection, path: Path, table: str, columns: list[str]) -> list[tuple]:
    """Every row of ``table``'s ``columns``: text columns as str (at most 255 characters, as
    CrowdPlay's schema says), ``value`` as bytes."""
    names = ", ".join(f'"{c}"' for c in columns)
    try:
        rows = conn.execute(f'SELECT {names} FROM "{table}"').fetchall()
    except sqlite3.Error as exc:
        why = "it took too long to read" if "interrupt" in str(exc) else str(exc)
        raise InvadersError(f"{path} is not CrowdPlay's dataset.sqlite: {table}: {why}") from None
    for row in rows:
        for name, value in zip(columns, row, strict=True):
            if name == "value":
                ok = isinstance(value, bytes) and len(value) <= MAX_KEYWORD_BYTES
                want = f"a pickle of at most {MAX_KEYWORD_BYTES:,} bytes"
            else:
                ok = isinstance(value, str) and 0 < len(value) <= 255
                want = "a text of 1 to 255 characters"
            if not ok:
                raise InvadersError(
                    f"{path}: {table}.{name} is {describe_value(value)} in a row, not {want}"
                )
    return rows


def read_database(root: Path) -> Database:
    """The episodes of ``root/dataset.sqlite`` with their environments and users."""
    path = root / DATABASE
    if not path.exists():
        raise InvadersError(f"{root} is not a CrowdPlay dataset folder: it has no {DATABASE}")
    conn = _connect(path)
    try:
        envs = _rows(conn, path, "environments", ["environment_id", "task_id"])
        env_kw = _rows(conn, path, "environmentkeyworddata",
                       ["environment_id", "agent_id", "key", "value"])  # fmt: skip
        episodes = _rows(conn, path, "episodes", ["episode_id", "environment_id"])
        ep_kw = _rows(conn, path, "episodekeyworddata", ["episode_id", "agent_id", "key", "value"])
        users = _rows(conn, path, "users", ["user_id", "permanent_user_id", "task_id",
                                            "environment_id", "agent_id"])  # fmt: skip
    finally:
        conn.close()
    keywords: dict[str, dict[str, dict[str, object]]] = collections.defaultdict(
        lambda: collections.defaultdict(dict)
    )
    for env_id, agent_id, key, value in env_kw:
        if agent_id == "all" and key in ("game", "task", "source"):
            where = f"{path} environmentkeyworddata ({env_id}, {agent_id}, {key})"
            keywords[env_id][agent_id][key] = safe_loads(value, where)
    environments: dict[str, Environment] = {}
    for env_id, task_id in envs:
        kw = keywords.get(env_id, {}).get("all", {})
        game, task, recruitment = TASK_DEFINITIONS.get(task_id, ("", "", ""))
        values = [kw.get("game", game), kw.get("task", task), kw.get("source", recruitment)]
        for name, v in zip(("game", "task", "source"), values, strict=True):
            if not isinstance(v, str) or len(v) > 255:
                raise InvadersError(
                    f"{path}: environment {env_id}'s {name} is {describe_value(v)}, not a text"
                )
        environments[env_id] = Environment(env_id, task_id, *values, keywords={})
    players: dict[tuple[str, str], list[str]] = collections.defaultdict(list)
    for _user, permanent, _task, env_id, agent_id in users:
        if permanent not in players[(env_id, agent_id)]:
            players[(env_id, agent_id)].append(permanent)
    kw_rows: dict[str, list[tuple[str, str, bytes]]] = collections.defaultdict(list)
    for ep_id, agent_id, key, value in ep_kw:
        kw_rows[ep_id].append((agent_id, key, value))
    out = []
    for ep_id, env_id in sorted(episodes):
        env = environments.get(env_id)
        if env is None:
            raise InvadersError(f"{path}: episode {ep_id[:80]} names environment "
                                f"{env_id[:80]}, which the environments table lacks")  # fmt: skip
        if not _EPISODE_ID.fullmatch(ep_id):
            raise InvadersError(
                f"{path}: episode id {ep_id[:80]!r} is not a file name (letters, digits, _ or -)"
            )
        agents = {a: p for (e, a), p in players.items() if e == env_id}
        out.append(Episode(ep_id, env, agents, kw_rows.get(ep_id, [])))
    return Database(path, out)
