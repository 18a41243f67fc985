"""benchmarks/dodging_variants.py: its extra inputs on worked RAM values (the offset of a shot
to the cannon, its height, the lower-half flag, the danger map and the cohort's own threat
test), and a split it cannot read refused in one sentence."""

import sys
from pathlib import Path

import numpy as np
import pytest

from collector.errors import InvadersError
from collector.objects import danger_map
from collector.scripted import Style

from .test_dodging_benchmark import ram  # RAM of worked values

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture(scope="module")
def variants():
    sys.path.insert(0, str(BENCHMARKS))  # it imports its sibling dodging.py by its bare name
    try:
        from tests.conftest import load_benchmark

        yield load_benchmark("dodging_variants")
    finally:
        sys.path.remove(str(BENCHMARKS))


def test_ego_inputs_are_the_offset_and_height_of_each_shot(variants):
    # shot 1 16 px right, lower end at row 2 * 60 + 11 = 131 (54 above the cannon's top row);
    # shot 2 40 px left (clipped), at height byte 30 (above the lower half)
    rams = np.stack([ram(60, (60, 16), (30, -40)), ram(60)])
    np.testing.assert_allclose(
        variants.ego(rams, 32.0), [[0.5, 0.54, -1.0, 1.0], [0, 0, 0, 0]], atol=1e-6
    )
    np.testing.assert_allclose(variants.ego(rams, 16.0)[0, 0], 1.0)
    x = variants.egox(rams)
    np.testing.assert_allclose(x[0], [0.5, 0.5, 0.54, 1, -1, 0, 1, 0], atol=1e-6)
    assert not x[1].any()


def test_map_and_oracle_inputs_are_the_projects_own(variants):
    style = Style(dodge=0.5, dodge_width=16, x_range=(35, 117))
    rams = np.stack([ram(60, (60, 10)), ram(60, (60, -16)), ram(60, (60, 17)), ram(60)])
    threat, way = variants.threat_steps(rams, style)
    np.testing.assert_array_equal(
        variants.variant_inputs("map1", rams, threat, way), danger_map(rams)
    )
    oracle = variants.variant_inputs("oracle", rams, threat, way)
    assert oracle.tolist() == [[1, 0, 1], [1, 1, 0], [0, 0, 0], [0, 0, 0]]
    assert variants.variant_inputs("base", rams, threat, way).shape == (4, 0)


def test_a_split_it_cannot_read_is_refused(variants, tmp_path):
    (tmp_path / "data.json").write_text('{"split": {"train": [], "val": []}}')
    with pytest.raises(InvadersError, match="no training or no validation episode"):
        variants.run_split(tmp_path)
    (tmp_path / "data.json").write_text("{")
    with pytest.raises(InvadersError, match=r"not a bc run's data\.json"):
        variants.run_split(tmp_path / "data.json")
