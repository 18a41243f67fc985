"""Import the Atari-HEAD dataset (Zhang et al. 2019/2020) into recordings, with gaze.

Published layout (as GuanSuns/Gaze-Data-Processor and ciao-group/atari-cr read it): the game's
zip (or its unpacked folder) holds, per trial, ``<trial>.txt`` and ``<trial>.tar.bz2``, where
``<trial>`` is ``<trial_id>_<subject>_<...>``; ``meta_data.csv`` (GameName, trial_id,
subject_id, load_trial, highest_score, total_frame, ...) lies in it or beside it.

* ``<trial>.tar.bz2``: ``<trial>/<frame_id>.png``, lossless, the screen shown on that row
  (saved before the action was applied).
* ``<trial>.txt``: the header ``frame_id,episode_id,score,duration(ms),unclipped_reward,action,
  gaze_positions``, then one row per emulator frame; ``gaze_positions`` is a variable list
  ``x0,y0,x1,y1,...`` in screen pixels; missing values are ``null``. Rows without an action are
  skipped, as both loaders do. A trial may hold several episodes (``episode_id``).

Timing: ALE 0.5, frame_skip 1, sticky actions 0, in "semi-frame-by-frame" mode: the game shows
a frame and waits for the player's key (at most 20 frames/s while a key is held). Each row is
still exactly one emulator frame, so agent step ``j`` is rows ``4j .. 4j+3`` as for 60 Hz data;
only the wall clock differs, and it is kept: ``duration_ms`` per frame and ``time`` = its sum.
Trials that start from a saved state (``load_trial``) cannot match an emulator reset and come in
frames-only.
"""

from __future__ import annotations

import csv
import io
import itertools
import math
import os
import tarfile
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np

from collector.errors import InvadersError
from collector.importers.common import SourceEpisode, Trial, decode_png

DATASET = "Atari-HEAD"
GAME_NAMES = {"spaceinvaders", "space_invaders"}
HEADER = ["frame_id", "episode_id", "score", "duration(ms)", "unclipped_reward", "action"]


@dataclass(frozen=True)
class _Source:
    """The dataset as a folder or a zip: named members that can be opened for reading."""

    path: Path
    zip: zipfile.ZipFile | None

    def names(self) -> list[str]:
        if self.zip is not None:
            return [n for n in self.zip.namelist() if not n.endswith("/")]
        return [str(p.relative_to(self.path)) for p in self.path.rglob("*") if p.is_file()]

    def open(self, name: str):
        try:
            return self.zip.open(name) if self.zip is not None else open(self.path / name, "rb")
        except (OSError, KeyError, zipfile.BadZipFile) as exc:
            raise InvadersError(f"cannot read {self.where(name)} ({exc})") from None

    def where(self, name: str) -> str:
        return f"{self.path}:{name}" if self.zip is not None else str(self.path / name)


def _open_source(path: Path) -> _Source:
    if path.is_dir():
        return _Source(path, None)
    if not path.is_file():
        raise InvadersError(f"{path}: no such file or folder")
    try:
        return _Source(path, zipfile.ZipFile(path))
    except (zipfile.BadZipFile, OSError) as exc:
        raise InvadersError(f"{path} is neither a folder nor a readable zip ({exc})") from None


def _null_int(text: str, where: str, what: str) -> int | None:
    if text == "null":
        return None
    try:
        return int(text)
    except ValueError:
        raise InvadersError(f"{where}: {what} {text!r} is not an integer or null") from None


@dataclass
class TrialRows:
    """A parsed ``<trial>.txt``: one entry per row that has an action."""

    lines: list[int]
    frame_ids: list[str]
    episode_ids: list[int]
    scores: list[int]
    durations: list[float]
    rewards: list[int]
    actions: list[int]
    gaze: list[list[float]]


