"""benchmarks/per_player_imitators.py: its plan trains every run on the chosen object-state kind
and runs only the chosen recipes (the evaluations themselves are tests/test_identify.py's)."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks/per_player_imitators.py"


def plan(tmp_path: Path, *args: str) -> dict[str, str]:
    done = subprocess.run(
        [sys.executable, str(SCRIPT), "--out", str(tmp_path / "pp"), "--print-plan", *args],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert done.returncode == 0, done.stderr
    assert not (tmp_path / "pp").exists()  # a plan writes nothing
    return {
        line.split("]")[0][1:]: line for line in done.stdout.splitlines() if "] invaders " in line
    }


def test_every_run_trains_on_the_chosen_kind_and_only_the_chosen_recipes_run(tmp_path):
    stages = plan(tmp_path, "--observation", "objects-action-danger", "--recipes", "bc", "kl",
                  "--players", "P01", "P02")  # fmt: skip
    trained = ["pooled-bc", "bc-P01", "bc-P02", "pooled-kl", "kl-P01", "kl-P02"]
    assert list(stages) == ["pooled-bc", "identify", "bc-P01", "bc-P02", "eval-bc", *trained[3:],
                            "eval-kl"]  # fmt: skip
    for name in trained:
        assert stages[name].count("--observation ") == 1, stages[name]
        assert "--observation objects-action-danger " in stages[name] + " ", stages[name]


def test_the_default_kind_is_objects_and_pixels_is_refused(tmp_path):
    stages = plan(tmp_path, "--recipes", "gail", "--players", "P03")
    assert list(stages) == ["pooled-bc", "identify", "bc-P03", "gail-P03", "eval-gail"]
    for name in ("pooled-bc", "bc-P03", "gail-P03"):
        assert "--observation objects " in stages[name], stages[name]
    done = subprocess.run(
        [sys.executable, str(SCRIPT), "--out", str(tmp_path / "x"), "--observation", "pixels"],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert done.returncode == 2 and "invalid choice: 'pixels'" in done.stderr
    assert "Traceback" not in done.stderr and not (tmp_path / "x").exists()


def test_kl_val_every_logs_the_selection_likelihood_of_every_kl_run_and_only_when_asked(tmp_path):
    asked = plan(tmp_path, "--recipes", "kl", "--players", "P01", "--kl-val-every", "25")
    plain = plan(tmp_path, "--recipes", "kl", "--players", "P01")
    for name in ("pooled-kl", "kl-P01"):
        assert asked[name].count("--val-every 25 ") == 1, asked[name]
        # at 0 the argv is the one runs trained before the flag have in stages.json
        assert "--val-every" not in plain[name], plain[name]
    assert "--val-every 25 " in asked["bc-P01"]  # (BC's own, unchanged)


def test_the_summary_counts_kl_players_against_the_pooled_kl_and_against_every_pooled_row(
    tmp_path,
):
    from tests.conftest import load_benchmark

    pp = load_benchmark("per_player_imitators")
    results = tmp_path / "eval-kl"
    results.mkdir()
    head = "player,held_out_episodes,imitator_loglik,pooled-bc_loglik,pooled-kl_loglik,"
    head += "uniform_loglik,attributed_own,attributed_imitator,attribution_floor,"
    head += "attribution_pass,own_clips,imitator_clips"
    rows = [
        "P01,3,-0.80,-0.90,-0.95,-1.79,0.8,0.5,0,yes,10,30",  # above both pooled rows
        "P02,3,-0.92,-0.90,-0.95,-1.79,0.8,0.5,0,yes,10,30",  # above pooled KL only
        "P03,3,-0.70,-0.90,-0.95,-1.79,0.8,0.1,0,no,10,30",  # not attributed
    ]
    (results / "per_player.csv").write_text("\n".join([head, *rows]) + "\n")
    text = pp.summary(tmp_path, {"kl": (results, "pooled-kl")})
    assert "Players passing both: 2 of 3 (P01, P02)." in text
    assert "Above every pooled row (pooled-bc, pooled-kl) and attributed: 1 of 3 (P01)." in text
    assert (tmp_path / "summary.md").read_text() == text
    # BC's evaluation has one pooled row (no pooled-kl column): no second count
    drop = [",".join(c for i, c in enumerate(r.split(",")) if i != 4) for r in [head, *rows]]
    (results / "per_player.csv").write_text("\n".join(drop) + "\n")
    bc = pp.summary(tmp_path, {"bc": (results, "pooled-bc")})
    assert "Players passing both: 1 of 3 (P01)." in bc and "Above every" not in bc


def test_several_bc_seeds_train_one_run_each_and_evaluate_under_a_name_of_their_own(tmp_path):
    stages = plan(tmp_path, "--recipes", "bc", "kl", "--players", "P01", "--bc-seed", "0", "2")
    assert list(stages) == ["pooled-bc", "identify", "bc-P01", "bc-P01-seed2", "eval-bc-seeds0-2",
                            "pooled-kl", "kl-P01-seeds0-2", "eval-kl-seeds0-2"]  # fmt: skip
    assert "--seed" not in stages["bc-P01"] and "--seed 2 " in stages["bc-P01-seed2"] + " "
    one = plan(tmp_path, "--recipes", "bc", "--players", "P01", "--bc-seed", "2")
    assert list(one) == ["pooled-bc", "identify", "bc-P01-seed2", "eval-bc-seed2"]


def test_a_bc_runs_selection_likelihood_is_its_best_logged_one_and_none_is_refused(tmp_path):
    import pytest

    from collector.errors import InvadersError
    from tests.conftest import load_benchmark

    pp = load_benchmark("per_player_imitators")
    run = tmp_path / "bc-P01"
    run.mkdir()
    rows = ["steps,loss,train_acc,val_loglik,val_acc", "25,1,0.5,-0.90,0.5", "30,1,0.5,,",
            "50,1,0.5,-0.82,0.6", "75,1,0.5,-0.85,0.6"]  # fmt: skip
    (run / "metrics.csv").write_text("\n".join(rows) + "\n")
    assert pp.selection_loglik(run) == -0.82
    (run / "metrics.csv").write_text(rows[0] + "\n" + rows[2] + "\n")
    with pytest.raises(InvadersError, match="logs no selection likelihood"):
        pp.selection_loglik(run)
    with pytest.raises(InvadersError, match="is not a BC run's metrics"):
        pp.selection_loglik(tmp_path / "absent")


def test_attribution_keeps_the_candidate_of_highest_share_ties_by_selection_likelihood():
    import pytest

    from collector.errors import InvadersError
    from tests.conftest import load_benchmark

    pp = load_benchmark("per_player_imitators")
    loglik = {"bc-P01": -0.662, "bc-P01-seed1": -0.670, "bc-P01-seed2": -0.667}
    # a share, not a count: 9 of 40 (0.225) loses to 8 of 30 (0.267)
    named = {"bc-P01": (9, 40), "bc-P01-seed1": (8, 30), "bc-P01-seed2": (4, 20)}
    assert pp.choose_by_attribution(named, loglik) == "bc-P01-seed1"
    # 3 of 6 and 5 of 10 tie at 0.5: the higher selection likelihood (-0.667) wins
    named = {"bc-P01": (1, 10), "bc-P01-seed1": (3, 6), "bc-P01-seed2": (5, 10)}
    assert pp.choose_by_attribution(named, loglik) == "bc-P01-seed2"
    # a candidate without clips ranks below one with none of its clips named
    named = {"bc-P01": (0, 0), "bc-P01-seed1": (0, 12), "bc-P01-seed2": (0, 0)}
    assert pp.choose_by_attribution(named, loglik) == "bc-P01-seed1"
    with pytest.raises(InvadersError, match="no candidate"):
        pp.choose_by_attribution({}, loglik)


def test_choosing_by_attribution_rolls_out_every_candidate_on_its_own_seeds(tmp_path):
    flags = ["--recipes", "bc", "--players", "P01", "--bc-seed", "0", "2"]
    stages = plan(tmp_path, *flags, "--choose-by", "attribution", "--choice-seed", "500")
    assert list(stages) == ["pooled-bc", "identify", "bc-P01", "bc-P01-seed2",
                            "choice-rollouts500/bc-P01", "choice-rollouts500/bc-P01-seed2",
                            "eval-bc-seeds0-2-byattribution500"]  # fmt: skip
    rollout = stages["choice-rollouts500/bc-P01-seed2"] + " "
    assert "--seed 500 " in rollout and "--episodes 10 " in rollout, rollout
    assert "--seed 500 " not in stages["eval-bc-seeds0-2-byattribution500"]
    done = subprocess.run(
        [sys.executable, str(SCRIPT), "--out", str(tmp_path / "pp"), "--print-plan", *flags,
         "--choose-by", "attribution", "--choice-seed", "1005", "--rollout-seed", "1000"],
        capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    assert done.returncode != 0 and "Traceback" not in done.stderr
    assert "overlap the scored ones (seeds 1000-1009)" in done.stderr, done.stderr
