"""benchmarks/attribution_novelty.py's table: who each agent's clips went to, how novel they
are and how long the agent lives (the rows themselves need an identifier: tests/test_identify.py
trains those)."""

from tests.conftest import load_benchmark


def test_the_table_gives_each_agents_mean_length_beside_its_clips_and_names():
    novelty = load_benchmark("attribution_novelty")
    rows = [
        {"agent": "bc-P07", "length": 554.4, "clips": 21, "median": 1.31, "min": 0.52,
         "own": 1.4, "named": {"P07": 10, "unknown": 7}},
        {"agent": "uniform", "length": 469.0, "clips": 16, "median": 24.1, "min": 9.0,
         "own": None, "named": {"unknown": 16}},
    ]  # fmt: skip
    lines = novelty.table(rows, 1.385).splitlines()
    assert lines[0] == "threshold 1.385"
    assert lines[2].startswith("| agent | mean length | clips |")
    assert lines[4] == "| bc-P07 | 554 | 21 | 1.31 | 0.52 | 1.40 | P07 10, unknown 7 |"
    assert lines[5] == "| uniform | 469 | 16 | 24.10 | 9.00 | - | unknown 16 |"
