"""The ``objects-action`` observation (issue 32): the objects kind's 56 features of each step and
the one-hot of the action taken at the step before (zeros at an episode's first step), over the
same 4-step history. The recording-vs-live-vs-vector-env bit-for-bit check is
``tests/test_objects.py``'s, run on both object kinds; the takeover start's is
``tests/test_takeover.py``'s, likewise."""

import json
import os

import numpy as np
import pytest

from collector import objects as O
from collector.env import EnvConfig, make_agent_env, observation_shape
from collector.errors import InvadersError
from collector.recording import Recording
from invaders.cli import main as invaders_main
from models.checkpoint import load_checkpoint
from models.data import RecordingDataset
from models.networks import (
    ObjectsActionDiscriminator,
    ObjectsActionPolicyNet,
    ObjectsDiscriminator,
    ObjectsPolicyNet,
    PolicyNet,
    network_for,
)
from models.policy import HybridPolicy, NetworkPolicy, load_policy

SAMPLE = "recordings/sample"
SHORT = EnvConfig(max_episode_frames=400)
KIND = "objects-action"


def one_line(exc: pytest.ExceptionInfo) -> str:
    text = str(exc.value)
    assert "\n" not in text and "Traceback" not in text
    return text


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float32).view(np.uint32)


def test_the_previous_action_is_the_action_one_step_back_worked_example():
    """A 3-step episode playing RIGHT, LEFTFIRE, NOOP: the block of step 0 is zeros (no action
    came before), step 1's is RIGHT's one-hot, step 2's LEFTFIRE's; the history stacks them."""
    ram = np.zeros(128, np.uint8)
    features = np.stack([O.object_features(ram)] * 3)
    actions = np.array([2, 5, 0])  # RIGHT, LEFTFIRE, NOOP
    steps = O.with_previous_action(features, actions)
    assert steps.shape == (3, 62) and steps.dtype == np.float32
    block = steps[:, O.NUM_FEATURES :]
    assert block.tolist() == [[0] * 6, [0, 0, 1, 0, 0, 0], [0, 0, 0, 0, 0, 1]]
    assert np.array_equal(steps[:, : O.NUM_FEATURES], features)
    assert O.ACTION_FEATURE_NAMES[O.NUM_FEATURES + 2] == "prev_RIGHT"
    obs = O.stack_history(steps)
    assert obs.shape == (3, *O.ACTION_OBSERVATION_SHAPE) == (3, 4, 62)
    assert not obs[2, 0].any() and np.array_equal(obs[2, 1:], steps)  # oldest first, zero pad
    # the live env's rolling history (it remembers the action it stepped) gives the same
    live = O.ObjectHistory(observation=KIND)
    got = [live.reset(ram)] + [live.push(ram, int(a)) for a in actions[:-1]]
    assert np.array_equal(_bits(np.stack(got)), _bits(obs))
    assert O.previous_actions(np.array([], np.int64)).shape == (0,)
    with pytest.raises(InvadersError, match="outside 0-5"):
        O.action_one_hot(np.array([6]))


def test_a_recorded_episode_reads_its_own_actions_shifted_by_one_step(noframes_path):
    with Recording(noframes_path) as rec:
        ep = rec[0]
        plain = O.episode_object_observations(ep)
        both = O.episode_object_observations(ep, KIND)
        actions = ep.agent_view().actions
    assert both.shape == (len(actions), 4, 62)
    assert np.array_equal(_bits(both[..., : O.NUM_FEATURES]), _bits(plain))
    newest = both[:, -1, O.NUM_FEATURES :]
    assert not newest[0].any()
    assert np.array_equal(newest[1:].argmax(1), actions[:-1])
    assert (newest[1:].sum(1) == 1).all()
    assert O.is_objects(KIND) and O.is_objects("objects") and not O.is_objects("pixels")
    assert observation_shape(SHORT, KIND) == (4, 62)
    assert O.kind_of_features(62) == KIND and O.kind_of_features(56) == "objects"


def test_the_dataset_caches_the_kind_under_its_own_key(noframes_path, tmp_path):
    cache_dir = tmp_path / "cache"
    data = RecordingDataset(noframes_path, observation=KIND, cache_dir=cache_dir)
    assert data.obs_shape == (4, 62)
    with Recording(noframes_path) as rec:
        expected = np.concatenate([O.episode_object_observations(ep, KIND) for ep in rec])
    obs, _ = data.all.get(np.arange(len(data.all)))
    assert np.array_equal(_bits(obs), _bits(expected))
    mine = {p.name for p in cache_dir.iterdir()}
    assert len(mine) == 4
    plain = data.viewed_as("objects")
    assert {p.name for p in cache_dir.iterdir()} - mine and plain.obs_shape == (4, 56)
    assert plain.split == data.split
    assert np.array_equal(
        _bits(plain.all.get(np.arange(5))[0]), _bits(expected[:5, :, : O.NUM_FEATURES])
    )


