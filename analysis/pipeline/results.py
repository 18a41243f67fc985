"""Reading what the stages wrote: ``invaders evaluate``'s ``table.csv`` as rows by name
(:func:`read_table`), a run's ``metrics.csv``, and the intervals and number formats the
report and the held-out tables share. It reads CSV files only (no torch, no emulator)."""

from __future__ import annotations

import csv
import math
from pathlib import Path


def read_table(results: Path) -> dict[str, dict]:
    """``invaders evaluate``'s ``table.csv`` by row name, the reference row (the data itself,
    named after its sources) as ``human``; the reference rows of held-out players (issue 31)
    by their names, ``human-reference`` and ``human-null``. ``shaped_score_mean/std`` are its
    shaped episode score (``episode_score``, B.1), and ``ci`` holds its 95% bootstrap
    intervals by column."""
    rows = {}
    with open(results / "table.csv", newline="") as fh:
        for raw in csv.DictReader(fh):
            r = {k: _num(v) for k, v in raw.items()}
            r["shaped_score_mean"], r["shaped_score_std"] = (
                r["episode_score"],
                r["episode_score_std"],
            )
            r["ci"] = {
                k[: -len("_low")]: (r[k], r[k[: -len("_low")] + "_high"])
                for k in raw
                if k.endswith("_low") and r[k] is not None
            }
            unnumbered = r["row"] is None and r["name"] not in REFERENCE_ROWS
            rows["human" if unnumbered else str(r["name"])] = r
    return rows


#: the unnumbered rows of an evaluation with held-out players besides the data itself
#: (analysis.table.HUMAN_REFERENCE, HUMAN_NULL; not imported: the report reads only CSVs)
REFERENCE_ROWS = ("human-reference", "human-null")


def _num(v: str) -> float | str | None:
    if v == "":
        return None
    try:
        return float(v)
    except ValueError:
        return v


def interval(row: dict, key: str) -> tuple[float, float]:
    """95% interval of the mean ``key`` (``score``: the shaped score, or ``length``): the
    table's bootstrap interval, or a normal one from its standard deviation."""
    table_column = {"score": "episode_score", "length": "length_mean"}[key]
    if table_column in row.get("ci", {}):
        return row["ci"][table_column]
    col = "shaped_score" if key == "score" else key
    mean, sd, n = row[f"{col}_mean"], row[f"{col}_std"], max(row["episodes"], 1)
    half = 1.96 * sd * math.sqrt(n / max(n - 1, 1)) / math.sqrt(n)  # ddof=1 from ddof=0
    return mean - half, mean + half


def fmt_ci(ci: tuple[float, float]) -> str:
    return f"[{ci[0]:.1f}, {ci[1]:.1f}]"


def read_metrics(run: Path) -> list[dict[str, str]]:
    with open(run / "metrics.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def fmt(v, digits=3) -> str:
    return "" if v is None else f"{v:.{digits}f}"
