"""``invaders evaluate --matched N:K`` (issue 37): continuations from people's recorded moments
against the people's own next K steps (analysis.matched)."""

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest

from analysis import statistics as st
from analysis.c2st import C2STConfig
from analysis.matched import (
    MatchedStarts,
    Window,
    human_twin,
    matched_statistics,
    overlap_groups,
    paired_c2st,
    play_matched,
    views_of,
)
from analysis.rollout import ScriptedAgent
from analysis.table import COLUMNS, MATCHED_COLUMNS, csv_header
from analysis.takeover import play_continuations
from collector.recording import Recording
from collector.scripted import record_scripted
from collector.takeover import StartMoment
from invaders.cli import main
from models.data import RecordingDataset
from models.policy import Policy

from .conftest import SHORT

K = 32  # one 32-step clip per window, the c2st's clip length
SCRIPTED_SEED = 7  # the session recording's: record_scripted("shield_shoot", seed=7, ...)


@pytest.fixture(scope="module")
def people(recording_path, tmp_path_factory):
    """A copy of the session-wide shield_shoot recording (epsilon 0.1, seed 7): the people."""
    folder = tmp_path_factory.mktemp("matched") / "people"
    folder.mkdir()
    shutil.copy(recording_path, folder / "shield_shoot.h5")
    return folder / "shield_shoot.h5"


def _starts(source, n, seed=0):
    views = views_of(RecordingDataset(source.parent, val_fraction=0.0).all)
    return MatchedStarts.draw([source], n, K, seed, views=views)


def _own_noise(_c, moment):
    """The recording's own noise stream of the start's episode: ``record_scripted`` gives
    episode ``i`` of a recording made with ``seed`` the stream ``default_rng([seed, i])`` (its
    game seed is ``seed + i``); the player watches the person's steps up to the start with it
    (analysis.takeover._actor), so it continues from the stream's position there."""
    return np.random.default_rng([SCRIPTED_SEED, moment.episode])


def _agent():
    return ScriptedAgent("shield_shoot", 0.1, env_config=SHORT)


def test_a_scripted_players_continuations_with_its_own_noise_are_its_next_k_steps(people, tmp_path):
    starts = _starts(people, 5)  # one per fold of the c2st
    path = tmp_path / "same-takeover.h5"
    windows = play_matched(_agent(), starts, path, SHORT, streams=_own_noise)
    for w, p in zip(windows, starts.people, strict=True):
        assert np.array_equal(w.actions, p.actions) and len(w.actions) == K
        assert (w.score, w.lives_lost) == (p.score, p.lives_lost)
        assert np.array_equal(w.newest, p.newest)  # the frames the clips are cut from
    with Recording(path) as cont, Recording(people) as rec:
        for ep, m in zip(cont, starts.moments, strict=True):
            orig, f = rec.episode(m.episode), m.frame
            for column in ("actions", "rewards", "lives"):
                assert np.array_equal(getattr(ep, column), getattr(orig, column)[f : f + 4 * K])
    result = matched_statistics(
        windows, starts.people, resamples=100, c2st=C2STConfig(permutations=10)
    )
    assert result.values["matched_action_kl"] == 0 and result.values["matched_pair_kl"] == 0
    # a start's two identical clips are in one fold, so exactly one of them is called right
    assert result.values["c2st_matched_accuracy"] == 0.5
    # a finished file of exactly these continuations is kept (a resumed evaluation)
    before = path.stat().st_mtime_ns
    again = play_matched(_agent(), starts, path, SHORT, streams=_own_noise)
    assert path.stat().st_mtime_ns == before
    assert [w.actions.tolist() for w in again] == [w.actions.tolist() for w in windows]
    assert all(np.array_equal(a.newest, b.newest) for a, b in zip(again, windows, strict=True))


