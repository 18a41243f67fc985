"""The comparison table (thesis appendix A, Table A.1) and its plots (figures 5.5-5.10): the
writers of ``invaders evaluate``. They only format :class:`Row` objects; nothing here plays or
computes a statistic."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from analysis.statistics import ACTION_SMOOTHING, INTERVAL_KEYS, TABLE_A1
from collector.outputs import write_csv, write_text

COLUMNS = [
    "row",
    "name",
    "source",
    "lam",
    *TABLE_A1,
    "action_kl",
    "episode_score_std",
    "raw_reward_score",
    "raw_score_mean",
    "raw_score_std",
    "length_mean",
    "length_std",
    "episodes",
    "score_p",
    "length_p",
    "action_pair_p",
    "judged_human",
    "judgements",
]
TITLES = {
    "policy_likelihood": "Policy likelihood (eq. 4.5)",
    "discriminator_reward": "Discriminator reward (eq. 4.4)",
    "episode_score": "Episode score (mean shaped, B.1)",
    "reward_score": "Reward Z-score (eq. 4.1, shaped)",
    "action_pair_kl": "Action pair KL-div (4.2.4)",
    "length_score": "Length Z-score (eq. 4.2)",
}


@dataclass
class Row:
    """One row of the table: a candidate (or the reference data) against the human data."""

    row: int | None  # numbered from the first candidate; None for the reference row
    name: str
    source: str  # the recordings' source(s), e.g. "human", "agent:a2c", "scripted:shield_shoot"
    lam: float | None
    policy_likelihood: float | None
    reward_score: float  # eq. 4.1 on the shaped episode return (Table A.1 "Reward Z-Score")
    episode_score: float  # mean shaped episode return (Table 5.1 / A.1 "Episode Score")
    length_score: float
    discriminator_reward: float | None
    action_pair_kl: float
    action_kl: float
    episode_score_std: float
    raw_reward_score: float  # eq. 4.1 on raw game points
    raw_score_mean: float  # raw game points
    raw_score_std: float
    length_mean: float  # agent steps
    length_std: float
    episodes: int
    score_p: float | None = None  # permutation tests against the human data
    length_p: float | None = None
    action_pair_p: float | None = None
    judged_human: float | None = None  # share of clips people judged human (Wilson interval)
    judgements: int | None = None  # number of answers
    #: 95% intervals by column: bootstrap for the statistics, Wilson for ``judged_human``.
    intervals: dict[str, tuple[float, float]] = field(default_factory=dict)


def _number(v, digits: int = 6) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.{digits}g}" if math.isfinite(v) else str(v)
    return str(v)


def csv_header() -> list[str]:
    out = []
    for c in COLUMNS:
        out.append(c)
        if c in INTERVAL_KEYS or c == "judged_human":
            out += [f"{c}_low", f"{c}_high"]
    return out


def _csv_cells(row: Row) -> list[str]:
    d = asdict(row)
    out = []
    for c in COLUMNS:
        out.append(_number(d[c]))
        if c in INTERVAL_KEYS or c == "judged_human":
            low, high = row.intervals.get(c, (None, None))
            out += [_number(low), _number(high)]
    return out


def _md_cell(row: Row, column: str) -> str:
    value = getattr(row, column)
    if column in row.intervals and value is not None:
        low, high = row.intervals[column]
        return f"{_number(value, 4)} [{_number(low, 4)}, {_number(high, 4)}]"
    return _number(value, 4)


def table_note(bootstrap: int) -> str:
    lines = [
        "Episode score and reward Z-score are on the thesis's shaped reward (B.1: +1 per alien "
        "shot, -5 per life lost), as in Tables 5.1 and A.1; `raw_*` columns are raw game "
        "points. Reward and length scores are Z-scores (divided by the human standard "
        "deviation; `analysis.statistics` documents the printed-variance variant). KLs are "
        f"D_KL(human || agent) with {ACTION_SMOOTHING} pseudo-counts per cell. Episode lengths "
        "are agent steps. Rows are numbered from the first candidate; the unnumbered row is "
        "the human data compared with itself.",
    ]
    if bootstrap:
        lines.append(
            f"`value [low, high]`: 95% percentile bootstrap intervals from {bootstrap} "
            "resamples of episodes (each resample redraws the row's episodes and, "
            "independently, the human episodes, with replacement; seeded). `score_p`, "
            "`length_p` and `action_pair_p` are two-sample permutation tests of the row's "
            f"episodes against the human episodes ({bootstrap} shuffles of the episode labels; "
            "statistics |difference of mean shaped scores|, |difference of mean lengths| and "
            "the action-pair KL; p = (1 + #{T* >= T}) / (1 + shuffles))."
        )
    lines.append(
        "`judged_human`: the share of a source's clips that people judged human in "
        "`invaders judge`, with its Wilson 95% interval, of `judgements` answers (empty "
        "without `--judgements`)."
    )
    return "\n\n".join(lines)


def write_table(rows: list[Row], out: Path, *, bootstrap: int = 0, notes: list[str] = ()) -> None:
    """``table.csv`` (intervals as ``<column>_low``/``_high``) and ``table.md``
    (``value [low, high]``) with the conventions in a note beneath, and ``notes`` (e.g. agents
    compared across environments by ``--allow-other-env``) under it."""
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "table.csv", [csv_header(), *(_csv_cells(r) for r in rows)])
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        lines.append("| " + " | ".join(_md_cell(r, c) for c in COLUMNS) + " |")
    extra = "".join(f"\nNote: {n} (allowed by --allow-other-env).\n" for n in notes)
    write_text(out / "table.md", "\n".join(lines) + "\n\n" + table_note(bootstrap) + "\n" + extra)


def write_plots(rows: list[Row], folder: Path) -> list[Path]:
    """Figures 5.5-5.10: each statistic against lambda, with its 95% interval as a band, and
    the other rows as reference lines with theirs; one PNG per statistic, and ``sweep.png``
    with all six."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    sweep = [r for r in rows if r.lam is not None]
    refs = [r for r in rows if r.lam is None]
    keys = [k for k in TITLES if all(getattr(r, k) is not None for r in sweep)]

    def draw(ax, key: str) -> None:
        lams, ys = [r.lam for r in sweep], [getattr(r, key) for r in sweep]
        ax.plot(lams, ys, "o-", ms=3, label="hybrid")
        for i, r in enumerate(refs):  # one colour per reference row in every panel
            if getattr(r, key) is not None:
                ax.axhline(getattr(r, key), linestyle="--", color=f"C{i + 1}", label=r.name)
        # Bands after the lines: an infinite bound (a score against a resample of a constant
        # human set) runs to the edge of the view that the finite values set.
        finite = [b for r in rows for b in r.intervals.get(key, ()) if math.isfinite(b)]
        if finite:
            ax.update_datalim([(lams[0], min(finite)), (lams[0], max(finite))])
            ax.autoscale_view()
        bottom, top = ax.get_ylim()
        bands = [r.intervals.get(key) for r in sweep]
        if all(bands):
            low, high = np.clip(np.array(bands, dtype=np.float64).T, bottom, top)
            ax.fill_between(lams, low, high, alpha=0.25, color="C0", linewidth=0)
        for i, r in enumerate(refs):
            if getattr(r, key) is not None and key in r.intervals:
                low, high = np.clip(r.intervals[key], bottom, top)
                ax.axhspan(low, high, color=f"C{i + 1}", alpha=0.12, linewidth=0)
        ax.set_ylim(bottom, top)
        ax.set_xlabel("lambda")
        ax.set_title(TITLES[key])
        ax.legend(fontsize=8)

    written = []
    for key in keys:
        fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
        draw(ax, key)
        fig.tight_layout()
        fig.savefig(folder / f"{key}.png")
        plt.close(fig)
        written.append(folder / f"{key}.png")
    if keys:
        cols = min(3, len(keys))
        nrows = -(-len(keys) // cols)
        fig, axes = plt.subplots(nrows, cols, figsize=(5 * cols, 3.6 * nrows), dpi=100)
        for ax, key in zip(np.ravel(axes), keys, strict=False):
            draw(ax, key)
        for ax in np.ravel(axes)[len(keys) :]:
            ax.set_visible(False)
        fig.suptitle("shaded: 95% intervals", fontsize=9)
        fig.tight_layout()
        fig.savefig(folder / "sweep.png")
        plt.close(fig)
        written.append(folder / "sweep.png")
    return written
