"""Damaged copies of a recording and of a journal, and what the public readers make of them.

Shared by ``tests/test_fuzz.py``, ``tests/test_journal_fuzz.py`` and ``benchmarks/fuzz.py``.
Every variant is made from a seed, so a failing one is reproduced by its (class, seed).

A recording variant is opened with :class:`Recording`, every per-frame array and derived view is
read, and every episode is replayed with ``check_frames=True``. The outcome is one of:

* ``clean error``: :class:`InvadersError` (one sentence) was raised;
* ``detected``: the replay reported a divergence or unreadable frames;
* ``accepted``: everything worked and what was read equals the undamaged file;
* ``undetectable``: everything worked; what differs is only metadata nothing reads (player,
  created, versions), a game seed the replay proves irrelevant (:data:`UNDETECTABLE`), or a
  decision interval loosened to a divisor of the recorded one (the data fit both);
* ``wrongly accepted``: everything worked but what was read differs from the undamaged file;
* ``traceback``: any other exception (a bug).
"""

from __future__ import annotations

import json
import os
import re
import select
import shutil
import signal
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from collector.env import SCREEN_SHAPE, EnvConfig
from collector.errors import InvadersError
from collector.journal import _RECORD, BEGIN, BLOCK, DISCARD, END, MAGIC, SESSION, _records
from collector.recording import FrameRecord, Recording, RecordingWriter, inspect_row, recover
from collector.replay import replay_episode
from collector.schema import COLUMNS, make_header

FUZZ_CONFIG = EnvConfig(max_episode_frames=200)
OUTCOMES = ("clean error", "detected", "accepted", "undetectable", "wrongly accepted", "traceback")


def make_base_recording(path: Path) -> Path:
    """Two 200-frame shield_shoot episodes with frames (small, so a variant replays fast)."""
    from collector.scripted import record_scripted

    record_scripted("shield_shoot", str(path), episodes=2, epsilon=0.1, seed=3, config=FUZZ_CONFIG)
    return path


# --------------------------------------------------------------------------------------------
# Reading a variant
# --------------------------------------------------------------------------------------------
def snapshot(rec: Recording) -> dict:
    """Everything the readers give, except frames (``--verify`` compares those)."""
    out = {"metadata": dict(rec.metadata), "episodes": []}
    for ep in rec:
        summary = inspect_row(ep)
        summary.pop("file")
        view = ep.agent_view()
        arrays = {name: np.array(getattr(ep, name)) for name in COLUMNS}
        arrays["reset_ram"] = np.array(ep.reset_ram)
        out["episodes"].append(
            {
                "attrs": dict(ep.attrs),
                "summary": summary,
                "arrays": arrays,
                "checkpoints": ep.checkpoints,
                "view": (view.actions, view.raw_rewards, view.rewards, view.dones),
            }
        )
    return out


def _same(a, b) -> bool:
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return (
            isinstance(b, list | tuple)
            and len(a) == len(b)
            and all(_same(x, y) for x, y in zip(a, b, strict=True))
        )
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b))
    return a == b or (a != a and b != b)  # NaN equals NaN here


def exercise(path: Path) -> tuple[dict, list]:
    """Open, read everything and replay with frame checks; returns (snapshot, replay results)."""
    with Recording(path) as rec:
        rec.check_rom()
        snap = snapshot(rec)
        results = [replay_episode(ep, check_frames=True) for ep in rec]
    return snap, results


def classify(path: Path, original: dict) -> tuple[str, str]:
    """``(outcome, detail)`` of reading the variant at ``path`` (see the module docstring)."""
    try:
        snap, results = exercise(path)
    except InvadersError as exc:
        return "clean error", str(exc)
    except Exception as exc:
        return "traceback", f"{type(exc).__name__}: {exc}"
    bad = [r for r in results if not r.ok]
    if bad:
        return "detected", bad[0].describe()
    if _same(snap, original):
        return "accepted", ""
    changed = _changes(snap, original)
    if all(UNDETECTABLE.match(p) or _looser_interval(p, snap, original) for p in changed):
        return "undetectable", ", ".join(changed)
    return "wrongly accepted", ", ".join(changed)


def _looser_interval(path: str, snap: dict, original: dict) -> bool:
    """An env_config whose only change is a decision interval dividing the recorded one: every
    trajectory recorded at interval k is also one at any divisor of k, so no check can object."""
    if path != "/metadata/env_config":
        return False
    new = json.loads(snap["metadata"]["env_config"])
    old = json.loads(original["metadata"]["env_config"])
    others = {k for k in old if old[k] != new.get(k)} | {k for k in new if k not in old}
    return (
        others == {"decision_interval"} and old["decision_interval"] % new["decision_interval"] == 0
    )


