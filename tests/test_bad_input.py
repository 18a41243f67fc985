"""Every bad input ends in one clear sentence and a non-zero exit, and damages nothing."""

import hashlib
import shutil

import h5py
import pytest

from .conftest import run_cli


def digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None


def copy_with(src, dst, mutate=None):
    shutil.copy(src, dst)
    if mutate:
        with h5py.File(dst, "r+") as f:
            mutate(f)
    return dst


def set_action(f):
    a = f["episodes/000/actions"][()]
    a[5] = 9
    f["episodes/000/actions"][...] = a


def make_case(name, tmp_path, recording_path):
    """Returns (argv, message fragment, files that must stay untouched)."""
    p = tmp_path / "input.h5"
    if name == "missing":
        return ["replay", str(tmp_path / "nope.h5")], "no such file", []
    if name == "not_hdf5":
        p.write_text("score,length\n10,20\n")
        return ["inspect", str(p)], "is not an HDF5 file", [p]
    if name == "truncated":
        data = recording_path.read_bytes()
        p.write_bytes(data[: len(data) // 2])
        return ["replay", str(p)], "truncated or damaged", [p]
    if name == "other_kind":
        with h5py.File(p, "w") as f:
            f["data"] = [1, 2, 3]
        return ["inspect", str(p)], "not an invaders recording", [p]
    if name == "schema_version":
        copy_with(recording_path, p, lambda f: f.attrs.__setitem__("schema_version", 2))
        return ["replay", str(p)], "schema version 2; this invaders reads version 1", [p]
    if name == "other_rom":
        copy_with(recording_path, p, lambda f: f.attrs.__setitem__("rom_md5", "0" * 32))
        return ["replay", str(p)], "recorded with ROM md5 0000", [p]
    if name == "action_out_of_range":
        copy_with(recording_path, p, set_action)
        return ["replay", str(p)], "frame 5 holds action 9, outside the 6-action set", [p]
    if name == "output_exists":
        p.write_bytes(b"someone's data")
        return (["scripted", "random", "--out", str(p)], "already exists; pass --overwrite", [p])
    if name == "recover_over_existing":
        shutil.copy(recording_path, p)
        (tmp_path / "input.h5.journal").write_bytes(b"INVADERS-JOURNAL 1\n")
        return ["recover", str(p)], "already exists; pass --overwrite", [p]
    if name == "empty_folder":
        (tmp_path / "empty").mkdir()
        return ["inspect", str(tmp_path / "empty")], "holds no recordings", []
    if name == "journal_given":
        j = tmp_path / "input.h5.journal"
        j.write_bytes(b"INVADERS-JOURNAL 1\n")
        return ["replay", str(j)], "journal of an unfinished session", [j]
    if name == "not_a_journal":
        j = tmp_path / "input.h5.journal"
        j.write_bytes(b"garbage")
        return ["recover", str(j)], "is not an invaders recording journal", [j]
    if name == "bad_epsilon":
        return (
            ["scripted", "random", "--epsilon", "2", "--out", str(p)],
            "epsilon must be between 0 and 1",
            [],
        )
    raise AssertionError(name)


CASES = [
    "missing",
    "not_hdf5",
    "truncated",
    "other_kind",
    "schema_version",
    "other_rom",
    "action_out_of_range",
    "output_exists",
    "recover_over_existing",
    "empty_folder",
    "journal_given",
    "not_a_journal",
    "bad_epsilon",
]


@pytest.mark.parametrize("case", CASES)
def test_bad_input_is_one_sentence_and_harmless(case, tmp_path, recording_path):
    argv, fragment, files = make_case(case, tmp_path, recording_path)
    before = {f: digest(f) for f in files}
    result = run_cli(*argv)
    assert result.returncode == 2, (result.stdout, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("invaders: error: ") and fragment in lines[0], lines[0]
    assert "Traceback" not in result.stderr + result.stdout
    assert {f: digest(f) for f in files} == before
    assert not (tmp_path / "input.h5.journal").exists() or case in (
        "recover_over_existing",
        "journal_given",
        "not_a_journal",
    )


def test_inspect_also_rejects_bad_actions(tmp_path, recording_path):
    p = copy_with(recording_path, tmp_path / "a.h5", set_action)
    result = run_cli("inspect", str(p))
    assert result.returncode == 2 and "outside the 6-action set" in result.stderr
