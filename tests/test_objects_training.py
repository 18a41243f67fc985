"""Learners on object state (issue 32): BC and A2C train on ``--observation objects`` through
the CLI, their checkpoints load, roll out and evaluate like any other, and a pixels checkpoint
never plays an objects env nor the reverse (one sentence)."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from analysis.evaluate import evaluate
from analysis.rollout import rollout
from collector.env import EnvConfig, make_agent_env
from collector.errors import InvadersError
from collector.objects import OBSERVATION_SHAPE
from collector.recording import Recording
from collector.replay import replay_episode
from invaders.cli import main as invaders_main
from models.checkpoint import load_checkpoint, save_networks
from models.data import RecordingDataset
from models.networks import (
    ActorCritic,
    ObjectsActorCritic,
    ObjectsDiscriminator,
    ObjectsPolicyNet,
)
from models.policy import HybridPolicy, load_discriminator, load_policy

from .conftest import run_cli

SAMPLE = "recordings/sample"
SHORT = EnvConfig(max_episode_frames=400)  # rollouts of a few seconds


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    path = tmp_path_factory.mktemp("cache")
    os.environ["XDG_CACHE_HOME"] = str(path)  # the CLI processes share this dataset cache
    return path


def one_line(exc: pytest.ExceptionInfo) -> str:
    text = str(exc.value)
    assert "\n" not in text and "Traceback" not in text
    return text


def test_a_pixels_checkpoint_never_plays_an_objects_env_nor_the_reverse(tmp_path):
    save_networks(tmp_path / "pixels.pt", "a2c", {"policy": ActorCritic()}, SHORT)
    save_networks(tmp_path / "objects.pt", "a2c", {"policy": ObjectsActorCritic()}, SHORT)
    pixels, objects = load_policy(tmp_path / "pixels.pt"), load_policy(tmp_path / "objects.pt")
    assert (pixels.observation, objects.observation) == ("pixels", "objects")
    # the checkpoint records what its network reads: the slot's network and the shape
    ckpt = load_checkpoint(tmp_path / "objects.pt", "a2c")
    assert ckpt["slots"]["policy"]["network"] == "ObjectsActorCritic"
    assert tuple(ckpt["obs_shape"]) == OBSERVATION_SHAPE
    rng = np.random.default_rng(0)
    seen = {}
    for kind in ("pixels", "objects"):
        env = make_agent_env(SHORT, observation=kind)
        seen[kind] = env.reset(seed=0)[0][None]
        env.close()
    assert seen["objects"].shape == (1, *OBSERVATION_SHAPE)
    assert pixels.sample(seen["pixels"], rng).shape == objects.sample(seen["objects"], rng).shape
    with pytest.raises(InvadersError) as refused:
        pixels.sample(seen["objects"], rng)
    assert "trained on pixels, not object state" in one_line(refused)
    with pytest.raises(InvadersError) as refused:
        objects.log_likelihood(seen["pixels"], [0])
    assert "trained on object state (--observation objects), not pixels" in one_line(refused)
    # the hybrid: pi and r read one kind
    with pytest.raises(InvadersError) as refused:
        HybridPolicy(pixels, ObjectsDiscriminator(), 1.0)
    assert "discriminator" in one_line(refused) and "object state" in str(refused.value)
    hybrid = HybridPolicy(objects, ObjectsDiscriminator(), 1.0)
    assert hybrid.observation == "objects"
    assert np.allclose(hybrid.probabilities(seen["objects"]).sum(axis=1), 1.0)
    # invaders view: an objects policy's series on a recorded episode's objects view
    from analysis.view import _policy_series

    with Recording(next(Path(SAMPLE).glob("*.h5"))) as rec:
        episode = rec.episodes[0]
        probs, loglik, reward = _policy_series(objects, ObjectsDiscriminator(), episode)
        assert probs.shape == (episode.agent_steps, 6) and len(loglik) == len(reward)
        assert np.isfinite(loglik).all() and (reward > 0).all()


@pytest.fixture(scope="module")
def bc_objects_run(tmp_path_factory, cache):
    run = tmp_path_factory.mktemp("runs") / "bc"
    argv = ["train", "bc", "--data", SAMPLE, "--observation", "objects", "--out", str(run)]
    # the command line in this process (a fresh one would cost a second torch import)
    assert invaders_main([*argv, "--updates", "30", "--val-every", "10", "--device", "cpu"]) == 0
    return run


def test_bc_on_objects_trains_loads_and_rolls_out(tmp_path, bc_objects_run):
    config = json.loads((bc_objects_run / "config.json").read_text())
    assert config["config"]["observation"] == "objects"
    policy = load_policy(bc_objects_run)
    assert isinstance(policy.net, ObjectsPolicyNet) and policy.observation == "objects"
    files = rollout(policy, tmp_path / "ro", episodes=1, num_envs=1, config=SHORT, progress=False)
    with Recording(files[0]) as rec:  # a recording like any other: pixels and RAM, replayable
        assert rec.source == "agent:bc" and rec.episodes[0].length <= 400
        assert replay_episode(rec.episodes[0]).ok


@pytest.mark.slow
def test_evaluate_scores_an_objects_run_on_the_objects_view(tmp_path, bc_objects_run):
    policy = load_policy(bc_objects_run)
    rows = evaluate([SAMPLE], tmp_path / "ev", agents=[str(bc_objects_run)], episodes=1)
    (row,) = [r for r in rows if r.name == "bc"]
    view = RecordingDataset(SAMPLE, val_fraction=0.0, observation="objects").all
    per_episode = [
        policy.log_likelihood(ep.observations(np.arange(len(ep))), ep.actions).mean()
        for ep in view.episodes
    ]
    assert view.episodes[0].observations([0]).dtype == np.float32
    assert row.policy_likelihood == pytest.approx(np.mean(per_episode), rel=1e-12)
    assert row.policy_likelihood < 0
    (played,) = (tmp_path / "ev" / "rollouts" / "bc").glob("*.h5")
    with Recording(played) as rec:  # played in an objects env, recorded as any other
        assert rec.source == "agent:bc" and rec.episodes[0].agent_steps == row.length_mean
        assert replay_episode(rec.episodes[0]).ok


@pytest.fixture(scope="module")
def a2c_objects_run(tmp_path_factory, cache):
    run = tmp_path_factory.mktemp("runs") / "a2c"
    argv = ["train", "a2c", "--observation", "objects", "--max-frames", "400", "--out", str(run)]
    assert invaders_main([*argv, "--steps", "160", "--num-envs", "2", "--device", "cpu"]) == 0
    assert load_checkpoint(run, "a2c")["step"] == 160
    return run


def test_a2c_on_objects_trains_and_rolls_out(tmp_path, a2c_objects_run):
    policy = load_policy(a2c_objects_run)
    assert isinstance(policy.net, ObjectsActorCritic) and policy.env_config == SHORT
    files = rollout(policy, tmp_path / "ro", episodes=1, num_envs=1, progress=False)
    with Recording(files[0]) as rec:
        assert rec.env_config == SHORT and rec.episodes[0].length <= 400
        assert rec.source == "agent:a2c"


@pytest.mark.slow
def test_a2c_on_objects_resumes_and_the_rollout_command_plays_it(tmp_path, a2c_objects_run):
    r = run_cli("train", "a2c", "--out", str(a2c_objects_run), "--resume", "--steps", "240")
    assert r.returncode == 0, r.stderr
    assert load_checkpoint(a2c_objects_run, "a2c")["step"] == 240
    out = tmp_path / "ro"
    r = run_cli("rollout", "--agent", str(a2c_objects_run), "--episodes", "2", "--out", str(out))
    assert r.returncode == 0, r.stderr
    with Recording(sorted(out.glob("*.h5"))[0]) as rec:
        assert rec.env_config == SHORT and rec.episodes[0].length <= 400


@pytest.mark.slow
def test_a_discriminator_on_objects_refuses_a_pixels_agent(tmp_path, cache):
    agent = tmp_path / "pixels.pt"
    save_networks(agent, "a2c", {"policy": ActorCritic()}, EnvConfig())
    argv = ["train", "discriminator", "--data", SAMPLE, "--agent", str(agent)]
    r = run_cli(*argv, "--observation", "objects", "--out", str(tmp_path / "d"))
    assert r.returncode == 2 and not (tmp_path / "d").exists()
    last = r.stderr.strip().splitlines()[-1]
    assert "trained on pixels, not object state" in last and "Traceback" not in r.stderr
    objects_disc = tmp_path / "disc.pt"
    save_networks(objects_disc, "discriminator", {"discriminator": ObjectsDiscriminator()}, SHORT)
    assert isinstance(load_discriminator(objects_disc), ObjectsDiscriminator)