def _changes(a, b, where: str = "") -> list[str]:
    """Every path at which two snapshots differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b), key=str):
            if k not in a or k not in b:
                out.append(f"{where}/{k}")
            elif not _same(a[k], b[k]):
                out += _changes(a[k], b[k], f"{where}/{k}")
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [
            p
            for i, (x, y) in enumerate(zip(a, b, strict=True))
            if not _same(x, y)
            for p in _changes(x, y, f"{where}[{i}]")
        ]
    return [where or "?"]


#: What no check can see: root attributes that nothing reads (player, created, versions, or
#: such a key's name), the episode's start time, wall-clock ``time`` values that stay finite and
#: increasing (nothing derives from them), and the game seed, which
#: Space Invaders without sticky actions ignores (a replay with another seed is identical).
UNDETECTABLE = re.compile(
    r"^(/metadata/(?!(env_config|format|schema_version|source|has_frames|episode_count|rom_md5)$)"
    r"[^/]+"
    r"|/episodes\[\d+\]/(attrs|summary)/(seed|started|player)|/episodes\[\d+\]/arrays/time)$"
)


# --------------------------------------------------------------------------------------------
# Damage
# --------------------------------------------------------------------------------------------
def _flip(path: Path, rng: np.random.Generator) -> None:
    data = bytearray(path.read_bytes())
    for _ in range(int(rng.integers(1, 4))):
        i = int(rng.integers(0, len(data)))
        data[i] ^= 1 << int(rng.integers(0, 8))
    path.write_bytes(bytes(data))


def _raw_data_ranges(path: Path) -> list[tuple[int, int]]:
    """Byte ranges of dataset contents (chunks, contiguous data); the rest is HDF5 metadata."""
    spans: list[tuple[int, int]] = []

    def visit(_name, obj):
        if not isinstance(obj, h5py.Dataset):
            return
        if obj.chunks is None:
            off = obj.id.get_offset()
            if off is not None:
                spans.append((off, off + obj.id.get_storage_size()))
            return
        for i in range(obj.id.get_num_chunks()):
            info = obj.id.get_chunk_info(i)
            spans.append((info.byte_offset, info.byte_offset + info.size))

    with h5py.File(path, "r") as f:
        f.visititems(visit)
    return sorted(spans)


def _metadata_flip(path: Path, rng: np.random.Generator) -> None:
    spans = _raw_data_ranges(path)
    data = bytearray(path.read_bytes())
    raw = np.zeros(len(data), dtype=bool)
    for a, b in spans:
        raw[a:b] = True
    meta = np.flatnonzero(~raw)
    for _ in range(int(rng.integers(1, 4))):
        i = int(meta[int(rng.integers(0, len(meta)))])
        data[i] ^= 1 << int(rng.integers(0, 8))
    path.write_bytes(bytes(data))


def _truncate(path: Path, rng: np.random.Generator) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(rng.integers(0, len(data)))])


def _zero(path: Path, rng: np.random.Generator) -> None:
    data = bytearray(path.read_bytes())
    n = int(rng.integers(16, 4096))
    i = int(rng.integers(0, max(1, len(data) - n)))
    data[i : i + n] = bytes(min(n, len(data) - i))
    path.write_bytes(bytes(data))


def _pick_episode(f: h5py.File, rng: np.random.Generator) -> h5py.Group:
    names = sorted(f["episodes"])
    return f["episodes"][names[int(rng.integers(0, len(names)))]]


_PER_FRAME = (*COLUMNS, "frames")


def _replace(g: h5py.Group, name: str, data=None, **kw) -> None:
    del g[name]
    g.create_dataset(name, data=data, **kw)


def _dtype_edit(path: Path, rng: np.random.Generator) -> None:
    with h5py.File(path, "r+") as f:
        g = _pick_episode(f, rng)
        name = list(COLUMNS)[int(rng.integers(0, len(COLUMNS)))]
        arr = g[name][()]
        choice = int(rng.integers(0, 5))
        if choice == 0:
            new = arr.astype(np.float64) + 0.5
        elif choice == 1:
            new = arr.astype(np.int8) - 1 if arr.dtype.kind != "f" else arr.astype(np.float32)
        elif choice == 2:
            new = arr.astype(np.int64)
        elif choice == 3:
            new = arr.astype(np.uint16)
        else:
            new = arr.astype("S8") if arr.ndim == 1 else arr.astype(np.int32)
        _replace(g, name, new)


def _shape_edit(path: Path, rng: np.random.Generator) -> None:
    with h5py.File(path, "r+") as f:
        g = _pick_episode(f, rng)
        name = _PER_FRAME[int(rng.integers(0, len(_PER_FRAME)))]
        if name == "frames":
            arr = g[name][:, :, :159]
            _replace(g, name, arr, chunks=True, compression="gzip")
            return
        arr = g[name][()]
        choice = int(rng.integers(0, 4))
        if choice == 0:
            new = arr.reshape(len(arr), -1)[:, :1] if arr.ndim == 1 else arr[:, :127]
        elif choice == 1:
            new = arr[0]  # a scalar or one row
        elif choice == 2:
            new = arr.reshape(1, *arr.shape)
        else:
            new = np.stack([arr, arr], axis=-1)
        _replace(g, name, new)


def _length_edit(path: Path, rng: np.random.Generator) -> None:
    with h5py.File(path, "r+") as f:
        g = _pick_episode(f, rng)
        names = [*_PER_FRAME, "checkpoint_frames", "checkpoint_hashes", "reset_ram"]
        name = names[int(rng.integers(0, len(names)))]
        arr = g[name][()]
        k = int(rng.integers(1, 60))
        if rng.random() < 0.5:
            new = arr[:-k] if len(arr) > k else arr[:0]
        else:
            new = np.concatenate([arr, arr[: min(k, len(arr))]])
        _replace(g, name, new)


#: (text in the env_config JSON, what it becomes)
CONFIG_EDITS = [
    ('"frame_skip": 4', '"frame_skip": "4"'),
    ('"alien_reward": 1.0', '"alien_reward": "x"'),
    ('"alien_reward": 1.0', '"alien_reward": 2.0'),
    ('"max_episode_frames": 200', '"max_episode_frames": 1e30'),
    ('"noop_max": 0', '"noop_max": -1'),
    ('"screen_size": 84', '"screen_size": 1000000000'),
    ('"decision_interval": 4', '"decision_interval": 2'),
]


def _attr_edit(path: Path, rng: np.random.Generator) -> None:
    with h5py.File(path, "r+") as f:
        g = _pick_episode(f, rng)
        cfg = FUZZ_CONFIG.to_json()
        edits = [
            lambda: g.attrs.__setitem__("seed", -1),
            lambda: g.attrs.__setitem__("seed", np.array([3, 4])),
            lambda: g.attrs.__setitem__("seed", "three"),
            lambda: g.attrs.__setitem__("seed", int(g.attrs["seed"]) + 1),
            lambda: g.attrs.__setitem__("score", int(g.attrs["score"]) + 10),
            lambda: g.attrs.__setitem__("shaped_score", float(g.attrs["shaped_score"]) + 1),
            lambda: g.attrs.__setitem__("length", int(g.attrs["length"]) - 5),
            lambda: g.attrs.__setitem__("length", 10**12),
            lambda: g.attrs.__setitem__("agent_steps", 1),
            lambda: g.attrs.__setitem__("reset_lives", 9),
            lambda: g.attrs.__setitem__("terminated", not bool(g.attrs["terminated"])),
            lambda: g.attrs.__delitem__("complete"),
            *(
                lambda old=old, new=new: f.attrs.__setitem__("env_config", cfg.replace(old, new))
                for old, new in CONFIG_EDITS
            ),
            lambda: f.attrs.__setitem__("env_config", "{not json"),
            lambda: f.attrs.__setitem__("env_config", np.array([1, 2])),
            lambda: f.attrs.__setitem__("schema_version", "1"),
            lambda: f.attrs.__setitem__("has_frames", False),
            lambda: f.attrs.__setitem__("episode_count", 5),
            lambda: f.attrs.__delitem__("player"),
            lambda: f.attrs.__setitem__("rom_md5", "f" * 32),
            lambda: _episodes_as_dataset(f),
            lambda: g.__delitem__("frames"),
            lambda: f["episodes"].move(g.name.rsplit("/", 1)[-1], "abc"),
        ]
        edits[int(rng.integers(0, len(edits)))]()


def _episodes_as_dataset(f: h5py.File) -> None:
    del f["episodes"]
    f["episodes"] = np.arange(3)


def _huge_dims(path: Path, rng: np.random.Generator) -> None:
    with h5py.File(path, "r+") as f:
        g = _pick_episode(f, rng)
        name = _PER_FRAME[int(rng.integers(0, len(_PER_FRAME)))]
        dtype, shape = COLUMNS.get(name, (np.dtype("u1"), SCREEN_SHAPE))
        n = 10 ** int(rng.integers(9, 13))
        del g[name]
        g.create_dataset(name, shape=(n, *shape), dtype=dtype, chunks=(1024, *shape))
        if rng.random() < 0.5:
            g.attrs["length"] = n


DAMAGE: dict[str, Callable[[Path, np.random.Generator], None]] = {
    "byte flips": _flip,
    "metadata byte flips": _metadata_flip,
    "truncation": _truncate,
    "zeroed block": _zero,
    "dtype edit": _dtype_edit,
    "shape edit": _shape_edit,
    "length edit": _length_edit,
    "attribute edit": _attr_edit,
    "huge dimensions": _huge_dims,
}


def make_variant(base: Path, out: Path, damage: str, seed: int) -> Path:
    """A damaged copy of ``base`` at ``out``; the same (damage, seed) gives the same bytes."""
    shutil.copy(base, out)
    DAMAGE[damage](out, np.random.default_rng([seed, list(DAMAGE).index(damage)]))
    return out


# --------------------------------------------------------------------------------------------
# Journals
# --------------------------------------------------------------------------------------------
@dataclass
class JournalRecord:
    offset: int
    size: int  # header + payload bytes
    kind: int
    episode: int | None  # index of the kept episode it belongs to (None: session records)
    order: int  # position within that episode (0: begin, 1..: blocks, then end)


def make_base_journal(path: Path) -> Path:
    """An abandoned session: a discarded game, two complete episodes and one open one (3-5
    blocks each), with small low-entropy frames so a journal is ~100 KB."""
    rng = np.random.default_rng(0)
    header = make_header(EnvConfig(max_episode_frames=1000), "scripted:fuzz", "fuzz")
    w = RecordingWriter(path, header, store_frames=True)
    base = np.zeros(SCREEN_SHAPE, np.uint8)
    frame = 0
    for n, ending in ((40, "discard"), (100, "end"), (130, "end"), (90, "open")):
        w.begin_episode(int(rng.integers(0, 1000)), 3, np.arange(128, dtype=np.uint8), base)
        for i in range(n):
            screen = base.copy()
            screen[i % 210, :, frame % 3] = i % 251
            frame += 1
            w.add_frame(
                FrameRecord(
                    int(rng.integers(0, 6)),
                    int(rng.integers(0, 32)),
                    int(rng.choice([0, 0, 10, 30])),
                    3,
                    i + 1,
                    rng.integers(0, 256, 128).astype(np.uint8),
                    frame / 60,
                    screen,
                )
            )
        if ending == "discard":
            w.discard_episode()
        elif ending == "end":
            w.end_episode(False, True, screen)
    w.abandon()
    return Path(f"{path}.journal")


def journal_layout(journal: Path) -> list[JournalRecord]:
    """Every record of an undamaged journal, with the kept episode it belongs to."""
    data = journal.read_bytes()
    out: list[JournalRecord] = []
    episode, order, pending = None, 0, []
    for item in _records(data, len(MAGIC)):
        off, kind, payload = item
        size = _RECORD.size + len(payload)
        if kind == BEGIN:
            episode, order, pending = int(json.loads(payload)["index"]), 0, []
        rec = JournalRecord(off, size, kind, episode, order)
        order += 1
        if kind in (BEGIN, BLOCK, END):
            pending.append(rec)
            out.append(rec)
        else:
            if kind == DISCARD:  # discard: the game's records belong to no kept episode
                for r in pending:
                    r.episode = None
                rec.episode = None
            out.append(JournalRecord(off, size, kind, None, 0))
        if kind == END:
            episode = None
    return out


def damage_journal(data: bytes, rng: np.random.Generator) -> tuple[bytes, tuple[int, int], str]:
    """``(damaged bytes, damaged span [lo, hi) in the original, how)``: a flip, a zeroed or
    garbage run, a deletion or an insertion at a random offset."""
    how = ("flip", "zero", "garbage", "delete", "insert")[int(rng.integers(0, 5))]
    n = int(rng.integers(1, 600))
    i = int(rng.integers(0, len(data)))
    b = bytearray(data)
    if how == "flip":
        b[i] ^= 1 << int(rng.integers(0, 8))
        return bytes(b), (i, i + 1), how
    if how == "zero":
        b[i : i + n] = bytes(len(b[i : i + n]))
        return bytes(b), (i, i + n), how
    if how == "garbage":
        b[i : i + n] = rng.integers(0, 256, len(b[i : i + n])).astype(np.uint8).tobytes()
        return bytes(b), (i, i + n), how
    if how == "delete":
        del b[i : i + n]
        return bytes(b), (i, i + n), how
    b[i:i] = rng.integers(0, 256, n).astype(np.uint8).tobytes()
    return bytes(b), (i, i + 1), how


def expected_frames(layout: list[JournalRecord], span: tuple[int, int]) -> dict[int, int]:
    """Kept episode -> frames that must survive: every block up to the first damaged record of
    the episode, if its begin record is intact."""
    lo, hi = span

    def intact(r: JournalRecord) -> bool:
        return r.offset + r.size <= lo or r.offset >= hi

    out: dict[int, int] = {}
    dead: set[int] = set()
    for r in layout:
        if r.episode is None or r.episode in dead:
            continue
        if not intact(r):
            dead.add(r.episode)
            continue
        if r.kind == BEGIN:
            out[r.episode] = 0
        elif r.kind == BLOCK and r.episode in out:
            out[r.episode] += 1  # counted in blocks; converted by the caller
    return out


def check_recover(base_h5: Path, journal: Path, damaged: bytes, span, layout) -> str:
    """Recover ``damaged`` (written at ``journal``); returns '' or what was lost or wrong."""
    journal.write_bytes(damaged)
    out = Path(str(journal).removesuffix(".journal"))
    try:
        contents = recover(journal)
    except InvadersError as exc:
        if journal.read_bytes() != damaged:
            return f"refused ({exc}) but changed the journal"
        session = next(r for r in layout if r.kind == SESSION)
        if span[0] < session.offset + session.size:
            return ""  # the session header itself was hit: nothing can be built, nothing lost
        return f"refused: {exc}"
    except Exception as exc:
        return f"traceback {type(exc).__name__}: {exc}"
    with Recording(base_h5) as whole, Recording(out) as got:
        by_index = {ep.index: ep for ep in got}
        for index, blocks in expected_frames(layout, span).items():
            want = whole.episode(index)
            frames = min(blocks * 32, want.length)
            ep = by_index.get(index)
            if ep is None or ep.length < frames:
                return f"episode {index}: {frames} intact frames, recovered {ep and ep.length}"
            for name in COLUMNS:
                a, b = getattr(ep, name)[:frames], getattr(want, name)[:frames]
                if not np.array_equal(a, b):
                    return f"episode {index}: {name} differs"
            if frames and not np.array_equal(ep.frames[:frames], want.frames[:frames]):
                return f"episode {index}: frames differ"
    lossless = damaged == journal_bytes_of(base_h5)
    if not lossless and contents.kept_as is None and contents.skipped:
        return "skipped records but deleted the journal"
    if contents.kept_as is not None and contents.kept_as.read_bytes() != damaged:
        return "the kept journal differs from the damaged input"
    return ""


_BASE_JOURNALS: dict[Path, bytes] = {}


def journal_bytes_of(base_h5: Path) -> bytes:
    return _BASE_JOURNALS.get(base_h5, b"")


def prepare_journal_base(folder: Path) -> tuple[Path, bytes, list[JournalRecord]]:
    """``(reference .h5 recovered from the undamaged journal, journal bytes, its layout)``."""
    journal = make_base_journal(folder / "base.h5")
    data = journal.read_bytes()
    layout = journal_layout(journal)
    ref = folder / "reference.h5"
    shutil.copy(journal, folder / "reference.h5.journal")
    recover(folder / "reference.h5.journal")
    _BASE_JOURNALS[ref] = data
    journal.unlink()
    return ref, data, layout


# --------------------------------------------------------------------------------------------
# Importers: small public datasets in their published layouts, damaged by class
# --------------------------------------------------------------------------------------------
#: A variant's file that is a FIFO (folder layouts only).
FIFO = None
IMPORT_LAYOUTS = ("agc folder", "atari-head zip", "atari-head folder")
_HEAD_TRIAL = "101_S1_1_x"
_HEAD_TEXT = f"spaceinvaders/{_HEAD_TRIAL}.txt"
_HEAD_TAR = f"spaceinvaders/{_HEAD_TRIAL}.tar.bz2"
_AGC_TEXT = "trajectories/spaceinvaders/1.txt"


@dataclass
class Dataset:
    """A dataset as named files (``FIFO`` marks a FIFO); an Atari-HEAD trial's archive is kept
    as its members (``tar``) unless a class damages its bytes (``tar_raw``)."""

    layout: str
    files: dict[str, bytes | None]
    tar: dict[str, bytes] | None = None
    tar_raw: bytes | None = None
    stored: bool = False  # zip members uncompressed (so a changed byte is a CRC failure)

    @property
    def text_name(self) -> str:
        return _AGC_TEXT if self.layout == "agc folder" else _HEAD_TEXT

    def screens(self) -> list[str]:
        if self.tar is not None:
            return sorted(self.tar)
        return sorted(n for n in self.files if n.endswith(".png"))

    def get_screen(self, name: str) -> bytes | None:
        return self.tar[name] if self.tar is not None else self.files[name]

    def set_screen(self, name: str, data: bytes) -> None:
        (self.tar if self.tar is not None else self.files)[name] = data


def make_import_bases(folder: Path) -> dict[str, Dataset]:
    """One small dataset per layout: an AGC trajectory of 40 rows, an Atari-HEAD trial of two
    episodes (30 and 12 rows), all made from real ale-py screens."""
    import io
    import tarfile
    import zipfile

    from tests.human_fixtures import write_agc, write_atari_head_zip

    root = folder / "agc" / "atari_v1"
    write_agc(root, {"1": 40})
    agc_files = {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}
    zpath = folder / "head.zip"
    write_atari_head_zip(zpath, {_HEAD_TRIAL: [30, 12]})
    with zipfile.ZipFile(zpath) as zf:
        files = {n: zf.read(n) for n in zf.namelist()}
    with tarfile.open(fileobj=io.BytesIO(files.pop(_HEAD_TAR)), mode="r:*") as tar:
        members = {m.name: tar.extractfile(m).read() for m in tar if m.isfile()}
    return {
        "agc folder": Dataset("agc folder", agc_files),
        "atari-head zip": Dataset("atari-head zip", dict(files), dict(members)),
        "atari-head folder": Dataset("atari-head folder", dict(files), dict(members)),
    }


def _tar_bz2(members: dict[str, bytes]) -> bytes:
    import io
    import tarfile

    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:bz2") as tar:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return buf.getvalue()


def write_dataset(ds: Dataset, at: Path) -> Path:
    """Materialise ``ds`` under ``at``; returns the path the importer is given."""
    import zipfile

    files = dict(ds.files)
    if ds.layout != "agc folder":
        files[_HEAD_TAR] = ds.tar_raw if ds.tar_raw is not None else _tar_bz2(ds.tar or {})
    if ds.layout == "atari-head zip":
        at.mkdir(parents=True, exist_ok=True)
        path = at / "spaceinvaders.zip"
        how = zipfile.ZIP_STORED if ds.stored else zipfile.ZIP_DEFLATED
        with zipfile.ZipFile(path, "w", how) as zf:
            for name, data in files.items():
                zf.writestr(name, data or b"")
        return path
    root = at / "atari_v1" if ds.layout == "agc folder" else at / "unpacked"
    for name, data in files.items():
        p = root / name
        p.parent.mkdir(parents=True, exist_ok=True)
        if data is FIFO:
            os.mkfifo(p)
        else:
            p.write_bytes(data)
    return root


def _rows(ds: Dataset) -> list[str]:
    return ds.files[ds.text_name].decode().split("\n")


def _set_rows(ds: Dataset, lines: list[str]) -> None:
    ds.files[ds.text_name] = "\n".join(lines).encode()


#: What a number in a source row becomes: too large for any column, or not a finite number.
HUGE_NUMBERS = ("1" + "0" * 30, "-" + "1" + "0" * 30, str(2**40), str(2**63), "1e39", "nan",
                "inf", "-1", "99999999999")  # fmt: skip


def _number_out_of_range(ds: Dataset, rng: np.random.Generator) -> None:
    lines = _rows(ds)
    first = 2 if ds.layout == "agc folder" else 1
    i = int(rng.integers(first, len(lines) - 1))
    fields = lines[i].split(",")
    j = int(rng.integers(0, len(fields)))
    value = HUGE_NUMBERS[int(rng.integers(0, len(HUGE_NUMBERS)))]
    if ds.layout != "agc folder" and j == 0:
        value = f"XY_10100_{value}"
    fields[j] = value
    lines[i] = ",".join(fields)
    _set_rows(ds, lines)


def _row_edit(ds: Dataset, rng: np.random.Generator) -> None:
    lines = _rows(ds)
    i = int(rng.integers(0, len(lines) - 1))
    choice = int(rng.integers(0, 6))
    if choice == 0:
        lines[i] = lines[i].rsplit(",", 1)[0]  # a field fewer
    elif choice == 1:
        lines[i] += ",7"  # a field more (Atari-HEAD: an odd gaze list)
    elif choice == 2:
        lines[i] = lines[i].replace("0", "zero", 1)
    elif choice == 3:
        lines.insert(i, "\x00\xff garbage ,,,")
    elif choice == 4:
        lines = lines[: i + 1]
        lines[-1] = lines[-1][: len(lines[-1]) // 2]  # cut mid-line
    else:
        del lines[i]  # a row (or the header) missing
    _set_rows(ds, lines)


def _text_bytes(ds: Dataset, rng: np.random.Generator) -> None:
    data = bytearray(ds.files[ds.text_name])
    for _ in range(int(rng.integers(1, 6))):
        k = int(rng.integers(0, len(data)))
        data[k] = int(rng.integers(0, 256))
    ds.files[ds.text_name] = bytes(data)


def png_header(width: int, height: int, depth: int = 8, colour: int = 2) -> bytes:
    """A PNG's signature, IHDR and IEND only: what a size check reads."""
    import struct
    import zlib

    def chunk(kind: bytes, body: bytes) -> bytes:
        crc = struct.pack(">I", zlib.crc32(kind + body))
        return struct.pack(">I", len(body)) + kind + body + crc

    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b"")


