"""The fast paths of the TRPO and GAIL updates compute what the plain computations compute."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import torch

SAMPLE = Path(__file__).parents[1] / "recordings" / "sample"


def test_subsampled_fisher_product_is_the_kl_hessian_of_every_kth_sample_by_hand():
    """``fisher_vector_product`` on ``obs[::k]`` equals the Hessian (``torch.func.hessian``) of
    the masked mean ``KL(old || new)`` over the samples ``0, k, 2k, ...`` only, at new = old,
    and differs from the full batch's product."""
    from torch.func import hessian

    from models.trpo import fisher_vector_product

    torch.manual_seed(1)
    net = torch.nn.Sequential(
        torch.nn.Linear(5, 4), torch.nn.Tanh(), torch.nn.Linear(4, 3)
    ).double()
    obs = torch.randn(13, 5, dtype=torch.float64)
    mask = torch.ones(13, dtype=torch.float64)
    mask[5] = 0.0  # one of the subsample's rows is a masked reset step
    old_logits = net(obs).detach()
    k = 5
    fvp = fisher_vector_product(net, obs[::k], old_logits[::k], mask[::k], damping=0.1)
    full = fisher_vector_product(net, obs, old_logits, mask, damping=0.1)

    theta = torch.cat([p.detach().reshape(-1) for p in net.parameters()])  # W1, b1, W2, b2
    rows = torch.tensor([0, 5, 10])  # every 5th; row 5 is masked out

    def mean_kl(flat: torch.Tensor) -> torch.Tensor:
        w1, b1 = flat[:20].reshape(4, 5), flat[20:24]
        w2, b2 = flat[24:36].reshape(3, 4), flat[36:39]
        new = torch.log_softmax(torch.tanh(obs[rows] @ w1.T + b1) @ w2.T + b2, dim=-1)
        old = torch.log_softmax(old_logits[rows], dim=-1)
        kl = (old.exp() * (old - new)).sum(-1)
        return (kl * mask[rows]).sum() / mask[rows].sum()

    fisher = hessian(mean_kl)(theta)  # (39, 39)
    for _ in range(3):
        v = torch.randn(theta.numel(), dtype=torch.float64)
        torch.testing.assert_close(fvp(v), fisher @ v + 0.1 * v)
        assert not torch.allclose(full(v), fvp(v))


