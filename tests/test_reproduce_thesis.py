"""benchmarks/reproduce_thesis.py and analysis.pipeline: the thesis's settings in its plan, the
deviation table, the verdict rules and the power formula on worked tables; the smoke preset end to
end (slow)."""

import dataclasses
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from analysis.pipeline import findings as fd
from analysis.pipeline import presets, results, stages
from analysis.pipeline.report import issue_20_sections, write_report

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks/reproduce_thesis.py"


def row(
    name,
    lam=None,
    score=0.0,
    score_sd=1.0,
    length=900.0,
    length_sd=50.0,
    ll=-1.75,
    disc=5.0,
    kl=2.5,
    se=0.01,
    n=10,
):
    """A table row as :func:`read_table` gives it; the statistics without a standard deviation
    column get 95% intervals of half-width 1.96 ``se``."""
    ci = {
        k: (v - 1.96 * se, v + 1.96 * se)
        for k, v in (
            ("policy_likelihood", ll),
            ("discriminator_reward", disc),
            ("action_pair_kl", kl),
        )
    }
    return {
        "name": name,
        "row": None if name == "human" else 1,
        "lam": lam,
        "policy_likelihood": None if name == "human" else ll,
        "reward_score": 1.0,
        "episode_score": score,
        "episode_score_std": score_sd,
        "length_score": 1.0,
        "discriminator_reward": disc,
        "action_pair_kl": kl,
        "shaped_score_mean": score,
        "shaped_score_std": score_sd,
        "length_mean": length,
        "length_std": length_sd,
        "episodes": n,
        "ci": ci,
    }


def thesis_like(betas=(0.1, 1.0)):
    """A table shaped like the thesis's, with errors small enough that every finding holds."""
    rows = {
        "human": row("human", score=4.67, score_sd=7.8, length=902, length_sd=230, n=39),
        "a2c": row("a2c", score=33.2, score_sd=5.0, length=1093, ll=-4.78, disc=0.0023, kl=2.73),
        "gail-a2c": row("gail-a2c", score=-11.9, score_sd=3.0, ll=-3.0, disc=1.0, kl=3.0),
        "gail-trpo": row("gail-trpo", score=-13.0, ll=-3.5, disc=1.0, kl=3.2),
    }
    for i, b in enumerate(betas):  # -8 at beta 0.1, -4 at 1: rising, above GAIL, below human
        rows[f"gail-beta{b:g}"] = row(
            f"gail-beta{b:g}", score=-8.0 + 4 * i, score_sd=2.0, ll=-2.0, disc=1.0, kl=3.0
        )
    for i in range(11):
        lam = 0.2 * i
        rows[f"hybrid_lam_{lam:.3f}"] = row(
            f"hybrid_lam_{lam:.3f}",
            lam=lam,
            score=4.67 + (2.0 if i % 2 else -2.0),  # on both sides of the human mean
            score_sd=6.0,
            length=700,
            ll=-1.74 - 0.015 * i,
            disc=5.0 + 0.1 * (i % 3),
            kl=2.15 + 0.05 * i,
            se=0.001,
        )
    return rows


def verdicts(table, betas=(0.1, 1.0)):
    return [f.verdict for f in fd.thesis_findings(table, betas)]


def hybrids(table):
    return [r for r in table.values() if r["lam"] is not None]


def test_every_finding_holds_on_a_thesis_shaped_table():
    found = fd.thesis_findings(thesis_like(), (0.1, 1.0))
    assert [f.number for f in found] == [1, 2, 3, 4, 5, 6, 7]
    assert [f.verdict for f in found] == ["holds"] * 7
    assert all(f.power_text() == "" for f in found)  # power is for undecided findings


def _break_a2c_below(t):
    t["a2c"]["episode_score"] = -10.0  # significantly sub-human


def _break_beta_past_human(t):
    t["gail-beta1"]["episode_score"] = 20.0


def _break_likelihood(t):
    for r in hybrids(t):
        r["policy_likelihood"] = -4.9  # below A2C's -4.78
        r["ci"]["policy_likelihood"] = (-4.902, -4.898)


