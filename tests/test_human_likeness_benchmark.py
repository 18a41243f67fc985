"""benchmarks/human_likeness.py (analysis.pipeline.human_likeness): its plan (every component
leaves the held-out players out, both evaluations score only them), its arguments, and the goal
imitator criteria on worked rows (analysis.pipeline.likeness_table). The stages themselves are
the thesis pipeline's (tests/test_reproduce_thesis.py)."""

import os
import subprocess
import sys
from pathlib import Path

from analysis.pipeline import likeness_table as hl

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks/human_likeness.py"


def run(*args):
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )


def commands(stdout: str) -> dict[str, str]:
    return {line.split("]")[0][1:]: line for line in stdout.splitlines() if "] invaders " in line}


def test_the_plan_leaves_the_held_out_players_out_everywhere_and_scores_only_them(tmp_path):
    out = tmp_path / "hl"
    done = run("--out", str(out), "--print-plan")
    assert done.returncode == 0, done.stderr
    stages = commands(done.stdout)
    assert list(stages) == [
        "cohort", "a2c", "disc-a2c", "bc", "disc-bc", "evaluate-a2c", "evaluate-bc",
    ]  # fmt: skip
    assert "--no-frames" in stages["cohort"]
    held = "P03 P07 P11"
    for name in ("bc", "disc-a2c", "disc-bc"):
        assert f"--exclude-player {held}" in stages[name], stages[name]
    assert "--updates 800" in stages["bc"] and "--data" not in stages["a2c"]
    assert f"--agent {out / 'bc'} " in stages["disc-bc"]
    for name in ("evaluate-a2c", "evaluate-bc"):
        assert f"--holdout-players {held}" in stages[name] and "--lambdas 0,1,2" in stages[name]
    assert (
        f"--agent uniform --agent {out / 'bc'} --agent {out / 'a2c'} --agent cohort:P05 --hybrid"
        in (stages["evaluate-a2c"])
    )  # on the cohort, a training player's generating policy is a row (issue 31)
    assert f"--hybrid {out / 'bc'} {out / 'disc-bc'}" in stages["evaluate-bc"]
    assert "no GAIL row" in done.stdout  # the small preset says why it has none
    assert not out.exists()  # a plan writes nothing


