"""Networks, formulas, policies and datasets of models/ (fast, CPU)."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from collector.recording import Recording
from collector.scripted import record_scripted
from models.a2c import nstep_returns
from models.data import RecordingDataset
from models.networks import (
    ActorCritic,
    Discriminator,
    discriminator_reward,
    gail_reward,
)
from models.policy import HybridPolicy, NetworkPolicy, hybrid_distribution

SAMPLE = "recordings/sample"


def obs_batch(b=5, seed=0):
    return torch.from_numpy(
        np.random.default_rng(seed).integers(0, 256, (b, 4, 84, 84), dtype=np.uint8)
    )


def test_network_shapes_and_discriminator_all_actions():
    torch.manual_seed(0)
    obs = obs_batch()
    logits, value = ActorCritic()(obs)
    assert logits.shape == (5, 6) and value.shape == (5,)
    disc = Discriminator()
    every = disc.all_actions(obs)
    for a in range(6):
        one = disc(obs, torch.full((5,), a))
        torch.testing.assert_close(every[:, a], one, rtol=1e-5, atol=1e-5)


def test_gail_reward_formula_worked_values():
    # D = sigmoid(logit): 0.5, 0.99 (logit ln 99), ~0
    logits = torch.tensor([0.0, math.log(99.0), -50.0])
    r = gail_reward(logits, alpha=0.01)
    expected = [-math.log(1 - 0.5 + 0.01), -math.log(1 - 0.99 + 0.01), -math.log(1 + 0.01)]
    torch.testing.assert_close(r, torch.tensor(expected), rtol=1e-5, atol=1e-6)
    # eq. 4.4 / 5.1 reward without alpha: -ln(1 - D)
    torch.testing.assert_close(
        discriminator_reward(logits),
        torch.tensor([math.log(2.0), math.log(100.0), 0.0]),
        rtol=1e-5,
        atol=1e-6,
    )


def test_hybrid_is_eq_5_1_by_hand():
    pi = torch.tensor([[0.5, 0.3, 0.1, 0.05, 0.05, 0.0]])
    d = torch.tensor([[0.9, 0.5, 0.2, 0.0, 0.7, 0.1]])  # D(s, a_j)
    r = -torch.log(1 - d)
    lam = 0.8
    by_hand = np.array(
        [(lam * p + ri) for p, ri in zip(pi[0].tolist(), r[0].tolist(), strict=True)]
    )
    by_hand /= by_hand.sum()
    torch.testing.assert_close(
        hybrid_distribution(pi, r, lam)[0], torch.tensor(by_hand, dtype=torch.float32)
    )
    # lambda -> infinity recovers pi; lambda = 0 is the discriminator's preference alone
    torch.testing.assert_close(hybrid_distribution(pi, r, 1e9), pi, atol=1e-6, rtol=0)
    torch.testing.assert_close(hybrid_distribution(pi, r, 0.0), r / r.sum())


def test_hybrid_policy_combines_real_networks_and_lambda_is_free():
    torch.manual_seed(1)
    base = NetworkPolicy(ActorCritic(), "a2c")
    disc = Discriminator().eval()
    obs = obs_batch(3, seed=2)
    hybrid = HybridPolicy(base, disc, lam=0.5)
    p = hybrid.probabilities(obs)
    with torch.no_grad():
        pi = torch.softmax(base.net.logits(obs), -1)
        r = discriminator_reward(disc.all_actions(obs))
    np.testing.assert_allclose(p, hybrid_distribution(pi, r, 0.5).numpy(), rtol=1e-5)
    with pytest.raises(dataclasses.FrozenInstanceError):
        hybrid.lam = 1e9  # a sweep builds one hybrid per lambda around the same networks
    far = HybridPolicy(base, disc, lam=1e9)
    np.testing.assert_allclose(far.probabilities(obs), pi.numpy(), atol=1e-6)
    assert far.name == "hybrid_lam_1000000000.000"


def test_policy_interface():
    torch.manual_seed(0)
    policy = NetworkPolicy(ActorCritic(), "a2c")
    obs = obs_batch(4).numpy()
    p = policy.probabilities(obs)
    np.testing.assert_allclose(p.sum(axis=1), 1.0)
    a1 = policy.sample(obs, np.random.default_rng(3))
    a2 = policy.sample(obs, np.random.default_rng(3))
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_allclose(policy.log_likelihood(obs, a1), np.log(p[np.arange(4), a1]))


def test_nstep_returns_worked_values():
    rewards = torch.tensor([[1.0], [0.0], [2.0]])
    dones = torch.tensor([[0.0], [1.0], [0.0]])
    bootstrap = torch.tensor([10.0])
    r = nstep_returns(rewards, dones, bootstrap, gamma=0.5)
    # step 2: 2 + 0.5*10 = 7; step 1 ends the episode: 0; step 0: 1 + 0.5*0 = 1
    torch.testing.assert_close(r, torch.tensor([[1.0], [0.0], [7.0]]))


def test_dataset_observations_are_the_agent_envs(tmp_path):
    data = RecordingDataset(SAMPLE, cache_dir=tmp_path, val_fraction=0.5)
    assert len(data.train.episodes) == 1 and len(data.val.episodes) == 1  # split by episode
    with Recording(data.train.episodes[0].path) as rec:
        for split in (data.train, data.val):
            ep = split.episodes[0]
            want = np.stack(list(rec.episode(ep.index).agent_observations()))
            got, actions = split.get(np.arange(len(split)))
            np.testing.assert_array_equal(got, want)
            np.testing.assert_array_equal(actions, rec.episode(ep.index).agent_view().actions)
    assert isinstance(data.train.episodes[0].newest, np.memmap)  # streamed from the disk cache
    again = RecordingDataset(SAMPLE, cache_dir=tmp_path, val_fraction=0.5)
    assert again.split == data.split


def test_dataset_filters_and_refuses_mixed_env_configs(tmp_path, short_config):
    from collector.env import EnvConfig

    sticky = tmp_path / "sticky.h5"
    record_scripted(
        "random",
        str(sticky),
        episodes=1,
        store_frames=False,
        config=EnvConfig(repeat_action_probability=0.25, max_episode_frames=200),
    )
    from collector.errors import InvadersError

    with pytest.raises(InvadersError, match="another environment config"):
        RecordingDataset([SAMPLE, sticky], cache_dir=tmp_path)
    only = RecordingDataset(
        [SAMPLE, sticky], sources=["scripted:random"], cache_dir=tmp_path, val_fraction=0
    )
    assert {e.path for e in only.train.episodes} == {sticky}
    with pytest.raises(InvadersError, match="no recorded episodes match"):
        RecordingDataset(SAMPLE, players=["nobody"], cache_dir=tmp_path)


def test_progress_line_gives_rate_and_eta_even_below_one_per_second(capsys, monkeypatch):
    import models.common as common

    now = [100.0]
    monkeypatch.setattr(common.time, "perf_counter", lambda: now[0])
    bar = common.Progress(20, unit="episodes")
    now[0] += 10.0
    bar.update(5)
    line = capsys.readouterr().err
    assert "5/20 episodes" in line and "0.5/s" in line and "ETA 00:30" in line
    now[0] += 4000.0
    bar.update(20)
    assert "ETA 00:00" in capsys.readouterr().err
    assert common.format_duration(3725) == "1:02:05"


def test_fisher_vector_product_is_the_categorical_fisher_by_hand():
    """TRPO's product equals ``sum_i m_i J_i^T (diag p_i - p_i p_i^T) J_i / sum_i m_i + d v``,
    with ``J_i`` the Jacobian of sample i's logits in the parameters, on every repeated call."""
    from torch.func import functional_call, jacrev

    from models.trpo import fisher_vector_product

    torch.manual_seed(0)
    net = torch.nn.Sequential(
        torch.nn.Linear(5, 4), torch.nn.Tanh(), torch.nn.Linear(4, 3)
    ).double()
    obs = torch.randn(7, 5, dtype=torch.float64)
    mask = torch.tensor([1, 1, 1, 0, 1, 1, 1], dtype=torch.float64)
    old_logits = net(obs).detach()
    fvp = fisher_vector_product(net, obs, old_logits, mask, damping=0.1)

    names = [n for n, _ in net.named_parameters()]
    shapes = [p.shape for p in net.parameters()]
    flat0 = torch.cat([p.detach().reshape(-1) for p in net.parameters()])

    def logits_of(flat):
        parts, offset = {}, 0
        for n, shape in zip(names, shapes, strict=True):
            k = shape.numel()
            parts[n] = flat[offset : offset + k].reshape(shape)
            offset += k
        return functional_call(net, parts, (obs,))

    jac = jacrev(logits_of)(flat0)  # (7, 3, P)
    p = torch.softmax(old_logits, dim=-1)
    fisher = (
        sum(
            mask[i] * jac[i].T @ (torch.diag(p[i]) - torch.outer(p[i], p[i])) @ jac[i]
            for i in range(7)
        )
        / mask.sum()
    )
    for _ in range(3):
        v = torch.randn(flat0.numel(), dtype=torch.float64)
        torch.testing.assert_close(fvp(v), fisher @ v + 0.1 * v)


