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