def test_the_same_plan_runs_on_a_data_folder_with_its_own_players(tmp_path):
    sample = ROOT / "recordings" / "sample"
    done = run(
        "--out", str(tmp_path / "x"), "--data", str(sample), "--holdout-players", "random",
        "--source", "scripted", "--preset", "thesis", "--print-plan",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    stages = commands(done.stdout)
    assert "cohort" not in stages
    assert f"--data {sample} --source scripted --exclude-player random" in stages["gail"]
    assert "--holdout-players random" in stages["evaluate-bc"]
    assert (
        "--lambdas 0:2:51" in stages["evaluate-a2c"]
        and "--iterations 30000" in (stages["disc-a2c"])
    )


def test_a_data_folder_without_held_out_players_is_refused_in_one_sentence(tmp_path):
    done = run("--out", str(tmp_path / "x"), "--data", str(ROOT / "recordings" / "sample"))
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert (
        done.stderr.strip()
        .splitlines()[-1]
        .endswith("--data needs --holdout-players: the players left out and scored")
    )
    assert not (tmp_path / "x").exists()


def row(name, ll, score, length, acc, number=1):
    return {
        "name": name,
        "row": number,
        "policy_likelihood": ll,
        "episode_score": score,
        "length_mean": length,
        "c2st_accuracy": acc,
        "ci": {},
    }


def test_goal_imitator_criteria_on_worked_rows():
    human = row("human", None, 5.0, 900.0, None, number=None)
    # normal interval of the mean: 5 +- 1.96 * 2 * sqrt(4/3) / 2 = [2.74, 7.26]; length same
    human |= {"shaped_score_mean": 5.0, "shaped_score_std": 2.0, "episodes": 4}
    human |= {"length_std": 20.0}
    rows = {
        "human": human,
        "bc": row("bc", -1.4, 5.0, 900.0, 0.7),
        "bc-hybrid_lam_1.000": row("bc-hybrid_lam_1.000", -1.39, 7.0, 905.0, 0.6),
        "a2c": row("a2c", -4.8, 30.0, 900.0, 0.6),  # ties the lowest c2st
        "uniform": row("uniform", -1.79, 7.5, 900.0, None),
    }
    met = hl.criteria(rows)
    assert met["bc"] == {"a": True, "b": True, "c": False}
    assert met["bc-hybrid_lam_1.000"] == {"a": True, "b": True, "c": True}
    assert met["a2c"] == {"a": False, "b": False, "c": True}
    assert met["uniform"] == {"a": False, "b": False, "c": None}  # 7.5 is above 7.26
    lines = hl.table_lines(rows, "# t")
    assert lines[-1].endswith("Rows meeting all three: bc-hybrid_lam_1.000.")


def test_with_reference_rows_criterion_c_reads_every_row_against_human_reference():
    """Issue 31: with held-out players, (c) is 'not above the human-reference row's c2st'
    (c2st_vs_reference_p >= 0.05), and the reference rows are shown, not judged."""
    human = row("human", None, 5.0, 900.0, None, number=None)
    human |= {"shaped_score_mean": 5.0, "shaped_score_std": 2.0, "episodes": 4}
    human |= {"length_std": 20.0}
    reference = row("human-reference", None, 5.0, 900.0, 0.68, number=None)
    reference["ci"] = {"c2st_accuracy": (0.6, 0.76)}
    null = row("human-null", None, 5.0, 900.0, 0.54, number=None)
    null |= {"c2st_null_sd": 0.04, "c2st_null_p95": 0.61}
    rows = {
        "human": human,
        "human-reference": reference,
        "human-null": null,
        "bc": row("bc", -1.4, 5.0, 900.0, 0.7) | {"c2st_vs_reference_p": 0.4},
        "uniform": row("uniform", -1.79, 5.0, 900.0, 0.99) | {"c2st_vs_reference_p": 0.001},
    }
    met = hl.criteria(rows)
    assert set(met) == {"bc", "uniform"}  # the reference rows are not candidates
    assert met["bc"]["c"] is True and met["uniform"]["c"] is False
    lines = hl.table_lines(rows, "# t")
    cells = {x.split(" | ")[0].strip("| "): x for x in lines if x.startswith("| ")}
    assert "0.680 [0.600, 0.760]" in cells["human-reference"]
    assert "0.540 (sd 0.040, p95 0.610)" in cells["human-null"]
    assert "| 0.400 | yes | yes | yes |" in cells["bc"]
    text = "\n".join(lines)
    assert "Rows meeting all three: bc." in text
    assert "score c2st 0.680 against the scored players" in text and "not above the human" in text


def test_a_row_is_one_entry_trained_in_its_lane_and_evaluated_in_order(tmp_path, capsys):
    """A TrainedRow added to the rows is trained in its lane (after that lane's earlier rows,
    before its discriminator), with the runs before it in its flags, and scored as an --agent
    after the rows before it: what helpers adding a row (issue 32) rely on."""
    import argparse

    from analysis.pipeline import human_likeness as pipeline
    from analysis.pipeline.stages import Pipeline

    extra = pipeline.TrainedRow(
        "bc-objects",
        "bc",
        "bc_updates",
        lambda c: ["--observation", "objects", "--note", str(c.runs["bc"])],
        lane="bc",
    )
    preset = pipeline.PRESETS["small"]
    p = Pipeline(tmp_path, preset, argparse.Namespace(device="cpu", threads=2), plan=True)
    dflags = ["--data", "D"]
    runs = pipeline.train_rows(
        p, preset, dflags, ["P03"], [], "heldout-", {"a2c": tmp_path / "a2c"}, 2,
        (*pipeline.ROWS, extra),
    )  # fmt: skip
    pipeline.evaluate_rows(p, preset, dflags, ["P03"], runs, "heldout-")
    stages = commands(capsys.readouterr().out)
    assert list(stages) == [
        "heldout-disc-a2c", "heldout-bc", "heldout-bc-objects", "heldout-disc-bc",
        "heldout-evaluate-a2c", "heldout-evaluate-bc",
    ]  # fmt: skip
    row = stages["heldout-bc-objects"]
    assert "invaders train bc --out " + str(tmp_path / "heldout-bc-objects") in row
    assert "--updates 800" in row and "--data D --exclude-player P03" in row
    assert f"--observation objects --note {tmp_path / 'heldout-bc'}" in row
    assert list(runs.rows) == ["bc", "a2c", "bc-objects"]  # the table's order; no GAIL budget
    agents = [
        "uniform", tmp_path / "heldout-bc", tmp_path / "a2c", tmp_path / "heldout-bc-objects",
    ]  # fmt: skip
    assert " ".join(f"--agent {a}" for a in agents) + " --hybrid" in stages["heldout-evaluate-a2c"]