def _break_centring(t):
    for r in hybrids(t):
        r["episode_score"] = 30.0


def _break_kl(t):
    for r in hybrids(t):
        r["action_pair_kl"] = 3.5 - r["lam"]  # above A2C's and falling
        r["ci"]["action_pair_kl"] = (3.499 - r["lam"], 3.501 - r["lam"])


def _break_disc_by_mixed_gail(t):
    # the issue's case: the mixed-reward GAIL rows beat every hybrid
    t["gail-beta1"]["discriminator_reward"] = 8.0
    t["gail-beta1"]["ci"]["discriminator_reward"] = (7.98, 8.02)


def _break_lengths(t):
    for r in hybrids(t):
        r["length_mean"] = 1200.0


@pytest.mark.parametrize(
    "number, damage",
    [
        (1, _break_a2c_below),
        (2, _break_beta_past_human),
        (3, _break_likelihood),
        (4, _break_centring),
        (5, _break_kl),
        (6, _break_disc_by_mixed_gail),
        (7, _break_lengths),
    ],
)
def test_each_finding_does_not_hold_when_its_numbers_go_the_other_way(number, damage):
    table = thesis_like()
    damage(table)
    got = verdicts(table)
    assert got[number - 1] == "does not hold", got
    assert got.count("holds") == 6, got


def test_an_insignificant_difference_is_not_distinguishable_with_the_episodes_for_power():
    table = thesis_like()
    table["a2c"]["episode_score"] = 8.0  # above the human 4.67, but within the noise
    f = fd.thesis_findings(table, (0.1, 1.0))[0]
    assert f.verdict == "not distinguishable"
    assert f.verdict_text() == "not distinguishable at n = 10"
    a2c_vs_human = f.comparisons[0]
    assert a2c_vs_human.verdict == "not distinguishable"
    # d = 3.33; A2C's per-episode variance 5^2 * 10/9 grows with n; the human mean's
    # 7.8^2 / 38 does not: n = ceil(27.78 / ((3.33 / 2.8016)^2 - 1.601)) = ceil(27.78 / -0.188)
    # is out of reach, so the power text says no number of rollouts decides it
    assert a2c_vs_human.power_episodes() is None
    assert "no number of rollouts gives 1 undecided comparison that power" in f.power_text()
    # a quiet data set and a smaller gap, still undecided: now more rollouts can decide it
    table["human"]["episode_score_std"] = 1.0
    table["a2c"]["episode_score"] = 7.0
    f = fd.thesis_findings(table, (0.1, 1.0))[0]
    assert f.verdict == "not distinguishable"
    d, fixed = 7.0 - 4.67, 1.0 / 38  # n = ceil(27.78 / (0.6917 - 0.0263)) = 42
    want = math.ceil(25.0 * 10 / 9 / ((d / (1.959964 + 0.841621)) ** 2 - fixed))
    assert f.comparisons[0].power_episodes() == want == 42
    assert f"{want:,} episodes per row give 80% power to each of 1 undecided" in f.power_text()


def test_a_likelihood_left_undecided_is_not_a_matter_of_rollouts():
    table = thesis_like()
    for r in hybrids(table):  # as likely as the mixed-reward runs' -2.0
        r["policy_likelihood"], r["ci"]["policy_likelihood"] = -2.0, (-2.1, -1.9)
    f = fd.thesis_findings(table, (0.1, 1.0))[2]
    assert f.verdict == "not distinguishable"
    # 11 hybrids x the 2 mixed-reward runs, and the slope, now 0
    assert "23 undecided comparisons measured on the recorded episodes alone" in f.power_text()


def test_finding_4_all_hybrids_below_the_data_never_holds():
    table = thesis_like()
    for r in hybrids(table):
        r["episode_score"] = 3.5  # all below 4.67, none significantly
    f = fd.thesis_findings(table, (0.1, 1.0))[3]
    assert f.verdict == "not distinguishable"
    assert "0 above and 11 below" in f.evidence
    for r in hybrids(table):
        r["episode_score"], r["episode_score_std"] = -2.0, 3.0  # all significantly below
    assert fd.thesis_findings(table, (0.1, 1.0))[3].verdict == "does not hold"


