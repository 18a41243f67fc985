"""Every command that writes, on a full disk (a 2 MB tmpfs): one clear sentence, exit 2, no
death by signal, and nothing left behind (issue 24: ``import agc`` and ``export minari`` died
with SIGSEGV inside HDF5, ``train`` left a run folder without a checkpoint, ``judgements --out``
blamed standard output and left a 0-byte file, ``scripted`` printed a two-line HDF5 message).

Needs root to mount the tmpfs; skipped with the reason where mounting fails.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from collector.errors import InvadersError
from tests.conftest import abandoned_session, run_cli
from tests.human_fixtures import write_agc, write_atari_head_zip

SAMPLE = "recordings/sample"
FILLER = "filler"


@pytest.fixture(scope="module")
def small_disk(tmp_path_factory):
    folder = tmp_path_factory.mktemp("disk")
    try:
        r = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(folder)],
            capture_output=True,
            text=True,
            timeout=30,
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        pytest.skip(f"cannot mount a tmpfs here ({exc})")
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip() or r.returncode})")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], capture_output=True, timeout=30)


@pytest.fixture
def disk(small_disk) -> Path:
    """The 2 MB tmpfs, emptied for each test."""
    for p in small_disk.iterdir():
        shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
    return small_disk


def fill(disk: Path, leave: int = 0) -> None:
    """Fill ``disk`` until at most ``leave`` bytes are free."""
    st = os.statvfs(disk)
    free = st.f_bavail * st.f_frsize
    with open(disk / FILLER, "wb", buffering=0) as fh:  # unbuffered: nothing left to flush
        try:
            fh.write(b"\0" * max(0, free - leave))
            while leave == 0:
                fh.write(b"\0" * 4096)
        except OSError as exc:
            assert exc.errno == errno.ENOSPC


def listing(disk: Path) -> list[str]:
    return sorted(str(p.relative_to(disk)) for p in disk.rglob("*"))


def assert_refused(r: subprocess.CompletedProcess, disk: Path, left: list[str]) -> str:
    """Exit 2 (not a signal), one sentence about the full disk, ``left`` all that is on it."""
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = r.stderr.strip().splitlines()
    assert len(lines) >= 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    sentence = lines[-1]
    assert sentence.startswith("invaders: error: "), r.stderr[-2000:]
    assert "No space left on device" in sentence or "MB free" in sentence, sentence
    assert listing(disk) == sorted(left), listing(disk)
    return sentence


@pytest.fixture(scope="module")
def agc_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("agc") / "atari_v1"
    write_agc(root, {"1": 300})
    return root


@pytest.fixture(scope="module")
def head_zip(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("head") / "spaceinvaders.zip"
    write_atari_head_zip(path, {"101_S1_1_x": [200]})
    return path


@pytest.mark.slow  # fixtures and a training run: a minute on a 2-core machine
def test_import_agc_on_a_full_disk(disk, agc_root):
    fill(disk, leave=100_000)
    r = run_cli("import", "agc", str(agc_root), "--out", str(disk / "imported"))
    assert_refused(r, disk, [FILLER])  # its --out folder, made for it, goes too


@pytest.mark.slow  # fixtures and a training run: a minute on a 2-core machine
def test_import_atari_head_on_a_full_disk_from_a_zip_and_a_folder(disk, head_zip, tmp_path):
    fill(disk, leave=100_000)
    r = run_cli("import", "atari-head", str(head_zip), "--out", str(disk / "imported"))
    assert_refused(r, disk, [FILLER])
    import zipfile

    with zipfile.ZipFile(head_zip) as zf:
        zf.extractall(tmp_path / "unpacked")
    r = run_cli("import", "atari-head", str(tmp_path / "unpacked"), "--out", str(disk / "i2"))
    assert_refused(r, disk, [FILLER])


def test_export_minari_on_a_full_disk(disk, recording_path):
    pytest.importorskip("minari")
    r = run_cli(
        "export", "minari", str(recording_path), "--dataset-id", "invaders/full-v0",
        "--root", str(disk / "minari"),
    )  # fmt: skip
    assert_refused(r, disk, [])  # no .invaders-export-PID/, no root made for it


@pytest.mark.slow  # fixtures and a training run: a minute on a 2-core machine
def test_train_on_a_full_disk_leaves_no_run_folder(disk):
    r = run_cli(
        "train", "bc", "--data", SAMPLE, "--out", str(disk / "run"), "--updates", "2",
        "--val-every", "1", "--device", "cpu", timeout=600,
    )  # fmt: skip
    assert "checkpoint.pt: No space left on device" in assert_refused(r, disk, [])


def _answers(path: Path) -> Path:
    study = {"kind": "study", "format": "invaders-judgements", "version": 1, "seed": 0}
    study.update(clips=2, clip_frames=60, human=[], agent=[])
    answer = {"kind": "answer", "judge": "j1", "file": "x.h5", "episode": 0, "start": 0}
    answer.update(frames=60, clip=0, truth="human", source="human", answer="agent")
    answer.update(confidence=2, response_s=1.5)
    path.write_text(json.dumps(study) + "\n" + json.dumps(answer) + "\n")
    return path


def test_judgements_out_on_a_full_disk(disk, tmp_path):
    (disk / "report").mkdir()
    fill(disk)
    r = run_cli("judgements", str(_answers(tmp_path / "a.jsonl")), "--out", str(disk / "report"))
    sentence = assert_refused(r, disk, [FILLER, "report"])
    assert "judgements.md: No space left on device" in sentence  # not "standard output"


def test_scripted_on_a_full_disk(disk):
    # the journal fits, the finished file does not
    r = run_cli("scripted", "random", "--out", str(disk / "s" / "x.h5"), "--max-frames", "1000")
    sentence = assert_refused(r, disk, [])
    assert sentence.endswith("nothing of this session was kept"), sentence
    # the journal itself does not fit
    fill(disk, leave=60_000)
    r = run_cli("scripted", "random", "--out", str(disk / "x.h5"), "--max-frames", "1000")
    assert "writing the journal of" in assert_refused(r, disk, [FILLER])


def test_rollout_on_a_full_disk(disk):
    fill(disk, leave=60_000)
    r = run_cli(
        "rollout", "--scripted", "random", "--episodes", "2", "--out", str(disk / "r"),
        timeout=300,
    )  # fmt: skip
    assert_refused(r, disk, [FILLER])


def test_recover_on_a_full_disk_keeps_the_journal_as_it_was(disk):
    """A person's session: its journal must survive a recover that cannot write."""
    path = disk / "session.h5"
    journal = abandoned_session(path, 1000, episodes=1, source="human", player="p01")
    before = journal.read_bytes()
    r = run_cli("recover", str(path))
    assert_refused(r, disk, [journal.name])
    assert journal.read_bytes() == before


