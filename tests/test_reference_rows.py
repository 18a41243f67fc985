"""Issue 31: the reference rows of an evaluation with held-out players (human-reference,
human-null, c2st_vs_reference_p), a c2st for every row (single-player --compare rows
included), and the generating policy as a row (--agent cohort:P.., scripted:NAME[:EPSILON])."""

import csv
import math
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from analysis.c2st import C2STConfig
from analysis.evaluate import evaluate, vs_reference_p
from analysis.plan import EvaluationPlan
from analysis.table import Row
from collector.cohort import COHORT, participant_header, participant_path
from collector.env import EnvConfig
from collector.errors import InvadersError
from collector.recording import Recording
from collector.scripted import EpsilonNoise, StyledPlayer, record_policy, record_scripted

#: 100 agent steps an episode: 3 clips of 32 steps, the fewest that keep every test runnable
SMALL = EnvConfig(max_episode_frames=400)
#: the held-out players play 2 episodes each (the human-null row needs 4), the reference
#: players 1 each: every episode costs an emulator start, most of these tests' time
EPISODES = {"P01": 1, "P03": 2, "P05": 1, "P07": 2, "P09": 1}
HELD_OUT = ("P03", "P07")


def styled(player: str):
    style = next(p for p in COHORT if p.player == player).style
    return EpsilonNoise(StyledPlayer(style), style.epsilon)


@pytest.fixture(scope="module")
def small_cohort(tmp_path_factory):
    """Five cohort participants, short episodes, recorded as `invaders cohort` does."""
    out = tmp_path_factory.mktemp("cohort")
    for k, participant in enumerate(p for p in COHORT if p.player in EPISODES):
        path = participant_path(out, participant)
        path.parent.mkdir(parents=True)
        header = participant_header(participant, SMALL, 100 * k)
        record_policy(styled(participant.player), str(path), header,
                      episodes=EPISODES[participant.player], seed=100 * k, rng_key=(k,),
                      store_frames=False)  # fmt: skip
    return out


@dataclass(frozen=True)
class FewerPermutations(C2STConfig):
    """The c2st with 20 permutations: these tests check the rows' wiring, not the test's
    power (tests/test_c2st.py), and 100 refits a row were most of their CPU time."""

    permutations: int = 20


@pytest.fixture
def quick_c2st(monkeypatch):
    monkeypatch.setattr("analysis.rows.C2STConfig", FewerPermutations)


def _table(out):
    with open(out / "table.csv") as fh:
        rows = list(csv.DictReader(fh))
    return {r["name"]: r for r in rows}, list(rows[0])


def test_held_out_players_get_reference_rows_and_generating_policies_are_rows(
    tmp_path, small_cohort, quick_c2st
):
    out = tmp_path / "held"
    agents = ["cohort:P05"]
    rows = evaluate([str(small_cohort)], out, agents=agents, holdout_players=list(HELD_OUT),
                    episodes=2, num_envs=2, bootstrap=0, null_draws=3)  # fmt: skip
    table, header = _table(out)
    assert [r.name for r in rows] == [
        "scripted:cohort", "human-reference", "human-null", *agents,
    ]  # fmt: skip
    for column in ("c2st_behaviour_accuracy", "c2st_behaviour_p", "c2st_vs_reference_p"):
        assert column in header
    reference, null = table["human-reference"], table["human-null"]
    assert reference["row"] == null["row"] == ""  # not candidates
    assert reference["episodes"] == "3"  # the three other players' one episode each
    assert null["episodes"] == "2"  # half of the held-out players' four
    assert 0 <= float(reference["c2st_accuracy"]) <= 1 and reference["c2st_p"] != ""
    assert float(null["c2st_null_sd"]) >= 0
    assert float(null["c2st_null_p95"]) >= float(null["c2st_accuracy"]) - 1e-9
    by_name = {r.name: r for r in rows}
    for name in agents:
        p = float(table[name]["c2st_vs_reference_p"])
        want = vs_reference_p(by_name[name], by_name["human-reference"])
        assert p == pytest.approx(want, rel=1e-5)  # the CSV's 6 digits
        assert table[name]["c2st_accuracy"] != "" and table[name]["c2st_behaviour_accuracy"] != ""
        assert table[name]["policy_likelihood"] == ""  # a scripted player has no pi(a | s)
    # cohort:P05 is P05's own style, played through the rollout path: episode k (game seed k,
    # action stream [0, k]) has exactly the actions of that style recorded directly
    direct = tmp_path / "p05.h5"
    header = participant_header(next(p for p in COHORT if p.player == "P05"), SMALL, 0)
    record_policy(styled("P05"), str(direct), header, episodes=1, store_frames=False)
    played = {}
    for path in sorted((out / "rollouts" / "cohort_P05").glob("*.h5")):
        with Recording(path) as rec:
            assert rec.source == "agent:cohort_P05" and rec.env_config == SMALL
            played.update({e.seed: e.actions for e in rec})
    with Recording(direct) as rec:
        assert sorted(played) == [0, 1] and [e.seed for e in rec] == [0]
        np.testing.assert_array_equal(played[0], rec[0].actions)


