"""The comparison table (thesis appendix A, Table A.1) and its plots (figures 5.5-5.10): the
writers of ``invaders evaluate``. They only format :class:`Row` objects; nothing here plays or
computes a statistic."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from analysis.statistics import ACTION_SMOOTHING, INTERVAL_KEYS, TABLE_A1
from collector.outputs import atomic_write, writable_folder, write_csv, write_text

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
    "in_sample",
    "c2st_accuracy",
    "c2st_p",
    "c2st_vs_reference_p",
    "c2st_behaviour_accuracy",
    "c2st_behaviour_p",
    "c2st_null_sd",
    "c2st_null_p95",
    "score_p",
    "length_p",
    "action_pair_p",
    "judged_human",
    "judgements",
]
#: columns with an interval of their own (not the bootstrap's): Wilson, the c2st's
OWN_INTERVALS = ("judged_human", "c2st_accuracy", "c2st_behaviour_accuracy")
#: the reference rows of an evaluation with held-out or reference players (issue 31)
HUMAN_REFERENCE, HUMAN_NULL = "human-reference", "human-null"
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
    #: whether a component of the row (its policy, a hybrid's discriminator) was trained on
    #: an episode of the human data it is compared with (None: unknown or not a trained row)
    in_sample: bool | None = None
    #: the classifier two-sample test against the human data (NOT from the thesis): held-out
    #: accuracy (0.5: indistinguishable), its 95% interval in ``intervals``, permutation p
    c2st_accuracy: float | None = None
    c2st_p: float | None = None
    c2st_seconds: float | None = None  # its cost, for the report (not a column)
    #: one-sided p of this row's c2st accuracy above the human-reference row's
    c2st_vs_reference_p: float | None = None
    #: the behaviour-only c2st (actions and the ship's track, clips of like game phase)
    c2st_behaviour_accuracy: float | None = None
    c2st_behaviour_p: float | None = None
    #: the human-null row only: sd and 95th percentile of its c2st accuracy over the draws
    c2st_null_sd: float | None = None
    c2st_null_p95: float | None = None
    #: ``--matched N:K`` (issue 37, :mod:`analysis.matched`): the row's continuations from the
    #: people's recorded moments against the people's own next K steps (None without it)
    matched_likelihood: float | None = None
    matched_action_kl: float | None = None
    matched_pair_kl: float | None = None
    matched_lives_lost: float | None = None
    matched_score: float | None = None
    c2st_matched_accuracy: float | None = None
    c2st_matched_p: float | None = None
    matched_seconds: float | None = None  # its cost, for the report (not a column)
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
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{digits}g}" if math.isfinite(v) else str(v)
    return str(v)


#: the columns ``--matched`` adds after :data:`COLUMNS` (:data:`analysis.matched.MATCHED_COLUMNS`),
#: each but the p with its interval; a table without ``--matched`` has none of them
MATCHED_COLUMNS = (
    "matched_likelihood",
    "matched_action_kl",
    "matched_pair_kl",
    "matched_lives_lost",
    "matched_score",
    "c2st_matched_accuracy",
    "c2st_matched_p",
)
MATCHED_INTERVALS = MATCHED_COLUMNS[:-1]


def _columns(matched: bool) -> list[str]:
    return [*COLUMNS, *MATCHED_COLUMNS] if matched else COLUMNS


def _has_interval(c: str) -> bool:
    return c in INTERVAL_KEYS or c in OWN_INTERVALS or c in MATCHED_INTERVALS


def csv_header(matched: bool = False) -> list[str]:
    out = []
    for c in _columns(matched):
        out.append(c)
        if _has_interval(c):
            out += [f"{c}_low", f"{c}_high"]
    return out


def _csv_cells(row: Row, matched: bool = False) -> list[str]:
    d = asdict(row)
    out = []
    for c in _columns(matched):
        out.append(_number(d[c]))
        if _has_interval(c):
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
        "`in_sample`: yes where a component of the row (its policy run, a hybrid's "
        "discriminator run) was trained on an episode of the human data it is compared with "
        "(by the runs' data.json, validation episodes included): its statistics against that "
        "data, the policy likelihood above all, are not evidence of generalisation; compare "
        "rows on players no component saw (`--holdout-players`). Empty: not a trained row, or "
        "a checkpoint file without its run folder."
    )
    lines.append(
        "`c2st_accuracy` (NOT from the thesis): a classifier two-sample test (Lopez-Paz & "
        "Oquab 2017, `analysis.c2st`) of behaviour and game state: a logistic regression on "
        "features of 32-step clips (actions, action pairs, the ship's track, the screen) "
        "learns to tell the row's clips from the human data's, with folds grouped by player "
        "in a sample of at least 5 players, else by episode (a rollout, a single-player "
        "recording), so no episode is in both training and test; its held-out accuracy with "
        "a 95% interval (the permutation null's spread moved to the accuracy: "
        "`analysis.c2st`), and `c2st_p`, a permutation test refitted on relabelled groups. "
        "0.5: the classifier cannot tell them apart. It sees clips, not whole games: a row "
        "can pass it and still differ in score or length. The screen features also tell how "
        "far into a game a clip is, so longer games differ from shorter ones there: "
        "`c2st_behaviour_accuracy` and `c2st_behaviour_p` are the same test on the action and "
        "ship-track features alone, with clips matched by game phase (aliens left, step in "
        "the episode; `analysis.c2st.c2st_behaviour`)."
    )
    lines.append(
        "`human-reference` and `human-null` (NOT from the thesis; with `--holdout-players` or "
        "`--reference-players`): `human-reference` is the other players' recordings (the "
        "reference players) as a row against the scored players, through the same statistics "
        "and c2st as any row: what a perfect imitator of the training players scores. "
        "`human-null` splits the scored episodes in two at random (by player where there are "
        "at least 10 players, else by episode), `--null-draws` times, and tests one half "
        "against the other: its `c2st_accuracy` is the mean over the draws, `c2st_null_sd` "
        "and `c2st_null_p95` their sd and 95th percentile (how far from 0.5 chance alone goes "
        "at this sample size; its other columns are the first draw's halves). "
        "`c2st_vs_reference_p`: a one-sided test that the row's c2st accuracy is above the "
        "human-reference row's: z = (acc_row - acc_ref) / sqrt(se_row^2 + se_ref^2), each "
        "standard error the half-width of its 95% interval / 1.96, p = 1 - Phi(z) (the two "
        "rows share the scored clips, so treating them as independent overstates the spread "
        "of the difference: the test is conservative). A row is indistinguishable from people "
        "only in this sense, relative to the reference: a large p says the classifier tells "
        "it from the scored players no better than it tells other people from them; it never "
        "means that the interval contains 0.5."
    )
    lines.append(
        "`judged_human`: the share of a source's clips that people judged human in "
        "`invaders judge`, with its Wilson 95% interval, of `judgements` answers (empty "
        "without `--judgements`)."
    )
    return "\n\n".join(lines)


def write_table(
    rows: list[Row],
    out: Path,
    *,
    bootstrap: int = 0,
    notes: list[str] = (),
    matched: str | None = None,
) -> None:
    """``table.csv`` (intervals as ``<column>_low``/``_high``) and ``table.md``
    (``value [low, high]``) with the conventions in a note beneath, and ``notes`` (e.g. agents
    compared across environments by ``--allow-other-env``) under it. ``matched``: the
    evaluation's ``--matched N:K``, whose columns (:data:`MATCHED_COLUMNS`) and note follow."""
    writable_folder(out)
    on = matched is not None
    columns = _columns(on)
    write_csv(out / "table.csv", [csv_header(on), *(_csv_cells(r, on) for r in rows)])
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        lines.append("| " + " | ".join(_md_cell(r, c) for c in columns) + " |")
    note = table_note(bootstrap) + ("\n\n" + matched_note(matched) if on else "")
    extra = "".join(f"\nNote: {n} (allowed by --allow-other-env).\n" for n in notes)
    write_text(out / "table.md", "\n".join(lines) + "\n\n" + note + "\n" + extra)