def _png_damage(ds: Dataset, rng: np.random.Generator) -> None:
    import cv2

    screens = ds.screens()
    name = screens[int(rng.integers(0, len(screens)))]
    png = ds.get_screen(name)
    choice = int(rng.integers(0, 8))
    if choice == 0:
        new = b""
    elif choice == 1:
        new = png[: int(rng.integers(8, len(png)))]
    elif choice == 2:
        b = bytearray(png)
        for _ in range(int(rng.integers(1, 4))):
            b[int(rng.integers(8, len(b)))] ^= 1 << int(rng.integers(0, 8))
        new = bytes(b)
    elif choice == 3:
        side = (30000, 40000, 2**31 - 1)[int(rng.integers(0, 3))]
        new = png_header(side, side)
    elif choice == 4:
        new = png_header(160, 210, depth=16)
    elif choice == 5:  # a real PNG, one pixel wider than a screen
        new = cv2.imencode(".png", np.zeros((210, 161, 3), np.uint8))[1].tobytes()
    elif choice == 6:
        new = cv2.imencode(".jpg", np.zeros((210, 160, 3), np.uint8))[1].tobytes()
    else:
        new = png + b"\x00" * (2 << 20)  # a valid screen padded past any PNG's size
    ds.set_screen(name, new)


def _missing_screen(ds: Dataset, rng: np.random.Generator) -> None:
    screens = ds.screens()
    name = screens[int(rng.integers(1, len(screens)))]
    if ds.tar is not None:
        ds.tar.pop(name)
    else:
        ds.files.pop(name)


