"""The experiment pipeline's outputs are the baseline's (the scripts before they became
analysis.pipeline, commit e6ca7aa): the report, the held-out table and the findings rendered from
saved stage results, and ``--print-plan``, each compared with what the baseline wrote
(tests/data/pipeline/expected/; only the output folder's path is normalised, to ``OUT``).

The stage results (tests/data/pipeline/thesis-smoke/) are a ``reproduce_thesis.py --scale
smoke --jobs 2`` run's stages.json, disc-selection.json, tables and metrics, with two of its
cohort's twelve players (P04, P08). A change that is meant to change these outputs (a new row
in ``analysis.pipeline.human_likeness.ROWS`` changes the plans, say) regenerates the expected
text from the changed code: ``python -m tests.test_pipeline_report`` (then read the diff)."""

import argparse
import contextlib
import io
import shutil
from pathlib import Path

import pytest

from analysis.pipeline import findings as fd
from analysis.pipeline.likeness_table import write_table
from analysis.pipeline.presets import SCALES
from analysis.pipeline.report import write_report
from analysis.pipeline.stages import Pipeline
from tests import test_reproduce_thesis as worked
from tests.conftest import load_benchmark

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(__file__).parent / "data" / "pipeline"
SMOKE = DATA / "thesis-smoke"
EXPECTED = DATA / "expected"
HOLDOUT = ["P03", "P07", "P11"]

#: --print-plan's arguments (``--out`` and ``--threads 2`` added: a plan shows each child's
#: torch threads, which would otherwise be this machine's cores)
PLANS = {
    "thesis-smoke": ("reproduce_thesis.py", "--scale", "smoke"),
    "thesis-mid-jobs2": ("reproduce_thesis.py", "--scale", "mid", "--jobs", "2"),
    "human-likeness": ("human_likeness.py",),
}


def render(out: Path) -> dict[str, str]:
    """Every text the pipeline renders from the stage results in ``out``, by expected file."""
    args = argparse.Namespace(
        scale="smoke", source=None, player=None, thesis_only=False, holdout_players=HOLDOUT
    )
    p = Pipeline(out, SCALES["smoke"], args)
    texts = {"report.md": write_report(p, out / "cohort", out / "results").read_text()}
    write_table(p, out / "results", out / "evaluate-bc", "SYNTHETIC cohort")
    texts |= {name: (out / name).read_text() for name in ("table.md", "table.csv")}
    return {name: text.replace(str(out), "OUT") for name, text in texts.items()}


def findings_text() -> str:
    """The findings as the report writes them on the worked tables of
    tests/test_reproduce_thesis.py (thesis-shaped, each finding broken, and undecided), and the
    appendix of the thesis-shaped one."""

    def undecided(table):
        table["a2c"]["episode_score"] = 8.0
        table["human"]["episode_score_std"] = 1.0
        for r in worked.hybrids(table):
            r["policy_likelihood"], r["ci"]["policy_likelihood"] = -2.0, (-2.1, -1.9)
            r["episode_score"] = 3.5

    damages = [
        worked._break_a2c_below,
        worked._break_beta_past_human,
        worked._break_likelihood,
        worked._break_centring,
        worked._break_kl,
        worked._break_disc_by_mixed_gail,
        worked._break_lengths,
    ]
    cases = {"thesis-like": lambda table: None}
    cases |= {d.__name__.removeprefix("_break_"): d for d in damages}
    cases["undecided"] = undecided
    lines = []
    for name, damage in cases.items():
        table = worked.thesis_like()
        damage(table)
        found = fd.thesis_findings(table, (0.1, 1.0))
        lines += [f"## case {name}"]
        lines += [
            f"- **{f.number}. {f.claim}: {f.verdict_text()}.** Rule: {f.rule} "
            f"Here: {f.evidence}. {f.power_text()}".rstrip()
            for f in found
        ]
        lines += [*(fd.findings_appendix(found) if name == "thesis-like" else []), ""]
    return "\n".join(lines)


def plan(name: str, out: Path) -> str:
    """``--print-plan``'s output, from the script's own ``main`` in this process."""
    script, *args = PLANS[name]
    main = load_benchmark(script.removesuffix(".py")).main
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        assert main([*args, "--out", str(out), "--print-plan", "--threads", "2"]) == 0
    return stdout.getvalue().replace(str(out), "OUT").replace(str(ROOT), "ROOT")


@pytest.fixture
def smoke_run(tmp_path):
    out = tmp_path / "run"
    shutil.copytree(SMOKE, out)
    return out


def test_the_report_and_held_out_table_from_saved_results_are_the_baselines(smoke_run):
    got = render(smoke_run)
    for name, text in got.items():
        assert text == (EXPECTED / name).read_text(), name
    # the expected report has every section a smoke run writes
    for section in (
        "## Settings against the thesis's",
        "## Table 5.1",
        "## Table A.1",
        "## Reference rows and the c2st (in-sample)",
        "## Held-out players (P03 P07 P11)",
        "## The thesis's findings",
        "## Discriminator early stopping (not from the thesis)",
        "## Participants against each other",
        "## Wall time",
        "## Appendix: every comparison the findings are judged on",
    ):
        assert section in got["report.md"], section
    assert (smoke_run / "c2st-heldout.png").stat().st_size > 0
    assert (smoke_run / "c2st.png").stat().st_size > 0


def test_the_findings_on_worked_tables_are_the_baselines():
    text = findings_text()
    assert text == (EXPECTED / "findings.md").read_text()
    assert text.count("## case ") == 9 and ": does not hold.**" in text and ": holds.**" in text


@pytest.mark.parametrize("name", sorted(PLANS))
def test_print_plan_is_the_baselines(name, tmp_path):
    assert plan(name, tmp_path / "run") == (EXPECTED / f"plan-{name}.txt").read_text()
    assert not (tmp_path / "run").exists()


def regenerate() -> None:
    """Write the expected texts from this tree's code (see the module's docstring)."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        shutil.copytree(SMOKE, out)
        for name, text in render(out).items():
            (EXPECTED / name).write_text(text)
        for name in PLANS:
            (EXPECTED / f"plan-{name}.txt").write_text(plan(name, Path(tmp) / "plan"))
    (EXPECTED / "findings.md").write_text(findings_text())


if __name__ == "__main__":
    regenerate()
