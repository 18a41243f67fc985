"""Importing the CrowdPlay Atari dataset (issue 36): small datasets in CrowdPlay's exact layout
(``dataset.sqlite`` and pickled trajectories written with sqlite3 and pickle) from games this
project's scripted players played in ale-py, so their screens and RAM are real."""

from __future__ import annotations

import bz2
import gzip
import io
import os
import pickle
import sqlite3

import h5py
import numpy as np
import pytest

from collector.errors import InvadersError
from collector.importers.crowdplay import DEFAULT_AGENT, Options, import_dataset
from collector.importers.crowdplay_pickle import safe_load, safe_loads
from collector.recording import Recording
from tests.conftest import run_cli
from tests.crowdplay_fixtures import (
    SECOND_AGENT,
    FixtureEpisode,
    play,
    steps,
    trajectory_name,
    write_crowdplay,
)

A, B, C = "a" * 40, "b" * 40, "c" * 40  # permanent_user_ids (40 hex digits, as released)
N, SPLIT = 120, 90  # steps of a game; where the human of e3 left and an AI took over


@pytest.fixture(scope="module")
def games():
    return {
        "steady": play("shield_shoot", N, seed=1),
        "random": play("random", 80, seed=2),
        "mover": play("move_to_shield", N, seed=3),
    }


@pytest.fixture(scope="module")
def cp_dir(tmp_path_factory, games):
    steady, rand, mover = games["steady"], games["random"], games["mover"]
    fallback = np.ones(N, np.uint8)
    fallback[SPLIT:] = 2  # the human left; an AI played on
    tampered = steps({DEFAULT_AGENT: steady})
    tampered[60]["info"][DEFAULT_AGENT]["RAM"][0x1C] ^= 1  # RAM after step 60 altered
    root = tmp_path_factory.mktemp("crowdplay") / "crowdplay_atari-v0"
    write_crowdplay(root, [
        FixtureEpisode("e1", "env1", "space_invaders_insideout", steps({DEFAULT_AGENT: steady}),
                       "gz", {DEFAULT_AGENT: A}, score=55),
        FixtureEpisode("e2", "env2", "space_invaders_socialmedia", steps({DEFAULT_AGENT: rand}),
                       "bz2", {DEFAULT_AGENT: A}),
        FixtureEpisode("e3", "env3", "space_invaders_mturk",
                       steps({DEFAULT_AGENT: mover}, {DEFAULT_AGENT: fallback}), "",
                       {DEFAULT_AGENT: B}),
        FixtureEpisode("e4", "env4", "space_invaders_2p_cooperative_mturk",
                       steps({DEFAULT_AGENT: mover, SECOND_AGENT: steady}), "gz",
                       {DEFAULT_AGENT: B, SECOND_AGENT: A}),
        FixtureEpisode("e5", "env5", "space_invaders_mturk", tampered, "gz", {DEFAULT_AGENT: C}),
        FixtureEpisode("e6", "env6", "breakout_mturk", steps({DEFAULT_AGENT: rand})[:5], "gz"),
    ])  # fmt: skip
    return root


