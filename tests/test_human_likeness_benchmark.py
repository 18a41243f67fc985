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
    kls = [f"kl-a2c-objects-{b}" for b in ("0.01", "0.1", "1")]
    assert list(stages) == [
        "cohort", "a2c", "bc-objects", "bc-objects-action", "bc-objects-action-danger", *kls,
        "gail-bc-objects",
        "kl-reward-a2c-objects",
        "disc-a2c", "disc-bc-objects",
        "bc", "disc-bc", "evaluate-a2c", "evaluate-bc", "evaluate-bc-objects",
    ]  # fmt: skip
    assert "--no-frames" in stages["cohort"]
    held = "P03 P07 P11"
    danger = "bc-objects-action-danger"
    trained_on_data = ("bc", "disc-a2c", "disc-bc", "bc-objects", "bc-objects-action", danger)
    for name in (*trained_on_data, "gail-bc-objects", "disc-bc-objects"):
        assert f"--exclude-player {held}" in stages[name], stages[name]
    assert "--updates 1000 " in stages["bc-objects-action"]
    assert "--observation objects-action " in stages["bc-objects-action"]
    assert "--updates 1000 " in stages[danger]
    assert "--observation objects-action-danger " in stages[danger]
    assert "--updates 800" in stages["bc"] and "--data" not in stages["a2c"]
    assert f"--agent {out / 'bc'} " in stages["disc-bc"]
    for name in ("evaluate-a2c", "evaluate-bc", "evaluate-bc-objects"):
        assert f"--holdout-players {held}" in stages[name] and "--lambdas 0,1,2" in stages[name]
    objects = [out / "bc-objects", out / "bc-objects-action", out / danger]
    objects += [*(out / k for k in kls), out / "gail-bc-objects"]
    objects.append(out / "kl-reward-a2c-objects")
    agents = ["uniform", out / "bc", out / "a2c", *objects, "cohort:P05"]
    assert " ".join(f"--agent {a}" for a in agents) + " --hybrid" in stages["evaluate-a2c"]
    # on the cohort, a training player's generating policy is a row (issue 31)
    assert f"--hybrid {out / 'bc'} {out / 'disc-bc'}" in stages["evaluate-bc"]
    # issue 32's rows: every one reads object state and starts from the objects BC
    bc_objects = out / "bc-objects"
    assert (
        "--updates 1000" in stages["bc-objects"] and "--observation objects" in stages["bc-objects"]
    )
    for k, beta in zip(kls, ("0.01", "0.1", "1"), strict=True):
        assert "--data" not in stages[k] and "--sticky 0.0 --max-frames 108000" in stages[k]
        assert f"--init-from {bc_objects} --kl-to {bc_objects} --kl-coef {beta} " in stages[k]
        assert "--steps 50000" in stages[k] and "--observation objects" in stages[k]
    reward = stages["kl-reward-a2c-objects"]  # KL in the reward, beta 1 -> 0.05, no entropy bonus
    assert "--ent-coef 0 " in reward and "--ent-coef 0.01" not in reward
    assert f"--kl-to {bc_objects} --kl-coef 1 --kl-coef-end 0.05 --kl-in-reward " in reward
    assert "--steps 100000" in reward
    gail = stages["gail-bc-objects"]
    assert f"--observation objects --init-from {bc_objects} --bc-coef 0.5 " in gail
    assert "--steps 30000" in gail and "--generator a2c" in gail
    disc = stages["disc-bc-objects"]
    assert f"--agent {bc_objects} " in disc and "--iterations 200" in disc
    assert "--observation objects" in disc
    assert f"--hybrid {bc_objects} {out / 'disc-bc-objects'}" in stages["evaluate-bc-objects"]
    assert "no pixels GAIL row" in done.stdout  # the small preset says why it has none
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
        "bc-extra",
        "bc",
        "bc_updates",
        lambda c: ["--observation", "objects", "--note", str(c.runs["bc"])],
        lane="bc",
    )
    from dataclasses import replace

    # without issue 32's objects rows (budgets 0, as in the thesis reproduction's held-out
    # stages): only the extra row is new
    preset = replace(
        pipeline.PRESETS["small"],
        bc_objects_updates=0, kl_a2c_steps=0, gail_objects_steps=0, disc_objects_iterations=0,
        kl_reward_steps=0,
    )  # fmt: skip
    p = Pipeline(tmp_path, preset, argparse.Namespace(device="cpu", threads=2), plan=True)
    dflags = ["--data", "D"]
    runs = pipeline.train_rows(
        p, preset, dflags, ["P03"], [], "heldout-", {"a2c": tmp_path / "a2c"}, 2,
        (*pipeline.ROWS, extra),
    )  # fmt: skip
    pipeline.evaluate_rows(p, preset, dflags, ["P03"], runs, "heldout-")
    stages = commands(capsys.readouterr().out)
    assert list(stages) == [
        "heldout-disc-a2c", "heldout-bc", "heldout-bc-extra", "heldout-disc-bc",
        "heldout-evaluate-a2c", "heldout-evaluate-bc",
    ]  # fmt: skip
    row = stages["heldout-bc-extra"]
    assert "invaders train bc --out " + str(tmp_path / "heldout-bc-extra") in row
    assert "--updates 800" in row and "--data D --exclude-player P03" in row
    assert f"--observation objects --note {tmp_path / 'heldout-bc'}" in row
    assert list(runs.rows) == ["bc", "a2c", "bc-extra"]  # the table's order; no GAIL budget
    agents = [
        "uniform", tmp_path / "heldout-bc", tmp_path / "a2c", tmp_path / "heldout-bc-extra",
    ]  # fmt: skip
    assert " ".join(f"--agent {a}" for a in agents) + " --hybrid" in stages["heldout-evaluate-a2c"]


