"""Damaged recordings: every seeded variant either reads correctly or raises InvadersError.

Each variant (byte flips, truncation, zeroed blocks, dtype/shape/length edits of datasets,
attribute edits, huge dimensions) is opened through :class:`Recording`, read in full and
replayed with frame checks, in this process. The default suite runs 12 seeds per damage class
(108 variants); ``-m slow`` runs 60 more per class. ``benchmarks/fuzz.py`` runs the big sample.
"""

import pytest

from . import fuzzing

FAST_SEEDS = range(12)
SLOW_SEEDS = range(1000, 1060)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    path = fuzzing.make_base_recording(tmp_path_factory.mktemp("fuzz") / "base.h5")
    snapshot, results = fuzzing.exercise(path)
    assert all(r.ok for r in results)
    return path, snapshot


def check_variant(base, tmp_path, damage, seed):
    path, original = base
    variant = fuzzing.make_variant(path, tmp_path / "variant.h5", damage, seed)
    before = variant.read_bytes()
    outcome, detail = fuzzing.classify(variant, original)
    assert outcome not in ("traceback", "wrongly accepted"), f"{damage} seed {seed}: {detail}"
    if outcome == "clean error":
        assert "\n" not in detail and detail, detail
    assert variant.read_bytes() == before  # reading never changes the file


@pytest.mark.parametrize("seed", FAST_SEEDS)
@pytest.mark.parametrize("damage", list(fuzzing.DAMAGE))
def test_a_damaged_recording_reads_correctly_or_fails_in_one_sentence(base, tmp_path, damage, seed):
    check_variant(base, tmp_path, damage, seed)


@pytest.mark.slow
@pytest.mark.parametrize("seed", SLOW_SEEDS)
@pytest.mark.parametrize("damage", list(fuzzing.DAMAGE))
def test_more_damaged_recordings(base, tmp_path, damage, seed):
    check_variant(base, tmp_path, damage, seed)


def test_the_fuzzer_can_tell_a_wrong_acceptance(base, tmp_path):
    """The classifier itself: an edit the readers cannot see is reported, not passed."""
    import h5py

    from collector.schema import stamp_metadata

    path, original = base
    copy = tmp_path / "c.h5"
    copy.write_bytes(path.read_bytes())
    with h5py.File(copy, "r+") as f:  # an attribute nothing reads, its checksum made anew
        f["episodes/000"].attrs["note"] = "added"
        stamp_metadata(f["episodes/000"].attrs)
    assert fuzzing.classify(copy, original)[0] == "wrongly accepted"
