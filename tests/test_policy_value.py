"""A trained policy is one self-describing value (issue 23): checkpoints publish their networks
in slots whatever trained them, a typed spec builds the same policy everywhere, and the edges
that disagreed before are one rule each."""

import json
import math
import shutil

import numpy as np
import pytest
import torch

from collector.env import EnvConfig
from collector.errors import InvadersError
from models.checkpoint import CHECKPOINT_FORMAT, load_checkpoint, save_networks
from models.networks import ActorCritic, Discriminator, PolicyNet, gail_reward
from models.policy import (
    AgentSpec,
    CheckpointRef,
    HybridSpec,
    UniformSpec,
    build,
    load_discriminator,
    load_policy,
)

from .conftest import run_cli

SAMPLE = "recordings/sample/scripted_shield_shoot_eps0.05.h5"


@pytest.fixture(scope="module")
def nets(tmp_path_factory):
    d = tmp_path_factory.mktemp("nets")
    torch.manual_seed(3)
    a2c, bc, disc = ActorCritic(), PolicyNet(), Discriminator()
    save_networks(d / "a2c.pt", "a2c", {"policy": a2c}, EnvConfig())
    save_networks(d / "bc.pt", "bc", {"policy": bc}, EnvConfig())
    save_networks(d / "disc.pt", "discriminator", {"discriminator": disc}, EnvConfig())
    return d, {"a2c": a2c, "bc": bc, "disc": disc}


def test_gail_reward_is_finite_for_every_logit_and_matches_its_formula():
    """-ln(1 - D + alpha) in float32: the old log1p(-sigmoid(x) + alpha) was inf above ~16.7."""
    x = torch.linspace(-100, 100, 20001)
    r = gail_reward(x)
    assert torch.isfinite(r).all()
    assert float(r.max()) == pytest.approx(-math.log(1e-8), rel=1e-6)  # at most -ln(alpha)
    exact = -torch.log1p(-torch.sigmoid(x.double()) + 1e-8)  # float64: finite here
    torch.testing.assert_close(r.double(), exact, atol=1e-5, rtol=1e-5)
    assert torch.isinf(-torch.log1p(-torch.sigmoid(torch.tensor(17.0)) + 1e-8))  # the old form


def test_every_network_loads_from_its_slot_without_a_branch_per_algorithm(nets):
    d, made = nets
    obs = torch.zeros(2, 4, 84, 84, dtype=torch.uint8)
    for kind, net in (("a2c", made["a2c"]), ("bc", made["bc"])):
        policy = load_policy(d / f"{kind}.pt")
        torch.testing.assert_close(policy.net.logits(obs), net.logits(obs))
    disc = load_discriminator(d / "disc.pt")
    torch.testing.assert_close(disc(obs, torch.zeros(2)), made["disc"](obs, torch.zeros(2)))
    ckpt = load_checkpoint(d / "bc.pt", "bc")
    assert ckpt["version"] == 2 and set(ckpt["slots"]) == {"policy"}
    assert ckpt["slots"]["policy"]["network"] == "PolicyNet"


def test_a_version_1_checkpoint_is_upgraded_by_one_function(tmp_path, nets):
    """Version 1 kept each kind's networks under its own keys (a TRPO-GAIL generator's at
    'policy', an A2C-GAIL's at 'model', BC's best weights at 'best_policy')."""
    _, made = nets
    env = EnvConfig().to_json()
    common = {"format": CHECKPOINT_FORMAT, "version": 1, "obs_shape": [4, 84, 84], "step": 0}
    cases = {
        "bc": {"policy": PolicyNet().state_dict(), "best_policy": made["bc"].state_dict()},
        "gail": {
            "generator": "trpo",
            "policy": made["bc"].state_dict(),
            "discriminator": made["disc"].state_dict(),
        },
    }
    obs = torch.zeros(1, 4, 84, 84, dtype=torch.uint8)
    for kind, keys in cases.items():
        path = tmp_path / f"{kind}.pt"
        torch.save({**common, "kind": kind, "env_config": env, **keys}, path)
        policy = load_policy(path)
        torch.testing.assert_close(policy.net.logits(obs), made["bc"].logits(obs))
    assert isinstance(load_discriminator(tmp_path / "gail.pt"), Discriminator)
    torch.save({**common, "kind": "a2c", "env_config": env}, tmp_path / "empty.pt")
    with pytest.raises(
        InvadersError, match="version-1 checkpoint of kind 'a2c' without its policy"
    ):
        load_policy(tmp_path / "empty.pt")


def test_a_checkpoint_without_its_environment_is_refused_not_defaulted(tmp_path):
    path = tmp_path / "old.pt"
    torch.save(
        {
            "format": CHECKPOINT_FORMAT,
            "version": 1,
            "kind": "a2c",
            "model": ActorCritic().state_dict(),
            "obs_shape": [4, 84, 84],
        },
        path,
    )
    with pytest.raises(InvadersError, match="does not record the environment it was trained in"):
        load_policy(path)


