"""Write-read round trip of every field, plainly readable with h5py."""

import json

import h5py
import numpy as np
import pytest

from collector.env import SCREEN_SHAPE, EnvConfig, screen_hash
from collector.errors import InvadersError
from collector.journal import journal_path
from collector.recording import FrameRecord, Recording, RecordingWriter
from collector.schema import (
    CHECKPOINT_EVERY,
    COLUMNS,
    METADATA_DIGEST,
    SCHEMA_VERSION,
    make_header,
    metadata_digest,
)

from .conftest import run_cli


def synthetic_episode(rng, n):
    return {
        "actions": rng.integers(0, 6, n).astype(np.uint8),
        "keys": rng.integers(0, 32, n).astype(np.uint8),
        "rewards": rng.choice([0, 0, 0, 10, 30, 200], n).astype(np.int16),
        "lives": np.sort(rng.integers(1, 4, n))[::-1].astype(np.uint8),
        "frame_number": np.arange(1, n + 1, dtype=np.int32),
        "time": np.arange(n) / 60.0,
        "ram": rng.integers(0, 256, (n, 128)).astype(np.uint8),
        "frames": rng.integers(0, 256, (n, *SCREEN_SHAPE)).astype(np.uint8),
    }


def write_synthetic(path, episodes, store_frames=True, discard_between=True):
    cfg = EnvConfig(decision_interval=4)
    header = make_header(cfg, "human", "participant-7")
    reset_ram = np.arange(128, dtype=np.uint8)
    reset_screen = np.full(SCREEN_SHAPE, 9, np.uint8)
    with RecordingWriter(path, header, store_frames=store_frames) as w:
        for j, ep in enumerate(episodes):
            if discard_between:  # a restarted game is not kept, and its index is reused
                w.begin_episode(999, 3, reset_ram, reset_screen)
                w.add_frame(FrameRecord(1, 1, 0, 3, 1, reset_ram, 0.0, reset_screen))
                w.discard_episode()
            assert w.begin_episode(100 + j, 3, reset_ram, reset_screen, difficulty=j) == j
            for i in range(len(ep["actions"])):
                w.add_frame(
                    FrameRecord(
                        *(
                            ep[c][i]
                            for c in (
                                "actions",
                                "keys",
                                "rewards",
                                "lives",
                                "frame_number",
                                "ram",
                                "time",
                                "frames",
                            )
                        )
                    )
                )
            w.end_episode(terminated=j == 0, truncated=j != 0, final_screen=ep["frames"][-1])
    return header