def test_a_further_hybrid_s_rows_are_named_after_its_base_in_the_table():
    """Issue 32's objects BC-hybrid is a third evaluation (evaluate sweeps one hybrid a call):
    its rows join the table as ``bc-objects-hybrid_lam_X`` beside the BC-hybrid's, the
    reference rows once. (The saved smoke evaluation of the BC-hybrid stands in for it.)"""
    smoke = ROOT / "tests/data/pipeline/thesis-smoke"
    a2c, bc = smoke / "heldout-evaluate-a2c", smoke / "heldout-evaluate-bc"
    two = hl.merged_rows(a2c, bc, prefix="heldout-")
    three = hl.merged_rows(a2c, bc, prefix="heldout-", more={"bc-objects": bc})
    hybrids = [n for n in two if n.startswith("bc-hybrid_lam_")]
    assert hybrids and set(three) == set(two) | {f"bc-objects-{n[3:]}" for n in hybrids}
    for n in hybrids:
        assert three[f"bc-objects-{n[3:]}"]["policy_likelihood"] == two[n]["policy_likelihood"]
    assert three["human-reference"] == two["human-reference"]


def test_criterion_a_reads_the_higher_of_pixels_and_objects_bc():
    """Issue 32: (a) is a likelihood at least BC's, pixels and objects: with both BC rows a
    row must reach the higher one (here bc-objects' -1.30), and the footer says so."""
    human = row("human", None, 5.0, 900.0, None, number=None)
    human |= {"shaped_score_mean": 5.0, "shaped_score_std": 2.0, "episodes": 4}
    human |= {"length_std": 20.0}
    rows = {
        "human": human,
        "bc": row("bc", -1.4, 5.0, 900.0, 0.7),
        "bc-objects": row("bc-objects", -1.3, 5.0, 900.0, 0.7),
        "kl-a2c-objects-0.1": row("kl-a2c-objects-0.1", -1.35, 5.0, 900.0, 0.7),
    }
    met = hl.criteria(rows)
    assert met["kl-a2c-objects-0.1"]["a"] is False and met["bc"]["a"] is False
    assert met["bc-objects"]["a"] is True
    assert (
        "(a) policy likelihood >= the higher of bc's and bc-objects'"
        in hl.table_lines(rows, "# t")[-1]
    )
    del rows["bc-objects"]  # pixels BC alone: the row beats it
    assert hl.criteria(rows)["kl-a2c-objects-0.1"]["a"] is True
    assert "(a) policy likelihood >= BC's;" in hl.table_lines(rows, "# t")[-1]