def read_trial_text(data: bytes, where: str) -> TrialRows:
    """Parse a trial's rows; a malformed row ends in one sentence naming ``where`` and the line."""
    try:
        text = data.decode()
    except UnicodeDecodeError:
        raise InvadersError(f"{where} is not a text file") from None
    lines = text.splitlines()
    if not lines or [h.strip() for h in lines[0].split(",")[: len(HEADER)]] != HEADER:
        raise InvadersError(
            f"{where} line 1: expected the header "
            "'frame_id,episode_id,score,duration(ms),unclipped_reward,action,gaze_positions'"
        )
    out = TrialRows([], [], [], [], [], [], [], [])
    episode = 0
    for n, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        f = [x.strip() for x in line.split(",")]
        at = f"{where} line {n}"
        if len(f) < 7:
            raise InvadersError(f"{at}: {len(f)} fields, expected at least 7")
        action = _null_int(f[5], at, "action")
        if action is None:
            continue
        ep = _null_int(f[1], at, "episode_id")
        episode = episode if ep is None else ep
        score = _null_int(f[2], at, "score")
        duration = _null_int(f[3], at, "duration")
        reward = _null_int(f[4], at, "unclipped_reward")
        gaze: list[float] = []
        if f[6:] != ["null"]:
            try:
                gaze = [float(x) for x in f[6:]]
            except ValueError:
                raise InvadersError(f"{at}: gaze positions are not numbers or null") from None
            if len(gaze) % 2 or not all(math.isfinite(g) for g in gaze):
                raise InvadersError(f"{at}: gaze positions must be finite x,y pairs")
        if "_" not in f[0]:
            raise InvadersError(f"{at}: frame_id {f[0]!r} is not <id>_<number>")
        out.lines.append(n)
        out.frame_ids.append(f[0])
        out.episode_ids.append(episode)
        out.scores.append(-1 if score is None else score)
        out.durations.append(math.nan if duration is None else float(duration))
        out.rewards.append(0 if reward is None else reward)
        out.actions.append(action)
        out.gaze.append(gaze)
    if not out.lines:
        raise InvadersError(f"{where} has no rows with an action")
    return out


def _frame_number(frame_id: str, where: str) -> int:
    try:
        return int(frame_id.rsplit("_", 1)[1])
    except ValueError:
        raise InvadersError(f"{where}: frame_id {frame_id!r} does not end in a number") from None


def _read_pngs(src: _Source, name: str) -> dict[str, bytes]:
    """Every PNG of a trial's ``.tar.bz2``, by file name without ``.png`` (read in one pass)."""
    out: dict[str, bytes] = {}
    with src.open(name) as fh:
        try:
            with tarfile.open(fileobj=fh, mode="r|*") as tar:
                for member in tar:
                    if member.isfile() and member.name.endswith(".png"):
                        data = tar.extractfile(member)
                        out[PurePosixPath(member.name).stem] = data.read() if data else b""
        except (tarfile.TarError, EOFError, OSError) as exc:
            raise InvadersError(f"{src.where(name)} is not a readable .tar.bz2 ({exc})") from None
    return out