@pytest.mark.slow
def test_other_noise_seeds_give_a_matched_c2st_interval_containing_one_half(tmp_path):
    """The recording's own next steps against the same player's continuations with other noise
    (each continuation ``c`` its stream ``default_rng([0, c])``): the null. The starts' windows
    share no step here; where they do, the person's windows hold the same recorded steps, and
    folds by start alone let the classifier learn that one realisation (measured: 0.66, p 0.01,
    on 60 starts in two 175-step episodes), which :func:`overlap_groups` prevents."""
    config = dataclasses.replace(SHORT, max_episode_frames=2400)
    source = tmp_path / "people" / "shield_shoot.h5"
    source.parent.mkdir()
    record_scripted(
        "shield_shoot", str(source), episodes=4, epsilon=0.1, seed=SCRIPTED_SEED, config=config,
        store_frames=False,
    )  # fmt: skip
    starts = _starts(source, 40, seed=3)
    groups = starts.groups()
    agent = ScriptedAgent("shield_shoot", 0.1, env_config=config)
    own = play_matched(agent, starts, tmp_path / "own-takeover.h5", config, streams=_own_noise)
    pairs = zip(own, starts.people, strict=True)
    assert all(np.array_equal(a.actions, p.actions) for a, p in pairs)
    other = play_matched(agent, starts, tmp_path / "other-takeover.h5", config)
    assert any(not np.array_equal(a.actions, b.actions) for a, b in zip(own, other, strict=True))
    test = paired_c2st(own, other, groups=groups, config=C2STConfig(seed=1))
    assert test.episodes == 40 and test.groups == len(set(groups)) >= 20
    assert test.accuracy_low <= 0.5 <= test.accuracy_high, test


def _window(actions, score=0, lives_lost=0):
    return Window(np.array(actions, dtype=np.int64), score, lives_lost)


def test_matched_statistics_of_a_hand_made_case():
    people = [_window([0, 0, 1, 1], 10, 0), _window([2, 2, 2, 2], 0, 0)]
    row = [_window([0, 1, 1, 1], 5, 1), _window([2, 2, 3, 3], 30, 0)]
    lines = []
    result = matched_statistics(
        row, people, loglik=[np.log([0.5] * 4), np.log([0.25] * 4)], resamples=200,
        c2st=C2STConfig(), report=lines.append, name="row",
    )  # fmt: skip
    v = result.values
    # actions, smoothed by 0.5 a cell: people 2.5 2.5 4.5 .5 .5 .5, row 1.5 3.5 2.5 2.5 .5 .5
    p = np.array([2.5, 2.5, 4.5, 0.5, 0.5, 0.5]) / 11
    q = np.array([1.5, 3.5, 2.5, 2.5, 0.5, 0.5]) / 11
    assert v["matched_action_kl"] == pytest.approx(float(np.sum(p * np.log(p / q))))
    # pairs (within a window only): people 00 01 11 22 22 22, row 01 11 11 22 23 33
    pc, qc = np.full(36, 0.5), np.full(36, 0.5)
    for a, b in [(0, 0), (0, 1), (1, 1), (2, 2), (2, 2), (2, 2)]:
        pc[6 * a + b] += 1
    for a, b in [(0, 1), (1, 1), (1, 1), (2, 2), (2, 3), (3, 3)]:
        qc[6 * a + b] += 1
    pc, qc = pc / pc.sum(), qc / qc.sum()
    assert v["matched_pair_kl"] == pytest.approx(float(np.sum(pc * np.log(pc / qc))))
    assert v["matched_lives_lost"] == 0.5 and v["matched_score"] == 17.5
    assert v["matched_likelihood"] == pytest.approx((np.log(0.5) + np.log(0.25)) / 2)
    low, high = result.intervals["matched_lives_lost"]
    assert 0 <= low <= 0.5 <= high <= 1
    # windows of 4 steps hold no 32-step clip: no c2st, and one sentence why
    assert v["c2st_matched_accuracy"] is None and len(lines) == 1
    assert "matched c2st needs 5 groups of starts" in lines[0] and "\n" not in lines[0]
    assert st.action_kl(people, people) == 0  # the estimator the columns share with action_kl