def matched_note(matched: str) -> str:
    """The note on ``--matched N:K``'s columns."""
    n, k = matched.split(":")
    return (
        f"Matched columns (`--matched {matched}`, issue 37, NOT from the thesis, "
        "`analysis.matched`, docs/takeover.md): each row's policy continues the scored "
        f"people's games for {k} agent steps from each of {n} recorded moments (the same "
        "starts for every row), and its continuations are compared with the people's own "
        f"next {k} steps from the same starts. `matched_likelihood`: mean over starts of the "
        f"mean ln pi(a | s) of the person's next {k} actions; `matched_action_kl` / "
        "`matched_pair_kl`: the action and action-pair KLs (as above) of the continuations "
        "against the people's windows; `matched_lives_lost` / `matched_score`: mean lives "
        f"lost and game points over the {k} steps (the unnumbered row: the people's own); "
        "intervals: 95% percentile bootstrap over starts (both sides of a start redrawn "
        "together). `c2st_matched_accuracy` / `c2st_matched_p`: the classifier two-sample "
        "test on 32-step clips of the continuations against the people's clips from the same "
        "starts, folds grouped by start (starts whose windows share a step: one group), the "
        "null swapping the two sides within groups (its interval calibrated as the c2st's). "
        "`human-reference`'s matched columns are its matched twin: other players' "
        "continuations from these starts do not exist, so they are the null of the people's "
        "own windows split in two (half the groups of starts against the other half, by the "
        "KLs and the unpaired c2st; its lives lost and score are the people's own). Rows of "
        "existing "
        "recordings (`--compare`) cannot continue a game and have none."
    )


