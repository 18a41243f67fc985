"""The per-player test's split of each player's episodes into train / selection / scoring:
the benchmark's record of it (``split.json``) and evaluate's choice of held-out episodes."""

import pytest

from analysis.per_player import held_out_keys
from collector.errors import InvadersError
from tests.conftest import load_benchmark


def data_json(split: dict[str, dict[str, list[int]]]) -> dict:
    """A run's data.json of players' session-1 files: player -> {"train": [...], "val": [...]}."""
    files = [{"path": f"/c/{p}.h5", "player": p} for p in split]
    parts = {
        part: [{"path": f"/c/{p}.h5", "episode": i} for p, s in split.items() for i in s[part]]
        for part in ("train", "val")
    }
    return {"files": files, "split": parts}


def scoring(player: str, episodes: list[int]) -> list[dict]:
    return [{"path": f"/c/{player}-session3.h5", "episode": i} for i in episodes]


def test_each_players_three_sets_are_recorded_when_disjoint_and_alike_in_every_run():
    bench = load_benchmark("per_player_imitators")
    pooled = data_json({"P01": {"train": [0, 2, 3], "val": [1]}, "P02": {"train": [1], "val": [0]}})
    mine = data_json({"P01": {"train": [0, 2, 3], "val": [1]}})  # bc-P01: the same split
    table = bench.episode_split(
        {"pooled-bc": pooled, "bc-P01": mine}, {"P01": scoring("P01", [0, 1]), "P02": []}
    )
    assert table["P01"]["train"] == [{"path": "/c/P01.h5", "episode": i} for i in (0, 2, 3)]
    assert table["P01"]["selection"] == [{"path": "/c/P01.h5", "episode": 1}]
    assert table["P01"]["scoring"] == scoring("P01", [0, 1])
    assert table["P02"]["selection"] == [{"path": "/c/P02.h5", "episode": 0}]
    assert table["P02"]["scoring"] == []


def test_an_overlap_or_a_run_split_otherwise_is_refused():
    bench = load_benchmark("per_player_imitators")
    pooled = data_json({"P01": {"train": [0, 2], "val": [1]}})
    other = data_json({"P01": {"train": [0, 1], "val": [2]}})  # another --val-fraction/seed
    with pytest.raises(InvadersError, match="bc-P01 split P01's episodes otherwise than pooled"):
        bench.episode_split({"pooled-bc": pooled, "bc-P01": other}, {})
    seen = {"P01": [{"path": "/c/P01.h5", "episode": 2}]}  # a scoring episode a run learnt on
    with pytest.raises(InvadersError, match="P01's train, selection and scoring episodes overlap"):
        bench.episode_split({"pooled-bc": pooled}, seen)
    both = data_json({"P01": {"train": [0, 1], "val": [1]}})
    with pytest.raises(InvadersError, match="overlap"):
        bench.episode_split({"pooled-bc": both}, {})


def test_evaluate_scores_on_the_unseen_episodes_where_there_are_any_else_on_validation():
    a, b, c, d, e = (("f", i) for i in range(5))
    # the runs saw a, b, c (train a, b; selection c); d and e are the scoring session's
    assert held_out_keys([a, b, c, d, e], {a, b, c}, {c}) == ({d, e}, "unseen")
    # every episode seen (runs trained on all of --data): the imitator's validation episodes
    assert held_out_keys([a, b, c], {a, b, c}, {c}) == ({c}, "validation")
    assert held_out_keys([a, b], {a, b}, set()) == (set(), "validation")


def test_an_evaluation_of_other_runs_is_begun_again_not_resumed(tmp_path):
    """One player's evaluation, then all twelve's into the same folder: the benchmark resumes
    only an evaluation begun with the same runs, rows and rollouts (it once resumed the one
    player's and would have marked all twelve done)."""
    import argparse
    import json

    bench = load_benchmark("per_player_imitators")
    args = argparse.Namespace(episodes=10, rollout_seed=0)
    runs, agents = [tmp_path / "bc-P01"], [tmp_path / "pooled-bc", "uniform"]
    assert not bench._same_evaluation(tmp_path, runs, agents, args)  # no evaluate.json
    saved = {"per_player": [str(r) for r in runs], "agents": [str(a) for a in agents]}
    saved |= {"episodes": 10, "seed": 0}
    (tmp_path / "evaluate.json").write_text(json.dumps({"args": saved}))
    assert bench._same_evaluation(tmp_path, runs, agents, args)
    assert not bench._same_evaluation(tmp_path, [*runs, tmp_path / "bc-P02"], agents, args)
    assert not bench._same_evaluation(
        tmp_path, runs, agents, argparse.Namespace(episodes=10, rollout_seed=1000)
    )
