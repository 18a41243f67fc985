"""The c2st's 95% interval and p are calibrated under no difference (issue 31): a small, seeded
version of ``benchmarks/c2st_calibration.py``.

The pairs here are of synthetic episodes (:func:`toy_episode`), so that a pair costs
milliseconds to make: a ship that moves with the actions, drawn in the ship's rows as the game
draws it, and a block of aliens that thins over the episode. Each episode has its own habits
(how long it holds a key, which keys it prefers) and its own length, so clips of one episode are
alike and episodes differ: what made the old cluster bootstrap, which resamples the test clips
without refitting, too narrow. Both samples of a pair come from the same generator; the real
games' figures (full-length scripted players, recorded and through the rollout path) are the
benchmark's, in benchmarks/RESULTS.md ("A calibrated c2st (issue 31)").
"""

import numpy as np
import pytest

from analysis.c2st import (
    BEHAVIOUR_FEATURES,
    FEATURE_NAMES,
    C2STConfig,
    _balance,
    c2st_behaviour,
    classifier_two_sample_test,
    permutation_interval,
    phase_strata,
)
from collector.errors import InvadersError

from .conftest import load_benchmark


class ToyEpisode:
    def __init__(self, newest, actions):
        self.newest, self.actions = newest, actions


def toy_episode(rng: np.random.Generator, fire_bias: float = 0.0) -> ToyEpisode:
    """One synthetic episode (96-199 agent steps) with its own habits; ``fire_bias`` makes FIRE
    (action 1) that much likelier whenever a key is chosen anew (a planted difference)."""
    steps = int(rng.integers(96, 200))
    prefer = rng.dirichlet(np.ones(6))
    prefer = (1 - fire_bias) * prefer + fire_bias * np.eye(6)[1]
    renew = rng.random(steps) > rng.uniform(0.3, 0.9)  # else the key is held
    choice = rng.choice(6, size=steps, p=prefer)
    last_renewal = np.maximum.accumulate(np.where(renew, np.arange(steps), 0))
    actions = choice[last_renewal].astype(np.int64)
    move = np.select([np.isin(actions, (2, 4)), np.isin(actions, (3, 5))], [1, -1], 0)
    x = np.clip(40 + np.cumsum(move), 2, 80)
    newest = np.zeros((steps, 84, 84), np.uint8)
    t = np.arange(steps)
    newest[t, 75, x] = newest[t, 75, x + 1] = 200
    aliens = np.clip((40 * np.exp(-rng.uniform(0.002, 0.01) * t)).astype(int), 1, 40)
    lit = np.arange(84)[None, :] < (20 + aliens)[:, None]
    lit[:, :20] = False
    newest[:, 20:30:2, :] = np.where(lit[:, None, :], 255, 0).astype(np.uint8)
    return ToyEpisode(newest, actions)


PAIRS, EPISODES = 16, 5
CONFIG = C2STConfig(permutations=39, folds=2)  # 39: the 95% interval's tails are single draws


def null_pairs():
    for i in range(PAIRS):
        rng = np.random.default_rng([31, i])
        yield (
            [toy_episode(rng) for _ in range(EPISODES)],
            [toy_episode(rng) for _ in range(EPISODES)],
        )


def test_under_no_difference_the_interval_holds_one_half_and_p_is_rarely_small():
    new_holds, old_holds, small_p = [], [], []
    for a, b in null_pairs():
        r = classifier_two_sample_test(a, b, config=CONFIG)
        # the interval before issue 31: the cluster bootstrap of the same observed fit
        old = classifier_two_sample_test(a, b, config=C2STConfig(permutations=0, folds=2))
        assert old.accuracy == r.accuracy
        new_holds.append(r.accuracy_low <= 0.5 <= r.accuracy_high)
        old_holds.append(old.accuracy_low <= 0.5 <= old.accuracy_high)
        small_p.append(r.p <= 0.05)
    # nominal: >= 95% and 5%; measured on these 16 pairs: 1.0, 0.0 and the old 0.81
    assert np.mean(new_holds) >= 0.9 and np.mean(small_p) <= 0.1, (new_holds, small_p)
    assert np.mean(old_holds) < 0.85, old_holds  # what issue 31 found (0.80 on real games)


