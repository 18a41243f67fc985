"""benchmarks/gpu_check.sh and gpu_check.py: the table match rules on worked rows, bad input,
and the CPU dry run end to end (slow)."""

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from collector.errors import InvadersError
from tests.conftest import load_benchmark

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks/gpu_check.sh"


gc = load_benchmark("gpu_check")


def table_row(name, row, **stats):
    """A table.csv row as text: each statistic ``value`` or ``(value, low, high)``."""
    out = {"name": name, "row": row}
    for k, v in stats.items():
        value, low, high = v if isinstance(v, tuple) else (v, None, None)
        out[k] = str(value)
        out[f"{k}_low"] = "" if low is None else str(low)
        out[f"{k}_high"] = "" if high is None else str(high)
    return out


def tables(device_ll=-1.80, device_score=(2.0, 0.0, 4.0)):
    device = {
        "human": table_row("human", "", episode_score=4.0, discriminator_reward=7.5),
        "a2c": table_row("a2c", "1", policy_likelihood=device_ll, episode_score=device_score),
    }
    cpu = {
        "human": table_row("human", "", episode_score=4.0, discriminator_reward=7.52),
        "a2c": table_row("a2c", "1", policy_likelihood=-1.80, episode_score=(2.5, 0.5, 4.5)),
    }
    return device, cpu


def test_match_rules_on_worked_rows():
    checks = {(c["row"], c["statistic"]): c for c in gc.match_rows(*tables())}
    assert len(checks) == 4 and all(c["ok"] for c in checks.values())
    # the data's discriminator reward plays no rollout: 7.5 against 7.52 is within 1e-2
    assert "no rollout" in checks[("human", "discriminator_reward")]["rule"]
    # a likelihood 2% off fails: it scores the same recorded episodes on both devices
    bad = {(c["row"], c["statistic"]): c for c in gc.match_rows(*tables(device_ll=-1.836))}
    assert not bad[("a2c", "policy_likelihood")]["ok"]
    # a rollout statistic outside the CPU's interval fails, even with its own overlapping
    out = gc.match_rows(*tables(device_score=(4.8, 3.0, 6.0)))
    assert [c["ok"] for c in out if c["statistic"] == "episode_score" and c["row"] == "a2c"] == [
        False
    ]
    # without intervals a rollout statistic cannot be judged: it fails, it is not skipped
    out = gc.match_rows(*tables(device_score=2.5))
    (score,) = [c for c in out if c["row"] == "a2c" and c["statistic"] == "episode_score"]
    assert not score["ok"] and score["rule"] == "needs both 95% intervals"


def test_tables_of_other_rows_are_refused():
    device, cpu = tables()
    del cpu["a2c"]
    with pytest.raises(InvadersError, match="other rows"):
        gc.match_rows(device, cpu)


def run_script(*args, timeout=120):
    """The script in its own process group, stopped with it on a timeout."""
    child = subprocess.Popen(
        ["bash", str(SCRIPT), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        env={**os.environ, "PYTHON": sys.executable},
    )
    try:
        out, err = child.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(child.pid, signal.SIGKILL)
        child.communicate()
        raise
    return child.returncode, out, err


def test_bad_flags_and_existing_output_end_in_one_sentence(tmp_path):
    code, _, err = run_script("--device", "tpu", "--out", str(tmp_path / "x"))
    assert code == 2 and err.strip() == "gpu_check.sh: --device must be cuda or cpu, not 'tpu'"
    assert not (tmp_path / "x").exists()
    code, _, err = run_script("--frobnicate")
    assert code == 2 and err.count("\n") == 1 and "unknown argument --frobnicate" in err
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("not a check")
    code, _, err = run_script("--device", "cpu", "--out", str(busy))
    assert code == 2 and "is not empty; pass --overwrite" in err and err.count("\n") == 1
    code, _, err = run_script("--device", "cpu", "--out", str(busy), "--overwrite")
    assert code == 2 and "not an earlier check" in err and err.count("\n") == 1
    assert (busy / "keep.txt").read_text() == "not a check"  # nothing removed


def test_cuda_without_a_gpu_is_refused(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    code, _, err = run_script("--out", str(tmp_path / "g"))
    assert code == 2 and "torch sees no CUDA GPU here" in err and err.count("\n") == 1


def test_compare_of_a_missing_table_ends_in_one_sentence(tmp_path):
    done = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks/gpu_check.py"),
            "compare",
            str(tmp_path / "a"),
            str(tmp_path / "b"),
            "--device",
            "cpu",
            "--md",
            str(tmp_path / "x.md"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert done.returncode == 2 and "does not exist" in done.stderr
    assert "Traceback" not in done.stderr and not (tmp_path / "x.md").exists()


@pytest.mark.slow
def test_the_cpu_dry_run_runs_every_stage_into_one_file(tmp_path):
    # about 3 min on an idle 2-core CPU (8 min under a load of 5)
    out = tmp_path / "check"
    code, stdout, err = run_script("--device", "cpu", "--out", str(out), timeout=1500)
    assert code == 0, stdout[-3000:] + err[-3000:]
    md = (out / "gpu_check.md").read_text()
    assert "**Dry run on the CPU**" in md and "**MATCH**" in md and "Tables: MATCH." in md
    for stage in ("train-a2c", "train-gail", "train-disc", "evaluate-device", "evaluate-cpu"):
        (line,) = [x for x in md.splitlines() if x.startswith(f"| {stage} |")]
        assert line.rsplit("|", 2)[1].strip().isdigit(), line  # its wall time
    assert "--device cpu" in md and "--num-envs 4 --num-steps 20" in md
    # three rollout rows (A2C, GAIL, the hybrid at lambda 1) beside the data's own
    assert {"a2c", "gail", "hybrid_lam_1.000"} <= {
        x.split(" | ")[0][2:] for x in md.splitlines() if x.startswith("| ")
    }
    assert "| A2C | 4 |" in md and "| GAIL (A2C generator, g 3, d 1) | 4 |" in md
    assert (out / "speed.json").exists()
    # run again: the folder is an earlier check, so --overwrite replaces it, and only then
    code, _, err = run_script("--device", "cpu", "--out", str(out))
    assert code == 2 and "is not empty" in err
