"""Chapter 4 statistics against values worked out by hand."""

import math

import numpy as np
import pytest

from analysis.statistics import (
    INTERVAL_KEYS,
    EpisodeSummary,
    action_counts,
    action_kl,
    action_pair_counts,
    action_pair_kl,
    bootstrap_intervals,
    discriminator_reward_score,
    distribution_score,
    kl_divergence,
    length_score,
    log_policy_likelihood,
    moments,
    permutation_pvalues,
    reward_score,
    summarise,
)
from collector.recording import Recording


def ep(actions, score=0.0, shaped=0.0):
    a = np.array(actions, dtype=np.int64)
    return EpisodeSummary(score, shaped, len(a), a)


def test_distribution_score_worked_values():
    target = [10, 20, 30]  # mean 20, population std sqrt(200/3), variance 200/3
    std = math.sqrt(200 / 3)
    assert distribution_score([20, 20], target) == 0.0  # every episode at the target mean
    assert distribution_score([30, 10, 25], target) == pytest.approx((10 + 10 + 5) / 3 / std)
    assert distribution_score([30], target, "printed") == pytest.approx(10 / (200 / 3))
    assert distribution_score(target, target) == pytest.approx((10 + 0 + 10) / 3 / std)
    with pytest.raises(ValueError):
        distribution_score([1], target, "variance?")


def test_reward_and_length_scores_use_the_right_fields():
    target = [ep([0] * 10, score=100, shaped=5), ep([0] * 30, score=300, shaped=-5)]
    cand = [ep([0] * 20, score=200, shaped=0)]
    assert reward_score(cand, target) == 0.0
    assert reward_score(cand, target, shaped=True) == 0.0
    assert length_score(cand, target) == 0.0
    assert length_score([ep([0] * 40)], target) == pytest.approx(20 / 10)


def test_identical_action_data_gives_zero_kl():
    eps = [ep([0, 1, 1, 2, 3]), ep([4, 5, 5, 0])]
    assert action_kl(eps, eps) == 0.0
    assert action_pair_kl(eps, eps) == 0.0


def test_kl_on_a_known_shift_and_the_smoothing():
    # without smoothing: p = (1/2, 1/2), q = (1/4, 3/4): KL = 1/2 ln 2 + 1/2 ln(2/3)
    assert kl_divergence([1, 1], [1, 3], smoothing=0) == pytest.approx(
        0.5 * math.log(2) + 0.5 * math.log(2 / 3)
    )
    # an action the candidate never takes: infinite without smoothing, finite with it
    p, q = [5, 5], [10, 0]
    with np.errstate(divide="ignore"):
        assert kl_divergence(p, q, smoothing=0) == math.inf
    smoothed = kl_divergence(p, q)  # counts become (5.5, 5.5) and (10.5, 0.5)
    assert smoothed == pytest.approx(
        0.5 * math.log(0.5 / (10.5 / 11)) + 0.5 * math.log(0.5 / (0.5 / 11))
    )


def test_action_pairs_stay_within_episodes():
    eps = [ep([0, 1, 1]), ep([2, 0])]
    pairs = action_pair_counts(eps)
    assert pairs.sum() == 3 and pairs[0, 1] == 1 and pairs[1, 1] == 1 and pairs[2, 0] == 1
    assert pairs[1, 2] == 0  # no pair across the episode boundary
    np.testing.assert_array_equal(action_counts(eps), [2, 2, 1, 0, 0, 0])


def test_episode_mean_statistics():
    per_episode = [np.array([1.0, 3.0]), np.array([10.0])]  # means 2 and 10
    assert discriminator_reward_score(per_episode) == 6.0
    assert log_policy_likelihood([np.log([0.5, 0.5]), np.log([0.25])]) == pytest.approx(
        (math.log(0.5) + math.log(0.25)) / 2
    )
    m = moments([ep([0] * 2, score=10, shaped=1), ep([0] * 4, score=30, shaped=3)])
    assert (m["score_mean"], m["score_std"], m["length_mean"], m["shaped_score_std"]) == (
        20.0,
        10.0,
        3.0,
        1.0,
    )


