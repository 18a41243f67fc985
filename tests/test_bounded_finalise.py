"""Finishing a recording in bounded memory (issue 35).

``finalise`` and ``recover`` stream the journal into the recording a block at a time: a child
process finalises a journal under a memory budget (``RLIMIT_DATA``) that the old
in-memory path (the whole journal read, then the whole file built in memory) exceeded, and
the file reads back with every frame as it was recorded. Two threads finalising at once (the
web server's sessions) no longer share a temporary name; a disk that fills mid-write leaves the
journal as it was and nothing else.
"""

from __future__ import annotations

import errno
import os
import subprocess
import sys
import threading
import zlib
from pathlib import Path

import numpy as np
import pytest

import collector.journal as journal_module
from collector.env import EnvConfig
from collector.errors import InvadersError
from collector.journal import journal_path
from collector.recording import FrameRecord, Recording, RecordingWriter, finalise
from collector.schema import CHUNK_FRAMES, make_header
from collector.writer import remove_orphan_tmp
from tests.conftest import abandoned_session

REPO = Path(__file__).resolve().parents[1]
#: Distinct screens a synthetic session cycles through (two blocks: a block repeats exactly).
CYCLE = 2 * CHUNK_FRAMES


def screens(noise_bytes: int, seed: int = 0) -> list[np.ndarray]:
    """``CYCLE`` screens, each with ``noise_bytes`` of random pixels (what keeps a compressed
    block as large as a real one: about 1,200 bytes a frame for Space Invaders)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(CYCLE):
        s = np.zeros((210, 160, 3), np.uint8)
        s.reshape(-1)[:noise_bytes] = rng.integers(0, 256, noise_bytes, dtype=np.uint8)
        out.append(s)
    return out


def write_journal(path: Path, episode_lengths: list[int], noise_bytes: int, monkeypatch) -> Path:
    """A killed session's journal, as :class:`RecordingWriter` writes it. Each distinct block
    of screens is compressed once (zlib is deterministic, so the bytes are the writer's)."""
    memo: dict[tuple, bytes] = {}
    real = journal_module.encode_frames_chunk

    def encode_once(
        frames: np.ndarray, level: int = journal_module.FRAME_COMPRESSION_LEVEL
    ) -> bytes:
        key = (level, len(frames), frames[0].tobytes(), frames[-1].tobytes())
        if key not in memo:
            memo[key] = real(frames, level)
        return memo[key]

    monkeypatch.setattr(journal_module, "encode_frames_chunk", encode_once)
    cycle = screens(noise_bytes)
    rng = np.random.default_rng(1)
    rams = rng.integers(0, 256, (CYCLE, 128), dtype=np.uint8)
    w = RecordingWriter(path, make_header(EnvConfig(), "human", "p01"))
    t = 0.0
    for e, n in enumerate(episode_lengths):
        w.begin_episode(e, 3, rams[0], cycle[0])
        for i in range(n):
            t += 1 / 60
            w.add_frame(FrameRecord(i % 6, 0, 10 * (i % 97 == 0), 3, i + 1, rams[i % CYCLE], t,
                                    cycle[i % CYCLE]))  # fmt: skip
        w.end_episode(False, False, cycle[(n - 1) % CYCLE])
    w.abandon()
    monkeypatch.undo()
    return journal_path(path)


#: What finalising may add to the data segment of a process that has imported what it needs:
#: the stream takes about 10 MiB; the old path took the journal's size and the file's.
GROWTH_MIB = 48


def finalise_in_child(journal: Path, growth_mib: int = GROWTH_MIB) -> subprocess.CompletedProcess:
    """``recover`` in a fresh process whose data segment (heap and private mappings:
    ``RLIMIT_DATA``) may grow by at most ``growth_mib`` past what its imports took (measured in
    the child, so the budget does not depend on the machine's libraries)."""
    code = (
        "import resource, sys\n"
        "from collector.recovery import recover\n"
        "status = dict(line.split(':', 1) for line in open('/proc/self/status'))\n"
        "data = int(status['VmData'].split()[0]) * 1024\n"
        f"limit = data + {growth_mib} * 2**20\n"
        "resource.setrlimit(resource.RLIMIT_DATA, (limit, limit))\n"
        "recover(sys.argv[1])\n"
    )
    env = dict(os.environ, PYTHONPATH=str(REPO), OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    return subprocess.run(
        [sys.executable, "-c", code, str(journal)],
        capture_output=True, text=True, timeout=300, env=env, start_new_session=True,
    )  # fmt: skip


def check_file(out: Path, episode_lengths: list[int], noise_bytes: int) -> None:
    """The recording reads back as every reader reads it, with the frames that were recorded."""
    cycle = screens(noise_bytes)
    with Recording(out) as rec:
        assert list(rec.lengths) == episode_lengths
        for ep in rec:
            ep.check_values()
            assert ep.derived_mismatch() is None
            n = ep.length
            for i in sorted({0, 31, 32, n // 2, n - 1}):
                assert np.array_equal(ep.frames[i], cycle[i % CYCLE]), (ep.index, i)
            assert ep.time[-1] > ep.time[0]


def test_a_large_journal_finalises_under_a_memory_limit_the_old_path_exceeded(
    tmp_path, monkeypatch
):
    # 5,000 frames of 20 KB (a 100 MB journal): the old path held the journal and the file in
    # memory at once (MemoryError reading the journal under this budget), the stream holds a
    # block and a chunk of each column.
    lengths, noise = [3000, 2000], 20_000
    journal = write_journal(tmp_path / "big.h5", lengths, noise, monkeypatch)
    assert journal.stat().st_size > 90 * 2**20
    r = finalise_in_child(journal)
    assert r.returncode == 0, r.stderr[-2000:]
    assert not journal.exists()
    check_file(tmp_path / "big.h5", lengths, noise)


@pytest.mark.slow  # building the 50,000-frame journal and recovering it: ~15 s on 2 cores
def test_a_50000_frame_session_finalises_under_a_memory_limit(tmp_path, monkeypatch):
    # about 1,200 bytes a frame, as Space Invaders' screens compress: a 60 MB journal that the
    # old path finalised at 285 MB peak RSS (MemoryError under this budget)
    lengths, noise = [20_000, 30_000], 1_200
    journal = write_journal(tmp_path / "s.h5", lengths, noise, monkeypatch)
    r = finalise_in_child(journal)
    assert r.returncode == 0, r.stderr[-2000:]
    check_file(tmp_path / "s.h5", lengths, noise)


def test_a_real_session_recovered_under_a_memory_limit_replays(tmp_path):
    from collector.replay import replay_episode

    path = tmp_path / "real.h5"
    journal = abandoned_session(path, 200, episodes=1, source="human", player="p01")
    r = finalise_in_child(journal)
    assert r.returncode == 0, r.stderr[-2000:]
    with Recording(path) as recording:
        assert list(recording.lengths) == [200]
        for ep in recording:
            result = replay_episode(ep, check_frames=True)
            assert result.ok, result.divergence


def test_two_threads_finalising_at_once_both_succeed(tmp_path, monkeypatch):
    # The web server finalises each session on its own thread. The old path built every file
    # in memory under one name per process, and the second thread failed with "unable to
    # truncate a file which is already open".
    lengths = {"a": [700, 300], "b": [500, 600]}
    journals = {k: write_journal(tmp_path / f"{k}.h5", v, 1_200, monkeypatch)
                for k, v in lengths.items()}  # fmt: skip
    start = threading.Barrier(len(journals))
    errors: dict[str, BaseException] = {}

    def run(key: str) -> None:
        try:
            start.wait(timeout=60)
            finalise(journals[key], tmp_path / f"{key}.h5", overwrite=False, how="clean")
        except BaseException as exc:  # reported by the test below
            errors[key] = exc

    threads = [threading.Thread(target=run, args=(k,)) for k in journals]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not any(t.is_alive() for t in threads)
    assert not errors, errors
    for key, ls in lengths.items():
        assert not journals[key].exists()
        check_file(tmp_path / f"{key}.h5", ls, 1_200)
    assert not list(tmp_path.glob(".*tmp*"))


def test_a_disk_that_fills_mid_write_leaves_the_journal_as_it_was(tmp_path, monkeypatch):
    """The file is written straight to disk now; HDF5 must never see the refused write (it can
    end the process with SIGSEGV), the sentence names the recording, nothing is left."""
    journal = write_journal(tmp_path / "f.h5", [400, 400], 1_200, monkeypatch)
    before = journal.read_bytes()
    real = os.pwrite
    budget = {"left": 200_000}

    def full_disk(fd, data, offset):
        n = len(memoryview(data))
        if budget["left"] < n:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        budget["left"] -= n
        return real(fd, data, offset)

    monkeypatch.setattr(os, "pwrite", full_disk)
    with pytest.raises(InvadersError) as info:
        finalise(journal, tmp_path / "f.h5", overwrite=False, how="recovered")
    assert str(info.value) == f"cannot write {tmp_path / 'f.h5'}: No space left on device"
    assert journal.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [journal.name]


def test_temporary_names_are_unique_and_a_dead_writers_are_removed(tmp_path):
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    ).stdout.strip()
    out = tmp_path / "o.h5"
    orphans = [tmp_path / f".o.h5.tmp{dead}-0a1b2c3d4e5f", tmp_path / f".o.h5.tmp{dead}"]
    mine = tmp_path / f".o.h5.tmp{os.getpid()}-abcdef012345"  # another thread's, in use
    other = tmp_path / f".other.h5.tmp{dead}-0a1b2c3d4e5f"
    for p in [*orphans, mine, other]:
        p.write_bytes(b"half an HDF5 file")
    assert sorted(remove_orphan_tmp(out)) == sorted(orphans)
    assert mine.exists() and other.exists()
    from collector.writer import _create_tmp

    names = {_create_tmp(out) for _ in range(20)}
    assert len(names) == 20 and all(p.is_file() and p.stat().st_size == 0 for p in names)
    assert all(p.name.startswith(f".o.h5.tmp{os.getpid()}-") for p in names)


def test_a_journal_changed_between_its_two_readings_is_refused(tmp_path, monkeypatch):
    journal = write_journal(tmp_path / "c.h5", [100], 1_200, monkeypatch)
    contents = journal_module.read_journal(journal)
    ref = contents.episodes[0].blocks[1]
    data = bytearray(journal.read_bytes())
    data[ref.offset + 40] ^= 0xFF  # a column byte: the index saw the block intact
    journal.write_bytes(bytes(data))
    assert zlib.crc32(bytes(data[ref.offset : ref.offset + ref.size])) != ref.crc
    with pytest.raises(InvadersError, match="changed while it was being read"):
        list(journal_module.journal_blocks(journal, contents.episodes[0]))