def test_an_answer_refused_by_a_full_disk_is_cut_back_off(disk):
    """A judge's answer that the disk refuses part-way leaves no half line for the next judge's
    line to follow (the file would be damaged): the file reads back as it was, and the next
    answer, once there is room, is appended whole."""
    from collector.answers import AnswerLog, read_answers

    study = {"kind": "study", "format": "invaders-judgements", "version": 1, "seed": 0}
    study.update(clips=2, clip_frames=60, human=[], agent=[])
    answer = {"kind": "answer", "judge": "j1", "file": "x.h5", "episode": 0, "start": 0}
    answer.update(frames=60, clip=0, truth="human", source="human", answer="agent")
    answer.update(confidence=2, response_s=1.5)
    log = AnswerLog(disk / "answers.jsonl", study)
    try:
        log.append(answer)
        before = (disk / "answers.jsonl").read_bytes()
        fill(disk, leave=0)
        big = {**answer, "file": "y" * 20_000, "clip": 1}  # more than any last block's room
        with pytest.raises(InvadersError, match="No space left on device"):
            log.append(big)
        assert (disk / "answers.jsonl").read_bytes() == before
        (disk / FILLER).unlink()
        log.append({**answer, "clip": 1})
    finally:
        log.close()
    back = read_answers(disk / "answers.jsonl")
    assert back.torn_bytes == 0 and [r["clip"] for r in back.records] == [0, 1]
