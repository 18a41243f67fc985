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
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np

from collector.errors import InvadersError
from collector.importers.common import (
    FRAME_IDS,
    INT16,
    MAX_ARCHIVE_BYTES,
    MAX_PNG_BYTES,
    MAX_TEXT_BYTES,
    MAX_TRIAL_PNG_BYTES,
    SourceEpisode,
    Trial,
    decode_png,
    parse_int,
)
from collector.inputs import open_regular_file, read_regular_file
from collector.text import PLAYER_NAME_RULE, is_player_name

DATASET = "Atari-HEAD"
GAME_NAMES = {"spaceinvaders", "space_invaders"}
HEADER = ["frame_id", "episode_id", "score", "duration(ms)", "unclipped_reward", "action"]
#: What a row's numbers may be (as stored: int32 scores and episode ids, int16 rewards, float32
#: durations and gaze). A frame waits for the player's key, but not an hour; gaze is in screen
#: pixels, a little off the 160 x 210 screen at most, never beyond this bound.
SCORES = (0, 2**31 - 1)
EPISODE_IDS = (0, 2**31 - 1)
MAX_DURATION_MS = 3_600_000
MAX_GAZE_PX = 100_000.0
#: Archive members beyond a trial's text lines (folders, stray files) that a trial may have.
SPARE_MEMBERS = 1024
#: Errors reading a zip member: a damaged one fails its CRC or its compressed stream.
_ZIP_ERRORS = (OSError, EOFError, zipfile.BadZipFile, zlib.error, NotImplementedError, RuntimeError)


@dataclass(frozen=True)
class _Source:
    """The dataset as a folder or a zip: named members that can be opened for reading."""

    path: Path
    zip: zipfile.ZipFile | None

    def names(self) -> list[str]:
        if self.zip is not None:
            return [n for n in self.zip.namelist() if not n.endswith("/")]
        # everything but folders: a FIFO or device is refused when read, not skipped unseen
        return [str(p.relative_to(self.path)) for p in self.path.rglob("*") if not p.is_dir()]

    def read(self, name: str, limit: int) -> bytes:
        """A member's bytes, if it holds at most ``limit`` (checked before it is read)."""
        if self.zip is None:
            return read_regular_file(self.path / name, limit)
        with self.open(name, limit) as fh:
            try:
                data = fh.read(limit + 1)
            except _ZIP_ERRORS as exc:
                raise InvadersError(f"cannot read {self.where(name)} ({exc})") from None
        if len(data) > limit:
            raise InvadersError(f"{self.where(name)} holds more than {limit:,} bytes")
        return data

    def open(self, name: str, limit: int):
        """A member as a binary stream, if it holds at most ``limit`` bytes."""
        if self.zip is None:
            return open_regular_file(self.path / name, limit)
        try:
            info = self.zip.getinfo(name)
            if info.file_size > limit:
                raise InvadersError(
                    f"{self.where(name)} holds {info.file_size:,} bytes, more than this kind of "
                    f"member can ({limit:,})"
                )
            return self.zip.open(info)
        except (KeyError, *_ZIP_ERRORS) as exc:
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


def _null_int(text: str, where: str, what: str, lo: int, hi: int) -> int | None:
    return None if text == "null" else parse_int(text, lo, hi, what, where)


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
    gaze: list[np.ndarray]  # float32 (2k,) per row: x0, y0, x1, y1, ...
    line_count: int = 0  # every line of the text (rows without an action too)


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
        action = _null_int(f[5], at, "action", 0, 17)
        if action is None:
            continue
        ep = _null_int(f[1], at, "episode_id", *EPISODE_IDS)
        episode = episode if ep is None else ep
        score = _null_int(f[2], at, "score", *SCORES)
        duration = _null_int(f[3], at, "duration", 0, MAX_DURATION_MS)
        reward = _null_int(f[4], at, "unclipped_reward", *INT16)
        gaze = _NO_GAZE
        if f[6:] != ["null"]:
            try:
                gaze = np.array(f[6:], dtype=np.float64)
            except ValueError:
                raise InvadersError(f"{at}: gaze positions are not numbers or null") from None
            if len(gaze) % 2 or not (np.abs(gaze) <= MAX_GAZE_PX).all():
                raise InvadersError(
                    f"{at}: gaze positions must be x,y pairs of finite pixels within "
                    f"{MAX_GAZE_PX:,.0f} of the screen"
                )
            gaze = gaze.astype(np.float32)
        if "_" not in f[0]:
            raise InvadersError(f"{at}: frame_id {f[0][:40]!r} is not <id>_<number>")
        _frame_number(f[0], at)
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
    out.line_count = len(lines)
    return out


