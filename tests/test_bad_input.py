"""Every bad input ends in one clear sentence and a non-zero exit, and damages nothing."""

import hashlib
import json
import re
import shutil

import h5py
import numpy as np
import pytest

from collector.schema import METADATA_DIGEST, stamp_metadata

from .conftest import run_cli


def digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None


def copy_with(src, dst, mutate=None):
    """A copy of ``src`` changed by ``mutate``, its metadata checksums made anew: a file that
    was written this way (the checksum itself is tested in tests/test_recording.py)."""
    shutil.copy(src, dst)
    if mutate:
        with h5py.File(dst, "r+") as f:
            mutate(f)
            restamp(f)
    return dst


def restamp(f):
    episodes = f.get("episodes")
    groups = [f, *(episodes.values() if isinstance(episodes, h5py.Group) else ())]
    for g in groups:
        if isinstance(g, h5py.Group) and METADATA_DIGEST in g.attrs:
            stamp_metadata(g.attrs)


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
    if name in DATASET_EDITS:
        copy_with(recording_path, p, DATASET_EDITS[name][0])
        return ["replay", str(p)], DATASET_EDITS[name][1], [p]
    if name in CONFIG_EDITS:
        field, value, fragment = CONFIG_EDITS[name]
        copy_with(recording_path, p, lambda f: set_config(f, field, value))
        return ["inspect", str(p)], fragment, [p]
    if name in ("negative_seed_flag", "huge_seed_flag"):
        seed = "-1" if name == "negative_seed_flag" else str(10**20)
        argv = ["scripted", "random", "--seed", seed, "--out", str(p), "--max-frames", "50"]
        return argv, "--seed must be an integer from 0 to 2^63 - 1", []
    if name == "bad_epsilon":
        return (
            ["scripted", "random", "--epsilon", "2", "--out", str(p)],
            "epsilon must be at most 1, not 2",
            [],
        )
    raise AssertionError(name)


def replace(name, make):
    """An edit that swaps episode 000's dataset ``name`` for ``make(old array)``."""

    def edit(f):
        g = f["episodes/000"]
        new = make(g[name][()])
        del g[name]
        g.create_dataset(name, data=new)

    return edit


def huge(f):
    g = f["episodes/000"]
    del g["actions"]
    g.create_dataset("actions", shape=(10**12,), dtype="u1", chunks=(4096,))
    g.attrs["length"] = 10**12


def set_config(f, field, value):
    cfg = json.loads(f.attrs["env_config"])
    cfg[field] = value
    f.attrs["env_config"] = json.dumps(cfg)


def episodes_as_dataset(f):
    del f["episodes"]
    f["episodes"] = [1, 2, 3]


# edit -> what the one sentence says
DATASET_EDITS = {
    "float_actions": (replace("actions", lambda a: a + 0.5), "'actions' has dtype float64"),
    "int8_actions": (replace("actions", lambda a: a.astype("i1") - 1), "has dtype int8"),
    "ram_127_columns": (replace("ram", lambda a: a[:, :127]), "'ram' has shape (700, 127)"),
    "rewards_short": (replace("rewards", lambda a: a[:-10]), "'rewards' has shape (690,)"),
    "extra_actions": (replace("actions", lambda a: np.concatenate([a, a[:50]])), "shape (750,)"),
    "extra_lives": (replace("lives", lambda a: np.concatenate([a, a[:10]])), "'lives' has shape"),
    "scalar_actions": (replace("actions", lambda a: a[0]), "'actions' has shape ()"),
    "column_actions": (replace("actions", lambda a: a[:, None]), "shape (700, 1)"),
    "seed_array": (
        lambda f: f["episodes/000"].attrs.__setitem__("seed", [7, 8]),
        "attribute 'seed' is not a single integer",
    ),
    "negative_seed": (
        lambda f: f["episodes/000"].attrs.__setitem__("seed", -3),
        "has seed -3, outside [0, 2^63)",
    ),
    "episodes_dataset": (episodes_as_dataset, "'episodes' is not an HDF5 group"),
    "huge_dataset": (huge, "claims 1000000000000 frames"),
    "frames_missing": (
        lambda f: f["episodes/001"].__delitem__("frames"),
        "has no 'frames' although the file says it stores frames",
    ),
}
CONFIG_EDITS = {
    "config_frame_skip_text": ("frame_skip", "4", "frame_skip must be a whole number, not '4'"),
    "config_alien_reward_text": ("alien_reward", "x", "alien_reward must be a number, not 'x'"),
    "config_huge_max_frames": (
        "max_episode_frames",
        10**30,
        "max_episode_frames must be at most 2160000, not 1e+30",
    ),
    "config_noop_negative": ("noop_max", -1, "noop_max must be at least 0, not -1"),
    "config_huge_screen": (
        "screen_size",
        10**9,
        "screen_size must be at most 1024, not 1000000000",
    ),
}

