"""What every training command shares: devices, run folders, random-number state, progress.

A checkpoint (finding, writing, reading, checking it) is :mod:`models.checkpoint`'s alone."""

from __future__ import annotations

import csv
import hashlib
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from collector.errors import InvadersError
from collector.outputs import writable_folder, write_csv, write_json
from models.checkpoint import read_data_json, read_run_config


def resolve_device(name: str) -> torch.device:
    """``auto`` picks CUDA when present, else the CPU; asking for CUDA without one is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise InvadersError("--device cuda was asked for, but torch sees no CUDA GPU here")
    if name not in ("cpu",) and not name.startswith("cuda"):
        raise InvadersError(f"--device must be auto, cpu or cuda, not {name!r}")
    return torch.device(name)


def rng_state(rng: np.random.Generator) -> dict[str, Any]:
    """Everything needed to continue the random streams exactly (weights-only safe)."""
    return {"numpy": json.dumps(rng.bit_generator.state), "torch": torch.get_rng_state()}


def restore_rng(rng: np.random.Generator, state: dict[str, Any]) -> None:
    try:
        rng.bit_generator.state = json.loads(state["numpy"])
        torch.set_rng_state(state["torch"])
    except (ValueError, TypeError, KeyError, RuntimeError, InvadersError) as exc:
        detail = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InvadersError(f"the checkpoint's random-number state is damaged ({detail})") from None


# -- run folders ---------------------------------------------------------------------------------
class RunDir:
    """A training run's folder.

    It holds ``config.json``, ``metrics.csv``, ``checkpoint.pt`` and ``data.json``. Opening one
    checks it and that the folder can be written; nothing in it is removed until :meth:`start`,
    and ``train`` removes what a run that is refused or fails before its first checkpoint wrote
    (:meth:`remove_if_unstarted`).
    """

    def __init__(self, path: str | Path, *, resume: bool, overwrite: bool = False):
        self.path = Path(path)
        self.config_path = self.path / "config.json"
        self.metrics_path = self.path / "metrics.csv"
        self.checkpoint = self.path / "checkpoint.pt"
        self.data_path = self.path / "data.json"
        if resume:
            if not self.checkpoint.exists():
                raise InvadersError(f"cannot resume: {self.checkpoint} does not exist")
        elif self.path.exists() and any(self.path.iterdir()) and not overwrite:
            raise InvadersError(
                f"{self.path} already holds a run; pass --resume to continue it or "
                "--overwrite to start again"
            )
        if self.path.exists() and not self.path.is_dir():
            raise InvadersError(f"{self.path} exists and is not a folder")
        self.created = not self.path.exists()
        self.resumed = resume
        writable_folder(self.path)
        self.overwrite = overwrite and not resume
        self._writer = None
        self._fields: list[str] | None = None

    def start(self) -> None:
        """Begin a new run: with ``overwrite``, the old run's files go only now, once the new
        run's arguments and data have been checked."""
        self.path.mkdir(parents=True, exist_ok=True)
        if self.overwrite:
            for p in (self.config_path, self.metrics_path, self.checkpoint, self.data_path):
                p.unlink(missing_ok=True)
            self.overwrite = False

    def remove_if_unstarted(self) -> None:
        """Remove what a new run wrote before its first checkpoint (a refused or failed run,
        a full disk): a run folder without a checkpoint can neither be resumed nor used."""
        if self.resumed or self.checkpoint.exists():
            return
        self.close()
        for p in (self.config_path, self.metrics_path, self.data_path):
            p.unlink(missing_ok=True)
        self.remove_if_empty()

    def remove_if_empty(self) -> None:
        """Remove the folder this run created if nothing was written in it (a refused run)."""
        if self.created and self.path.is_dir() and not any(self.path.iterdir()):
            self.path.rmdir()

    def write_config(self, kind: str, config: Any, extra: dict[str, Any] | None = None) -> None:
        body = {"kind": kind, "config": config.to_saved(), **(extra or {})}  # (Settings)
        write_json(self.config_path, body)

    def read_config(self) -> dict[str, Any]:
        return read_run_config(self.config_path)

    def read_data(self) -> dict[str, Any]:
        """``data.json``: the recordings (path, sha256) and env config the run trained on."""
        return read_data_json(self.data_path)

    def log(self, row: dict[str, Any]) -> None:
        """Append one row to ``metrics.csv`` (columns fixed by the first row)."""
        if self._writer is None:
            new = not self.metrics_path.exists() or self.metrics_path.stat().st_size == 0
            fh = open(self.metrics_path, "a", newline="")  # noqa: SIM115 - kept open for the run
            if not new:
                with open(self.metrics_path, newline="") as rd:
                    self._fields = next(csv.reader(rd))
            else:
                self._fields = list(row)
            self._writer = (fh, csv.DictWriter(fh, fieldnames=self._fields, extrasaction="ignore"))
            if new:
                self._writer[1].writeheader()
        fh, w = self._writer
        w.writerow({k: _fmt(v) for k, v in row.items()})
        fh.flush()

    def truncate_metrics(self, step: int) -> None:
        """On resume, drop rows logged after the checkpoint (they will be redone)."""
        if not self.metrics_path.exists():
            return
        with open(self.metrics_path, newline="") as fh:
            rows = list(csv.reader(fh))
        if not rows:
            return
        i = rows[0].index("steps") if "steps" in rows[0] else None
        keep = [rows[0]] + [r for r in rows[1:] if i is None or int(float(r[i])) <= step]
        write_csv(self.metrics_path, keep)

    def close(self) -> None:
        if self._writer is not None:
            self._writer[0].close()
            self._writer = None


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return f"{v:.6g}"
    return v


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# -- progress ------------------------------------------------------------------------------------
class Progress:
    """A one-line progress bar on stderr: done/total, rate, ETA, and a few live figures."""

    def __init__(self, total: int, unit: str = "steps", start: int = 0):
        self.total, self.unit, self.start = total, unit, start
        self.t0 = time.perf_counter()
        self.last_print = 0.0
        self.tty = sys.stderr.isatty()

    def update(self, done: int, **figures: Any) -> None:
        now = time.perf_counter()
        if now - self.last_print < (0.25 if self.tty else 10.0) and done < self.total:
            return
        self.last_print = now
        rate = (done - self.start) / max(now - self.t0, 1e-9)
        eta = max(self.total - done, 0) / rate if rate > 0 else math.inf
        frac = min(max(done / self.total, 0.0), 1.0) if self.total else 1.0
        bar = "#" * int(frac * 20)
        extra = "  ".join(
            f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in figures.items()
        )
        shown = f"{rate:,.0f}" if rate >= 10 else f"{rate:.2g}"  # episodes come < 1/s
        line = (
            f"[{bar:<20}] {done:,}/{self.total:,} {self.unit}  {shown}/s  "
            f"ETA {format_duration(eta)}  {extra}"
        )
        print(
            ("\r" if self.tty else "") + line,
            end="" if self.tty else "\n",
            file=sys.stderr,
            flush=True,
        )

    def close(self) -> None:
        if self.tty:
            print(file=sys.stderr)


def format_duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--"
    s = int(seconds)
    return (
        f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"
        if s >= 3600
        else f"{s // 60:02d}:{s % 60:02d}"
    )