#: The columns ``invaders evaluate`` prints (``--verbose``: all of them), with the short names
#: that keep the summary within a terminal's width. Columns empty in every row are left out.
HEADLINE = {
    "policy_likelihood": "loglik",
    "episode_score": "score",
    "reward_score": "reward_z",
    "length_score": "length_z",
    "action_pair_kl": "pair_kl",
    "discriminator_reward": "disc_reward",
    "c2st_accuracy": "c2st",
    "c2st_vs_reference_p": "vs_ref_p",
    "c2st_behaviour_accuracy": "c2st_beh",
    "matched_lives_lost": "m_lives",
    "c2st_matched_accuracy": "c2st_m",
    "judged_human": "judged_human",
}
#: what each short name is, for the summary's key
HEADLINE_KEY = {
    "loglik": "policy_likelihood (eq. 4.5, nats/step)",
    "score": "mean shaped episode score",
    "reward_z": "reward Z-score (eq. 4.1)",
    "length_z": "length Z-score (eq. 4.2)",
    "pair_kl": "action-pair KL (4.2.4)",
    "disc_reward": "discriminator reward (eq. 4.4)",
    "c2st": "classifier two-sample accuracy (0.5: chance; read it against human-reference)",
    "vs_ref_p": "p of a c2st accuracy above human-reference's",
    "c2st_beh": "behaviour-only classifier two-sample accuracy",
    "m_lives": "lives lost over the --matched K steps",
    "c2st_m": "matched (paired by start) classifier two-sample accuracy",
    "judged_human": "share judged human",
}
#: hybrid rows a summary shows at most (evenly spaced in lambda, the first and last included)
SUMMARY_SWEEP_ROWS = 10


