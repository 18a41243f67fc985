"""The classifier two-sample test (analysis/c2st.py) on real scripted recordings: it cannot tell
two halves of one player apart, it tells a scripted player from random play, and it finds a
planted small difference (epsilon 0.05 against 0.2); plus its parts on worked values."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from analysis.c2st import (
    FEATURE_NAMES,
    C2STConfig,
    _deal_folds,
    c2st_behaviour,
    classifier_two_sample_test,
    clip_ends,
    clip_features,
    fit_logistic,
    players_of,
    ship_x,
)
from collector.errors import InvadersError
from collector.scripted import record_scripted
from models.data import RecordingDataset

from .conftest import SHORT


def scripted_episodes(folder, policy, epsilon, episodes, seed):
    """``episodes`` short recorded episodes of a scripted player, as the dataset gives them.
    Sticky actions are off, so the game does not depend on the seed: the episodes differ by
    their epsilon-noise streams (the recorder's ``default_rng([seed, i])``)."""
    path = folder / f"{policy}-{epsilon}-{seed}.h5"
    record_scripted(
        policy, str(path), episodes=episodes, epsilon=epsilon, seed=seed, config=SHORT,
        store_frames=False,
    )  # fmt: skip
    return RecordingDataset(path, val_fraction=0.0, cache_dir=folder / "cache")


@pytest.fixture(scope="module")
def played(tmp_path_factory):
    folder = tmp_path_factory.mktemp("c2st")
    return {
        "eps05": scripted_episodes(folder, "shield_shoot", 0.05, 10, 100),
        "eps20": scripted_episodes(folder, "shield_shoot", 0.2, 6, 200),
        "random": scripted_episodes(folder, "random", 0.0, 5, 300),
    }


def test_scripted_episodes_differ_by_their_noise_streams(played):
    for data in played.values():
        episodes = data.all.episodes
        assert len({e.actions.tobytes() for e in episodes}) == len(episodes)


def test_two_halves_of_one_player_cannot_be_told_apart(played):
    episodes = played["eps05"].all.episodes
    r = classifier_two_sample_test(episodes[:5], episodes[5:])
    assert r.accuracy_low <= 0.5 <= r.accuracy_high and r.p > 0.05, r
    assert r.episodes == 10 and r.groups == 10 and r.folds == 5 and r.clips == 50


def test_a_scripted_player_is_told_from_random_play(played):
    r = classifier_two_sample_test(
        played["eps05"].all.episodes[:5], played["random"].all.episodes, names=("ss", "random")
    )
    assert r.accuracy >= 0.9 and r.p == 1 / (1 + r.permutations), r  # no relabelling does as well
    # the interval takes the null's spread (50 clips: wide), which is too wide near 1.0
    assert 0.6 < r.accuracy_low < r.accuracy and r.accuracy_high == 1.0, r


def test_a_planted_small_difference_is_detected(played):
    # Measured: 5 episodes (25 clips) a side already give p at its floor (benchmarks/RESULTS.md)
    a, b = played["eps05"].all.episodes, played["eps20"].all.episodes
    r = classifier_two_sample_test(a, b, config=C2STConfig(permutations=39))
    assert r.p < 0.05 and r.accuracy_low > 0.5, r
    assert r.clips == 2 * 5 * len(b)  # 175 steps: 5 clips of 32 each; A subsampled to B's 30


def test_the_behaviour_only_test_finds_the_planted_difference_and_not_halves(played):
    a, b = played["eps05"].all.episodes, played["eps20"].all.episodes
    cfg = C2STConfig(permutations=39)
    r = c2st_behaviour(a, b, config=cfg)
    assert r.p < 0.05 and r.accuracy_low > 0.5 and r.clips <= 2 * 5 * len(b), r
    same = c2st_behaviour(a[:5], a[5:], config=cfg)
    assert same.accuracy_low <= 0.5 <= same.accuracy_high and same.p > 0.05, same


def test_the_test_is_seeded_and_deterministic(played):
    a, b = played["eps05"].all.episodes, played["eps20"].all.episodes
    cfg = C2STConfig(permutations=5, seed=3)
    one, two = (classifier_two_sample_test(a, b, config=cfg) for _ in range(2))
    assert replace(one, seconds=0) == replace(two, seconds=0)
    other = classifier_two_sample_test(a, b, config=replace(cfg, seed=4))
    assert replace(other, seconds=0) != replace(one, seconds=0)


def test_groups_keep_a_players_episodes_in_one_fold_and_one_sample(played):
    a = played["eps05"].all.episodes
    b = played["eps20"].all.episodes
    # five "players" of two episodes each: five groups, enough for five folds
    r = classifier_two_sample_test(a, b, groups_a=[f"P{i // 2}" for i in range(10)])
    assert r.groups == 5 + 6 and r.episodes == 16
    with pytest.raises(InvadersError, match="the group 'P0' is in both samples"):
        classifier_two_sample_test(a, b, groups_a=["P0"] * 10, groups_b=["P0"] * len(b))
    with pytest.raises(InvadersError, match="needs, in each sample, 5 players"):
        classifier_two_sample_test(a, b, groups_a=[f"P{i // 5}" for i in range(10)])
    assert players_of(played["eps05"]) == ["shield_shoot"] * 10


def test_too_few_episodes_or_clips_is_one_clear_sentence(played):
    a, b = played["eps05"].all.episodes, played["eps20"].all.episodes
    with pytest.raises(
        InvadersError, match=r"needs, in each sample, 5 episodes .* B has 4 with 20 clips"
    ):
        classifier_two_sample_test(a, b[:4])
    with pytest.raises(InvadersError, match=r"at least 200 agent steps .* A has 0 with 0 clips"):
        classifier_two_sample_test(a, b, config=C2STConfig(clip_steps=200))
    with pytest.raises(InvadersError, match="10 episodes but 3 group labels"):
        classifier_two_sample_test(a, b, groups_a=["x"] * 3)
    with pytest.raises(InvadersError, match="the c2st's folds must be at least 2, not 1"):
        C2STConfig(folds=1)


class Episode:
    def __init__(self, newest, actions):
        self.newest, self.actions = newest, np.asarray(actions)


def test_clip_features_worked_values():
    frames = np.zeros((4, 84, 84), np.uint8)
    frames[0, 75, 40:43] = 200  # ship at columns 40-42: x 41
    frames[1, 76, 44:48] = 200  # 44-47: x 45.5
    frames[2, 74, 44:48] = 200
    # frame 3: no ship (hit)
    frames[3, 20, 10] = frames[3, 30, 70] = 255  # two aliens at columns 10 and 70
    np.testing.assert_array_equal(ship_x(frames), [41.0, 45.5, 45.5, np.nan])
    f = dict(
        zip(FEATURE_NAMES, clip_features(Episode(frames, [1, 1, 2, 1]), [3], 4)[0], strict=True)
    )
    assert f["action_FIRE"] == 0.75 and f["action_RIGHT"] == 0.25 and f["action_NOOP"] == 0
    assert (
        f["pair_FIRE_FIRE"] == f["pair_FIRE_RIGHT"] == f["pair_RIGHT_FIRE"] == pytest.approx(1 / 3)
    )
    assert f["action_changes"] == pytest.approx(2 / 3)
    assert f["ship_absent"] == 0.25
    seen = np.array([41, 45.5, 45.5]) / 84
    assert f["ship_x_mean"] == pytest.approx(seen.mean())
    assert f["ship_speed"] == pytest.approx(4.5 / 84 / 2) and f["ship_moving"] == 0.5
    # 41 / 84 lies in [2/6, 3/6), 45.5 / 84 in [3/6, 4/6)
    assert f["ship_x_bin2"] == pytest.approx(1 / 3) and f["ship_x_bin3"] == pytest.approx(2 / 3)
    assert f["aliens_left"] == pytest.approx(10 / 84) and f["aliens_right"] == pytest.approx(
        70 / 84
    )
    assert f["aliens_lit"] == pytest.approx(2 / (52 * 84))
    assert f["screen_1_0"] == pytest.approx(255 / 255 / 196)  # one lit pixel in a 14x14 block
    with pytest.raises(InvadersError, match="runs past its episode"):
        clip_features(Episode(frames, [1, 1, 2, 1]), [2], 4)


def test_clip_ends_are_non_overlapping_and_capped():
    rng = np.random.default_rng(0)
    np.testing.assert_array_equal(clip_ends(100, 32, 10, rng), [31, 63, 95])
    assert len(clip_ends(31, 32, 10, rng)) == 0
    capped = clip_ends(32 * 20, 32, 4, rng)
    assert len(capped) == 4 and np.all(np.diff(capped) > 0) and np.all((capped + 1) % 32 == 0)


def test_folds_deal_largest_groups_first_to_the_lightest_fold():
    sizes = np.array([5, 3, 3, 2, 1])
    fold = _deal_folds(sizes, 2, np.random.default_rng(0))
    assert fold[0] == fold[3] and fold[1] == fold[2] == fold[4] != fold[0]
    assert sorted(np.bincount(fold, weights=sizes)) == [7, 7]


def test_logistic_regression_is_at_its_regularised_optimum():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(300, 4))
    y = (x[:, 0] + 0.5 * rng.normal(size=300) > 0.3).astype(np.float64)
    w = fit_logistic(torch.from_numpy(x), torch.from_numpy(y), l2=2.0).numpy()
    xb = np.hstack([x, np.ones((300, 1))])
    p = 1 / (1 + np.exp(-(xb @ w)))
    c = np.where(y > 0, 300 / (2 * y.sum()), 300 / (2 * (300 - y.sum())))
    grad = xb.T @ (c * (p - y)) + 2.0 * np.r_[w[:-1], 0.0]  # the bias is not penalised
    np.testing.assert_allclose(grad, 0, atol=1e-8)
    assert w[0] > 1 and abs(w[1]) < 0.5


@pytest.mark.slow
def test_validation_cases_with_more_episodes(tmp_path):
    """The same three cases with 20 episodes a side and 99 permutations."""
    same = scripted_episodes(tmp_path, "shield_shoot", 0.1, 40, 0).all.episodes
    r = classifier_two_sample_test(same[:20], same[20:], config=C2STConfig(permutations=99))
    assert r.accuracy_low <= 0.5 <= r.accuracy_high and r.p > 0.05, r
    noisy = scripted_episodes(tmp_path, "shield_shoot", 0.2, 20, 200).all.episodes
    quiet = scripted_episodes(tmp_path, "shield_shoot", 0.05, 20, 100).all.episodes
    r = classifier_two_sample_test(quiet, noisy, config=C2STConfig(permutations=99))
    assert r.p == 0.01 and r.accuracy_low > 0.75, r
    rand = scripted_episodes(tmp_path, "random", 0.0, 20, 300).all.episodes
    r = classifier_two_sample_test(same[:20], rand, config=C2STConfig(permutations=99))
    # 1.0, [0.865, 1.0]: the interval takes the null's spread, wider than needed near 1.0
    assert r.accuracy >= 0.95 and r.accuracy_low > 0.8 and r.p == 0.01, r
