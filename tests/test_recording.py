"""Write-read round trip of every field, plainly readable with h5py."""

import json

import h5py
import numpy as np
import pytest

from collector.env import SCREEN_SHAPE, EnvConfig, screen_hash
from collector.errors import InvadersError
from collector.journal import journal_path
from collector.recording import FrameRecord, Recording, RecordingWriter
from collector.schema import CHECKPOINT_EVERY, COLUMNS, SCHEMA_VERSION, make_header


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
    episodes = [synthetic_episode(rng, n) for n in (37, 130)]  # a partial and several chunks
    path = tmp_path / "s.h5"
    header = write_synthetic(path, episodes)
    assert not journal_path(path).exists()

    with Recording(path) as rec:
        assert rec.schema_version == SCHEMA_VERSION
        assert rec.source == "human" and rec.player == "participant-7"
        assert rec.env_config == EnvConfig(decision_interval=4)
        for key in ("ale_py_version", "gymnasium_version", "rom_md5", "created"):
            assert rec.metadata[key] == header[key]
        assert len(rec) == 2
        np.testing.assert_array_equal(rec.lengths, [37, 130])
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