def test_comparisons_with_the_data_use_the_tables_permutation_p():
    table = thesis_like()
    table["a2c"]["score_p"] = 0.3  # the table's permutation test says not significant
    f = fd.thesis_findings(table, (0.1, 1.0))[0]
    assert f.comparisons[0].test == "permutation" and f.comparisons[0].p == 0.3
    assert f.verdict == "not distinguishable"


def test_the_appendix_lists_every_comparison_a_finding_is_judged_on():
    found = fd.thesis_findings(thesis_like(), (0.1, 1.0))
    text = "\n".join(fd.findings_appendix(found))
    # finding 6: 11 hybrids x (A2C + 4 GAIL runs) cells, finding 5 only lambda < 1.5 (8 rows)
    six = text.split("### Finding 6")[1].split("### Finding 7")[0]
    assert six.count("\n| ") == 1 + 11
    assert six.count("✓") == 11 * 5
    five = text.split("### Finding 5")[1].split("### Finding 6")[0]
    assert five.count("\n| ") == 1 + 8
    assert "| lambda | a2c | gail-a2c | gail-trpo | gail-beta0.1 | gail-beta1 |" in five
    assert "| 1.40 |" in five and "| 1.60 |" not in five


def test_power_formula_on_worked_values_and_by_simulation():
    # the textbook two-sample sizes: 16 per group for d = 1 sd, 63 for d = 0.5 sd
    assert fd.episodes_for_power(1.0, 2.0) == 16
    assert fd.episodes_for_power(0.5, 2.0) == 63
    # a fixed part: (2 / 2.8016)^2 = 0.5096, less 0.1 -> 4 / 0.4096 = 9.77 -> 10
    assert fd.episodes_for_power(2.0, 4.0, fixed_var=0.1) == 10
    assert fd.episodes_for_power(2.0, 4.0, fixed_var=0.6) is None  # the fixed part alone
    assert fd.episodes_for_power(0.0, 2.0) is None
    assert fd.episodes_for_power(1.0, 0.0, fixed_var=0.01) is None  # nothing grows with n
    assert fd.normal_p(1.959964, 1.0) == pytest.approx(0.05, abs=1e-6)
    # at the n it gives, a two-sided z-test at 5% rejects about 80% of the time
    n = fd.episodes_for_power(1.0, 2.0)
    rng = np.random.default_rng(0)
    a = rng.normal(1.0, 1.0, (20_000, n)).mean(axis=1)
    b = rng.normal(0.0, 1.0, (20_000, n)).mean(axis=1)
    power = np.mean(np.abs(a - b) / math.sqrt(2 / n) > 1.959964)
    assert 0.79 < power < 0.83


def test_trend_slope_and_its_error_on_worked_values():
    rows = [row(f"r{i}", lam=float(i), disc=y, se=1.0) for i, y in enumerate([1.0, 2.0, 4.0])]
    c = fd.trend(rows, [0.0, 1.0, 2.0], "discriminator_reward", +1, "slope")
    # weights (x - 1) / 2: slope (4 - 1) / 2 = 1.5; se sqrt(0.25 + 0.25) = 0.707
    assert c.diff == pytest.approx(1.5)
    assert c.se == pytest.approx(math.sqrt(0.5), rel=1e-4)
    assert c.per_episode_var == pytest.approx(0.5 * 10, rel=1e-3)  # rollout rows of 10
    assert fd.judge([c]) == "holds"


