"""Damaged CrowdPlay datasets, by class, for ``benchmarks/fuzz.py``'s importer part (issue 36).

A base dataset (``tests.crowdplay_fixtures``: two 40-step games of a scripted player, one
``.pickle.gz`` and one ``.pickle.bz2``) is damaged by a seeded class: a damaged SQLite file,
truncated gz or bz2, changed pickle bytes, wrong shapes and types in the steps, huge arrays and
size claims, pickles that would call a function (a marker file shows whether anything ran),
FIFOs, decompression bombs. Each variant is imported with ``collector.importers.crowdplay``;
the outcome is ``clean error``, ``accepted`` (what was written reads back as the readers
require: :func:`tests.fuzzing.check_imported`) or ``wrongly accepted`` / ``traceback``.
"""

from __future__ import annotations

import bz2
import copy
import gzip
import os
import pickle
import shutil
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tests.crowdplay_fixtures import FixtureEpisode, database, play, steps, trajectory_name

AGENT = "game_0>player_0"
MARKER = "ran.marker"


@dataclass
class Base:
    episodes: list[FixtureEpisode]
    files: dict[str, bytes]  # file name -> bytes, as written


def make_base() -> Base:
    game = play("shield_shoot", 40, seed=5)
    other = play("move_to_shield", 40, seed=6)
    episodes = [
        FixtureEpisode("f1", "env1", "space_invaders_insideout", steps({AGENT: game}), "gz",
                       {AGENT: "1" * 40}),
        FixtureEpisode("f2", "env2", "space_invaders_mturk", steps({AGENT: other}), "bz2",
                       {AGENT: "2" * 40}),
    ]  # fmt: skip
    return Base(episodes, {})


def _write(episodes: list[FixtureEpisode], at: Path, raw: dict[str, bytes | None]) -> Path:
    """The dataset under ``at``; ``raw[name]`` replaces a file's bytes (``None``: a FIFO)."""
    from tests.crowdplay_fixtures import trajectory_bytes

    root = at / "crowdplay_atari-v0"
    root.mkdir(parents=True)
    database(episodes, root / "dataset.sqlite")
    for ep in episodes:
        (root / trajectory_name(ep)).write_bytes(trajectory_bytes(ep))
    for name, data in raw.items():
        path = root / name
        if path.exists():
            path.unlink()
        if data is None:
            os.mkfifo(path)
        else:
            path.write_bytes(data)
    return root


def _flip(data: bytes, rng: np.random.Generator, at_least: int = 0) -> bytes:
    out = bytearray(data)
    for _ in range(int(rng.integers(1, 8))):
        k = int(rng.integers(at_least, len(out)))
        out[k] ^= 1 << int(rng.integers(0, 8))
    return bytes(out)


def _pick(rng: np.random.Generator, n: int) -> int:
    return int(rng.integers(0, n))


