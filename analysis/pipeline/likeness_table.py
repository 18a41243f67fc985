"""The held-out table of ``benchmarks/human_likeness.py`` (and the report's issue 20 tables):
both evaluations' rows merged (:func:`merged_rows`), issue 20's goal imitator criteria read
against the reference rows of issue 31 (:func:`criteria`), as markdown (:func:`table_lines`),
CSV (:func:`write_csv`) and the c2st figure (:func:`plot_c2st`)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from analysis.pipeline.results import REFERENCE_ROWS, interval, read_table
from collector.outputs import atomic_write, write_text
from collector.outputs import write_csv as write_csv_file

if TYPE_CHECKING:
    from analysis.pipeline.stages import Pipeline

#: the reference rows of an evaluation with held-out players (analysis.table's names)
HUMAN_REFERENCE, HUMAN_NULL = REFERENCE_ROWS
#: criterion (c) with a reference row: the row's c2st is not above the reference's at this level
ALPHA = 0.05
#: the BC rows criterion (a) reads: a row must reach the higher of their likelihoods (issue 32:
#: "at least BC's, pixels and objects")
BC_ROWS = ("bc", "bc-objects")

#: the table's columns: (header, table.csv column, digits)
COLUMNS = (
    ("policy likelihood", "policy_likelihood", 3),
    ("shaped score", "episode_score", 1),
    ("length", "length_mean", 0),
    ("c2st accuracy", "c2st_accuracy", 3),
    ("behaviour c2st", "c2st_behaviour_accuracy", 3),
)


def merged_rows(
    a2c_results: Path, bc_results: Path, prefix: str = "", more: dict[str, Path] | None = None
) -> dict[str, dict]:
    """Both evaluations' rows by name, the hybrids named after their base; ``human`` once.
    ``prefix``: the stage prefix of the runs, taken off their rows' names (evaluate names a
    row after its run folder: ``heldout-bc`` is the table's ``bc``). ``more``: further
    hybrids' evaluations by their base row (``human_likeness.HYBRIDS``)."""
    rows = {}
    evaluations = (("a2c", a2c_results), ("bc", bc_results), *(more or {}).items())
    for base, results in evaluations:
        for name, r in read_table(results).items():
            name = f"{base}-{name}" if r.get("lam") is not None else name.removeprefix(prefix)
            rows.setdefault(name, r)
    return rows


def criteria(rows: dict[str, dict]) -> dict[str, dict[str, bool | None]]:
    """Issue 20's goal imitator criteria for each candidate row: (a) a policy likelihood at
    least BC's (the higher of :data:`BC_ROWS`' where both are rows), (b) mean shaped score
    and length inside the human 95% intervals, (c) with a ``human-reference`` row (held-out
    players, issue 31): a c2st accuracy not above the reference's (``c2st_vs_reference_p``
    >= :data:`ALPHA`): the classifier tells the row from the scored players no better than
    it tells other people from them; without one, the lowest c2st accuracy of all rows.
    None: the row lacks the figure."""
    human = rows["human"]
    score_ci, length_ci = interval(human, "score"), interval(human, "length")
    candidates = {n: r for n, r in rows.items() if n != "human" and n not in REFERENCE_ROWS}
    relative = HUMAN_REFERENCE in rows
    bcs = [candidates.get(n, {}).get("policy_likelihood") for n in BC_ROWS]
    bc = max((x for x in bcs if x is not None), default=None)
    c2sts = [r["c2st_accuracy"] for r in candidates.values() if r.get("c2st_accuracy") is not None]
    out = {}
    for name, r in candidates.items():
        ll, acc = r.get("policy_likelihood"), r.get("c2st_accuracy")
        inside = (
            score_ci[0] <= r["episode_score"] <= score_ci[1]
            and length_ci[0] <= r["length_mean"] <= length_ci[1]
        )
        if relative:
            vs = r.get("c2st_vs_reference_p")
            c = None if vs is None else vs >= ALPHA
        else:
            c = None if acc is None else acc <= min(c2sts)
        out[name] = {"a": None if ll is None or bc is None else ll >= bc, "b": inside, "c": c}
    return out


def _cell(r: dict, column: str, digits: int) -> str:
    value = r.get(column)
    if value is None:
        return ""
    text = f"{value:.{digits}f}"
    if column == "c2st_accuracy" and r.get("c2st_null_sd") is not None:  # human-null
        return text + f" (sd {r['c2st_null_sd']:.{digits}f}, p95 {r['c2st_null_p95']:.{digits}f})"
    ci = r.get("ci", {}).get(column)
    if ci and (r["row"] is not None or r.get("name") == HUMAN_REFERENCE):
        text += f" [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"
    return text


def _p(r: dict, column: str) -> str:
    return "" if r.get(column) is None else f"{r[column]:.3f}"


def reference_lines(rows: dict[str, dict]) -> list[str]:
    """What the reference rows say, in sentences (none without them)."""
    ref, null = rows.get(HUMAN_REFERENCE), rows.get(HUMAN_NULL)
    if ref is None or ref.get("c2st_accuracy") is None:
        return []
    text = (
        f"Reference: the other players' own recordings score c2st {ref['c2st_accuracy']:.3f} "
        "against the scored players (`human-reference`: a perfect imitator of the training "
        "players would score about this)"
    )
    if null is not None and null.get("c2st_accuracy") is not None:
        text += (
            f"; the scored episodes split in two score {null['c2st_accuracy']:.3f} on average "
            f"(sd {null['c2st_null_sd']:.3f}, 95th percentile {null['c2st_null_p95']:.3f}: "
            "`human-null`, how far from 0.5 chance alone goes at this sample size)"
        )
    return [
        text + ". A row passes (c) when its accuracy is not significantly above the "
        f"reference's (`vs ref p` >= {ALPHA}, a one-sided test, `analysis.evaluate."
        "vs_reference_p`); that says the classifier tells it from the scored players no better "
        "than it tells other people from them, not that the two cannot be told apart."
    ]