def test_nstep_returns_bootstrap_a_truncated_episode_but_not_a_terminated_one():
    rewards = torch.tensor([[1.0, 1.0], [2.0, 2.0], [0.0, 0.0], [3.0, 3.0]])
    ended = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    truncated = torch.tensor([[0.0, 0.0], [0.0, 1.0], [0.0, 0.0], [0.0, 0.0]])
    next_values = torch.tensor([[9.0, 9.0], [8.0, 8.0], [7.0, 7.0], [6.0, 6.0]])
    bootstrap = torch.tensor([6.0, 6.0])
    r = nstep_returns(rewards, ended, bootstrap, 0.5, truncated, next_values)
    # env 0 dies at step 1: R_1 = 2, R_0 = 1 + 0.5 * 2 = 2.
    # env 1 is cut off at step 1: R_1 = 2 + 0.5 * V(s_2) = 2 + 0.5 * 8 = 6, R_0 = 1 + 3 = 4.
    # after the end both restart: R_3 = 3 + 0.5 * 6 = 6, R_2 = 0 + 0.5 * 6 = 3.
    torch.testing.assert_close(r[:, 0], torch.tensor([2.0, 2.0, 3.0, 6.0]))
    torch.testing.assert_close(r[:, 1], torch.tensor([4.0, 6.0, 3.0, 6.0]))