def _damaged_sqlite(base, rng, episodes, raw, at) -> None:
    db = at / "db.sqlite"
    database(episodes, db)
    data = db.read_bytes()
    choice = _pick(rng, 4)
    if choice == 0:
        data = _flip(data, rng)
    elif choice == 1:
        data = data[: int(rng.integers(0, len(data)))]
    elif choice == 2:
        page = 4096 * _pick(rng, max(1, len(data) // 4096))
        data = data[:page] + bytes(4096) + data[page + 4096 :]
    else:  # values of the wrong type or size where CrowdPlay's schema has text and pickles
        import sqlite3

        with sqlite3.connect(db) as conn:
            edit = (
                "UPDATE episodes SET episode_id = x'00ff' WHERE episode_id = 'f1'",
                "UPDATE episodekeyworddata SET value = 'text'",
                "UPDATE environmentkeyworddata SET value = zeroblob(1 << 17)",
                "UPDATE users SET permanent_user_id = 12",
                "UPDATE episodes SET environment_id = 'nowhere'",
                "UPDATE episodes SET episode_id = '../../escape' WHERE episode_id = 'f2'",
                "DROP TABLE environments",
                "UPDATE environmentkeyworddata SET value = x'80049503'",
            )[_pick(rng, 8)]
            conn.execute(edit)
        data = db.read_bytes()
    db.unlink()
    raw["dataset.sqlite"] = data


def _compressed(ep: FixtureEpisode) -> bytes:
    from tests.crowdplay_fixtures import trajectory_bytes

    return trajectory_bytes(ep)


def _truncated(kind: str) -> Callable:
    def damage(base, rng, episodes, raw, at) -> None:
        ep = next(e for e in episodes if e.compression == kind)
        data = _compressed(ep)
        raw[trajectory_name(ep)] = data[: int(rng.integers(0, len(data)))]

    return damage


def _pickle_bytes(base, rng, episodes, raw, at) -> None:
    """Changed bytes in the pickle itself (recompressed, so the decompressor is happy)."""
    ep = episodes[_pick(rng, len(episodes))]
    data = pickle.dumps(ep.steps, protocol=int(rng.integers(2, 6)))
    ep.steps = _flip(data, rng)


def _image(step, value):
    step["prev_obs"] = {AGENT: {"image": value}}


WRONG = [
    lambda s, rng: _image(s, np.zeros((210, 160), np.uint8)),
    lambda s, rng: _image(s, np.zeros((210, 160, 3), np.float32)),
    lambda s, rng: _image(s, np.zeros((160, 210, 3), np.uint8)),
    lambda s, rng: _image(s, "not an image"),
    lambda s, rng: s["info"][AGENT].__setitem__("RAM", list(range(127))),
    lambda s, rng: s["info"][AGENT].__setitem__("RAM", [256] * 128),
    lambda s, rng: s["info"][AGENT].__setitem__("RAM", np.zeros(128, np.float64)),
    lambda s, rng: s["action"].__setitem__(AGENT, {"game": int(rng.integers(6, 1 << 40))}),
    lambda s, rng: s["action"].__setitem__(AGENT, {"game": -1}),
    lambda s, rng: s["action"].__setitem__(AGENT, {"game": 1.5}),
    lambda s, rng: s["reward"].__setitem__(AGENT, 10**30),
    lambda s, rng: s["reward"].__setitem__(AGENT, float("nan")),
    lambda s, rng: s["done"].__setitem__(AGENT, "yes"),
    lambda s, rng: s.pop(["prev_obs", "action", "reward", "done", "info"][_pick(rng, 5)]),
    lambda s, rng: s["user_type"].__setitem__(AGENT, "human"),
    lambda s, rng: s.__setitem__("action", [1, 2, 3]),
]


def _wrong_shapes(base, rng, episodes, raw, at) -> None:
    ep = episodes[_pick(rng, len(episodes))]
    trajectory = copy.deepcopy(ep.steps)
    for _ in range(int(rng.integers(1, 3))):
        step = trajectory[_pick(rng, len(trajectory))]
        WRONG[_pick(rng, len(WRONG))](step, rng)
    choice = _pick(rng, 6)
    if choice == 0:
        trajectory = {"steps": trajectory}
    elif choice == 1:
        trajectory = []
    ep.steps = trajectory


def _huge_arrays(base, rng, episodes, raw, at) -> None:
    """Arrays and items whose headers claim far more than the file holds."""
    ep = episodes[_pick(rng, len(episodes))]
    choice = _pick(rng, 5)
    if choice == 0:  # an array claiming a huge shape (its data stays small)
        small = pickle.dumps(np.zeros(10, np.uint8), protocol=2)
        side = struct.pack("<i", int(rng.integers(1 << 20, 1 << 31)))
        claim = small.replace(b"K\n\x85", b"J" + side + b"J" + side + b"\x86", 1)[2:-1]
        ep.steps = b"\x80\x02]q\x00(" + claim + b"e."
    elif choice == 1:  # BINBYTES8 / BYTEARRAY8 / FRAME claiming up to 2**62 bytes
        opcode = (b"\x8e", b"\x96", b"\x95")[_pick(rng, 3)]
        ep.steps = b"\x80\x05" + opcode + struct.pack("<Q", int(rng.integers(1 << 25, 1 << 62)))
    elif choice == 2:  # a real array larger than any screen
        big = np.zeros(int(rng.integers(2 << 20, 8 << 20)), np.uint8)
        ep.steps = [dict(ep.steps[0], prev_obs={AGENT: {"image": big}})]
    elif choice == 3:  # a memo index of 2**31 (the C unpickler would size its memo so)
        ep.steps = b"\x80\x02N" + b"r" + struct.pack("<I", 2**31 + _pick(rng, 1 << 20)) + b"."
    else:  # a flood of tiny objects
        ep.steps = b"\x80\x04]" + b"Na" * int(rng.integers(2_000_000, 4_000_000)) + b"."


class _Call:
    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def _hostile(base, rng, episodes, raw, at) -> None:
    """A pickle that would call something: it must be refused and the marker never made."""
    marker = str(at / "crowdplay_atari-v0" / MARKER)
    calls = [
        _Call(os.system, f"touch {marker}"),
        _Call(eval, f"open({marker!r}, 'w')"),
        _Call(exec, f"open({marker!r}, 'w')"),
        _Call(shutil.copyfile, "/etc/hostname", marker),
        _Call(np.save, marker, np.zeros(1)),
        _Call(__import__, "os"),
    ]
    call = calls[_pick(rng, len(calls))]
    ep = episodes[_pick(rng, len(episodes))]
    where = _pick(rng, 3)
    if where == 0:
        ep.steps = [call]
    elif where == 1:
        trajectory = list(ep.steps)
        trajectory[_pick(rng, len(trajectory))] = dict(trajectory[0], reward={AGENT: call})
        ep.steps = trajectory
    else:  # in a keyword value of the database
        import sqlite3

        db = at / "db.sqlite"
        database(episodes, db)
        with sqlite3.connect(db) as conn:
            conn.execute("UPDATE episodekeyworddata SET value = ?", (pickle.dumps(call),))
        raw["dataset.sqlite"] = db.read_bytes()
        db.unlink()


def _not_regular(base, rng, episodes, raw, at) -> None:
    names = ["dataset.sqlite", *(trajectory_name(e) for e in episodes)]
    raw[names[_pick(rng, len(names))]] = None


def _bomb(base, rng, episodes, raw, at) -> None:
    """A small file that decompresses to hundreds of MB."""
    ep = episodes[_pick(rng, len(episodes))]
    body = (b"\x00", b"N", b"\x80\x04]" + b"N" * 1000)[_pick(rng, 3)]
    size = int(rng.integers(50, 300)) << 20
    data = body + bytes(size)
    packed = gzip.compress(data, 9) if ep.compression == "gz" else bz2.compress(data, 9)
    raw[trajectory_name(ep)] = packed


CROWDPLAY_DAMAGE: dict[str, Callable] = {
    "damaged SQLite": _damaged_sqlite,
    "truncated gz": _truncated("gz"),
    "truncated bz2": _truncated("bz2"),
    "pickle bytes": _pickle_bytes,
    "wrong shapes and types": _wrong_shapes,
    "huge arrays and claims": _huge_arrays,
    "calls a function": _hostile,
    "not a regular file": _not_regular,
    "decompression bomb": _bomb,
}


def write_variant(base: Base, at: Path, damage: str, seed: int) -> Path:
    """A damaged copy of ``base`` under ``at``; the same (damage, seed), the same bytes."""
    rng = np.random.default_rng([seed, list(CROWDPLAY_DAMAGE).index(damage), 36])
    episodes = copy.deepcopy(base.episodes)
    raw: dict[str, bytes | None] = {}
    at.mkdir(parents=True, exist_ok=True)
    CROWDPLAY_DAMAGE[damage](base, rng, episodes, raw, at)
    return _write(episodes, at, raw)


def classify(root: Path, out: Path) -> tuple[str, str]:
    """``(outcome, detail)`` of importing ``root``; a marker file made means a call ran."""
    import contextlib
    import io

    from collector.errors import InvadersError
    from collector.importers.crowdplay import Options, import_dataset
    from tests.fuzzing import check_imported

    try:
        with contextlib.redirect_stdout(io.StringIO()):
            import_dataset(root, out, Options())
        outcome, detail = "accepted", ""
    except InvadersError as exc:
        outcome, detail = "clean error", str(exc)
    except Exception as exc:
        return "traceback", f"{type(exc).__name__}: {exc}"
    if (root / MARKER).exists():
        return "wrongly accepted", "a pickled call ran: the marker file exists"
    if outcome == "accepted":
        try:
            problem = check_imported(out)
        except InvadersError as exc:
            return "wrongly accepted", f"written but refused by the reader: {exc}"
        if problem:
            return "wrongly accepted", problem
    elif out.exists():
        # a refusal keeps the episodes imported before it (restartable), each complete
        left = [p.name for p in out.iterdir() if not p.name.endswith(".h5")]
        if left:
            return "wrongly accepted", f"refused, but {out} holds {sorted(left)[:3]}"
        if problem := check_imported(out):
            return "wrongly accepted", f"refused, and what it kept is wrong: {problem}"
    return outcome, detail