@pytest.mark.parametrize("k", [1, 5])
def test_trpo_update_takes_its_fisher_products_on_every_kth_sample(monkeypatch, k):
    import models.trpo as trpo
    from models.a2c import Batch
    from models.configs import GAILConfig, TRPOConfig

    seen = {}
    real = trpo.fisher_vector_product

    def spy(policy, obs, old_logits, mask, damping):
        seen.update(obs=obs, mask=mask, damping=damping)
        return real(policy, obs, old_logits, mask, damping)

    monkeypatch.setattr(trpo, "fisher_vector_product", spy)
    torch.manual_seed(0)
    t, n = 5, 2
    obs = torch.randint(0, 256, (t, n, 4, 84, 84), dtype=torch.uint8)
    valid = torch.ones(t, n)
    valid[2, 1] = 0.0
    zeros = torch.zeros(t, n)
    batch = Batch(obs, torch.randint(0, 6, (t, n)), torch.randn(t, n), zeros, zeros, valid, obs[0])
    # value_iters reaches the learner from GAIL's flags, as every TRPO knob does.
    settings = GAILConfig(
        generator=TRPOConfig(fvp_subsample=k, cg_damping=0.2, value_iters=k)
    ).generator_config()
    learner = trpo.TRPOLearner(settings, torch.device("cpu"))
    critic_steps = []
    real_step = learner.value_opt.step
    learner.value_opt.step = lambda: critic_steps.append(real_step())
    stats = learner.update(batch, torch.randn(t, n))
    assert torch.equal(seen["obs"], obs.flatten(0, 1)[::k]) and len(seen["obs"]) == -(-10 // k)
    assert torch.equal(seen["mask"], valid.flatten()[::k]) and seen["damping"] == 0.2
    assert len(critic_steps) == k
    assert 0.0 <= stats["kl"] <= 0.015 and np.isfinite(stats["entropy"])
    assert stats["accepted"] == float(stats["step_fraction"] > 0)


def test_shared_discriminator_pass_gives_the_separate_passes_reward_and_update(tmp_path):
    """GAIL's one discriminator pass per generator batch gives the generator the reward a
    separate no-grad pass gives, and the discriminator the same first step (and, with
    ``d_steps=2``, the same second step) as ``discriminator_update`` on the pairs alone."""
    from models.configs import GAILConfig
    from models.data import RecordingDataset
    from models.gail import GAIL, discriminator_update
    from models.networks import gail_reward

    data = RecordingDataset(SAMPLE, cache_dir=tmp_path / "cache")
    cfg = GAILConfig(num_envs=2, num_steps=6, g_steps=2, d_steps=2, beta=0.5)
    gail = GAIL(cfg, data, torch.device("cpu"), np.random.default_rng(3))
    disc0 = copy.deepcopy(gail.disc)
    opt0 = type(gail.disc_opt)(disc0.parameters(), **gail.disc_opt.defaults)
    opt0.load_state_dict(gail.disc_opt.state_dict())
    batches, rewards, samples, stats = [], [], [], []
    real_update, real_sample = gail.generator.update, data.train.sample

    def update(batch, reward):
        batches.append(batch)
        rewards.append(reward.clone())
        stats.append(real_update(batch, reward))
        return stats[-1]

    def sample(size, rng):
        samples.append(real_sample(size, rng))
        return samples[-1]

    gail.generator.update = update
    data.train.sample = sample
    gail.start(game_seed=0)
    try:
        row = gail.update()
    finally:
        gail.close()
    for key in stats[0]:  # the row logs each generator figure's mean over the g updates
        assert row[key] == pytest.approx(np.mean([st[key] for st in stats]))
    for batch, reward in zip(batches, rewards, strict=True):
        with torch.no_grad():
            d = disc0(batch.obs.flatten(0, 1), batch.actions.flatten()).view_as(batch.rewards)
        expected = (gail_reward(d, cfg.alpha) + cfg.beta * batch.rewards) * batch.valid
        torch.testing.assert_close(reward, expected)
    keep = [b.valid.flatten() > 0 for b in batches]
    gen_obs = torch.cat([b.obs.flatten(0, 1)[m] for b, m in zip(batches, keep, strict=True)])
    gen_act = torch.cat([b.actions.flatten()[m] for b, m in zip(batches, keep, strict=True)])
    assert len(samples) == 2 and len(samples[0][1]) == len(gen_act)
    for obs, act in samples:
        discriminator_update(
            disc0, opt0, gen_obs, gen_act, torch.from_numpy(obs), torch.from_numpy(act)
        )
    for mine, ref in zip(gail.disc.parameters(), disc0.parameters(), strict=True):
        # Adam moves each weight by ~2.5e-4 a step; float noise in near-zero gradients is 1e-6.
        torch.testing.assert_close(mine, ref, rtol=1e-4, atol=2e-5)


def _trpo_batch(t: int = 6, n: int = 2):
    from models.a2c import Batch

    obs = torch.randint(0, 256, (t, n, 4, 84, 84), dtype=torch.uint8)
    zeros = torch.zeros(t, n)
    return Batch(
        obs, torch.randint(0, 6, (t, n)), torch.randn(t, n), zeros, zeros, torch.ones(t, n), obs[-1]
    )


def test_shared_critic_trains_only_its_head_and_the_policy_moves_only_by_the_trpo_step():
    """``--critic shared`` (sb3-contrib's CnnPolicy layout): V is a head on the policy's trunk;
    the critic's steps change the head and never the policy, so however hard the critic trains,
    the policy after an update is the same; and the head's loss on the batch falls."""
    from models.configs import GAILConfig, TRPOConfig
    from models.networks import ValueHead
    from models.trpo import TRPOLearner

    torch.manual_seed(0)
    batch, rewards = _trpo_batch(), torch.randn(6, 2)
    policies, heads = [], []
    for iters in (1, 8):
        torch.manual_seed(1)  # the same initial networks for both
        settings = GAILConfig(generator=TRPOConfig(critic="shared", value_iters=iters))
        learner = TRPOLearner(settings.generator_config(), torch.device("cpu"))
        assert isinstance(learner.value, ValueHead)
        assert not {id(p) for p in learner.value.parameters()} & {
            id(p) for p in learner.policy.parameters()
        }
        before = copy.deepcopy(learner.policy.state_dict())
        head0 = copy.deepcopy(learner.value.state_dict())
        stats = learner.update(batch, rewards)
        assert stats["accepted"] == 1.0  # the step was taken, so the policy did move
        assert not torch.equal(before["trunk.fc.weight"], learner.policy.trunk.fc.weight)
        policies.append(learner.policy.state_dict())
        heads.append((head0, learner.value.state_dict()))
    for name in policies[0]:
        assert torch.equal(policies[0][name], policies[1][name]), name
    assert torch.equal(heads[0][0]["value.weight"], heads[1][0]["value.weight"])
    assert not torch.equal(heads[0][1]["value.weight"], heads[1][1]["value.weight"])


def test_trpo_checkpoint_names_its_critic_and_a_mismatch_is_one_sentence():
    from collector.errors import InvadersError
    from models.configs import GAILConfig, TRPOConfig
    from models.trpo import TRPOLearner

    cpu = torch.device("cpu")
    shared = TRPOLearner(GAILConfig(generator=TRPOConfig(critic="shared")).generator_config(), cpu)
    shared.update(_trpo_batch(), torch.randn(6, 2))
    state = shared.state_dict()
    assert state["trpo"]["critic"] == "shared"
    again = TRPOLearner(GAILConfig(generator=TRPOConfig(critic="shared")).generator_config(), cpu)
    again.load_state_dict(state)
    for a, b in zip(again.value.parameters(), shared.value.parameters(), strict=True):
        assert torch.equal(a, b)
    own = TRPOLearner(GAILConfig(generator=TRPOConfig(critic="own")).generator_config(), cpu)
    with pytest.raises(InvadersError, match=r"'shared' critic, not 'own' \(--critic shared"):
        own.load_state_dict(state, "run/checkpoint.pt")
    legacy = own.state_dict()
    del legacy["trpo"]["critic"]  # a checkpoint from before the option had its own critic
    own.load_state_dict(legacy)
    with pytest.raises(InvadersError, match="'own' critic, not 'shared'"):
        again.load_state_dict(legacy)


@pytest.mark.parametrize("generator", ["a2c", "trpo"])
def test_discriminator_overlap_gives_the_same_run_bit_for_bit_and_leaves_no_thread(
    tmp_path, generator
):
    """``--disc-overlap on`` runs the discriminator's backward passes in a second thread while
    the generator works; ``off`` runs the same passes in turn. Two iterations each way: the same
    discriminator, generator and metrics (bar the clock), and the worker thread is gone once
    training ends."""
    import threading

    from models.checkpoint import load_checkpoint
    from models.common import RunDir
    from models.configs import GAILConfig
    from models.data import RecordingDataset
    from models.gail import train

    data = RecordingDataset(SAMPLE, cache_dir=tmp_path / "cache")
    states, rows = [], []
    for overlap in (True, False):
        cfg = GAILConfig(
            generator=generator, steps=2 * 2 * 6 * 3, num_envs=2, num_steps=6, g_steps=3,
            val_every=2, val_max_steps=50, disc_overlap="on" if overlap else "off", seed=4,
        )  # fmt: skip
        run = RunDir(tmp_path / f"run-{overlap}", resume=False)
        train(cfg, data, run, torch.device("cpu"))
        assert not [t for t in threading.enumerate() if t.name.startswith("gail-discriminator")]
        states.append(load_checkpoint(run.checkpoint, "gail", (4, 84, 84)))
        rows.append([r.split(",") for r in run.metrics_path.read_text().splitlines()])
    header = rows[0][0]
    clock = header.index("fps")
    for a, b in zip(rows[0], rows[1], strict=True):
        assert a[:clock] + a[clock + 1 :] == b[:clock] + b[clock + 1 :]

    def same(a, b, where: str) -> None:  # the whole checkpoint: weights, Adam, random streams
        if isinstance(a, dict):
            assert a.keys() == b.keys(), where
            for key in a:
                same(a[key], b[key], f"{where}/{key}")
        elif isinstance(a, torch.Tensor):
            assert torch.equal(a, b), where
        else:
            assert a == b, where

    same(states[0], states[1], "checkpoint")
    assert "discriminator" in states[0] and "disc_optimizer" in states[0]


def test_disc_overlap_auto_wants_twice_the_torch_threads_in_cores(monkeypatch):
    import models.gail as gail

    for cores, threads, want in [(2, 1, True), (2, 2, False), (16, 4, True), (3, 2, False)]:
        monkeypatch.setattr(gail.os, "sched_getaffinity", lambda _pid, c=cores: set(range(c)))
        monkeypatch.setattr(gail.torch, "get_num_threads", lambda t=threads: t)
        assert gail.overlap_discriminator("auto") is want, (cores, threads)
        assert gail.overlap_discriminator("on") and not gail.overlap_discriminator("off")


def test_bf16_discriminator_runs_its_trunk_in_bfloat16_and_keeps_float32_outside():
    """``precision="bf16"``: the convolutions see bfloat16, the logits, the gradients and the
    weights are float32, the state dict is the float32 one's, and the logits agree with the
    float32 network's to bfloat16's precision."""
    from models.networks import Discriminator

    torch.manual_seed(0)
    fp32 = Discriminator()
    bf16 = Discriminator(precision="bf16")
    bf16.load_state_dict(fp32.state_dict())
    seen = []
    bf16.trunk.conv[0].register_forward_hook(lambda _m, _i, out: seen.append(out.dtype))
    obs = torch.randint(0, 256, (8, 4, 84, 84), dtype=torch.uint8)
    act = torch.randint(0, 6, (8,))
    logits = bf16(obs, act)
    assert seen == [torch.bfloat16] and logits.dtype == torch.float32
    reference = fp32(obs, act).detach()
    assert not torch.equal(logits.detach(), reference)  # autocast was really in effect
    torch.testing.assert_close(logits.detach(), reference, atol=0.05, rtol=0.05)
    torch.testing.assert_close(
        bf16.all_actions(obs).detach(), fp32.all_actions(obs).detach(), atol=0.05, rtol=0.05
    )
    logits.sum().backward()
    assert all(p.grad is not None and p.grad.dtype == torch.float32 for p in bf16.parameters())
    assert {k: v.dtype for k, v in bf16.state_dict().items()} == {
        k: v.dtype for k, v in fp32.state_dict().items()
    }
    with pytest.raises(ValueError, match="fp32 or bf16"):
        Discriminator(precision="fp16")


def test_replayed_trunk_backpropagates_as_the_trunk_itself():
    """The A2C update's trunk from the acting passes' activations (``replay_trunk``): the same
    features and the same weight gradients as a forward and backward pass over the batch, when
    the activations were saved one step (batch of N) at a time, up to float rounding (the
    convolutions of a batch of 3 and of 15 may sum in another order; with 4 envs they were bit for
    bit the same on the 2-core CPU this was written on)."""
    from models.networks import ActorCritic, TrunkActivations, replay_trunk

    torch.manual_seed(0)
    model = ActorCritic().to(memory_format=torch.channels_last)
    obs = torch.randint(0, 256, (5, 3, 4, 84, 84), dtype=torch.uint8)  # (T, N, ...)
    weights = torch.randn(15, 6), torch.randn(15)

    def loss_of(logits, values):
        return (logits * weights[0]).sum() + (values * weights[1]).sum() + logits.pow(2).sum()

    logits, values = model(obs.flatten(0, 1))
    loss_of(logits, values).backward()
    expected = [p.grad.clone() for p in model.parameters()]
    model.zero_grad(set_to_none=True)
    with torch.no_grad():
        saved = TrunkActivations.cat([model.trunk.forward_saving(o)[1] for o in obs])
    replayed = model.heads(replay_trunk(model.trunk, saved))
    torch.testing.assert_close(replayed[0], logits, rtol=1e-6, atol=1e-7)
    loss_of(*replayed).backward()
    for p, want in zip(model.parameters(), expected, strict=True):
        # float rounding of sums over the batch, relative to the gradient's scale
        assert float((p.grad - want).abs().max()) <= 1e-5 * float(want.abs().max())
    assert any(p.grad.abs().sum() > 0 for p in model.trunk.conv[0].parameters())


def _a2c_updates(count: int, reuse: bool) -> tuple[list[dict], dict]:
    from collector.env import EnvConfig
    from models.a2c import A2C, A2CConfig

    torch.manual_seed(3)
    algo = A2C(A2CConfig(num_envs=2, num_steps=5, seed=3), EnvConfig(), torch.device("cpu"))
    if not reuse:  # the update passes its batch forward again, as before the acting passes
        algo.learner.act = algo.learner.logits
    algo.start(3)
    try:
        rows = [algo.update() for _ in range(count)]
    finally:
        algo.close()
    return rows, algo.learner.model.state_dict()


def test_a2c_reusing_its_acting_passes_trains_as_passing_the_batch_again():
    """Same seed, same first updates: the losses and the weights after them agree whether the
    update reuses the acting passes or passes the batch forward again."""
    reused, reused_state = _a2c_updates(4, reuse=True)
    again, again_state = _a2c_updates(4, reuse=False)
    for a, b in zip(reused, again, strict=True):
        for key in ("loss", "pg_loss", "vf_loss", "entropy"):
            assert a[key] == pytest.approx(b[key], rel=1e-4, abs=1e-6), key
    for name, tensor in reused_state.items():
        torch.testing.assert_close(tensor, again_state[name], rtol=1e-5, atol=1e-6)
    assert reused[0]["loss"] != reused[-1]["loss"]  # it trained


def test_acting_passes_of_older_weights_are_not_reused(monkeypatch):
    """A batch acted with weights that an update has since changed (or a loaded checkpoint)
    is passed forward again, and a batch acted with the current ones is replayed."""
    from collector.env import EnvConfig
    from models import a2c

    learner = a2c.A2CLearner(a2c.A2CConfig(num_envs=2, num_steps=3), torch.device("cpu"))
    runner = a2c.EnvRunner(EnvConfig(), 2, torch.device("cpu"), 0)
    replays = []
    real = a2c.replay_trunk
    monkeypatch.setattr(a2c, "replay_trunk", lambda *a: replays.append(1) or real(*a))
    try:
        batch = runner.collect(learner.act, 3)
        assert len(batch.acted) == 3 and batch.acted[0].trunk.h.shape == (2, 512)
        learner.update(batch, batch.rewards)
        assert replays == [1]
        learner.update(batch, batch.rewards)  # the weights moved: a forward pass again
        assert replays == [1]
        batch = runner.collect(learner.act, 3)
        learner.load_state_dict(learner.state_dict())
        learner.update(batch, batch.rewards)
        assert replays == [1]
        batch = runner.collect(learner.logits, 3)  # logits alone: nothing to reuse
        assert batch.acted == []
        learner.update(batch, batch.rewards)
        assert replays == [1]
    finally:
        runner.close()


def test_bf16_a2c_runs_its_trunk_in_bfloat16_and_passes_the_batch_again():
    from models.a2c import A2CConfig, A2CLearner

    learner = A2CLearner(A2CConfig(precision="bf16"), torch.device("cpu"))
    seen = []
    learner.model.trunk.conv[0].register_forward_hook(lambda _m, _i, out: seen.append(out.dtype))
    obs = torch.randint(0, 256, (4, 4, 84, 84), dtype=torch.uint8)
    out = learner.act(obs)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32  # no activations
    assert seen == [torch.bfloat16]
    fp32 = A2CLearner(A2CConfig(), torch.device("cpu"))
    fp32.model.load_state_dict(learner.model.state_dict())
    torch.testing.assert_close(out, fp32.logits(obs), atol=0.02, rtol=0.05)
    with pytest.raises(ValueError, match="fp32 or bf16"):
        from models.networks import ActorCritic

        ActorCritic(precision="fp16")


def test_a2c_precision_flag_is_checked_recorded_and_kept_on_resume(tmp_path):
    from collector.errors import InvadersError
    from models.a2c import A2CConfig

    from .conftest import run_cli

    with pytest.raises(InvadersError, match="--precision must be 'fp32' or 'bf16'"):
        A2CConfig(precision="fp16")
    r = run_cli("train", "a2c", "--out", str(tmp_path / "bad"), "--precision", "fp16")
    assert r.returncode != 0 and "precision" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "bad").exists()
    run = tmp_path / "bf16"
    args = ("train", "a2c", "--out", str(run), "--num-envs", "2", "--num-steps", "5")
    r = run_cli(*args, "--steps", "10", "--precision", "bf16", "--device", "cpu")
    assert r.returncode == 0, r.stderr
    config = json.loads((run / "config.json").read_text())
    assert config["config"]["precision"] == "bf16"
    r = run_cli("train", "a2c", "--out", str(run), "--resume", "--steps", "20")
    assert r.returncode == 0, r.stderr
    assert json.loads((run / "config.json").read_text())["config"]["precision"] == "bf16"
    r = run_cli(
        "train", "a2c", "--out", str(run), "--resume", "--steps", "30", "--precision", "fp32"
    )
    assert r.returncode != 0 and "drop --precision" in r.stderr and "Traceback" not in r.stderr
    assert (run / "metrics.csv").read_text().count("\n") == 1 + 2  # an update in each run