@pytest.fixture(scope="module")
def cp_out(cp_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("cp_out")
    r = run_cli("import", "crowdplay", str(cp_dir), "--out", str(out))
    assert r.returncode == 0, r.stderr
    return out, r.stdout


def test_crowdplay_import_verifies_against_the_stored_ram_and_keeps_players_and_tasks(
    cp_out, games
):
    out, stdout = cp_out
    assert sorted(p.name for p in out.glob("*.h5")) == [
        "crowdplay_e1.h5", "crowdplay_e2.h5", "crowdplay_e3.h5", "crowdplay_e3_ai.h5",
        "crowdplay_e5.h5",
    ]  # fmt: skip
    assert "4 CrowdPlay episodes" in stdout and "5 episodes, 3 verified, 2 unverified" in stdout
    assert "1 the RAM differs from the emulator's" in stdout
    assert f"1 it starts at step {SPLIT}" in stdout
    assert "not selected: 2 another game" in stdout  # the two-player game and Breakout
    steady = games["steady"]
    with Recording(out / "crowdplay_e1.h5") as rec:
        assert rec.source == "human:crowdplay" and rec.player == "cp-" + A[:37]
        meta = rec.metadata
        assert (meta["task"], meta["recruitment_source"], meta["game"]) == (
            "insideout", "mturk", "space_invaders")  # fmt: skip
        assert meta["player_permanent_id"] == A and meta["crowdplay_score"] == 55
        assert meta["source_task_id"] == "space_invaders_insideout"
        assert meta["dataset"] == "CrowdPlay Atari"
        assert meta["dataset_version"] == "crowdplay_atari-v0"
        ep = rec[0]
        assert ep.replayable and ep.length == N - 1
        assert np.array_equal(ep.ram, steady.ram[: N - 1])  # the emulator's RAM is CrowdPlay's
        assert np.array_equal(ep.actions, steady.actions[: N - 1])
        assert np.array_equal(ep.frames[10], steady.screens[11])
        assert np.array_equal(ep.lives, steady.lives[: N - 1])
    with Recording(out / "crowdplay_e2.h5") as rec:  # the same person, another session
        assert rec.player == "cp-" + A[:37] and rec.metadata["recruitment_source"] == "socialmedia"
        assert rec[0].replayable
    r = run_cli("replay", str(out / "crowdplay_e1.h5"), "--verify")
    assert r.returncode == 0 and " ok " in r.stdout, r.stdout + r.stderr


def test_a_ram_mismatch_is_kept_frames_only_with_the_source_ram(cp_out, games):
    out, _ = cp_out
    with Recording(out / "crowdplay_e5.h5") as rec:
        ep = rec[0]
        assert not ep.replayable and ep.first_mismatch == 60 and ep.attrs["mismatch"] == "ram"
        assert ep.has_frames and ep.length == N - 1
        with h5py.File(rec.path, "r", locking=False) as f:
            kept = f["episodes/000/source_ram"][()]
        want = games["steady"].ram[: N - 1].copy()
        want[60, 0x1C] ^= 1
        assert np.array_equal(kept, want)
        assert "frames-only" in ep.frames_only_reason()


def test_ai_steps_are_split_off_into_their_own_recording(cp_out, games):
    out, _ = cp_out
    mover = games["mover"]
    with Recording(out / "crowdplay_e3.h5") as rec:  # the human's steps, verified
        ep = rec[0]
        assert rec.source == "human:crowdplay" and rec.player == "cp-" + B[:37]
        assert ep.replayable and ep.length == SPLIT
        assert np.array_equal(ep.actions, mover.actions[:SPLIT])
        assert rec.metadata["control_of_agent"] == "mixed"
    with Recording(out / "crowdplay_e3_ai.h5") as rec:  # the AI's steps, frames only
        ep = rec[0]
        assert rec.source == "agent:crowdplay-ai" and rec.player == "crowdplay-ai"
        assert not ep.replayable and "mid-game" in ep.attrs["unverified_reason"]
        assert ep.length == N - SPLIT - 1 and ep.attrs["source_first_step"] == SPLIT
        assert np.array_equal(ep.frames[0], mover.screens[SPLIT + 1])
        with h5py.File(rec.path, "r", locking=False) as f:
            assert np.array_equal(f["episodes/000/source_ram"][()], mover.ram[SPLIT : N - 1])


def test_humans_only_drops_ai_steps_and_filters_by_task_and_source(cp_dir, tmp_path, capsys):
    opts = Options(tasks=("plain",), sources=("mturk",), humans_only=True)
    import_dataset(cp_dir, tmp_path / "o", opts)
    assert sorted(p.name for p in (tmp_path / "o").glob("*.h5")) == [
        "crowdplay_e3.h5", "crowdplay_e5.h5"]  # fmt: skip
    printed = capsys.readouterr().out
    assert f"steps not imported: {N - SPLIT} AI control" in printed
    assert "1 another task; 1 another recruitment source" in printed
    import_dataset(cp_dir, tmp_path / "o", opts)  # restartable: nothing is written again
    assert "2 already there" in capsys.readouterr().out


def test_a_two_player_game_imports_the_chosen_agent_and_records_the_other(cp_dir, tmp_path, capsys):
    import_dataset(cp_dir, tmp_path, Options(games=("space_invaders_2p",), agent=SECOND_AGENT))
    assert "1 unverified (1 a two-player game)" in capsys.readouterr().out
    with Recording(tmp_path / "crowdplay_e4_game_0_player_1.h5") as rec:
        assert rec.player == "cp-" + A[:37] and rec.metadata["agent"] == SECOND_AGENT
        assert rec.metadata["other_agent"] == DEFAULT_AGENT
        assert rec.metadata["other_agent_control"] == "human"
        assert rec.metadata["other_player"] == "cp-" + B[:37]
        assert rec.metadata["task"] == "cooperative" and rec.metadata["agents_in_game"] == 2
        ep = rec[0]
        assert not ep.replayable and "two-player" in ep.attrs["unverified_reason"]


# -- what is refused, in one sentence, with nothing left behind ---------------------------------
class _Call:
    """Pickles as a call of ``func(*args)``: what a hostile trajectory file holds."""

    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


@pytest.fixture()
def small(tmp_path, games):
    """A one-episode dataset to damage: 30 steps of the steady game."""
    base = steps({DEFAULT_AGENT: games["steady"]})[:30]

    def make(trajectory=None, compression="gz", name="crowdplay"):
        ep = FixtureEpisode("s1", "env1", "space_invaders_mturk", trajectory or base, compression)
        return write_crowdplay(tmp_path / name, [ep])

    make.base = base
    return make


def _refused(root, tmp_path) -> str:
    with pytest.raises(InvadersError) as err:
        import_dataset(root, tmp_path / "out", Options())
    assert not (tmp_path / "out").exists()  # not even an empty folder
    message = str(err.value)
    assert message and "\n" not in message
    return message


@pytest.mark.parametrize(
    "payload",
    [
        lambda marker: _Call(os.system, f"touch {marker}"),
        lambda marker: _Call(eval, f"open({str(marker)!r}, 'w')"),
        lambda marker: _Call(__import__, "os"),
    ],
    ids=["os.system", "eval", "__import__"],
)
def test_a_trajectory_that_would_call_anything_else_is_refused_and_nothing_runs(
    small, tmp_path, payload
):
    marker = tmp_path / "marker"
    trajectory = [{"prev_obs": payload(marker)}]
    root = small(pickle.dumps(trajectory))
    message = _refused(root, tmp_path)
    assert "refused, nothing run" in message and "s1.pickle.gz" in message
    assert not marker.exists()


def test_a_hostile_trajectory_is_refused_by_the_command_in_one_sentence(small, tmp_path):
    marker = tmp_path / "marker"
    root = small(pickle.dumps([_Call(os.system, f"touch {marker}")]), compression="")
    r = run_cli("import", "crowdplay", str(root), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "posix.system" in r.stderr
    assert not marker.exists() and not (tmp_path / "o").exists()


def _with(base, i, change):
    out = [dict(s) for s in base]
    out[i] = change(dict(out[i]))
    return out


def _image(step, image):
    step["prev_obs"] = {DEFAULT_AGENT: {"image": image}}
    return step


def _huge_array() -> bytes:
    """A pickled array whose header claims 2**20 x 2**20 bytes and holds 10."""
    data = pickle.dumps(np.zeros(10, np.uint8), protocol=2)
    return data.replace(b"K\n\x85", b"J\x00\x00\x10\x00J\x00\x00\x10\x00\x86", 1)


@pytest.mark.parametrize(
    "damage, says",
    [
        ("truncated gz", "not a readable compressed file"),
        ("truncated bz2", "not a readable compressed file"),
        ("cut pickle", "cut short"),
        ("damaged database", "dataset.sqlite"),
        ("not a database", "is not an SQLite database"),
        ("wrong column type", "episodes.episode_id is a bytes"),
        ("no table", "no such table: users"),
        ("wrong shape", "not a 210x160x3 uint8 Atari screen"),
        ("huge array", "a numpy array of 1,099,511,627,776 bytes"),
        ("object array", "not a plain number type"),
        ("action without counterpart", "action 7 has no counterpart"),
        ("short RAM", "not the emulator's 128 bytes"),
        ("not a list", "not CrowdPlay's list of steps"),
        ("missing trajectory", "has no trajectory of episode s1"),
        ("a FIFO", "is not a regular file"),
    ],
)
def test_damaged_inputs_end_in_one_sentence(small, tmp_path, damage, says):
    base = small.base
    if damage in ("truncated gz", "truncated bz2"):
        kind = damage.split()[1]
        root = small(compression=kind)
        path = root / f"s1.pickle.{kind}"
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif damage == "cut pickle":
        root = small(pickle.dumps(base)[:-5000], compression="")
    elif damage in ("damaged database", "not a database", "wrong column type", "no table"):
        root = small()
        db = root / "dataset.sqlite"
        if damage == "damaged database":
            data = bytearray(db.read_bytes())
            data[100:4096] = b"\xff" * (4096 - 100)  # the header's rest and the schema page
            db.write_bytes(bytes(data))
        elif damage == "not a database":
            db.write_bytes(b"PK\x03\x04" + bytes(200))
        else:
            with sqlite3.connect(db) as conn:
                if damage == "no table":
                    conn.execute("DROP TABLE users")
                else:
                    conn.execute("UPDATE episodes SET episode_id = x'00ff'")
    elif damage == "wrong shape":
        root = small(_with(base, 5, lambda s: _image(s, np.zeros((210, 161, 3), np.uint8))))
    elif damage == "huge array":
        trajectory = pickle.dumps([{"prev_obs": None}], protocol=2)
        root = small(trajectory.replace(b"N", _huge_array()[2:-1], 1))
    elif damage == "object array":
        root = small(_with(base, 3, lambda s: _image(s, np.array([None, 1], dtype=object))))
    elif damage == "action without counterpart":
        root = small(_with(base, 7, lambda s: dict(s, action={DEFAULT_AGENT: {"game": 7}})))
    elif damage == "short RAM":
        root = small(_with(base, 2, lambda s: dict(s, info={DEFAULT_AGENT: {"RAM": [0] * 127}})))
    elif damage == "not a list":
        root = small({"steps": base})
    elif damage == "missing trajectory":
        root = small()
        (root / "s1.pickle.gz").unlink()
    else:
        root = small()
        (root / "s1.pickle.gz").unlink()
        os.mkfifo(root / "s1.pickle.gz")
    message = _refused(root, tmp_path)
    assert says in message, message


def test_the_restricted_unpickler_reads_numpy_1_and_2_pickles_of_every_protocol():
    image = np.arange(210 * 160 * 3, dtype=np.uint8).reshape(210, 160, 3)
    value = {"image": image, "reward": np.int64(-3), "flag": np.bool_(True), "t": (1, "x")}
    for protocol in range(6):
        data = pickle.dumps(value, protocol=protocol)
        variants = [data]
        if protocol <= 2:  # numpy 1's module names, as CrowdPlay's release was written
            variants.append(data.replace(b"numpy._core.", b"numpy.core."))
        for blob in variants:
            got = safe_loads(blob, "x")
            array = got["image"].array if hasattr(got["image"], "array") else got["image"]
            assert np.array_equal(array, image) and array.dtype == np.uint8
            assert got["reward"] == -3 and got["flag"] is True and got["t"] == (1, "x")


def test_a_flood_of_tiny_objects_is_refused_before_it_fills_memory():
    flood = b"\x80\x04]" + b"Na" * 1_500_000 + b"."  # 3 MB: 1.5 million appends of None
    with pytest.raises(InvadersError, match="a flood of tiny objects"):
        safe_loads(flood, "flood")
    # a bytes object claiming 2 GB in a 30-byte file: refused before anything is allocated
    claim = b"\x80\x03" + b"B" + (2**31 - 1).to_bytes(4, "little")
    for packed in (gzip.GzipFile(fileobj=io.BytesIO(gzip.compress(claim))),
                   bz2.BZ2File(io.BytesIO(bz2.compress(claim)))):  # fmt: skip
        with pytest.raises(InvadersError, match="more than 16,777,216"):
            safe_load(packed, "claim", 1 << 40)


# -- the lab's analyses on an imported CrowdPlay folder ------------------------------------------
@pytest.mark.slow
def test_identify_and_held_out_evaluation_run_on_an_imported_crowdplay_folder(tmp_path):
    episodes, k = [], 0
    for player, policy in (("1" * 40, "shield_shoot"), ("2" * 40, "move_to_shield"),
                           ("3" * 40, "random")):  # fmt: skip
        for seed in range(3):
            k += 1
            game = steps({DEFAULT_AGENT: play(policy, 900, seed=seed, epsilon=0.1)})
            episodes.append(FixtureEpisode(f"p{k}", f"env{k}", "space_invaders_mturk", game,
                                           "gz", {DEFAULT_AGENT: player}))  # fmt: skip
    root = write_crowdplay(tmp_path / "cp", episodes)
    assert trajectory_name(episodes[0]) == "p1.pickle.gz"
    out = tmp_path / "imported"
    r = run_cli("import", "crowdplay", str(root), "--out", str(out), timeout=600)
    assert r.returncode == 0 and "9 verified" in r.stdout, r.stdout + r.stderr
    cache = {"XDG_CACHE_HOME": str(tmp_path / "cache")}
    r = run_cli("identify", "train", "--data", str(out), "--out", str(tmp_path / "id"),
                "--device", "cpu", "--clip-seconds", "5", "--stride-seconds", "2.5",
                "--updates", "60", timeout=900, env=cache)  # fmt: skip
    assert r.returncode == 0 and "held-out top-1" in r.stdout, r.stdout + r.stderr
    r = run_cli("evaluate", "--data", str(out), "--holdout-players", "cp-" + "3" * 37,
                "--agent", "uniform", "--episodes", "1", "--envs", "1", "--bootstrap", "0",
                "--device", "cpu", "--out", str(tmp_path / "eval"), timeout=900,
                env=cache)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert (tmp_path / "eval" / "table.csv").exists()