def test_a_recording_without_ram_is_refused_as_for_objects(tmp_path):
    from collector.importers import agc
    from collector.importers.common import run_import
    from tests.human_fixtures import write_agc

    root = tmp_path / "atari_v1"
    write_agc(root, {"1": 8})
    run_import(agc.trials(root, keep_palette=True), tmp_path / "out", "human:agc")
    with pytest.raises(InvadersError, match=r"episode 000 stores no RAM"):
        RecordingDataset(tmp_path / "out", observation=KIND, cache_dir=tmp_path / "c")


def test_networks_twin_with_the_wider_input_and_mixing_kinds_is_refused():
    assert network_for(PolicyNet, KIND) is ObjectsActionPolicyNet
    net = ObjectsActionPolicyNet()
    assert net.observation == KIND and net.trunk.fc[0].in_features == 248
    assert ObjectsPolicyNet().trunk.fc[0].in_features == 224
    action_policy = NetworkPolicy(net, "bc-oa")
    objects_policy = NetworkPolicy(ObjectsPolicyNet(), "bc-o")
    rng = np.random.default_rng(0)
    seen = {}
    for kind in ("objects", KIND):
        env = make_agent_env(SHORT, observation=kind)
        seen[kind] = env.reset(seed=0)[0][None]
        env.close()
    assert seen[KIND].shape == (1, 4, 62) and action_policy.sample(seen[KIND], rng).shape == (1,)
    with pytest.raises(InvadersError) as refused:
        action_policy.sample(seen["objects"], rng)
    assert "with the previous action (--observation objects-action), not object state (--" in (
        one_line(refused)
    )
    with pytest.raises(InvadersError) as refused:
        objects_policy.log_likelihood(seen[KIND], [0])
    assert "trained on object state (--observation objects), not object state with" in (
        one_line(refused)
    )
    with pytest.raises(InvadersError) as refused:
        HybridPolicy(action_policy, ObjectsDiscriminator(), 1.0)
    assert "discriminator" in one_line(refused)
    hybrid = HybridPolicy(action_policy, ObjectsActionDiscriminator(), 1.0)
    assert np.allclose(hybrid.probabilities(seen[KIND]).sum(axis=1), 1.0)


@pytest.fixture(scope="module")
def bc_run(tmp_path_factory):
    cache = tmp_path_factory.mktemp("cache")
    old = os.environ.get("XDG_CACHE_HOME")
    os.environ["XDG_CACHE_HOME"] = str(cache)
    run = tmp_path_factory.mktemp("runs") / "bc"
    argv = ["train", "bc", "--data", SAMPLE, "--observation", KIND, "--out", str(run)]
    try:
        assert (
            invaders_main([*argv, "--updates", "20", "--val-every", "10", "--device", "cpu"]) == 0
        )
    finally:
        if old is None:
            os.environ.pop("XDG_CACHE_HOME", None)
        else:
            os.environ["XDG_CACHE_HOME"] = old
    return run


def test_bc_trains_on_it_and_its_checkpoint_refuses_an_objects_env(tmp_path, bc_run):
    config = json.loads((bc_run / "config.json").read_text())
    assert config["config"]["observation"] == KIND
    ckpt = load_checkpoint(bc_run / "checkpoint.pt", "bc")
    assert ckpt["slots"]["policy"]["network"] == "ObjectsActionPolicyNet"
    assert tuple(ckpt["obs_shape"]) == (4, 62)
    policy = load_policy(bc_run)
    assert isinstance(policy.net, ObjectsActionPolicyNet) and policy.observation == KIND
    env = make_agent_env(SHORT, observation="objects")
    obs = env.reset(seed=1)[0][None]
    env.close()
    with pytest.raises(InvadersError) as refused:
        policy.sample(obs, np.random.default_rng(0))
    assert "not object state (--observation objects)" in one_line(refused)
    # an A2C run on the other kind may not take it as --kl-to / --init-from
    from models.bc import initial_policy

    with pytest.raises(InvadersError) as refused:
        initial_policy(str(bc_run), SHORT, "objects")
    assert "--init-from" in one_line(refused)


@pytest.mark.slow
def test_its_rollout_is_a_recording_like_any_other(tmp_path, bc_run):
    from analysis.rollout import rollout
    from collector.replay import replay_episode

    policy = load_policy(bc_run)
    files = rollout(policy, tmp_path / "ro", episodes=1, num_envs=1, config=SHORT, progress=False)
    with Recording(files[0]) as rec:
        assert replay_episode(rec.episodes[0]).ok
