"""benchmarks/attribution_rescore.py refuses what it cannot read in one sentence (its figures,
on finished evaluations, are benchmarks/RESULTS.md's)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]


def rescore(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "attribution_rescore.py"), *args],
        capture_output=True, text=True, cwd=ROOT, timeout=120,
    )  # fmt: skip


@pytest.mark.parametrize(
    ("own", "evaluation", "said"),
    [
        ("x/{player}.h5", "kept=NOWHERE", "is not LABEL=DIR with DIR/rollouts in it"),
        ("x/{player}.h5", "NOLABEL", "is not LABEL=DIR with DIR/rollouts in it"),
        ("x/P01.h5", "kept={tmp}", "--own must name each player's file with {player} in it"),
    ],
)
def test_what_it_cannot_read_is_one_sentence(tmp_path, own, evaluation, said):
    (tmp_path / "rollouts").mkdir()
    done = rescore("--identifier", str(tmp_path), "--own", own,
                   "--eval", evaluation.format(tmp=tmp_path))  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert done.stderr.count("\n") == 1 and said in done.stderr, done.stderr
    assert "Traceback" not in done.stderr