def _moments(steps, episode=0):
    return [StartMoment(Path("p.h5"), "", episode, 0, s, 4 * s, 0) for s in steps]


def test_starts_whose_windows_share_a_step_are_one_fold_group():
    # windows of 4 steps: 10-13 and 13-16 share step 13; 17 is apart; another episode is apart
    moments = _moments([10, 13, 17, 40]) + _moments([10], episode=1)
    assert overlap_groups(moments, 4) == [0, 0, 1, 2, 3]
    assert overlap_groups(list(reversed(moments)), 4) == [3, 2, 1, 0, 0]


def test_the_human_reference_twin_is_the_people_split_in_two():
    rng = np.random.default_rng(0)
    people = [_window(rng.integers(0, 6, 4), int(s), int(s) % 2) for s in range(10)]
    starts = MatchedStarts(_moments(range(10, 110, 10)), 4, 0, people)
    twin = human_twin(starts, seed=0, resamples=0, c2st=None)
    assert twin.values["matched_lives_lost"] == 0.5  # the people's own, all ten starts
    assert twin.values["matched_score"] == 4.5
    assert twin.values["matched_action_kl"] > 0  # one half against the other


@pytest.mark.parametrize(
    ("value", "says"),
    [
        ("0:5", "--matched must be N:K"),
        ("3:x", "--matched must be N:K"),
        ("3", "--matched must be N:K"),
        ("3:5000", "--matched 3:5000: the recordings hold 0 agent steps a start of 5000"),
    ],
)
def test_a_bad_matched_value_ends_in_one_sentence(people, tmp_path, capsys, value, says):
    out = tmp_path / "r"
    argv = ["evaluate", "--data", str(people.parent), "--agent", "uniform", "--episodes", "1"]
    assert main([*argv, "--matched", value, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0], err
    assert not out.exists()  # refused before anything is written


def test_without_matched_the_table_and_the_manifest_are_as_before():
    from analysis.plan import EvaluationPlan

    golden = "tests/data/pipeline/thesis-smoke/heldout-evaluate-a2c/table.csv"
    with open(golden) as fh:
        assert fh.readline().strip() == ",".join(csv_header())
    with_matched = csv_header(matched=True)
    assert with_matched[: len(csv_header())] == csv_header()
    assert [c for c in with_matched if c in MATCHED_COLUMNS] == list(MATCHED_COLUMNS)
    assert not set(MATCHED_COLUMNS) & set(COLUMNS)
    plan = EvaluationPlan.make(data=["x"], agents=["uniform"])
    assert "matched" not in plan.args()  # an older manifest still resumes
    matched = EvaluationPlan.make(data=["x"], agents=["uniform"], matched="0200:32")
    assert matched.args()["matched"] == "200:32"


class _Looking(Policy):
    """A policy whose distribution depends on what it sees (the mean of each of its frames),
    float64, so that batching cannot change it."""

    name = "looking"

    def __init__(self):
        self.env_config = SHORT

    def probabilities(self, obs):
        z = np.asarray(obs, dtype=np.float64).mean(axis=(2, 3)) / 8.0  # (B, 4)
        logits = np.concatenate([z, -z[:, :2]], axis=1)  # (B, 6)
        p = np.exp(logits - logits.max(axis=1, keepdims=True))
        return p / p.sum(axis=1, keepdims=True)


@pytest.mark.slow
def test_a_network_policys_continuations_played_in_batches_are_those_played_one_by_one(
    people, tmp_path
):
    starts = _starts(people, 4)
    files = []
    for batch in (1, 3):  # one by one (one call a step), then three at once and one
        path = tmp_path / f"batch{batch}-takeover.h5"
        play_continuations(
            _Looking(), starts.moments, starts.states, path, SHORT,
            seed=5, steps=12, label="looking", batch=batch, progress=False,
        )  # fmt: skip
        with Recording(path) as rec:
            files.append([(ep.actions.tolist(), ep.rewards.tolist()) for ep in rec])
    assert files[0] == files[1]
    assert len({str(actions) for actions, _ in files[0]}) > 1  # they differ between starts
