"""Eq. 5.1, the hybrid policy: one formula (`hybrid_distribution`) on one pair of inputs
(`HybridPolicy.parts`, float64), whoever asks: playing, a sweep's batch, the sweep's likelihoods,
the diagnostics."""

import math

import numpy as np
import pytest
import torch

from models.discriminator import reward_scale
from models.networks import ActorCritic, Discriminator
from models.policy import (
    HybridPolicy,
    NetworkPolicy,
    batched_probabilities,
    hybrid_distribution,
    hybrid_log_likelihood,
    hybrid_reward,
)

# pi(.|s) and r(s, .) chosen so that lam * pi + r is exact in binary: with lam = 2,
# w = (1, 1.5, 2.25, 0.25, 0.5, 0.25), sum_j w_j = 5.75.
PI = [0.5, 0.25, 0.125, 0.125, 0.0, 0.0]
R = [0.0, 1.0, 2.0, 0.0, 0.5, 0.25]
BY_HAND = [1 / 5.75, 1.5 / 5.75, 2.25 / 5.75, 0.25 / 5.75, 0.5 / 5.75, 0.25 / 5.75]


def test_eq_5_1_on_worked_values():
    # r = -ln(1 - D): the logit ln(e^k - 1) is D = 1 - e^-k, whose r is k
    # (and r = 0 is a logit of -50: r = e^-50)
    logits = [math.log(math.expm1(k)) if k else -50.0 for k in R]
    r = hybrid_reward(torch.tensor([logits], dtype=torch.float64))
    torch.testing.assert_close(r, torch.tensor([R], dtype=torch.float64), rtol=0, atol=1e-15)
    pi = torch.tensor([PI], dtype=torch.float64)
    got = hybrid_distribution(pi, torch.tensor([R], dtype=torch.float64), 2.0)
    assert got.dtype == torch.float64
    np.testing.assert_allclose(got[0].numpy(), BY_HAND, rtol=1e-15)
    # the same formula on numpy arrays (the sweep's likelihoods), and its log at the actions
    np.testing.assert_allclose(hybrid_distribution(np.array([PI]), np.array([R]), 2.0)[0], BY_HAND)
    ll = hybrid_log_likelihood(np.array([PI, PI]), np.array([R, R]), np.array([2, 4]), 2.0)
    np.testing.assert_allclose(ll, [math.log(2.25 / 5.75), math.log(0.5 / 5.75)], rtol=1e-15)
    # lambda = 0: D's preference alone, r / sum r; lambda -> infinity: pi
    np.testing.assert_allclose(
        hybrid_distribution(np.array(PI), np.array(R), 0.0), np.array(R) / 3.75
    )
    np.testing.assert_allclose(hybrid_distribution(np.array(PI), np.array(R), 1e12), PI, atol=1e-11)


@pytest.fixture(scope="module")
def networks():
    torch.manual_seed(3)
    policy = NetworkPolicy(ActorCritic(), "a2c")
    disc = Discriminator()
    with torch.no_grad():
        disc.head[-1].weight.mul_(60.0)  # D from near 0 to near 1: r spans orders of magnitude
    obs = np.random.default_rng(4).integers(0, 256, (7, 4, 84, 84), dtype=np.uint8)
    return policy, disc.eval(), obs


@pytest.mark.parametrize("lam", [0.0, 0.37, 1.0])
def test_the_hybrid_plays_eq_5_1_of_its_parts(networks, lam):
    policy, disc, obs = networks
    hybrid = HybridPolicy(policy, disc, lam)
    pi, r = hybrid.parts(obs)
    assert pi.dtype == r.dtype == torch.float64 and pi.shape == r.shape == (7, 6)
    # pi is the policy's own distribution (widened); r is -ln(1 - D) from D's logits in float64
    np.testing.assert_array_equal(pi.numpy(), policy.probabilities(obs))
    with torch.no_grad():
        logits = disc.all_actions(torch.from_numpy(obs)).double()
    torch.testing.assert_close(r, torch.log1p(torch.exp(logits)), rtol=1e-12, atol=0)
    expected = hybrid_distribution(pi, r, lam).numpy()
    np.testing.assert_array_equal(hybrid.probabilities(obs), expected)  # bit for bit
    # a sweep's batch: one forward pass over its rows' observations, each row's slice mixed
    # at its own lambda
    both = batched_probabilities([HybridPolicy(policy, disc, 5.0), hybrid], [obs[:2], obs])
    pi2, r2 = hybrid.parts(np.concatenate([obs[:2], obs]))
    np.testing.assert_array_equal(both[0], hybrid_distribution(pi2[:2], r2[:2], 5.0).numpy())
    np.testing.assert_array_equal(both[1], hybrid_distribution(pi2[2:], r2[2:], lam).numpy())
    np.testing.assert_allclose(  # the sweep's shortcut (numpy, where torch divided: an ulp)
        hybrid.log_likelihood(obs, np.arange(7) % 6),
        hybrid_log_likelihood(pi.numpy(), r.numpy(), np.arange(7) % 6, lam),
        rtol=1e-14,
    )
    tv = 0.5 * np.abs(expected - pi.numpy()).sum(-1).mean()
    assert reward_scale(policy, disc, obs, lam)["tv_from_pi"] == pytest.approx(tv, rel=1e-12)