CASES = [
    *DATASET_EDITS,
    *CONFIG_EDITS,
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
    "negative_seed_flag",
    "huge_seed_flag",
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
    assert case != "negative_seed_flag" or not (tmp_path / "input.h5").exists()
    assert not (tmp_path / "input.h5.journal").exists() or case in (
        "recover_over_existing",
        "journal_given",
        "not_a_journal",
    )


def test_inspect_also_rejects_bad_actions(tmp_path, recording_path):
    p = copy_with(recording_path, tmp_path / "a.h5", set_action)
    result = run_cli("inspect", str(p))
    assert result.returncode == 2 and "outside the 6-action set" in result.stderr


def frames_chunk_offset(path, episode, chunk):
    with h5py.File(path, "r") as f:
        info = f[f"episodes/{episode}/frames"].id.get_chunk_info(chunk)
        return info.byte_offset + info.size // 2


def test_verify_reports_an_unreadable_frames_chunk_and_checks_the_rest(tmp_path, recording_path):
    """A flipped byte inside a gzip frames chunk: the episode and frames, exit 1, and on."""
    p = tmp_path / "flip.h5"
    shutil.copy(recording_path, p)
    data = bytearray(p.read_bytes())
    data[frames_chunk_offset(p, "000", 2)] ^= 0xFF
    p.write_bytes(bytes(data))
    result = run_cli("replay", str(p), "--verify")
    assert result.returncode == 1, result.stdout + result.stderr
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 2 and "Traceback" not in result.stderr
    assert "episode 000" in lines[0] and "stored frames 64-95 are unreadable" in lines[0]
    assert "episode 001" in lines[1] and " ok (" in lines[1]  # the rest was checked
    assert run_cli("replay", str(p)).returncode == 0  # frames are a cache: replay alone is fine


def test_an_hdf5_metadata_error_is_one_sentence_naming_the_file(tmp_path, recording_path):
    """Damaged B-tree nodes (HDF5's own metadata) make h5py raise several error types."""
    data = recording_path.read_bytes()
    nodes = [i for i in range(len(data)) if data.startswith(b"TREE", i)]
    assert nodes
    for n, node in enumerate(nodes[:4]):
        p = tmp_path / f"meta{n}.h5"
        damaged = bytearray(data)
        damaged[node + 4 : node + 40] = b"\xff" * 36
        p.write_bytes(bytes(damaged))
        result = run_cli("replay", str(p))
        assert "Traceback" not in result.stderr, result.stderr
        assert result.returncode in (0, 1, 2), result.stderr
        if result.returncode == 2:
            assert str(p) in result.stderr and len(result.stderr.strip().splitlines()) == 1


# -- checkpoints and run folders ---------------------------------------------------------------
def a2c_payload(optimizer_of=None):
    """A real A2C checkpoint payload (one Adam step taken, so the optimiser has state)."""
    import torch

    from collector.env import EnvConfig
    from models.common import rng_state
    from models.networks import ActorCritic

    model = ActorCritic()
    params = (optimizer_of or model).parameters()
    opt = torch.optim.Adam(params, lr=1e-3)
    sum(p.sum() for p in (optimizer_of or model).parameters()).backward()
    opt.step()
    return {
        "model": model.state_dict(),
        "optimizer": opt.state_dict(),
        "step": 80,
        "update": 1,
        "rng": rng_state(np.random.default_rng(0)),
        "obs_shape": [4, 84, 84],
        "env_config": EnvConfig().to_json(),
    }


def save_version_1(path, kind, payload):
    """A checkpoint as version 1 wrote it (its networks under each kind's own keys)."""
    import torch

    from models.checkpoint import CHECKPOINT_FORMAT

    torch.save({"format": CHECKPOINT_FORMAT, "version": 1, "kind": kind, **payload}, path)


def _nan_weights(p):
    p["model"] = {k: v.clone() for k, v in p["model"].items()}
    next(iter(p["model"].values()))[0] = float("nan")


def _policy_net_shapes(p):
    from models.networks import PolicyNet

    p["model"] = PolicyNet().state_dict()


def _bad_rng(p):
    import torch

    p["rng"] = {"numpy": p["rng"]["numpy"], "torch": torch.zeros(3)}


def _other_optimizer(p):
    from models.networks import Discriminator

    p["optimizer"] = a2c_payload(optimizer_of=Discriminator())["optimizer"]


CHECKPOINT_EDITS = {
    "other_kinds_shape": (_policy_net_shapes, "belongs to another network|does not fit"),
    "missing_model": (lambda p: p.pop("model"), "checkpoint of kind 'a2c' without its policy"),
    "string_state_dict": (
        lambda p: p.__setitem__("model", "weights"),
        "'model' is not a state dict of named tensors",
    ),
    "other_optimizer": (_other_optimizer, "it belongs to another network"),
    "step_text": (lambda p: p.__setitem__("step", "abc"), "'step' is 'abc', not a count"),
    "damaged_rng": (_bad_rng, "random-number state is damaged"),
    "nan_weights": (_nan_weights, "holds NaN or infinite weights"),
}


@pytest.mark.parametrize("case", list(CHECKPOINT_EDITS))
def test_a_damaged_checkpoint_is_one_sentence(tmp_path, case):
    from collector.errors import InvadersError
    from models.checkpoint import load_checkpoint
    from models.policy import load_policy

    edit, fragment = CHECKPOINT_EDITS[case]
    payload = a2c_payload()
    edit(payload)
    path = tmp_path / "checkpoint.pt"
    save_version_1(path, "a2c", payload)  # an older file: the upgrade is checked as a new one
    before = digest(path)
    with pytest.raises(InvadersError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
        load_policy(path)
        # what train --resume reads
        ckpt = load_checkpoint(path, "a2c", optimizers={"optimizer": "model"})
        from models.common import restore_rng

        restore_rng(np.random.default_rng(), ckpt["rng"])
    assert digest(path) == before


def test_a_checkpoint_whose_zip_crc_fails_is_refused(tmp_path):
    import zipfile

    from collector.errors import InvadersError
    from models.checkpoint import load_checkpoint, save_checkpoint

    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, "a2c", a2c_payload())
    with zipfile.ZipFile(path) as zf:
        member = max(zf.infolist(), key=lambda i: i.file_size)
    data = bytearray(path.read_bytes())
    data[member.header_offset + 200 + member.file_size // 2] ^= 0x01  # inside its stored bytes
    path.write_bytes(bytes(data))
    with pytest.raises(InvadersError, match="fails its CRC check"):
        load_checkpoint(path, "a2c")


@pytest.mark.parametrize(
    "saved, fragment",
    [
        ({"steps": 100, "colour": 1}, "settings this version does not know: colour"),
        ({"learning_rate": "fast"}, "learning_rate must be a number, not 'fast'"),
        ({"val_every": 0}, "val_every must be at least 1, not 0"),
        # saved before --steps became --updates: read as updates, checked as its flag is
        ({"steps": True}, "updates must be a whole number, not True"),
        ({"learning_rate": -1.0}, "learning_rate must be above 0, not -1"),
    ],
)
def test_a_damaged_config_json_is_one_sentence(tmp_path, saved, fragment):
    from collector.errors import InvadersError
    from models.bc import BCConfig
    from models.checkpoint import config_from_saved

    with pytest.raises(InvadersError, match=re.escape(fragment)):
        config_from_saved(BCConfig, saved, tmp_path / "config.json")


def test_a_config_json_from_before_a_field_existed_runs_as_it_did(tmp_path):
    """A field added later with a new default (the TRPO critic, now ``shared``) reads as what
    runs without it had (``own``) when a saved config lacks it, and as saved otherwise; a new
    config takes the new default."""
    from collector.errors import InvadersError
    from models.checkpoint import config_from_saved
    from models.configs import GAILConfig

    path = tmp_path / "config.json"
    assert GAILConfig(generator="trpo").generator.critic == "shared"
    assert config_from_saved(GAILConfig, {"generator": "trpo"}, path).generator.critic == "own"
    saved = {"generator": "trpo", "critic": "shared"}
    assert config_from_saved(GAILConfig, saved, path).generator.critic == "shared"
    assert config_from_saved(GAILConfig, {}, path).disc_overlap == "auto"  # no absent: default
    with pytest.raises(InvadersError, match="critic"):
        config_from_saved(GAILConfig, {"critic": "theirs"}, path)


def test_a_data_json_without_files_is_one_sentence(tmp_path):
    from collector.errors import InvadersError
    from models.common import RunDir

    run = RunDir(tmp_path / "run", resume=False)
    run.data_path.write_text('{"env_config": "{}"}')
    with pytest.raises(InvadersError, match="has no list of 'files'"):
        run.read_data()
    run.config_path.write_text("[1, 2]")
    with pytest.raises(InvadersError, match="is not a run config"):
        run.read_config()


# -- outputs ------------------------------------------------------------------------------------
def test_an_output_that_is_not_a_regular_file_is_refused_even_with_overwrite(tmp_path):
    import os

    result = run_cli("scripted", "random", "--out", os.devnull, "--overwrite", "--max-frames", "50")
    assert result.returncode == 2, result.stderr
    assert "is not a regular file" in result.stderr and len(result.stderr.splitlines()) == 1
    assert not os.path.isfile(os.devnull)  # still the device
    (tmp_path / "d.h5").mkdir()
    result = run_cli("scripted", "random", "--out", str(tmp_path / "d.h5"), "--overwrite")
    assert result.returncode == 2 and "is a folder" in result.stderr


@pytest.mark.parametrize("argv", [["inspect", "--json"], ["replay"]])
def test_a_failing_stdout_is_one_sentence(recording_path, argv):
    import os
    import subprocess
    import sys

    with open("/dev/full", "w") as full:
        result = subprocess.run(
            [sys.executable, "-m", "invaders", argv[0], str(recording_path), *argv[1:]],
            stdout=full,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONWARNINGS": "ignore"},
            timeout=120,
        )
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip() == (
        "invaders: error: cannot write standard output: No space left on device"
    )


def test_an_unwritable_folder_is_one_sentence_and_a_refused_run_leaves_no_folder(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    for argv in (
        ["scripted", "random", "--out", str(blocker / "x.h5")],
        ["train", "a2c", "--out", str(blocker / "run"), "--steps", "80"],
    ):
        result = run_cli(*argv)
        assert result.returncode == 2, result.stderr
        assert re.search("cannot create the folder|exists and is not a folder", result.stderr)
        assert len(result.stderr.strip().splitlines()) == 1 and "Traceback" not in result.stderr
    (tmp_path / "empty").mkdir()
    run = tmp_path / "new-run"
    result = run_cli("train", "bc", "--data", str(tmp_path / "empty"), "--out", str(run))
    assert result.returncode == 2 and "holds no recordings" in result.stderr
    assert not run.exists()


def test_a_full_disk_leaves_no_temporary_file_and_the_old_file_intact(tmp_path):
    import errno

    from collector.errors import InvadersError
    from collector.outputs import atomic_write

    target = tmp_path / "checkpoint.pt"
    target.write_bytes(b"the last good checkpoint")

    def fill_disk(tmp):
        tmp.write_bytes(b"half")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(InvadersError, match=r"cannot write .*checkpoint.pt: No space left"):
        atomic_write(target, fill_disk)
    assert target.read_bytes() == b"the last good checkpoint"
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]


def test_a_worker_error_carries_the_workers_traceback_and_shutdown_is_quiet():
    from collector.env_pool import EnvWorkers

    pool = EnvWorkers(1)
    procs = list(pool.procs)
    with pytest.raises(RuntimeError) as info:
        pool._call({0: ("step", {0: 1})})  # before any envs are open: a bug in the caller
    text = str(info.value)
    assert "env worker failed: AttributeError" in text
    assert "--- in the worker ---" in text and "Traceback" in text and "_serve" in text
    pool._call({0: ("close", None)})  # the worker still answers
    pool.shutdown()
    assert all(not p.is_alive() and p.exitcode == 0 for p in procs)