def test_a_planted_difference_is_found_and_its_interval_excludes_one_half():
    rng = np.random.default_rng([31, 1000])
    a = [toy_episode(rng) for _ in range(6)]
    b = [toy_episode(rng, fire_bias=1.0) for _ in range(6)]  # B fires whenever it presses anew
    r = classifier_two_sample_test(a, b, config=CONFIG)
    assert r.p == 1 / 40 and 0.5 < r.accuracy_low < r.accuracy <= r.accuracy_high, r
    behaviour = c2st_behaviour(a, b, config=CONFIG)  # FIRE is an action: still seen
    assert behaviour.p == 1 / 40 and behaviour.accuracy_low > 0.5, behaviour


def test_the_permutation_interval_worked_values():
    null = np.linspace(0.3, 0.7, 100)  # sorted: the 2nd is 0.30404, the 2nd largest 0.69596
    low, high = permutation_interval(0.8, null)
    assert low == pytest.approx(0.8 - (null[98] - 0.5)) and high == pytest.approx(
        0.8 + (0.5 - null[1])
    )
    assert permutation_interval(1.0, null)[1] == 1.0 and permutation_interval(0.0, null)[0] == 0.0
    assert permutation_interval(0.5, np.array([0.4, 0.6, 0.5])) == pytest.approx((0.4, 0.6))


def test_phase_strata_are_pooled_tertiles_of_aliens_lit_and_step():
    x = np.zeros((9, 94))
    aliens = FEATURE_NAMES.index("aliens_lit")
    x[:, aliens] = [0.1, 0.1, 0.1, 0.2, 0.2, 0.2, 0.3, 0.3, 0.3]
    step = np.array([10, 20, 30, 10, 20, 30, 10, 20, 30])
    np.testing.assert_array_equal(phase_strata(x, step), [0, 1, 2, 3, 4, 5, 6, 7, 8])
    np.testing.assert_array_equal(phase_strata(x, step, bins=1), np.zeros(9))
    with pytest.raises(InvadersError, match="phase bins must be a whole number >= 1"):
        phase_strata(x, step, bins=0)


def test_matching_keeps_as_many_clips_of_each_sample_per_phase():
    label = np.array([0, 0, 0, 1, 0, 1, 1, 1, 1])
    strata = np.array([0, 0, 0, 0, 1, 1, 1, 1, 2])
    kept = _balance(label, strata, np.random.default_rng(0))
    # cell 0: 3 A, 1 B -> 1 each; cell 1: 1 A, 3 B -> 1 each; cell 2: B only -> none
    assert len(kept) == 4 and set(kept) >= {3, 4}
    for cell in (0, 1):
        assert np.bincount(label[kept][strata[kept] == cell], minlength=2).tolist() == [1, 1]


def test_the_behaviour_test_sees_no_screen_and_refuses_samples_of_other_phases():
    assert len(BEHAVIOUR_FEATURES) == 54 and not any(
        n.startswith(("screen_", "aliens_", "shields_")) for n in BEHAVIOUR_FEATURES
    )
    rng = np.random.default_rng([31, 2000])
    a = [toy_episode(rng) for _ in range(5)]
    # B: the same games with no aliens left; with 2 bins the pooled median parts them
    b = []
    for e in a:
        empty = e.newest.copy()
        empty[:, 10:62] = 0
        b.append(ToyEpisode(empty, e.actions))
    with pytest.raises(InvadersError, match=r"after matching clips of like game phase.* A keeps 0"):
        c2st_behaviour(a, b, config=CONFIG, phase_bins=2)
    assert c2st_behaviour(a, b, config=CONFIG).clips > 0  # tertiles: the middle one is shared


@pytest.mark.slow
def test_the_calibration_benchmark_runs_on_real_games(tmp_path):
    """The benchmark end to end on one null pair of full-length games (one recorded block, one
    through the rollout path) and no power draws."""
    bench = load_benchmark("c2st_calibration")
    import sys

    argv = sys.argv
    sys.argv = ["c2st_calibration", "--pairs", "1", "--draws", "0", "--sizes", "10",
                "--cache", str(tmp_path)]  # fmt: skip
    try:
        bench.main()
    finally:
        sys.argv = argv
    rows = bench.read_results(tmp_path / "results.jsonl")
    assert {r["test"] for r in rows} == {"full", "behaviour"} and all(r["size"] == 10 for r in rows)
    assert sorted(p.name for p in (tmp_path / "episodes").iterdir()) == [
        "eps0.10-b00-recorded", "eps0.10-b01-rollout",
    ]  # fmt: skip