def test_round_trip_of_every_field(tmp_path):
    rng = np.random.default_rng(3)
    # a partial chunk, a whole number of chunks (its last checkpoint after the last block), several
    episodes = [synthetic_episode(rng, n) for n in (37, 64, 130)]
    path = tmp_path / "s.h5"
    header = write_synthetic(path, episodes)
    assert not journal_path(path).exists()

    with Recording(path) as rec:
        assert rec.schema_version == SCHEMA_VERSION
        assert rec.source == "human" and rec.player == "participant-7"
        assert rec.env_config == EnvConfig(decision_interval=4)
        for key in ("ale_py_version", "gymnasium_version", "rom_md5", "created"):
            assert rec.metadata[key] == header[key]
        assert len(rec) == 3
        np.testing.assert_array_equal(rec.lengths, [37, 64, 130])
        for j, (ep, want) in enumerate(zip(rec, episodes, strict=True)):
            assert (ep.index, ep.seed, ep.length) == (j, 100 + j, len(want["actions"]))
            assert ep.attrs["difficulty"] == j
            for name in COLUMNS:
                np.testing.assert_array_equal(getattr(ep, name), want[name], err_msg=name)
            np.testing.assert_array_equal(ep.frames[:], want["frames"])
            np.testing.assert_array_equal(list(ep.frames), want["frames"])
            assert ep.score == int(want["rewards"].sum())
            assert ep.agent_steps == -(-ep.length // 4)
            assert ep.shaped_score == pytest.approx(ep.agent_view().rewards.sum())
            assert (ep.terminated, ep.truncated, ep.complete) == (j == 0, j != 0, True)
            cks = ep.checkpoints
            assert cks[0] == (-1, screen_hash(np.full(SCREEN_SHAPE, 9, np.uint8)))
            expected = [i for i in range(ep.length) if i % CHECKPOINT_EVERY == CHECKPOINT_EVERY - 1]
            assert [i for i, _ in cks[1:]] == sorted(set(expected) | {ep.length - 1})
            for i, h in cks[1:]:
                assert h == screen_hash(want["frames"][i])
            np.testing.assert_array_equal(ep.reset_ram, np.arange(128))


def test_plain_h5py_sees_the_documented_layout(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "s.h5"
    write_synthetic(path, [synthetic_episode(rng, 40)], discard_between=False)
    with h5py.File(path, "r") as f:
        assert f.attrs["schema_version"] == 1
        json.loads(f.attrs["env_config"])
        for key in (
            "ale_py_version",
            "gymnasium_version",
            "rom_md5",
            "player",
            "created",
            "source",
        ):
            assert key in f.attrs
        g = f["episodes/000"]
        expect = {
            "actions": ("u1", (40,)),
            "keys": ("u1", (40,)),
            "rewards": ("i2", (40,)),
            "lives": ("u1", (40,)),
            "frame_number": ("i4", (40,)),
            "ram": ("u1", (40, 128)),
            "time": ("f8", (40,)),
            "frames": ("u1", (40, 210, 160, 3)),
        }
        for name, (dtype, shape) in expect.items():
            assert (g[name].dtype.str[1:], g[name].shape) == (dtype, shape), name
        assert g["frames"].compression == "gzip" and g["frames"].chunks[0] == 32
        for key in (
            "seed",
            "score",
            "shaped_score",
            "length",
            "agent_steps",
            "terminated",
            "truncated",
        ):
            assert key in g.attrs


def test_no_frames_recording_keeps_everything_else(tmp_path):
    rng = np.random.default_rng(1)
    ep = synthetic_episode(rng, 50)
    path = tmp_path / "nf.h5"
    write_synthetic(path, [ep], store_frames=False, discard_between=False)
    with Recording(path) as rec:
        e = rec[0]
        assert not rec.has_frames and not e.has_frames
        np.testing.assert_array_equal(e.ram, ep["ram"])
        assert len(e.checkpoints) == 1 + 1  # reset + the last frame (50 < 60)
        with pytest.raises(InvadersError, match="without frames"):
            e.frames  # noqa: B018


def test_an_episode_open_at_close_is_kept_as_interrupted(tmp_path):
    cfg = EnvConfig()
    path = tmp_path / "i.h5"
    z = np.zeros(SCREEN_SHAPE, np.uint8)
    with RecordingWriter(path, make_header(cfg, "scripted:x", "x"), store_frames=False) as w:
        w.begin_episode(5, 3, np.zeros(128, np.uint8), z)
        for i in range(70):
            w.add_frame(FrameRecord(0, 0, 0, 3, i + 1, np.zeros(128, np.uint8), i / 60, z))
    with Recording(path) as rec:
        ep = rec[0]
        assert (ep.length, ep.complete, ep.terminated, ep.truncated) == (70, False, False, True)


def test_writer_refuses_to_clobber(tmp_path):
    path = tmp_path / "x.h5"
    path.write_bytes(b"precious")
    header = make_header(EnvConfig(), "human", "p")
    with pytest.raises(InvadersError, match="already exists; pass --overwrite"):
        RecordingWriter(path, header)
    assert path.read_bytes() == b"precious"
    other = tmp_path / "y.h5"
    journal_path(other).write_bytes(b"left by a crash")
    with pytest.raises(InvadersError, match="interrupted; run 'invaders recover'"):
        RecordingWriter(other, header)
    assert journal_path(other).read_bytes() == b"left by a crash"


def test_header_rejects_bad_source():
    with pytest.raises(InvadersError, match="source"):
        make_header(EnvConfig(), "robot", "p")


def small_session(path, frames=70, close=True):
    """A writer with one episode of ``frames`` frames; closed, or left open (returned)."""
    z = np.zeros(SCREEN_SHAPE, np.uint8)
    w = RecordingWriter(path, make_header(EnvConfig(), "scripted:x", "x"), store_frames=False)
    w.begin_episode(5, 3, np.zeros(128, np.uint8), z)
    for i in range(frames):
        w.add_frame(FrameRecord(0, 0, 0, 3, i + 1, np.zeros(128, np.uint8), i / 60, z))
    if close:
        w.close()
    return w


def test_a_frame_value_that_does_not_fit_its_column_is_refused(tmp_path):
    z = np.zeros(SCREEN_SHAPE, np.uint8)
    w = RecordingWriter(tmp_path / "v.h5", make_header(EnvConfig(), "human", "p"))
    w.begin_episode(5, 3, np.zeros(128, np.uint8), z)
    w.add_frame(FrameRecord(0, 0, 0, 3, 1, np.zeros(128, np.uint8), 0.0, z))
    w.add_frame(FrameRecord(0, 0, 0, 300, 2, np.zeros(128, np.uint8), 0.1, z))  # lives 300
    with pytest.raises(InvadersError, match="frame 1 has lives 300; the 'lives' column holds"):
        w.end_episode(True, False, z)
    w.discard()


def test_frame_record_fields_cover_the_schema():
    from collector.writer import FRAME_FIELDS

    names = set(FrameRecord._fields)
    assert set(FRAME_FIELDS) == set(COLUMNS) and set(FRAME_FIELDS.values()) <= names


def test_a_journal_being_written_is_refused_by_recover_and_a_second_writer(tmp_path):
    from collector.recording import recover

    path = tmp_path / "live.h5"
    w = small_session(path, close=False)
    result = run_cli("recover", str(path))
    assert result.returncode == 2 and "being recorded by a running session" in result.stderr
    assert "invaders recover" not in result.stderr
    with pytest.raises(InvadersError, match="being recorded by a running session"):
        recover(path)
    with pytest.raises(InvadersError, match="being recorded by a running session"):
        RecordingWriter(path, make_header(EnvConfig(), "human", "p"), overwrite=True)
    assert journal_path(path).exists()
    w.close()  # the live session is unharmed
    with Recording(path) as rec:
        assert rec[0].length == 70


def test_malformed_records_are_skipped_and_reported(tmp_path):
    """CRC-valid records of the wrong content: a header-less begin, a list, a bad hash."""
    import struct
    import zlib

    from collector.journal import BEGIN, END, read_journal
    from collector.recording import recover

    path = tmp_path / "m.h5"
    w = small_session(path, close=False)
    w.abandon()
    j = journal_path(path)

    def record(kind, obj):
        payload = json.dumps(obj).encode()
        return struct.pack("<BII", kind, len(payload), zlib.crc32(payload)) + payload

    extra = record(END, [1, 2]) + record(BEGIN, {"index": 1, "reset_hash": "zz"})
    extra += record(BEGIN, {"index": 1, "seed": 1, "player": {"a": 1}})
    j.write_bytes(j.read_bytes() + extra)
    contents = read_journal(j)
    assert len(contents.skipped) == 3 and contents.episodes[0].length == 64
    contents = recover(path)
    assert contents.kept_as == tmp_path / "m.h5.damaged-journal" and contents.kept_as.exists()
    with Recording(path) as rec:
        assert rec[0].length == 64


def test_an_orphan_tmp_file_is_removed_and_a_header_only_journal_replaced(tmp_path):
    import subprocess
    import sys

    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    ).stdout.strip()
    path = tmp_path / "o.h5"
    orphan = tmp_path / f".o.h5.tmp{dead}"
    orphan.write_bytes(b"half an HDF5 file")
    # what a Ctrl-C right after the journal was created leaves: the magic line and the header
    w = RecordingWriter(path, make_header(EnvConfig(), "human", "p"))
    w.abandon()
    assert journal_path(path).exists() and not orphan.exists()
    orphan.write_bytes(b"again")
    small_session(path)  # replaces the empty journal: nothing in it was an episode
    with Recording(path) as rec:
        assert rec[0].length == 70
    assert not orphan.exists()


def test_errors_name_the_recording_not_its_temporary_file(tmp_path, monkeypatch):
    import collector.recovery as recovery
    import collector.writer as writer

    path = tmp_path / "n.h5"
    w = small_session(path, close=False)
    w.abandon()
    real_atomically = writer.write_atomically

    def failing_atomically(out, _write):  # what h5py raises on a full or read-only disk
        def failing_write(tmp):
            tmp.write_bytes(b"partial")
            raise OSError(f"Unable to synchronously create file (name = '{tmp}', errno = 28)")

        real_atomically(out, failing_write)

    monkeypatch.setattr(writer, "write_atomically", failing_atomically)
    with pytest.raises(InvadersError) as info:
        recovery.recover(path)
    assert f"cannot write {path}:" in str(info.value) and ".tmp" not in str(info.value)
    assert journal_path(path).exists() and not list(tmp_path.glob(".n.h5.tmp*"))


# -- the metadata checksum (schema 1.2) ---------------------------------------------------------
def test_metadata_digest_worked_value():
    # pinned: a change of the hashing would make every 1.2 file unreadable
    attrs = {"seed": np.int64(7), "player": "P01", "terminated": np.bool_(True), "x": 0.5}
    assert metadata_digest(attrs) == metadata_digest({**attrs, METADATA_DIGEST: "anything"})
    assert metadata_digest(attrs) == (
        "ca13f6e49b0327a5c30d5e05388ff76220c8a5e546035e0dbb4252c2db5e92bd"
    )
    # the type counts, not only the value: 7 as int64 and as int32 differ
    assert metadata_digest({**attrs, "seed": np.int32(7)}) != metadata_digest(attrs)


def test_changed_metadata_is_one_sentence_and_the_file_is_untouched(tmp_path):
    path = tmp_path / "s.h5"
    write_synthetic(path, [synthetic_episode(np.random.default_rng(0), 40)] * 2)
    with Recording(path) as rec:  # a fresh file reads, and says it is 1.2
        assert rec.schema_minor == 2 and rec[1].seed == 101
    with h5py.File(path, "r") as f:
        assert METADATA_DIGEST in f.attrs and METADATA_DIGEST in f["episodes/001"].attrs
    cases = [
        ("episodes/001", "seed", np.int64(102), "episode 001: its metadata does not match"),
        ("/", "player", "someone else", "player.h5: its metadata does not match"),
        ("episodes/000", METADATA_DIGEST, None, "lacks its metadata checksum"),
    ]
    for group, key, value, message in cases:
        damaged = tmp_path / f"damaged-{key}.h5"
        damaged.write_bytes(path.read_bytes())
        with h5py.File(damaged, "r+") as f:
            if value is None:
                del f[group].attrs[key]
            else:
                f[group].attrs[key] = value
        before = damaged.read_bytes()
        r = run_cli("inspect", str(damaged))
        assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
        assert damaged.read_bytes() == before


def test_files_without_a_checksum_read_as_before(tmp_path):
    path = tmp_path / "old.h5"
    write_synthetic(path, [synthetic_episode(np.random.default_rng(1), 20)])
    with h5py.File(path, "r+") as f:  # what a 1.0 writer made
        for attrs in (f.attrs, f["episodes/000"].attrs):
            del attrs[METADATA_DIGEST]
        del f.attrs["schema_minor"]
    with Recording(path) as rec:
        assert rec.schema_minor == 0 and rec[0].seed == 100