def test_summaries_of_a_real_recording():
    with Recording("recordings/sample/scripted_shield_shoot_eps0.05.h5") as rec:
        s = [summarise(e) for e in rec]
        assert [x.length for x in s] == [e.agent_steps for e in rec]
        assert [x.score for x in s] == [e.score for e in rec]
    assert action_kl(s, s) == 0.0 and reward_score(s[:1], s) > 0


# -- intervals and tests ------------------------------------------------------------------------
def test_a_bootstrap_interval_covers_the_mean_about_95_percent_of_the_time():
    """Episodes whose shaped scores are drawn from a known distribution (normal, mean 5, sd 3):
    over 300 seeded repeats the 95% interval of the mean episode score holds 5 about 95% of
    the time (binomial sd 1.3%; the percentile bootstrap runs a little under for n = 40)."""
    rng = np.random.default_rng(0)
    target = [ep([0, 1, 2], score=0, shaped=s) for s in rng.normal(5, 3, 40)]
    covered = 0
    for repeat in range(300):
        scores = rng.normal(5, 3, 40)
        cand = [ep([0, 1], score=float(s), shaped=float(s)) for s in scores]
        low, high = bootstrap_intervals(cand, target, resamples=500, seed=repeat)["episode_score"]
        covered += low <= 5 <= high
    assert 0.90 <= covered / 300 <= 0.985


def test_bootstrap_intervals_are_seeded_and_hold_the_value():
    eps = [ep([0, 1, 1, 2], score=10 * i, shaped=i) for i in range(8)]
    other = [ep([3, 3, 4, 5], score=5 * i, shaped=i / 2) for i in range(6)]
    loglik = [np.log([0.5, 0.25]), np.log([0.1])]
    a = bootstrap_intervals(other, eps, loglik=loglik, resamples=300, seed=4)
    assert a == bootstrap_intervals(other, eps, loglik=loglik, resamples=300, seed=4)
    assert set(a) == {k for k in INTERVAL_KEYS if k != "discriminator_reward"}
    values = {
        "episode_score": moments(other)["shaped_score_mean"],
        "raw_score_mean": moments(other)["score_mean"],
        "length_mean": 4.0,
        "action_pair_kl": action_pair_kl(other, eps),
        "reward_score": reward_score(other, eps, shaped=True),
        "policy_likelihood": log_policy_likelihood(loglik),
    }
    for key, value in values.items():
        low, high = a[key]
        assert low <= value <= high, key
    # the mean of two per-episode means cannot leave the range of those means
    means = sorted(float(np.mean(x)) for x in loglik)
    assert means[0] - 1e-12 <= a["policy_likelihood"][0] <= a["policy_likelihood"][1] <= means[1]


def test_the_permutation_test_on_worked_values():
    """Candidate shaped scores {10, 11} against target {0, 1}: of the 6 equally likely splits
    of the 4 episodes, 2 (the observed and its mirror) give |difference of means| >= 10, so the
    exact p is 1/3; the Monte Carlo p is within its binomial noise of that."""
    cand = [ep([0, 0], shaped=10), ep([0, 0], shaped=11)]
    target = [ep([0, 0], shaped=0), ep([0, 0], shaped=1)]
    p = permutation_pvalues(cand, target, permutations=4000, seed=1)
    assert p["score_p"] == pytest.approx(1 / 3, abs=0.03)
    assert p["length_p"] == 1.0  # equal lengths: every shuffle ties
    assert p["action_pair_p"] == 1.0  # the same actions
    # different action pairs: 3 of 3 + 3 episodes, 20 splits, 2 as extreme as observed
    a = [ep([1, 1, 1, 1]) for _ in range(3)]
    b = [ep([2, 3, 2, 3]) for _ in range(3)]
    assert permutation_pvalues(a, b, permutations=4000, seed=2)["action_pair_p"] == pytest.approx(
        2 / 20, abs=0.02
    )