def _not_a_regular_file(ds: Dataset, rng: np.random.Generator) -> None:
    """A FIFO where a screen, the text or the archive is (folder layouts)."""
    choice = int(rng.integers(0, 3))
    if choice == 0 or ds.layout == "atari-head zip":
        if ds.layout == "agc folder":
            screens = ds.screens()
            ds.files[screens[int(rng.integers(0, len(screens)))]] = FIFO
            return
        choice = 1
    if choice == 1 or ds.layout == "agc folder":
        ds.files[ds.text_name] = FIFO
    else:
        ds.tar_raw = b""  # replaced by a FIFO when written
        ds.files[_HEAD_TAR + ".fifo"] = FIFO


def _archive_damage(ds: Dataset, rng: np.random.Generator) -> None:
    """The zip or tar itself: a changed byte (CRC), cut short, not an archive, bombs."""
    import tarfile

    if ds.tar is None:  # AGC has no archive: a tree of many stray files instead
        for k in range(int(rng.integers(1, 3000))):
            ds.files[f"screens/spaceinvaders/1/stray{k}.txt"] = b""
        return
    choice = int(rng.integers(0, 5))
    raw = _tar_bz2(ds.tar)
    if choice == 0:  # many empty members
        ds.tar_raw = _tar_bz2({f"{_HEAD_TRIAL}/e{k}.png": b"" for k in range(5000)})
    elif choice == 1:  # a member whose header claims 1 GiB
        info = tarfile.TarInfo(f"{_HEAD_TRIAL}/XY_10100_1.png")
        info.size = 1 << 30
        import bz2

        ds.tar_raw = bz2.compress(info.tobuf(format=tarfile.GNU_FORMAT))
    elif choice == 2:
        ds.tar_raw = raw[: int(rng.integers(0, len(raw)))]
    elif choice == 3:
        ds.tar_raw = bytes(rng.integers(0, 256, 4096).astype(np.uint8))
    else:  # a changed byte in a stored member: the zip's CRC check (folder: a damaged text)
        ds.stored = True
        data = bytearray(ds.files[ds.text_name])
        data[int(rng.integers(0, len(data)))] ^= 0x10
        ds.files[ds.text_name] = bytes(data)
        ds.files["CRC"] = b"flip"  # marks the zip for write_import_variant