def plan(*args):
    done = subprocess.run(
        [sys.executable, str(SCRIPT), "--print-plan", *args],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def stage_lines(text, name):
    return [line for line in text.splitlines() if line.startswith(f"[{name}] invaders")]


def stage(text, name):
    lines = stage_lines(text, name)
    assert lines, text
    return lines


def test_print_plan_shows_the_thesis_batches_and_runs_nothing(tmp_path):
    out = tmp_path / "run"
    text = plan("--out", str(out), "--scale", "mid", "--jobs", "2")
    assert not out.exists()  # nothing written, nothing run
    (a2c,) = stage(text, "a2c")
    assert "invaders train a2c" in a2c and "--num-envs 4 --num-steps 20" in a2c
    assert "--steps 2000000" in a2c and "--gamma 0.99 --ent-coef 0.01 --vf-coef 0.5" in a2c
    (trpo,) = stage(text, "gail-trpo")
    assert "--generator trpo --num-envs 1 --num-steps 20 --g-steps 3 --d-steps 1" in trpo
    assert "--gamma 0.995 --max-kl 0.01" in trpo
    (gail,) = stage(text, "gail-a2c")
    assert "--generator a2c --num-envs 4 --num-steps 20 --g-steps 3 --d-steps 1" in gail
    assert len(stage(text, "gail-beta0.1")) == 1 and len(stage(text, "gail-beta1")) == 1
    disc = stage(text, "disc")
    assert len(disc) == 8 and "--batch-size 240" in disc[0]  # chunks of 500 up to 4,000
    assert disc[-1].split("--iterations ")[1].startswith("4000") and "--resume" in disc[-1]
    (ev,) = stage(text, "evaluate")
    assert "--lambdas 0:2:51 --episodes 10" in ev and str(out / "disc-best") in ev
    assert stage(text, "cohort")
    # the deviation table: the mid budgets, with their reasons
    assert "| GAIL and mixed-reward budget (steps each) | 2,500,000 (5.5.2) | 250,000 |" in text
    assert "| mixed-reward beta | 0.01, 0.05, 0.1, 0.5, 1 (5.5.2) | 0.1, 1 | deviation |" in text
    assert "| data | 39 episodes of 12 people (5.5.1) | SYNTHETIC" in text
    assert "A2C envs 4; A2C steps per env per update 20" in text.split("As the thesis:")[1]


def test_print_plan_full_scale_is_the_thesis_and_names_command_line_overrides(tmp_path):
    text = plan("--out", str(tmp_path / "run"), "--gail-steps", "1000")
    (disc,) = stage(text, "disc")  # one 30,000-iteration run, no early stopping (fig. 5.4)
    assert "--iterations 30000" in disc and "--resume" not in disc
    (ev,) = stage(text, "evaluate")
    assert str(tmp_path / "run" / "disc ") in ev + " "
    table = text.split("## Settings against the thesis's")[1]
    deviations = [line.split(" | ")[0] for line in table.splitlines() if "| deviation |" in line]
    assert deviations == [
        "| data",
        "| GAIL and mixed-reward budget (steps each)",
        "| A2C-GAIL generator advantage normalisation",
    ]
    assert "set on the command line (--gail-steps)" in table
    assert "discriminator iterations 30,000" in table and "early stopping off" in table


def test_print_plan_follows_the_folders_state_and_writes_nothing(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    state = {
        "cohort": {"wall_s": 54.0, "done": True, "params": {"max_frames": None, "frames": True}}
    }
    (out / "stages.json").write_text(json.dumps(state))
    (out / "a2c").mkdir()
    (out / "a2c" / "checkpoint.pt").write_bytes(b"not read by the plan")
    text = plan("--out", str(out), "--scale", "mid")
    assert "[cohort] done already (54 s); skipped" in text
    (a2c,) = stage(text, "a2c")
    assert "--resume" in a2c.split()  # continued from its checkpoint
    assert "--num-envs" not in a2c  # --resume takes the run's own config
    assert json.loads((out / "stages.json").read_text()) == state
    assert sorted(x.name for x in out.iterdir()) == ["a2c", "stages.json"]


def test_the_deviation_table_follows_the_presets():
    scale = presets.SCALES["full"]
    rows = presets.settings_rows(scale, "full", set(), False)
    assert not [r for r in rows if r["status"] == "deviation" and r["label"].startswith("A2C ")]
    changed = dataclasses.replace(scale, a2c_envs=16, trpo_envs=4)
    rows = {r["label"]: r for r in presets.settings_rows(changed, "full", set(), False)}
    assert rows["A2C envs"]["status"] == "deviation" and rows["A2C envs"]["here"] == "16"
    assert rows["TRPO-GAIL generator envs"]["status"] == "deviation"
    assert rows["data"]["status"] == "other data"
    lines = presets.settings_table(list(rows.values()))
    assert any(line.startswith("| A2C envs | 4 (B.3) | 16 | deviation |") for line in lines)
    assert "A2C envs" not in lines[-1]  # not listed as the thesis's any more


def write_thesis_like_table(results):
    """A real table.csv (written by analysis.table) of the thesis-shaped rows."""
    from analysis.table import Row, write_table

    def as_row(number, r):
        half = {k: (lo, hi) for k, (lo, hi) in r["ci"].items()}
        half["episode_score"] = (r["episode_score"] - 1.0, r["episode_score"] + 1.0)
        half["length_mean"] = (r["length_mean"] - 20.0, r["length_mean"] + 20.0)
        return Row(
            row=number,
            name=r["name"],
            source="scripted:x",
            lam=r["lam"],
            policy_likelihood=r["policy_likelihood"],
            reward_score=1.0,
            episode_score=r["episode_score"],
            length_score=1.0,
            discriminator_reward=r["discriminator_reward"],
            action_pair_kl=r["action_pair_kl"],
            action_kl=0.1,
            episode_score_std=r["episode_score_std"],
            raw_reward_score=1.0,
            raw_score_mean=100.0,
            raw_score_std=10.0,
            length_mean=r["length_mean"],
            length_std=r["length_std"],
            episodes=r["episodes"],
            score_p=None if number is None else 0.5,
            length_p=None if number is None else 0.5,
            intervals=half,
        )

    table = thesis_like()
    rows = [as_row(None if name == "human" else i, r) for i, (name, r) in enumerate(table.items())]
    write_table(rows, results, bootstrap=1000)


def test_the_report_from_an_evaluate_table_judges_every_row(tmp_path):
    """write_report on a real table.csv (written by analysis.table) and the sample recording."""
    import argparse

    write_thesis_like_table(tmp_path / "results")
    args = argparse.Namespace(scale="mid", source=None, player=None, thesis_only=False)
    p = stages.Pipeline(tmp_path, presets.SCALES["mid"], args)
    p.state = {"_scale": {"overridden": ["episodes"]}}
    report = write_report(p, ROOT / "recordings" / "sample", tmp_path / "results").read_text()
    assert "**The data is SYNTHETIC, not people**" in report
    assert (
        "| episodes per evaluated row | not stated | 10 | not stated | set on the command" in report
    )
    assert report.count("\n- **") == 7
    # the table's permutation p (0.5) makes A2C against the data undecided, so finding 1 is too
    assert "- **1. A2C plays at a superhuman level" in report
    assert "level (5.5.1, Table 5.1): not distinguishable at n = 10.**" in report
    appendix = report.split("## Appendix")[1]
    for lam in ("0.00", "0.20", "1.00", "2.00"):
        assert f"| {lam} |" in appendix.split("### Finding 6")[1]


def test_interval_and_held_out_accuracy_on_worked_values():
    r = row("x", score=10.0, score_sd=3.0, n=4)  # ddof=0 sd 3 -> ddof=1 sd 3 * sqrt(4/3)
    r["ci"] = {}
    lo, hi = results.interval(r, "score")
    assert hi - 10.0 == pytest.approx(1.96 * 3.0 * math.sqrt(4 / 3) / 2)
    assert lo == pytest.approx(20.0 - hi)
    assert fd.estimate(r, "episode_score")[1] == pytest.approx(3.0 / math.sqrt(3))
    metrics = [
        {"steps": "5", "val_acc_agent": "1.0", "val_acc_data": "0.5"},
        {"steps": "6", "val_acc_agent": "", "val_acc_data": ""},
        {"steps": "10", "val_acc_agent": "0.9", "val_acc_data": "0.7"},
        {"steps": "15", "val_acc_agent": "0.2", "val_acc_data": "0.2"},
    ]
    assert stages.held_out_accuracy(metrics, upto=10, since=0) == pytest.approx((0.75 + 0.8) / 2)
    assert stages.held_out_accuracy(metrics, upto=10, since=10) is None


def test_print_plan_shows_issue_20s_rows_and_held_out_stages(tmp_path):
    out = tmp_path / "run"
    text = plan("--out", str(out), "--scale", "smoke")
    (bc,) = stage(text, "bc")
    assert "invaders train bc" in bc and "--updates 20" in bc and "--exclude-player" not in bc
    (disc_bc,) = stage(text, "disc-bc")
    assert f"--agent {out / 'bc'} " in disc_bc and "--iterations 30" in disc_bc
    (ev,) = stage(text, "evaluate")  # the thesis's rows, then the reference rows
    assert f"--agent uniform --agent {out / 'bc'} --hybrid {out / 'a2c'}" in ev
    (ev_bc,) = stage(text, "evaluate-bc")
    assert f"--hybrid {out / 'bc'} {out / 'disc-bc'} --lambdas 0,2" in ev_bc
    assert "--holdout-players" not in ev_bc  # in-sample, as the thesis's rows
    held = ("P03", "P07", "P11")
    for name in ("heldout-bc", "heldout-gail", "heldout-disc-a2c", "heldout-disc-bc"):
        (line,) = stage(text, name)
        assert f"--exclude-player {' '.join(held)}" in line, line
    assert not stage_lines(text, "heldout-a2c")  # A2C reads no recordings: reused
    (disc_a2c,) = stage(text, "heldout-disc-a2c")
    assert f"--agent {out / 'a2c'} " in disc_a2c and "--iterations 30" in disc_a2c
    (disc_bc,) = stage(text, "heldout-disc-bc")
    assert f"--agent {out / 'heldout-bc'} " in disc_bc
    (ev,) = stage(text, "heldout-evaluate-a2c")
    assert f"--holdout-players {' '.join(held)} --agent uniform --agent {out / 'heldout-bc'}" in ev
    assert f"--hybrid {out / 'a2c'} {out / 'heldout-disc-a2c'} --lambdas 0,2" in ev
    (ev_bc,) = stage(text, "heldout-evaluate-bc")
    assert f"--hybrid {out / 'heldout-bc'} {out / 'heldout-disc-bc'}" in ev_bc
    assert not out.exists()


def test_thesis_only_plans_the_thesis_stages_and_bc_and_the_report_names_the_rest(tmp_path):
    import argparse

    out = tmp_path / "run"
    text = plan("--out", str(out), "--scale", "smoke", "--thesis-only")
    for name in ("a2c", "gail-a2c", "gail-trpo", "bc", "evaluate"):
        assert len(stage(text, name)) == 1, name
    assert stage(text, "disc")
    for name in ("disc-bc", "evaluate-bc", "heldout-bc", "heldout-gail", "heldout-disc-a2c"):
        assert not stage_lines(text, name), name
    assert "[disc-bc, evaluate-bc, heldout-*] --thesis-only: not run" in text
    (ev,) = stage(text, "evaluate")  # BC's row is still there
    assert f"--agent uniform --agent {out / 'bc'} --hybrid {out / 'a2c'}" in ev
    assert not out.exists()

    write_thesis_like_table(tmp_path / "results")
    args = argparse.Namespace(scale="mid", source=None, player=None, thesis_only=True)
    p = stages.Pipeline(tmp_path, presets.SCALES["mid"], args)
    p.state = {"_scale": {"overridden": []}}
    report = write_report(p, ROOT / "recordings" / "sample", tmp_path / "results").read_text()
    assert "Not run (`--thesis-only`): `disc-bc`, `evaluate-bc`, `heldout-*`" in report
    assert "## Table A.1" in report and report.count("\n- **") == 7


def test_print_plan_with_data_has_held_out_stages_only_when_players_are_given(tmp_path):
    sample = str(ROOT / "recordings" / "sample")
    text = plan("--out", str(tmp_path / "a"), "--scale", "smoke", "--data", sample)
    assert "no --holdout-players: no held-out stages" in text
    assert not stage_lines(text, "heldout-bc") and stage(text, "evaluate-bc")
    text = plan(
        "--out", str(tmp_path / "b"), "--scale", "smoke", "--data", sample,
        "--holdout-players", "shield_shoot",
    )  # fmt: skip
    (bc,) = stage(text, "heldout-bc")
    assert f"--data {sample} --exclude-player shield_shoot" in bc


def candidate(name, number, lam=None, ll=-1.7, score=4.0, length=900.0, acc=0.8, in_sample=None):
    """An analysis.table Row with a c2st, for write_table."""
    from analysis.table import Row

    return Row(
        row=number,
        name=name,
        source="human" if number is None else "agent:x",
        lam=lam,
        policy_likelihood=None if number is None else ll,
        reward_score=1.0,
        episode_score=score,
        length_score=1.0,
        discriminator_reward=5.0,
        action_pair_kl=2.0,
        action_kl=0.1,
        episode_score_std=4.0,
        raw_reward_score=1.0,
        raw_score_mean=100.0,
        raw_score_std=10.0,
        length_mean=length,
        length_std=100.0,
        episodes=10,
        in_sample=in_sample,
        c2st_accuracy=None if number is None else acc,
        c2st_p=None if number is None else 0.01,
        intervals={} if number is None else {"c2st_accuracy": (acc - 0.05, acc + 0.05)},
    )


def test_the_report_has_the_c2st_tables_in_sample_and_held_out(tmp_path):
    import argparse

    from analysis.table import write_table

    human = candidate("human", None)  # score 4 sd 4 over 10: [1.3, 6.7]; length [833, 967]
    a2c_rows = [
        human,
        candidate("uniform", 1, ll=-1.792, score=-10.0, length=500.0, acc=0.95),
        candidate("heldout-bc", 2, ll=-1.4, score=3.0, length=880.0, acc=0.7, in_sample=False),
        candidate("a2c", 3, ll=-4.8, score=30.0, acc=0.99, in_sample=False),
        candidate("hybrid_lam_0.000", 4, lam=0.0, ll=-1.75, acc=0.9, in_sample=False),
    ]
    bc_rows = [
        human,
        candidate("hybrid_lam_0.000", 1, lam=0.0, ll=-1.4, score=4.5, acc=0.6, in_sample=False),
        candidate("hybrid_lam_2.000", 2, lam=2.0, ll=-1.5, score=4.5, acc=0.55, in_sample=False),
    ]
    for folder, rows in (("heldout-evaluate-a2c", a2c_rows), ("heldout-evaluate-bc", bc_rows)):
        write_table(rows, tmp_path / folder, bootstrap=1000)
    args = argparse.Namespace(
        scale="mid", source=None, player=None, holdout_players=["P03"], thesis_only=False
    )
    p = stages.Pipeline(tmp_path, presets.SCALES["mid"], args)
    lines = issue_20_sections(p, tmp_path / "results")
    text = "\n".join(lines)
    assert "## Reference rows and the c2st (in-sample)" not in text  # no evaluate-bc table
    assert "## Held-out players (P03)" in text
    cells = [[c.strip() for c in x.strip("| ").split(" | ")] for x in lines if x.startswith("| ")]
    table = {c[0]: c for c in cells}
    # the held-out BC run's row is the table's bc, the row criterion (a) compares with
    assert set(table) >= {"human", "uniform", "bc", "a2c", "a2c-hybrid_lam_0.000"}
    assert table["bc"][-3:] == ["yes", "yes", "no"]
    assert table["bc-hybrid_lam_0.000"][1] == "no"  # in_sample
    assert table["bc-hybrid_lam_0.000"][5].startswith("0.600 [0.550, 0.650]")
    # (a) ll >= BC's -1.4, (b) inside the human intervals, (c) the lowest c2st (0.55)
    assert table["bc-hybrid_lam_0.000"][-3:] == ["yes", "yes", "no"]
    assert table["bc-hybrid_lam_2.000"][-3:] == ["no", "yes", "yes"]
    assert table["uniform"][-3:] == ["no", "no", "no"]
    assert "Rows meeting all three: none." in text
    assert (tmp_path / "c2st-heldout.png").stat().st_size > 0


@pytest.mark.slow
def test_smoke_preset_runs_end_to_end_and_resumes_as_a_no_op(tmp_path):
    out = tmp_path / "smoke"
    cmd = [
        sys.executable,
        str(ROOT / "benchmarks/reproduce_thesis.py"),
        "--scale",
        "smoke",
        "--out",
        str(out),
    ]
    # two lanes: the GAIL runs train beside A2C and the discriminator, a core each
    # generous: on the shared 2-core machine at load 14 the baseline took 1,964 s (2026-12-23)
    done = subprocess.run([*cmd, "--jobs", "2"], capture_output=True, text=True, timeout=3600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    launched = [line for line in done.stdout.splitlines() if "invaders train" in line]
    assert any(line.startswith("[gail-a2c]") for line in launched)
    a2c = next(line for line in launched if line.startswith("[a2c]"))
    assert a2c.endswith(f"({max(1, (os.cpu_count() or 1) // 2)} torch threads)")
    report = (out / "report.md").read_text()
    assert "The data is SYNTHETIC, not people" in report and "scripted:cohort" in report
    assert report.count("**1.") == 1 and report.count("**6.") == 1
    assert "| hybrid_lam_2.000 |" in report and "Table 5.1" in report
    stages = json.loads((out / "stages.json").read_text())
    assert all(stages[s]["done"] for s in ("cohort", "a2c", "disc", "gail-trpo", "evaluate"))
    assert (out / "disc-best" / "checkpoint.pt").exists()
    assert "## Held-out players (P03 P07 P11)" in report and "| bc-hybrid_lam_2.000 |" in report
    assert (out / "c2st-heldout.png").exists()
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    # cohort, a2c, disc, 4 GAIL runs, evaluate; bc, disc-bc, evaluate-bc; 6 held-out stages
    assert again.stdout.count("skipped") == 17
    assert "invaders train" not in again.stdout


def test_a_stage_its_child_saw_interrupted_is_reported_as_interrupted(tmp_path, monkeypatch):
    """A child that saved and stopped on a Ctrl-C (exit 130) is an interruption, not a failure,
    also when this process ignored the signal; another exit is a failure. Either way the
    stage stays undone, to resume."""
    import argparse

    class Child:
        def __init__(self, code):
            self.code = code

        def wait(self):
            return self.code

    args = argparse.Namespace(threads=1, device="cpu")
    p = stages.Pipeline(tmp_path, presets.SCALES["smoke"], args)
    for code, said in ((130, "interrupted in stage a2c"), (1, r"stage a2c failed \(exit 1\)")):
        monkeypatch.setattr(stages.subprocess, "Popen", lambda *a, code=code, **k: Child(code))
        with pytest.raises(SystemExit, match=said):
            p.invaders("a2c", {"length": 1}, ["train", "a2c"])
        assert p.state["a2c"]["done"] is False


def test_read_table_keeps_the_reference_rows_apart_from_the_data_row(tmp_path):
    """Issue 31: human-reference and human-null are unnumbered like the data's own row, and
    the report reads each under its own name (the held-out tables read rows against them)."""
    from dataclasses import replace

    from analysis.table import write_table

    human = candidate("human", None)
    reference = replace(candidate("x", 1, acc=0.64), row=None, name="human-reference")
    null = replace(candidate("x", 1, acc=0.52), row=None, name="human-null", c2st_null_sd=0.1)
    bc = replace(candidate("bc", 1, acc=0.7), c2st_vs_reference_p=0.3)
    write_table([human, reference, null, bc], tmp_path, bootstrap=1000)
    rows = results.read_table(tmp_path)
    assert list(rows) == ["human", "human-reference", "human-null", "bc"]
    assert rows["human-reference"]["c2st_accuracy"] == 0.64
    assert rows["human-null"]["c2st_null_sd"] == 0.1 and rows["bc"]["c2st_vs_reference_p"] == 0.3