_NO_GAZE = np.zeros(0, np.float32)


def _frame_number(frame_id: str, where: str) -> int:
    text = frame_id.rsplit("_", 1)[1]
    if not text.isdigit():
        raise InvadersError(f"{where}: frame_id {frame_id[:40]!r} does not end in a number")
    return parse_int(text, *FRAME_IDS, "frame number", where)


class _MemberTooLarge(Exception):
    def __init__(self, member: tarfile.TarInfo):
        super().__init__(member.name, member.size)
        self.name, self.size = member.name, member.size


class _BoundedTarInfo(tarfile.TarInfo):
    """A tar header that is refused, from the size it declares, before tarfile reads or skips
    that many bytes: a member's data (a member of a type tarfile does not know is skipped by
    reading through it), or an extended header's (pax, GNU long name: read whole)."""

    def _proc_member(self, tarfile):
        _check_member_size(self)
        member = super()._proc_member(tarfile)
        _check_member_size(member)  # its pax header may have given it another size
        return member


def _check_member_size(member: tarfile.TarInfo) -> None:
    if member.size > MAX_PNG_BYTES:
        raise _MemberTooLarge(member)


def _read_pngs(src: _Source, name: str, max_members: int) -> dict[str, bytes]:
    """Every PNG of a trial's ``.tar.bz2``, by file name without ``.png`` (read in one pass).

    Bounded before anything is read: at most ``max_members`` members, each header declaring at
    most :data:`MAX_PNG_BYTES` (refused from the header, :class:`_BoundedTarInfo`),
    :data:`MAX_TRIAL_PNG_BYTES` in all."""
    where = src.where(name)
    out: dict[str, bytes] = {}
    held = 0
    with src.open(name, MAX_ARCHIVE_BYTES) as fh:
        try:
            with tarfile.open(fileobj=fh, mode="r|*", tarinfo=_BoundedTarInfo) as tar:
                for count, member in enumerate(tar, 1):
                    if count > max_members:
                        raise InvadersError(
                            f"{where} holds more than {max_members:,} members, more than its "
                            "trial has frames"
                        )
                    if not member.isfile():
                        continue  # folders, links, devices: never read
                    if not member.name.endswith(".png"):
                        continue
                    held += member.size
                    if held > MAX_TRIAL_PNG_BYTES:
                        raise InvadersError(
                            f"{where}: its screens hold more than {MAX_TRIAL_PNG_BYTES:,} bytes"
                        )
                    data = tar.extractfile(member)
                    out[PurePosixPath(member.name).stem] = data.read() if data else b""
        except _MemberTooLarge as big:
            raise InvadersError(
                f"{where}:{big.name[:80]} holds {big.size:,} bytes, more than a screen's PNG "
                f"can ({MAX_PNG_BYTES:,}); refused from its tar header, unread"
            ) from None
        except (tarfile.TarError, *_ZIP_ERRORS) as exc:
            raise InvadersError(f"{where} is not a readable .tar.bz2 ({exc})") from None
    return out


def _episodes(src: _Source, txt: str, tar: str) -> Iterator[SourceEpisode]:
    where = src.where(txt)
    rows = read_trial_text(src.read(txt, MAX_TEXT_BYTES), where)
    pngs = _read_pngs(src, tar, rows.line_count + SPARE_MEMBERS)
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
        flat = np.concatenate([_NO_GAZE, *gaze]).reshape(-1, 2)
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
        files.append((src.where(n), src.read(n, MAX_TEXT_BYTES)))
    beside = src.path.parent / "meta_data.csv" if src.zip is not None else None
    if beside is not None and beside.is_file():
        files.append((str(beside), read_regular_file(beside, MAX_TEXT_BYTES)))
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
        if not parts[0].isdigit() or not int(parts[0]) <= FRAME_IDS[1]:
            raise InvadersError(
                f"{src.where(txt)}: the trial name {stem[:80]!r} does not start with a trial id"
            )
        trial_id = int(parts[0])
        row = meta.get(trial_id, {})
        player = row.get("subject_id") or (parts[1] if len(parts) > 1 else f"trial{trial_id}")
        if not is_player_name(player):  # refused here, before any trial is imported
            raise InvadersError(
                f"{src.where(txt)}: its subject {player[:80]!r} is not a player name: a player "
                f"name is {PLAYER_NAME_RULE}"
            )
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