def test_single_player_compare_rows_and_a_scripted_agent_row_get_a_c2st(
    tmp_path, capfd, quick_c2st
):
    """`evaluate --data A --compare B --compare C --agent scripted:shield_shoot:0.05` of
    single-player recordings: every row's c2st columns are filled (grouped by episode), random
    play is told from shield_shoot, and the scripted row plays in the data's game."""
    paths = {}
    for name, policy in (("a", "shield_shoot"), ("b", "shield_shoot"), ("c", "random")):
        paths[name] = tmp_path / f"{name}.h5"
        record_scripted(policy, str(paths[name]), episodes=2, epsilon=0.1, seed=len(paths) * 10,
                        config=SMALL, store_frames=False)  # fmt: skip
    out = tmp_path / "out"
    agent = "scripted:shield_shoot:0.05"
    evaluate([str(paths["a"])], out, compare=[str(paths["b"]), str(paths["c"])], agents=[agent],
             episodes=2, num_envs=2, bootstrap=0)  # fmt: skip
    assert "no c2st" not in capfd.readouterr().err
    table, _ = _table(out)
    assert table[agent]["row"] == "1" and table[agent]["episodes"] == "2"
    with Recording(next((out / "rollouts" / "scripted_shield_shoot_0.05").glob("*.h5"))) as rec:
        assert rec.source == "agent:scripted_shield_shoot_0.05" and rec.env_config == SMALL
    for name in (agent, "b", "c"):
        row = table[name]
        low, high = float(row["c2st_accuracy_low"]), float(row["c2st_accuracy_high"])
        assert low <= float(row["c2st_accuracy"]) <= high and row["c2st_p"] != ""
        assert row["c2st_behaviour_accuracy"] != ""
    assert float(table["c"]["c2st_accuracy"]) > 0.8
    assert table["b"]["c2st_vs_reference_p"] == ""  # no held-out players: no reference row


@pytest.mark.parametrize(
    "given, says",
    [
        ({"agents": ["scripted:nosuch"]}, "unknown scripted policy 'nosuch'"),
        ({"agents": ["scripted:random:2"]}, "epsilon after the name must be a number from 0"),
        ({"agents": ["cohort:P99"]}, "no participant 'P99'"),
        ({"agents": ["uniform"], "null_draws": 1}, "--null-draws must be 0"),
        (
            {"agents": ["uniform"], "holdout_players": ["P03"], "reference_players": ["P03"]},
            "both name P03",
        ),
    ],
)
def test_bad_reference_and_builtin_rows_are_one_sentence(given, says):
    with pytest.raises(InvadersError, match=says):
        EvaluationPlan.make(data=["x"], **given)


def test_vs_reference_p_is_a_one_sided_z_test_on_the_intervals():
    def row(acc, low, high):
        r = Row(1, "r", "", None, None, 0.0, 0.0, 0.0, None, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                0.0, 1, c2st_accuracy=acc)  # fmt: skip
        r.intervals["c2st_accuracy"] = (low, high)
        return r

    z95 = 1.959963984540054
    ref = row(0.6, 0.6 - 0.1 * z95, 0.6 + 0.1 * z95)  # se 0.1
    cand = row(0.9, 0.9 - 0.1 * z95, 0.9 + 0.1 * z95)  # se 0.1: z = 0.3 / sqrt(0.02)
    z = 0.3 / math.sqrt(0.02)
    assert vs_reference_p(cand, ref) == pytest.approx(0.5 * math.erfc(z / math.sqrt(2)))
    assert vs_reference_p(ref, ref) == pytest.approx(0.5)
    assert vs_reference_p(row(None, 0, 0), ref) is None


def test_reference_players_alone_score_the_others_and_misnamed_ones_are_refused(
    tmp_path, small_cohort
):
    """--reference-players without --holdout-players: the other players of --data are
    scored; a reference player with no recording is one sentence naming the flag."""
    from analysis.evaluate import load_inputs

    plan = EvaluationPlan.make(data=[str(small_cohort)], agents=["uniform"],
                               reference_players=["P01", "P05", "P09"])  # fmt: skip
    inputs = load_inputs(plan, torch.device("cpu"))
    assert {f["player"] for f in inputs.human_data.files} == {"P03", "P07"}
    assert {f["player"] for f in inputs.reference_data.files} == {"P01", "P05", "P09"}
    assert len(inputs.reference_data.all.episodes) == 3
    bad = EvaluationPlan.make(data=[str(small_cohort)], agents=["uniform"],
                              reference_players=["P02"])  # fmt: skip
    with pytest.raises(InvadersError, match=r"^--reference-players P02: no matching recording"):
        load_inputs(bad, torch.device("cpu"))