def _oversized(ds: Dataset, rng: np.random.Generator) -> None:
    """A text longer than any trial's (valid blank lines), or metadata that is huge."""
    if rng.random() < 0.5 or ds.layout == "agc folder":
        ds.files[ds.text_name] += b"\n" * (65 << 20)
    else:
        ds.files["meta_data.csv"] += b"x" * (65 << 20)


IMPORT_DAMAGE: dict[str, Callable[[Dataset, np.random.Generator], None]] = {
    "number out of range": _number_out_of_range,
    "row edit": _row_edit,
    "text bytes": _text_bytes,
    "PNG damage": _png_damage,
    "missing screen": _missing_screen,
    "not a regular file": _not_a_regular_file,
    "archive damage": _archive_damage,
    "oversized member": _oversized,
}


def write_import_variant(base: Dataset, at: Path, damage: str, seed: int) -> Path:
    """A damaged copy of ``base`` under ``at``; the same (layout, damage, seed), the same bytes."""
    import copy
    import zipfile

    ds = copy.deepcopy(base)
    rng = np.random.default_rng([seed, list(IMPORT_DAMAGE).index(damage)])
    IMPORT_DAMAGE[damage](ds, rng)
    crc = ds.files.pop("CRC", None) is not None
    fifo_tar = ds.files.pop(_HEAD_TAR + ".fifo", 0) is FIFO
    if crc and ds.layout == "atari-head zip":
        # flip the byte after the member is written, so the zip holds a failing CRC
        good = copy.deepcopy(base)
        good.stored = True
        path = write_dataset(good, at)
        data = bytearray(path.read_bytes())
        text = good.files[good.text_name]
        k = data.index(text) + int(rng.integers(0, len(text)))
        data[k] ^= 0x10
        path.write_bytes(bytes(data))
        with zipfile.ZipFile(path):  # still opens: the damage shows when the member is read
            pass
        return path
    path = write_dataset(ds, at)
    if fifo_tar and ds.layout == "atari-head folder":
        tar = path / _HEAD_TAR
        tar.unlink()
        os.mkfifo(tar)
    return path