def test_a2c_batch_marks_a_frame_limit_as_truncation_and_bootstraps_from_its_last_obs():
    from collector.env import EnvConfig
    from models.a2c import A2CLearner, EnvRunner
    from models.configs import A2CConfig

    # 40 frames = 10 agent steps: the episode is cut off, the game is not over.
    runner = EnvRunner(EnvConfig(max_episode_frames=40), 1, torch.device("cpu"), seed=0)
    batch = runner.collect(lambda obs: torch.zeros(len(obs), 6), 14)
    runner.close()
    assert batch.truncated[:, 0].tolist() == [0.0] * 9 + [1.0] + [0.0] * 4
    assert batch.terminated.sum() == 0 and batch.valid[10, 0] == 0  # step 10 only resets
    learner = A2CLearner(A2CConfig(gamma=0.9), torch.device("cpu"))
    with torch.no_grad():
        values = learner.model(batch.obs.flatten(0, 1))[1].view(14, 1)
        bootstrap = learner.model(batch.last_obs)[1]
    next_values = torch.cat([values[1:], bootstrap[None]])
    r = nstep_returns(batch.rewards, batch.terminated, bootstrap, 0.9, batch.truncated, next_values)
    # the cut-off step's return is its reward plus the discounted value of the screen it left
    assert float(r[9, 0]) == pytest.approx(float(batch.rewards[9, 0] + 0.9 * values[10, 0]))
    assert float(values[10, 0]) != 0.0


def test_progress_never_runs_past_its_total_and_fit_says_when_it_rounds_up(capsys, monkeypatch):
    import models.common as common
    from models.loop import planned_updates

    now = [0.0]
    monkeypatch.setattr(common.time, "perf_counter", lambda: now[0])
    bar = common.Progress(2_000)
    now[0] += 5.0
    bar.update(2_160)
    line = capsys.readouterr().err
    assert "[" + "#" * 20 + "]" in line and "#" * 21 not in line
    assert "ETA 00:00" in line and "-" not in line.split("ETA")[1].split()[0]
    assert planned_updates(2_000, 240, "steps") == 9
    assert "rounds up to 2,160" in capsys.readouterr().err
    assert planned_updates(160, 80, "steps") == 2 and capsys.readouterr().err == ""


def test_env_difference_names_what_changes_the_agents_mdp():
    from collector.env import EnvConfig
    from collector.errors import InvadersError
    from models.policy import env_difference, require_env

    base = EnvConfig()
    assert env_difference(EnvConfig(decision_interval=1), base) == ""  # a person's latching only
    other = EnvConfig(max_episode_frames=400, repeat_action_probability=0.25)
    diff = env_difference(other, base)
    assert diff == "repeat_action_probability 0.25 (not 0.0), max_episode_frames 400 (not 108000)"
    with pytest.raises(InvadersError, match=r"another environment .*; pass --x to compare"):
        require_env("run", other, base, flag="--x")
    assert require_env("run", other, base, allow=True, flag="--x") == diff
