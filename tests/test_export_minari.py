"""``invaders export minari``: the real minari package opens what we write."""

from __future__ import annotations

import json

import gymnasium as gym
import h5py
import numpy as np
import pytest

from collector.export_minari import ENV_IDS
from collector.recording import Recording
from tests.conftest import run_cli

minari = pytest.importorskip("minari")


def _export(tmp_path, recordings, dataset_id, *flags):
    root = tmp_path / "minari"
    r = run_cli(
        "export", "minari", str(recordings), "--dataset-id", dataset_id, "--root", str(root),
        *flags,
    )  # fmt: skip
    return r, root


def test_agent_view_round_trip(tmp_path, recording_path, monkeypatch):
    r, root = _export(tmp_path, recording_path, "invaders/shield-shoot-v0")
    assert r.returncode == 0, r.stderr
    data = root / "invaders" / "shield-shoot-v0" / "data"
    meta = json.loads((data / "metadata.json").read_text())
    assert meta["jpeg_encoding"] is False
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    ds = minari.load_dataset("invaders/shield-shoot-v0")
    same = minari.MinariDataset(data)
    assert ds.total_episodes == same.total_episodes == 2
    assert ds.observation_space == gym.spaces.Box(0, 255, (4, 84, 84), np.uint8)
    assert ds.action_space == gym.spaces.Discrete(6)
    with Recording(recording_path) as rec:
        for ep, mep in zip(rec, ds.iterate_episodes(), strict=True):
            view = ep.agent_view()
            obs = np.stack(list(ep.agent_observations(final=True)))
            assert mep.id == ep.index
            with h5py.File(data / "main_data.hdf5", "r") as f:
                attrs = f[f"episode_{mep.id}"].attrs
                assert attrs["seed"] == ep.seed and attrs["total_steps"] == len(view.actions)
            assert np.array_equal(mep.observations, obs)  # lossless
            assert np.array_equal(mep.actions, view.actions)
            np.testing.assert_allclose(mep.rewards, view.rewards)
            assert mep.terminations[-1] == ep.terminated and mep.truncations[-1] != ep.terminated
            assert not mep.terminations[:-1].any() and not mep.truncations[:-1].any()
    env = ds.recover_environment()
    try:
        assert env.spec.id == ENV_IDS["agent"]
        obs, _ = env.reset(seed=rec_seed(recording_path))
        assert np.array_equal(obs, mep_first_obs(ds))
        _obs, reward, *_ = env.step(1)
        assert isinstance(reward, float)
    finally:
        env.close()


def rec_seed(path) -> int:
    with Recording(path) as rec:
        return rec[0].seed


def mep_first_obs(ds) -> np.ndarray:
    return next(ds.iterate_episodes()).observations[0]


def test_rgb_raw_view_of_an_imported_frames_only_folder(tmp_path, monkeypatch):
    from tests.human_fixtures import write_agc

    write_agc(tmp_path / "agc", {"7": 90}, tamper={"7": 1})
    assert (
        run_cli("import", "agc", str(tmp_path / "agc"), "--out", str(tmp_path / "imp")).returncode
        == 0
    )
    r, root = _export(
        tmp_path, tmp_path / "imp", "humans/agc-rgb-v1", "--observations", "rgb", "--reward", "raw"
    )
    assert r.returncode == 0, r.stderr
    ds = minari.MinariDataset(root / "humans" / "agc-rgb-v1" / "data")
    assert ds.observation_space == gym.spaces.Box(0, 255, (210, 160, 3), np.uint8)
    mep = next(ds.iterate_episodes())
    with Recording(tmp_path / "imp" / "agc_spaceinvaders_7.h5") as rec:
        ep = rec[0]
        assert not ep.replayable
        assert np.array_equal(mep.observations[0], ep.reset_frame())
        assert np.array_equal(mep.observations[1:], ep.frames[:])
        assert np.array_equal(mep.actions, ep.actions)
        np.testing.assert_array_equal(mep.rewards, ep.rewards.astype(float))
    env = ds.recover_environment()
    try:
        assert env.spec.id == ENV_IDS["rgb"] and env.observation_space.shape == (210, 160, 3)
    finally:
        env.close()
    # the agent view of a frames-only episode comes from its frames, through the agent wrappers
    r, root = _export(tmp_path, tmp_path / "imp", "humans/agc-agent-v1")
    assert r.returncode == 0, r.stderr
    mep = next(minari.MinariDataset(root / "humans" / "agc-agent-v1" / "data").iterate_episodes())
    with Recording(tmp_path / "imp" / "agc_spaceinvaders_7.h5") as rec:
        obs = np.stack(list(rec[0].agent_observations(final=True)))
        assert mep.observations.shape == (rec[0].agent_steps + 1, 4, 84, 84)
        assert np.array_equal(mep.observations, obs)
        # a frames-only episode ends as the source says: AGC's last row is terminal
        assert rec[0].terminated and mep.terminations[-1] and not mep.truncations[-1]


def test_export_refuses_an_existing_dataset_and_bad_ids(tmp_path, recording_path):
    r, root = _export(tmp_path, recording_path, "ns/name-v0")
    assert r.returncode == 0, r.stderr
    before = sorted(p.name for p in (root / "ns" / "name-v0" / "data").iterdir())
    r, _ = _export(tmp_path, recording_path, "ns/name-v0")
    assert r.returncode == 2 and "already exists" in r.stderr and "Traceback" not in r.stderr
    assert sorted(p.name for p in (root / "ns" / "name-v0" / "data").iterdir()) == before
    r, _ = _export(tmp_path, recording_path, "no-version")
    assert r.returncode == 2 and "NAMESPACE/NAME-vN" in r.stderr
    assert not [p for p in root.iterdir() if p.name.startswith(".")]  # no temporary left