def check_imported(out: Path) -> str:
    """'' if every recording the import wrote reads back as the readers require and holds only
    values the format allows; else what is wrong (a wrong acceptance)."""
    import math

    for f in sorted(out.glob("*.h5")):
        with Recording(f) as rec:
            for ep in rec:
                ep.actions, ep.time, ep.checkpoints  # noqa: B018 - each validates what it reads
                if (why := ep.derived_mismatch()) is not None:
                    return f"{f.name} episode {ep.name}: {why}"
                frames = ep.frames[:]
                if frames.shape != (ep.length, *SCREEN_SHAPE):
                    return f"{f.name} episode {ep.name}: frames of shape {frames.shape}"
                with h5py.File(f, "r", locking=False) as h:
                    g = h[f"episodes/{ep.name}"]
                    if "gaze_xy" in g and not np.isfinite(g["gaze_xy"][()]).all():
                        return f"{f.name} episode {ep.name}: a gaze is not finite"
                    if "duration_ms" in g:
                        d = g["duration_ms"][()]
                        bad = ~np.isnan(d) & ((d < 0) | (d > 3_600_000))
                        if bad.any():
                            return f"{f.name} episode {ep.name}: a duration of {d[bad][0]} ms"
                if not all(math.isfinite(float(t)) for t in ep.time[-1:]):
                    return f"{f.name} episode {ep.name}: time is not finite"
    return ""