def _mark(value: bool | None) -> str:
    return "" if value is None else ("yes" if value else "no")


def table_lines(rows: dict[str, dict], header: str) -> list[str]:
    met = criteria(rows)
    human = rows["human"]
    score_ci, length_ci = interval(human, "score"), interval(human, "length")
    lines = [
        header,
        "",
        "| row | in_sample | " + " | ".join(h for h, _, _ in COLUMNS) + " | c2st p | vs ref p "
        "| (a) | (b) | (c) |",
        "|---|---|" + "---|" * (len(COLUMNS) + 5),
    ]
    for name, r in rows.items():
        cells = [_cell(r, c, d) for _, c, d in COLUMNS]
        if name == "human":
            cells[1] += f" [{score_ci[0]:.1f}, {score_ci[1]:.1f}]"
            cells[2] += f" [{length_ci[0]:.0f}, {length_ci[1]:.0f}]"
        m = met.get(name, {})
        p, vs = _p(r, "c2st_p"), _p(r, "c2st_vs_reference_p")
        marks = [_mark(m.get(k)) for k in "abc"]
        lines.append(
            f"| {name} | {r.get('in_sample') or ''} | " + " | ".join([*cells, p, vs, *marks]) + " |"
        )
    goal = [n for n, m in met.items() if all(m.values())]
    relative = HUMAN_REFERENCE in rows
    c_text = (
        f"(c) c2st accuracy not above the human-reference row's (vs ref p >= {ALPHA})"
        if relative
        else "(c) the lowest c2st accuracy of all rows (no reference rows: no held-out players)"
    )
    both = all(n in rows for n in BC_ROWS)
    bc_text = "the higher of bc's and bc-objects'" if both else "BC's"
    lines += [
        "",
        "Intervals are 95%: the table's bootstrap intervals for the rows, normal intervals of "
        "the mean for the human row's score and length (the range criterion (b) uses). "
        f"(a) policy likelihood >= {bc_text}; (b) mean shaped score and length inside the human "
        f"intervals; {c_text}. Rows meeting all three: "
        + (", ".join(goal) if goal else "none")
        + ".",
    ]
    reference = reference_lines(rows)
    return lines + (["", *reference] if reference else [])


def write_csv(rows: dict[str, dict], path: Path) -> None:
    met = criteria(rows)
    keys = ["name", "in_sample"]
    for _, c, _ in COLUMNS:
        keys += [c, f"{c}_low", f"{c}_high"]
    keys += ["c2st_p", "c2st_vs_reference_p", "c2st_null_sd", "c2st_null_p95", "episodes"]
    keys += ["criterion_a", "criterion_b", "criterion_c"]
    table = [keys]
    for name, r in rows.items():
        line = [name, r.get("in_sample")]
        for _, c, _ in COLUMNS:
            ci = r.get("ci", {}).get(c, (None, None))
            line += [r.get(c), *ci]
        m = met.get(name, {})
        line += [r.get(k) for k in ("c2st_p", "c2st_vs_reference_p", "c2st_null_sd")]
        line += [r.get("c2st_null_p95"), r.get("episodes"), *(m.get(k) for k in "abc")]
        table.append(["" if v is None else v for v in line])
    write_csv_file(path, table)


def plot_c2st(rows: dict[str, dict], path: Path) -> None:
    """c2st accuracy per row with its 95% interval; 0.5 (cannot tell) marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    named = [(n, r) for n, r in rows.items() if r.get("c2st_accuracy") is not None]
    fig, ax = plt.subplots(figsize=(6.5, 0.45 * len(named) + 1.2))
    for i, (_, r) in enumerate(reversed(named)):
        acc = r["c2st_accuracy"]
        low, high = r.get("ci", {}).get("c2st_accuracy", (acc, acc))
        ax.errorbar(acc, i, xerr=[[acc - low], [high - acc]], fmt="o", color="C0", capsize=3)
    ax.set_yticks(range(len(named)), [n for n, _ in reversed(named)])
    ax.axvline(0.5, color="grey", linestyle="--", label="0.5: cannot tell from the data")
    ref, null = rows.get(HUMAN_REFERENCE, {}), rows.get(HUMAN_NULL, {})
    if ref.get("c2st_accuracy") is not None:
        ax.axvline(ref["c2st_accuracy"], color="C2", label="human-reference (other players)")
    if null.get("c2st_null_p95") is not None:
        ax.axvspan(0.5, null["c2st_null_p95"], color="grey", alpha=0.15,
                   label="human-null: up to its 95th percentile")  # fmt: skip
    ax.set_xlim(0.4, 1.02)
    ax.set_xlabel("c2st accuracy against the scored players (95% interval)")
    ax.legend(loc="upper left", fontsize=8)  # the left of the plot is empty
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=120, format="png"))
    plt.close(fig)


def write_table(
    p: Pipeline, a2c_results: Path, bc_results: Path, what: str, more: dict[str, Path] | None = None
) -> Path:
    rows = merged_rows(a2c_results, bc_results, more=more)
    header = f"# How human is it: held-out players ({what})"
    write_text(p.out / "table.md", "\n".join(table_lines(rows, header)) + "\n")
    write_csv(rows, p.out / "table.csv")
    plot_c2st(rows, p.out / "c2st.png")
    return p.out / "table.md"