def test_specs_build_the_same_policy_and_share_networks(nets):
    d, _ = nets
    policy, disc = CheckpointRef.of(d / "a2c.pt"), CheckpointRef.of(d / "disc.pt")
    cache: dict = {}
    hybrids = [build(HybridSpec(policy, disc, lam), cache=cache) for lam in (0.0, 0.5, 2.0)]
    assert len({id(h.policy) for h in hybrids}) == 1  # one network for the whole sweep
    assert len({id(h.discriminator) for h in hybrids}) == 1
    assert [h.lam for h in hybrids] == [0.0, 0.5, 2.0]
    keys = {HybridSpec(policy, disc, lam).batch_key for lam in (0.0, 0.5)}
    assert len(keys) == 1 and HybridSpec(policy, disc, 0.0, 2.0).batch_key not in keys
    assert build(AgentSpec(policy)).name == "a2c.pt"
    with pytest.raises(InvadersError, match="--lam must be at least 0, not -1"):
        HybridSpec(policy, disc, -1.0)


def test_a_spec_refuses_a_checkpoint_that_changed_after_it_was_named(tmp_path, nets):
    d, _ = nets
    path = tmp_path / "a2c.pt"
    shutil.copy(d / "a2c.pt", path)
    spec = AgentSpec(CheckpointRef.of(path))
    save_networks(path, "a2c", {"policy": ActorCritic()}, EnvConfig())
    with pytest.raises(InvadersError, match="has changed since it was named"):
        build(spec)


def test_the_uniform_policy_has_likelihood_ln_one_sixth_exactly():
    uniform = build(UniformSpec(EnvConfig()))
    obs = np.zeros((5, 4, 84, 84), np.uint8)
    assert np.all(uniform.log_likelihood(obs, np.arange(5) % 6) == -math.log(6))
    np.testing.assert_array_equal(uniform.probabilities(obs), np.full((5, 6), 1 / 6))


def _run_folder(tmp_path, nets, kind_of_folder: str, name: str = "run"):
    d, _ = nets
    run = tmp_path / name
    run.mkdir()
    shutil.copy(d / "a2c.pt", run / "checkpoint.pt")
    (run / "config.json").write_text(json.dumps({"kind": kind_of_folder, "config": {}}))
    return run


@pytest.mark.parametrize(
    "argv",
    [
        ["rollout", "--episodes", "1", "--envs", "1", "--out", "{tmp}/r", "--agent", "{run}"],
        ["evaluate", "--data", SAMPLE, "--episodes", "1", "--out", "{tmp}/e", "--agent", "{run}"],
        ["view", SAMPLE, "--save", "{tmp}/v.rrd", "--agent", "{run}"],
    ],
    ids=["rollout", "evaluate", "view"],
)
def test_a_checkpoint_in_the_folder_of_another_kind_of_run_is_refused(tmp_path, nets, argv):
    run = _run_folder(tmp_path, nets, "bc")
    r = run_cli(*(a.format(tmp=tmp_path, run=run) for a in argv))
    assert r.returncode == 2, r.stdout + r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert "lies in the folder of a bc run" in last and "Traceback" not in r.stderr
    assert not (tmp_path / "r").exists() and not (tmp_path / "e").exists()


def test_a_rollout_of_a_run_is_named_after_the_run(tmp_path, nets):
    run = _run_folder(tmp_path, nets, "a2c", name="gail")
    r = run_cli("rollout", "--agent", str(run), "--episodes", "1", "--envs", "1",
                "--out", str(tmp_path / "out"), "--device", "cpu", timeout=600)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["gail-env00.h5"]


@pytest.mark.parametrize("cluster", [[], ["--cluster", "local"]], ids=["here", "cluster"])
def test_rollout_envs_zero_is_refused_the_same_way_everywhere(tmp_path, cluster):
    r = run_cli("rollout", "--scripted", "random", "--episodes", "2", "--envs", "0",
                "--out", str(tmp_path / "out"), *cluster)  # fmt: skip
    assert r.returncode == 2
    assert "--envs must be at least 1, not 0" in r.stderr
    assert not (tmp_path / "out").exists()


def test_evaluate_resume_compares_fields_and_lets_how_it_runs_change(tmp_path):
    out = tmp_path / "e"
    flags = ["--data", SAMPLE, "--agent", "uniform", "--episodes", "1", "--envs", "1"]
    first = run_cli("evaluate", *flags, "--bootstrap", "0", "--out", str(out), timeout=600)
    assert first.returncode == 0, first.stderr
    assert "| uniform " in first.stdout and "-1.792" in first.stdout  # the summary's row
    again = run_cli("evaluate", "--out", str(out), "--resume", "--episodes", "1",
                    "--workers", "1", "--lambda-batch", "2", timeout=600)  # fmt: skip
    assert again.returncode == 0, again.stderr  # a plan field given with its own value
    other = run_cli("evaluate", "--out", str(out), "--resume", "--episodes", "3")
    assert other.returncode == 2 and "drop --episodes" in other.stderr


def test_evaluate_without_ray_on_a_cluster_leaves_nothing(tmp_path):
    blocker = tmp_path / "noray"
    blocker.mkdir()
    (blocker / "ray.py").write_text("raise ImportError('no ray here')\n")
    import os

    env = {"PYTHONPATH": f"{blocker}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    out = tmp_path / "e"
    r = run_cli("evaluate", "--data", SAMPLE, "--agent", "uniform", "--out", str(out),
                "--cluster", "local", env=env)  # fmt: skip
    assert r.returncode == 2 and "--cluster needs Ray" in r.stderr
    assert not out.exists()