def classify_import(path: Path, layout: str, out: Path) -> tuple[str, str]:
    """``(outcome, detail)`` of importing ``path``: clean error, accepted, wrongly accepted or
    traceback (hangs and signals are seen by the caller, which runs this in a child)."""
    import contextlib
    import io

    from collector.importers import agc, atari_head
    from collector.importers.common import run_import

    module, source = (agc, "human:agc") if layout == "agc folder" else (
        atari_head, "human:atari-head")  # fmt: skip
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            run_import(module.trials(path), out, source)
    except InvadersError as exc:
        return "clean error", str(exc)
    except Exception as exc:
        return "traceback", f"{type(exc).__name__}: {exc}"
    try:
        problem = check_imported(out)
    except InvadersError as exc:
        return "wrongly accepted", f"written but refused by the reader: {exc}"
    return ("wrongly accepted", problem) if problem else ("accepted", "")


# --------------------------------------------------------------------------------------------
# Answers files (invaders judge / judgements)
# --------------------------------------------------------------------------------------------
def base_answers() -> list[dict]:
    """A study line, then shown and answer records of two judges."""
    study = {"kind": "study", "format": "invaders-judgements", "version": 1, "seed": 0,
             "clips": 2, "clip_frames": 60, "human": [], "agent": [],
             "created": "2026-12-17T00:00:00+00:00"}  # fmt: skip
    out = [study]
    for judge in ("j1", "j2"):
        for clip, truth in enumerate(("human", "agent")):
            shown = {"kind": "shown", "judge": judge, "file": "x.h5", "episode": clip,
                     "start": 60 * clip, "frames": 60, "clip": clip, "truth": truth,
                     "source": "human" if truth == "human" else "agent:a2c"}  # fmt: skip
            out.append(shown)
            out.append({**shown, "kind": "answer", "answer": "human", "confidence": 2,
                        "response_s": 1.25})  # fmt: skip
    return out


ODD_VALUES = (5, -1, 2**70, 1.5, True, False, None, "x", "", [], {}, [["deep"]], float("nan"),
              float("inf"), "human", 2, "../../x")  # fmt: skip


def _field_type(records: list, rng: np.random.Generator) -> bytes:
    i = int(rng.integers(1, len(records)))
    keys = sorted(records[i])
    key = keys[int(rng.integers(0, len(keys)))]
    records[i][key] = ODD_VALUES[int(rng.integers(0, len(ODD_VALUES)))]
    return _lines(records)


def _missing_key(records: list, rng: np.random.Generator) -> bytes:
    i = int(rng.integers(0, len(records)))
    keys = sorted(records[i])
    del records[i][keys[int(rng.integers(0, len(keys)))]]
    return _lines(records)