def _episodes(src: _Source, txt: str, tar: str) -> Iterator[SourceEpisode]:
    where = src.where(txt)
    with src.open(txt) as fh:
        rows = read_trial_text(fh.read(), where)
    pngs = _read_pngs(src, tar)
    ids = np.array(rows.episode_ids)
    starts = [0, *(np.flatnonzero(ids[1:] != ids[:-1]) + 1).tolist(), len(ids)]
    for a, b in itertools.pairwise(starts):
        sel = slice(a, b)
        frame_ids = rows.frame_ids[sel]
        lines = rows.lines[sel]

        def screen(r: int, frame_ids=frame_ids, lines=lines) -> np.ndarray:
            data = pngs.get(frame_ids[r])
            if data is None:
                raise InvadersError(
                    f"{src.where(tar)} has no {frame_ids[r]}.png, the frame of {where} "
                    f"line {lines[r]}"
                )
            return decode_png(data, f"{src.where(tar)}:{frame_ids[r]}.png")

        durations = np.array(rows.durations[sel], dtype=np.float32)
        gaze = rows.gaze[sel]
        offsets = np.concatenate([[0], np.cumsum([len(g) // 2 for g in gaze])]).astype(np.int64)
        flat = np.array([v for g in gaze for v in g], dtype=np.float32).reshape(-1, 2)
        scores = np.array(rows.scores[sel], dtype=np.int32)
        yield SourceEpisode(
            name=f"{txt}#{rows.episode_ids[a]}",
            full_actions=np.array(rows.actions[sel], dtype=np.int64),
            rewards=np.array(rows.rewards[sel], dtype=np.int64),
            frame_ids=np.array([_frame_number(f, where) for f in frame_ids], dtype=np.int64),
            # seconds from the first frame's display to each row's action
            times=np.cumsum(np.nan_to_num(durations, nan=0.0), dtype=np.float64) / 1000.0,
            # a new episode id follows a game over; the trial's last game may have been cut off
            terminated=b < len(ids),
            screen=screen,
            where=lambda r, lines=lines: f"{where} line {lines[r]}",
            attrs={
                "source_episode_id": int(rows.episode_ids[a]),
                "source_first_frame_id": frame_ids[0],
                "source_highest_score": int(scores.max()),
            },
            columns={"duration_ms": durations, "source_score": scores},
            ragged={"gaze_xy": (flat, offsets)},
        )


def _read_meta(src: _Source, names: list[str]) -> dict[int, dict[str, str]]:
    meta = [n for n in names if PurePosixPath(n).name == "meta_data.csv"]
    files: list[tuple[str, bytes]] = []
    for n in meta:
        with src.open(n) as fh:
            files.append((src.where(n), fh.read()))
    beside = src.path.parent / "meta_data.csv" if src.zip is not None else None
    if beside is not None and beside.is_file():
        files.append((str(beside), beside.read_bytes()))
    out: dict[int, dict[str, str]] = {}
    for where, data in files:
        try:
            reader = csv.DictReader(io.StringIO(data.decode("utf-8-sig")))
            for row in reader:
                game = (row.get("GameName") or "").strip().lower()
                if game not in GAME_NAMES:
                    continue
                out[int(row["trial_id"])] = {k: (v or "").strip() for k, v in row.items() if k}
        except (UnicodeDecodeError, KeyError, ValueError, csv.Error) as exc:
            raise InvadersError(f"{where} is not Atari-HEAD's meta_data.csv ({exc})") from None
    return out


def trials(path: str | os.PathLike) -> list[Trial]:
    """One trial per ``<trial>.txt`` + ``<trial>.tar.bz2`` pair, in trial-id order."""
    src = _open_source(Path(path))
    names = src.names()
    by_stem = {n[: -len(".tar.bz2")]: n for n in names if n.endswith(".tar.bz2")}
    pairs = [(n, by_stem[n[:-4]]) for n in names if n.endswith(".txt") and n[:-4] in by_stem]
    if not pairs:
        raise InvadersError(
            f"{path} holds no Atari-HEAD trials (pairs of <trial>.txt and <trial>.tar.bz2)"
        )
    meta = _read_meta(src, names)
    out = []
    for txt, tar in sorted(pairs, key=lambda p: PurePosixPath(p[0]).stem):
        stem = PurePosixPath(txt).stem
        parts = stem.split("_")
        try:
            trial_id = int(parts[0])
        except ValueError:
            raise InvadersError(
                f"{src.where(txt)}: the trial name {stem!r} does not start with a trial id"
            ) from None
        row = meta.get(trial_id, {})
        player = row.get("subject_id") or (parts[1] if len(parts) > 1 else f"trial{trial_id}")
        attrs: dict[str, object] = {
            "dataset": DATASET,
            "dataset_version": PurePosixPath(src.path.name).stem,
            "source_trial": stem,
            "source_trial_id": trial_id,
            "source_path": src.where(txt),
        }
        for key in ("load_trial", "highest_score", "total_frame"):
            if row.get(key):
                attrs[f"source_{key}"] = row[key]
        out.append(
            Trial(
                name=f"atari-head_{stem}",
                player=player,
                attrs=attrs,
                episodes=lambda txt=txt, tar=tar: _episodes(src, txt, tar),
            )
        )
    return out
