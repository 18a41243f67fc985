"""The answers file of ``invaders judge`` and ``invaders serve``: its format, reading and
checking it (:func:`read_answers`), and appending to it (:class:`AnswerLog`).

The answers file is JSON lines: a ``study`` line first (what the clips are drawn from:
``collector.clip_draw.study_header``), then one line per clip shown and one per answer, each
appended with a single write and fsync'd, so a crash loses at most the answer being typed. A clip
is marked shown when it starts to play: after a crash or Esc the judge does not see it again (a
judge never sees a clip twice).

Reading an answers file (``invaders judgements``, ``analysis.judgements``) imports no emulator
and no pygame: this module needs neither.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import threading
from dataclasses import dataclass
from pathlib import Path

from collector.errors import InvadersError
from collector.inputs import read_regular_file
from collector.outputs import reason, write_text
from collector.text import check_player_name

FORMAT = "invaders-judgements"
FORMAT_VERSION = 1
#: An answers file is a few hundred bytes per clip judged; anything larger is not one.
MAX_ANSWERS_BYTES = 64 << 20
ANSWERS = ("human", "agent")
CONFIDENCES = (1, 2, 3)
#: A matched study's records name the start their clip begins from (docs/takeover.md "Matched
#: judging"): the person's recording, episode and frame; records of other studies have none.
#: The person's clip of a start also lists the sources of the agents that continue it
#: (``start_agents``).
MATCHED_KEYS = ("start_file", "start_episode", "start_frame")
#: A matched study's designs (``collector.clip_draw.DESIGNS``).
MATCHED_DESIGNS = ("unpaired", "paired")


def _check_study(study: dict, where: str) -> None:
    """Validate the study line's fields (types and ranges, as :func:`_study_header` writes
    them) where they are given: a report needs only the records, so a bare study line reads."""

    def count(value, lo: int) -> bool:
        return type(value) is int and lo <= value < 2**63

    def recordings(value) -> bool:
        return isinstance(value, list) and all(
            isinstance(r, dict)
            and isinstance(r.get("file"), str)
            and isinstance(r.get("lengths"), list)
            and all(count(n, 0) for n in r["lengths"])
            for r in value
        )

    for key, check in (
        ("seed", lambda v: count(v, 0)),
        ("clips", lambda v: count(v, 0)),
        ("clip_frames", lambda v: count(v, 1)),
        ("human", recordings),
        ("agent", recordings),
        ("matched", recordings),
        ("design", lambda v: v in MATCHED_DESIGNS),
    ):
        if key in study and not check(study[key]):
            raise InvadersError(f"{where} is not a valid study record ({key})")


def _check_answer(rec: dict, where: str) -> dict:
    """Validate one ``shown`` or ``answer`` record (types and ranges)."""

    def integer(value) -> bool:  # JSON true/false are not numbers here
        return isinstance(value, int) and not isinstance(value, bool)

    try:
        if not isinstance(rec["judge"], str):
            raise ValueError("judge")
        check_player_name(rec["judge"])
        lowest = {"start": -1 if "start_file" in rec else 0}  # -1: a matched continuation's
        for k in ("episode", "start", "frames", "clip"):  # clip opens on its start's screen
            if not integer(rec[k]) or not lowest.get(k, 0) <= rec[k] < 2**63:
                raise ValueError(k)
        given = [k for k in MATCHED_KEYS if k in rec]
        if given and (
            len(given) < len(MATCHED_KEYS)
            or not isinstance(rec["start_file"], str)
            or not all(
                integer(rec[k]) and 0 <= rec[k] < 2**63 for k in ("start_episode", "start_frame")
            )
        ):
            raise ValueError("start_file, start_episode, start_frame")
        agents = rec.get("start_agents", [])
        if not isinstance(agents, list) or not all(isinstance(a, str) for a in agents):
            raise ValueError("start_agents")
        if not isinstance(rec["file"], str) or rec["truth"] not in ANSWERS:
            raise ValueError("file")
        if not isinstance(rec["source"], str):
            raise ValueError("source")
        if rec["kind"] == "answer":
            if rec["answer"] not in ANSWERS:
                raise ValueError("answer")
            if not integer(rec["confidence"]) or rec["confidence"] not in CONFIDENCES:
                raise ValueError("confidence")
            t = rec["response_s"]
            if not (integer(t) or isinstance(t, float)) or not 0 <= t < 1e6:
                raise ValueError("response_s")
    except (KeyError, ValueError, TypeError, InvadersError) as exc:
        raise InvadersError(f"{where} is not a valid judgement record ({exc})") from None
    return rec


@dataclass
class AnswersFile:
    """The contents of an answers file: its study line and its records, in order."""

    path: Path
    study: dict
    records: list[dict]
    torn_bytes: int  # bytes of a last line cut short by a crash (not a record)

    def answers(self) -> list[dict]:
        return [r for r in self.records if r["kind"] == "answer"]

    def shown(self, judge: str) -> set[tuple[str, int, int, int]]:
        return {
            (r["file"], r["episode"], r["start"], r["frames"])
            for r in self.records
            if r["judge"] == judge
        }


def read_answers(path: str | os.PathLike) -> AnswersFile:
    """Read and validate an answers file. A last line without its newline is what a crash
    mid-write leaves: it is not a record and is reported in ``torn_bytes``."""
    path = Path(path)
    if not path.is_file():
        raise InvadersError(f"{path} is not a file" if path.exists() else f"{path}: no such file")
    data = read_regular_file(path, MAX_ANSWERS_BYTES)
    complete, _, torn = data.rpartition(b"\n")
    if not complete and not data.endswith(b"\n"):
        complete, torn = b"", data
    lines = complete.split(b"\n") if complete else []
    if not lines:
        raise InvadersError(f"{path} is not an invaders answers file (it is empty)")
    records = []
    for number, line in enumerate(lines, 1):
        try:
            rec = json.loads(line)
            if not isinstance(rec, dict):
                raise ValueError
        except (ValueError, RecursionError):  # RecursionError: arrays nested thousands deep
            raise InvadersError(f"{path} line {number} is not a JSON record") from None
        records.append(rec)
    study = records[0]
    if study.get("kind") != "study" or study.get("format") != FORMAT:
        raise InvadersError(f"{path} is not an invaders answers file")
    if type(study.get("version")) is not int or study["version"] != FORMAT_VERSION:
        raise InvadersError(
            f"{path} has answers format version {study.get('version')!r:.40}; this invaders "
            f"reads version {FORMAT_VERSION}"
        )
    _check_study(study, f"{path} line 1")
    body = []
    for number, rec in enumerate(records[1:], 2):
        if rec.get("kind") not in ("shown", "answer"):
            raise InvadersError(f"{path} line {number} is not a judgement record")
        body.append(_check_answer(rec, f"{path} line {number}"))
    return AnswersFile(path, study, body, len(torn))


class AnswerLog:
    """Appends records to an answers file, each as one write followed by fsync (one at a time:
    the judges of a server append from their own threads)."""

    def __init__(self, path: Path, study: dict):
        self.path = path
        self._lock = threading.Lock()
        if path.exists():
            existing = read_answers(path)
            theirs = {k: v for k, v in existing.study.items() if k != "created"}
            if theirs != study:
                raise InvadersError(
                    f"{path} holds a study of other clips (other recordings, --seed, --clips or "
                    "--clip-seconds); give another --out to start a new study"
                )
            self.contents = existing
            if existing.torn_bytes:  # a crash cut the last line short: it was never saved
                with open(path, "r+b") as fh:
                    fh.truncate(path.stat().st_size - existing.torn_bytes)
        else:
            if path.parent and not path.parent.is_dir():
                raise InvadersError(f"{path.parent} is not a folder")
            created = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
            write_text(path, json.dumps({**study, "created": created}) + "\n")
            self.contents = AnswersFile(path, study, [], 0)
        self._fd = os.open(path, os.O_WRONLY | os.O_APPEND)

    def append(self, record: dict) -> None:
        """Append ``record`` as one line. A write the disk refuses part-way is cut back off, so
        the next judge's line never follows half a line (which would damage the file)."""
        line = (json.dumps(record) + "\n").encode()
        with self._lock:
            size = os.fstat(self._fd).st_size
            try:
                view = memoryview(line)
                while view:
                    view = view[os.write(self._fd, view) :]
                os.fsync(self._fd)
            except OSError as exc:
                with contextlib.suppress(OSError):
                    os.ftruncate(self._fd, size)
                why = reason(exc)
                raise InvadersError(f"cannot save an answer to {self.path}: {why}") from None
            self.contents.records.append(record)

    def close(self) -> None:
        with self._lock:
            if self._fd >= 0:
                os.close(self._fd)
                self._fd = -1