def _deep_nesting(records: list, rng: np.random.Generator) -> bytes:
    depth = int(rng.integers(1000, 200_000))
    data = _lines(records)
    nest = (
        ("[" * depth + "]" * depth) if rng.random() < 0.5 else ('{"a":' * depth + "1" + "}" * depth)
    )
    return data + nest.encode() + b"\n"


def _line_bytes(records: list, rng: np.random.Generator) -> bytes:
    data = bytearray(_lines(records))
    choice = int(rng.integers(0, 4))
    if choice == 0:
        for _ in range(int(rng.integers(1, 6))):
            data[int(rng.integers(0, len(data)))] = int(rng.integers(0, 256))
    elif choice == 1:
        data = data[: int(rng.integers(0, len(data)))]
    elif choice == 2:
        k = int(rng.integers(0, len(data)))
        data[k:k] = b"\n\xff\xfe not json\n"
    else:
        data += b"\n\n"
    return bytes(data)


def _study_edit(records: list, rng: np.random.Generator) -> bytes:
    key = ("kind", "format", "version", "seed")[int(rng.integers(0, 4))]
    records[0][key] = ODD_VALUES[int(rng.integers(0, len(ODD_VALUES)))]
    return _lines(records)


def _lines(records: list) -> bytes:
    return "".join(json.dumps(r) + "\n" for r in records).encode()


ANSWERS_DAMAGE: dict[str, Callable[[list, np.random.Generator], bytes]] = {
    "field type": _field_type,
    "missing key": _missing_key,
    "deep nesting": _deep_nesting,
    "line bytes": _line_bytes,
    "study edit": _study_edit,
}


def write_answers_variant(path: Path, damage: str, seed: int) -> Path:
    rng = np.random.default_rng([seed, 100 + list(ANSWERS_DAMAGE).index(damage)])
    path.write_bytes(ANSWERS_DAMAGE[damage](base_answers(), rng))
    return path


def _strictly_valid(rec: dict) -> bool:
    """An independent statement of what an accepted answers record must be."""
    from collector.answers import ANSWERS, CONFIDENCES

    def integer(v) -> bool:
        return type(v) is int and 0 <= v < 2**63

    ok = (
        type(rec.get("judge")) is str
        and re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,39}", rec["judge"].strip()) is not None
        and all(integer(rec.get(k)) for k in ("episode", "start", "frames", "clip"))
        and type(rec.get("file")) is str
        and type(rec.get("source")) is str
        and rec.get("truth") in ANSWERS
        and type(rec.get("truth")) is str
    )
    if ok and rec["kind"] == "answer":
        t = rec.get("response_s")
        ok = (
            type(rec.get("answer")) is str
            and rec["answer"] in ANSWERS
            and type(rec.get("confidence")) is int
            and rec["confidence"] in CONFIDENCES
            and type(t) in (int, float)
            and 0 <= t < 1e6
        )
    return ok


def classify_answers(path: Path) -> tuple[str, str]:
    """``(outcome, detail)`` of reading an answers file as ``invaders judgements`` does."""
    from analysis.judgements import read_judgements
    from collector.answers import read_answers

    try:
        report = read_judgements([path])
        report.markdown()
        with tempfile.TemporaryDirectory() as tmp:
            report.write(Path(tmp) / "report")
        records = read_answers(path).records
    except InvadersError as exc:
        return "clean error", str(exc)
    except Exception as exc:
        return "traceback", f"{type(exc).__name__}: {exc}"
    study = read_answers(path).study
    ints = all(type(study[k]) is int and study[k] >= 0 for k in ("seed", "clips") if k in study)
    lists = all(type(study[k]) is list for k in ("human", "agent") if k in study)
    if not ints or not lists or type(study.get("version")) is not int:
        return "wrongly accepted", f"study line {json.dumps(study)[:200]}"
    bad = [r for r in records if not _strictly_valid(r)]
    if bad:
        return "wrongly accepted", json.dumps(bad[0])[:200]
    return "accepted", ""


# --------------------------------------------------------------------------------------------
# Running a variant where a hang, a signal and its memory can be seen
# --------------------------------------------------------------------------------------------
def in_child(fn, *args, hang_s: float = 60) -> tuple[str, str, float]:
    """``fn(*args) -> (outcome, detail)`` run in a forked child: ``(outcome, detail, peak MB)``.
    A child still running after ``hang_s`` seconds is killed (``hang``); one that dies by a signal
    is ``signal``."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: never returns into the caller's code
        os.close(r)
        try:
            signal.alarm(0)
            result = list(fn(*args))
        except BaseException as exc:
            result = ["traceback", f"{type(exc).__name__}: {exc}"]
        data = json.dumps(result).encode()
        while data:
            data = data[os.write(w, data) :]
        os._exit(0)
    os.close(w)
    deadline = time.monotonic() + hang_s
    parts: list[bytes] = []
    hung = False
    while True:
        left = deadline - time.monotonic()
        if left <= 0 or not select.select([r], [], [], left)[0]:
            hung = True
            os.kill(pid, signal.SIGKILL)
            break
        chunk = os.read(r, 1 << 16)
        if not chunk:
            break
        parts.append(chunk)
    os.close(r)
    _, status, usage = os.wait4(pid, 0)
    peak = usage.ru_maxrss / 1024
    if hung:
        return "hang", f"over {hang_s} s", peak
    if os.WIFSIGNALED(status):
        return "signal", f"killed by signal {os.WTERMSIG(status)}", peak
    try:
        outcome, detail = json.loads(b"".join(parts))
    except ValueError:
        return "traceback", f"the child exited {os.WEXITSTATUS(status)} without a result", peak
    return outcome, detail, peak