def summary(rows: list[Row], out: Path, *, bootstrap: int = 0, notes: list[str] = ()) -> str:
    """What ``invaders evaluate`` prints: the headline columns of the rows (of a long hybrid
    sweep, :data:`SUMMARY_SWEEP_ROWS` of its rows), with no intervals, a key to the short
    names, and where the full table and its notes are."""
    sweep = [r for r in rows if r.lam is not None]
    shown, skipped = rows, 0
    if len(sweep) > SUMMARY_SWEEP_ROWS:
        picks = {round(i) for i in np.linspace(0, len(sweep) - 1, SUMMARY_SWEEP_ROWS)}
        keep = {id(sweep[i]) for i in picks}
        shown = [r for r in rows if r.lam is None or id(r) in keep]
        skipped = len(rows) - len(shown)
    columns = ["row", "name"] + (["lam"] if sweep else [])
    columns += [c for c in HEADLINE if any(getattr(r, c) is not None for r in rows)]
    columns.append("episodes")
    header = [HEADLINE.get(c, c) for c in columns]
    cells = [[_number(getattr(r, c), 4) for c in columns] for r in shown]
    widths = [max(len(h), *(len(row[k]) for row in cells)) for k, h in enumerate(header)]

    def line(values: list[str]) -> str:
        cells = [  # names left, numbers right
            v.ljust(w) if c == "name" else v.rjust(w)
            for c, v, w in zip(columns, values, widths, strict=True)
        ]
        return "| " + " | ".join(cells) + " |"

    lines = [line(header), "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
    lines += [line(row) for row in cells]
    if skipped:
        lines.append(f"({skipped} of the {len(sweep)} hybrid rows not shown)")
    key = [f"{h}: {HEADLINE_KEY[h]}" for h in header if h in HEADLINE_KEY]
    lines.append("; ".join(key) + ".")
    matched = any(r.matched_lives_lost is not None for r in rows)
    intervals = ", with 95% intervals and p-values" if bootstrap else ""
    full = f"{len(_columns(matched))} columns{intervals}"
    lines.append(
        f"{len(rows)} row{'s' if len(rows) != 1 else ''} ({full}) and the notes on how to read "
        f"them: {out / 'table.md'} and {out / 'table.csv'}"
        + (f"; plots in {out / 'plots'}" if (out / "plots").is_dir() else "")
    )
    if notes:
        lines.append(
            f"table.md notes {len(notes)} agent{'s' if len(notes) != 1 else ''} played in "
            "another environment than the human data (--allow-other-env)"
        )
    return "\n".join(lines) + "\n"


def table_notes(out: Path) -> list[str]:
    """The ``notes`` that :func:`write_table` wrote under ``out/table.md``'s table."""
    text = (out / "table.md").read_text()
    return [line[len("Note: ") :] for line in text.splitlines() if line.startswith("Note: ")]


#: each statistic's y-axis: what its numbers are
Y_LABELS = {
    "policy_likelihood": "mean ln pi(human action | s)",
    "discriminator_reward": "mean -ln(1 - D(s, a)) per step",
    "episode_score": "shaped points per episode",
    "reward_score": "Z (human SDs from the human mean)",
    "action_pair_kl": "D_KL(human || row), nats",
    "length_score": "Z (human SDs from the human mean)",
}
CAPTION = (
    "Each statistic against the hybrid's lambda (solid) and the other rows (dashed). "
    "Shaded: 95% bootstrap intervals, drawn where they can be estimated."
)


def _finite(interval) -> bool:
    return interval is not None and all(math.isfinite(b) for b in interval)


def draw_panel(ax, rows: list[Row], key: str) -> str | None:
    """One statistic of a sweep on ``ax``: the hybrid rows against lambda with their 95%
    intervals as a band, the other rows as dashed lines with theirs. An interval with an infinite
    bound (a Z-score against a resample of too few human episodes, which can have no spread) is
    not drawn; the panel says so. Returns that note, or ``None``."""
    sweep = [r for r in rows if r.lam is not None]
    refs = [r for r in rows if r.lam is None]
    lams = np.array([r.lam for r in sweep], dtype=np.float64)
    ax.plot(lams, [getattr(r, key) for r in sweep], "o-", ms=3, color="C0", label="hybrid")
    for i, r in enumerate(refs):  # one colour per reference row in every panel
        if getattr(r, key) is not None:
            ax.axhline(getattr(r, key), linestyle="--", color=f"C{i + 1}", label=r.name)
    bands = [r.intervals.get(key) for r in sweep]
    ok = np.array([_finite(b) for b in bands])
    if ok.any():
        low, high = np.array([b if _finite(b) else (np.nan, np.nan) for b in bands]).T
        ax.fill_between(lams, low, high, where=ok, alpha=0.25, color="C0", linewidth=0)
    with_interval = ["hybrid"] if any(b is not None for b in bands) else []
    missing = with_interval if not ok.all() else []
    for i, r in enumerate(refs):
        if getattr(r, key) is None or key not in r.intervals:
            continue
        with_interval = [*with_interval, r.name]
        if _finite(r.intervals[key]):
            ax.axhspan(*r.intervals[key], color=f"C{i + 1}", alpha=0.12, linewidth=0)
        else:
            missing = [*missing, r.name]
    ax.set_xlabel("lambda")
    ax.set_ylabel(Y_LABELS[key], fontsize=9)
    note = None
    if missing:
        human = next((r.episodes for r in refs if r.row is None), None)
        few = f"{human} human episodes are" if human is not None else "n is"
        shown = "" if missing == with_interval else " for " + ", ".join(missing)
        note = f"no 95% interval{shown}: {few} too few (a resample can have no spread)"
        ax.annotate(
            note, xy=(0.5, 1.0), xycoords="axes fraction", xytext=(0, 3),
            textcoords="offset points", ha="center", va="bottom", fontsize=8, style="italic",
        )  # fmt: skip
        ax.set_title(TITLES[key], pad=16)
    else:
        ax.set_title(TITLES[key])
    return note


def panel_figure(rows: list[Row], key: str):
    """One statistic's figure, its legend beside the axes (never over the data)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4), dpi=100)
    draw_panel(ax, rows, key)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0)
    fig.tight_layout()
    return fig


def sweep_figure(rows: list[Row], keys: list[str]):
    """All the statistics in one figure: one legend for every panel beneath them, and the
    caption above them."""
    import matplotlib.pyplot as plt

    cols = min(3, len(keys))
    nrows = -(-len(keys) // cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(5.5 * cols, 3.8 * nrows + 0.8), dpi=100)
    for ax, key in zip(np.ravel(axes), keys, strict=False):
        draw_panel(ax, rows, key)
    for ax in np.ravel(axes)[len(keys) :]:
        ax.set_visible(False)
    found: dict[str, object] = {}  # every label once, from whichever panel has it
    for ax in np.ravel(axes)[: len(keys)]:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            found.setdefault(label, handle)
    order = ["hybrid", *(r.name for r in rows if r.lam is None)]  # the rows' colour order
    legend = {label: found[label] for label in order if label in found}
    fig.legend(
        list(legend.values()), list(legend), loc="lower center", ncol=min(8, len(legend)),
        fontsize=10, frameon=False,
    )  # fmt: skip
    fig.suptitle(CAPTION, fontsize=12)
    lines = 1 + (len(legend) - 1) // 8
    fig.tight_layout(rect=(0, (0.15 + 0.25 * lines) / fig.get_figheight(), 1, 1))
    return fig


def write_plots(rows: list[Row], folder: Path) -> list[Path]:
    """Figures 5.5-5.10: each statistic against lambda, with its 95% interval as a band, and
    the other rows as reference lines with theirs; one PNG per statistic, and ``sweep.png``
    with all six."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    writable_folder(folder)
    sweep = [r for r in rows if r.lam is not None]
    keys = [k for k in TITLES if all(getattr(r, k) is not None for r in sweep)]
    figures = [(f"{key}.png", lambda key=key: panel_figure(rows, key)) for key in keys]
    if keys:
        figures.append(("sweep.png", lambda: sweep_figure(rows, keys)))
    written = []
    for name, draw in figures:
        fig = draw()
        try:  # atomically, never over something that is not a regular file
            atomic_write(folder / name, lambda tmp, fig=fig: fig.savefig(tmp, format="png"))
        finally:
            plt.close(fig)
        written.append(folder / name)
    return written
