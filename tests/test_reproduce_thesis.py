"""benchmarks/reproduce_thesis.py: its findings on worked tables; the smoke preset end to end."""

import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def load_script():
    spec = importlib.util.spec_from_file_location(
        "reproduce_thesis", ROOT / "benchmarks/reproduce_thesis.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


rt = load_script()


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
    n=10,
):
    return {
        "name": name,
        "lam": lam,
        "policy_likelihood": ll,
        "reward_score": 1.0,
        "episode_score": score,
        "length_score": 1.0,
        "discriminator_reward": disc,
        "action_pair_kl": kl,
        "action_kl": 0.1,
        "score_mean": score,
        "score_std": score_sd,
        "shaped_score_mean": score,
        "shaped_score_std": score_sd,
        "length_mean": length,
        "length_std": length_sd,
        "episodes": n,
    }


def thesis_like(betas=(0.1, 1.0)):
    """A table shaped like the thesis's: every finding should hold."""
    rows = {
        "human": row("human", score=4.67, length=902),
        "a2c": row("a2c", score=33.2, length=1093, ll=-4.78, disc=0.0023, kl=2.73),
        "gail-a2c": row("gail-a2c", score=-11.9, length=426, ll=-3.0, disc=1.0, kl=3.0),
        "gail-trpo": row("gail-trpo", score=-13.0, length=400, ll=-3.5, disc=1.0, kl=3.2),
    }
    for i, b in enumerate(betas):
        rows[f"gail-beta{b:g}"] = row(f"gail-beta{b:g}", score=-10.0 + 3 * i, length=450)
    for i in range(11):
        lam = 0.2 * i
        rows[f"hybrid_lam_{lam:.3f}"] = row(
            f"hybrid_lam_{lam:.3f}",
            lam=lam,
            score=4.0 + 0.2 * i,
            length=890,
            ll=-1.74 - 0.015 * i,
            disc=5.0 + 0.1 * (i % 3),
            kl=2.15 + 0.05 * i,
        )
    return rows


def test_all_six_findings_hold_on_a_thesis_shaped_table():
    verdicts = [v for _, v, _ in rt.findings(thesis_like(), (0.1, 1.0))]
    assert verdicts == ["holds"] * 6


def test_each_finding_fails_when_its_own_numbers_do():
    betas = (0.1, 1.0)
    broken = []
    t = thesis_like()
    t["a2c"]["shaped_score_mean"] = 4.0
    broken.append(t)  # not superhuman
    t = thesis_like()
    t["gail-beta1"]["shaped_score_mean"] = 20.0
    broken.append(t)  # past human
    t = thesis_like()
    for r in t.values():
        if r["lam"] is not None:
            r["policy_likelihood"] = -4.7  # no better than A2C
    broken.append(t)
    t = thesis_like()
    for r in t.values():
        if r["lam"] is not None:
            r["shaped_score_mean"] = 30.0  # hybrids far above the human level
    broken.append(t)
    t = thesis_like()
    for r in t.values():
        if r["lam"] is not None:
            r["action_pair_kl"] = 3.5 - r["lam"]  # above A2C's and falling
    broken.append(t)
    t = thesis_like()
    for r in t.values():
        if r["lam"] is not None:
            r["discriminator_reward"] = 0.003  # as low as A2C's
    broken.append(t)
    for k, table in enumerate(broken):
        verdicts = [v for _, v, _ in rt.findings(table, betas)]
        assert verdicts[k] == "does not hold", k
        assert verdicts.count("holds") == 5, (k, verdicts)


def test_interval_and_held_out_accuracy_on_worked_values():
    r = row("x", score=10.0, score_sd=3.0, n=4)  # ddof=0 sd 3 -> ddof=1 sd 3 * sqrt(4/3)
    lo, hi = rt.interval(r, "score")
    assert hi - 10.0 == pytest.approx(1.96 * 3.0 * math.sqrt(4 / 3) / 2)
    assert lo == pytest.approx(20.0 - hi)
    metrics = [
        {"steps": "5", "val_acc_agent": "1.0", "val_acc_data": "0.5"},
        {"steps": "6", "val_acc_agent": "", "val_acc_data": ""},
        {"steps": "10", "val_acc_agent": "0.9", "val_acc_data": "0.7"},
        {"steps": "15", "val_acc_agent": "0.2", "val_acc_data": "0.2"},
    ]
    assert rt.held_out_accuracy(metrics, upto=10, since=0) == pytest.approx((0.75 + 0.8) / 2)
    assert rt.held_out_accuracy(metrics, upto=10, since=10) is None
    assert rt.spearman([0, 1, 2], [1.3, 1.3, 1.4]) == pytest.approx(math.sqrt(3) / 2)
    assert rt.spearman([0, 1, 2], [5, 5, 5]) == 0.0
    assert rt.spearman([0, 1, 2, 3], [4, 3, 2, 1]) == pytest.approx(-1.0)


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
    done = subprocess.run([*cmd, "--jobs", "2"], capture_output=True, text=True, timeout=1800)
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
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stdout.count("skipped") == 8  # cohort, a2c, disc, 4 GAIL runs, evaluate
    assert "invaders train" not in again.stdout
