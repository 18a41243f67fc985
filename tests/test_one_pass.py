"""One pass per evaluated row (issue 34): what a row needs of its rollout is taken while it plays,
and equals what re-simulating the rollout gives."""

import numpy as np
import pytest
import torch

import analysis.rows as rows_module
from analysis.cluster import measures_from_wire, measures_to_wire
from analysis.evaluate import disc_reward_fn, evaluate
from analysis.rollout import RolloutRow, RowMeasures, rollout_episode_order, rollout_rows
from analysis.rows import per_episode, played_measures
from collector.env import EnvConfig
from collector.errors import InvadersError
from models.clips import clip_features
from models.data import RecordingDataset
from models.networks import ActorCritic, Discriminator
from models.policy import HybridPolicy, NetworkPolicy, UniformPolicy

CONFIG = EnvConfig(max_episode_frames=160)  # 40 agent steps


def _counted(disc: Discriminator) -> list[int]:
    """How often ``disc(obs, actions)`` runs (a hybrid's ``all_actions`` pass is not counted)."""
    calls = [0]
    disc.register_forward_hook(lambda *_: calls.__setitem__(0, calls[0] + 1))
    return calls


def test_a_row_takes_its_measures_while_it_plays(tmp_path):
    torch.manual_seed(0)
    policy = NetworkPolicy(ActorCritic(), "a2c", env_config=CONFIG)
    own, other = Discriminator().eval(), Discriminator().eval()
    own_calls, other_calls = _counted(own), _counted(other)
    hybrid, uniform = HybridPolicy(policy, own, 1.0), UniformPolicy(CONFIG)
    rows = [  # a hybrid scored by its own D (taken from its pass), a row scored by another D
        RolloutRow(hybrid, tmp_path / "h", "h", 2, measures=RowMeasures(own, (8,))),
        RolloutRow(uniform, tmp_path / "u", "u", 2, measures=RowMeasures(other, (8,))),
    ]
    rollout_rows(rows, num_envs=2, seed=4, config=CONFIG, progress=False)
    assert own_calls[0] == 0 and other_calls[0] > 0  # the hybrid's D ran once per step, not twice
    for row, disc in zip(rows, (own, other), strict=True):
        played = row.measures.episodes
        assert sorted(e.k for e in played) == [0, 1]
        resim = RecordingDataset(row.out, val_fraction=0.0, cache_dir=tmp_path / "cache").all
        expected = per_episode(resim, disc_reward_fn(disc, torch.device("cpu")))
        expected = [expected[i] for i in rollout_episode_order([e.seed for e in resim.episodes])]
        rewards, clips = played_measures(played, row.out, True, lambda episodes: episodes)
        for got, want in zip(rewards, expected, strict=True):
            # the same observations; float32 convolutions of another batch size: last bits only
            np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
        # the clips' features equal those of the re-simulated frames, in the reader's order
        for taken, episode in zip(clips, resim.episodes, strict=True):
            assert np.array_equal(taken.actions, episode.actions)
            ends = np.arange(7, len(episode), 8)
            np.testing.assert_array_equal(
                clip_features(taken, ends, 8), clip_features(episode, ends, 8)
            )
            last = np.array([len(episode) - 1])  # a short episode's one clip ends at its end
            np.testing.assert_array_equal(
                clip_features(taken, last, 5), clip_features(episode, last, 5)
            )
        with pytest.raises(InvadersError, match="no clip features"):
            clip_features(clips[0], np.array([9]), 5)
        # what a Ray task sends back arrives as it left, and anything else is refused
        files = {e.file for e in played}
        again = measures_from_wire(measures_to_wire(row.measures), files)
        assert [e.k for e in again] == [e.k for e in played]
        np.testing.assert_array_equal(again[0].clips.ship_x, played[0].clips.ship_x)
        wire = measures_to_wire(row.measures)
        wire[0]["rewards"] = wire[0]["rewards"].astype(np.float32)
        with pytest.raises(InvadersError, match="do not check"):
            measures_from_wire(wire, files)
        with pytest.raises(InvadersError, match="do not check"):
            measures_from_wire(measures_to_wire(row.measures), {"elsewhere.h5"})


@pytest.mark.slow
def test_evaluate_plays_each_row_once(tmp_path, monkeypatch):
    """A played row is not re-simulated; one read back (--resume) is, to the same table."""
    from models.checkpoint import save_networks

    torch.manual_seed(0)
    save_networks(tmp_path / "a2c.pt", "a2c", {"policy": ActorCritic()}, EnvConfig())
    save_networks(
        tmp_path / "d.pt", "discriminator", {"discriminator": Discriminator()}, EnvConfig()
    )
    keywords = dict(hybrid=(str(tmp_path / "a2c.pt"), str(tmp_path / "d.pt")), lambdas=[0.0, 1.0])
    keywords.update(episodes=1, num_envs=1, seed=3, bootstrap=0)
    resimulated = []
    real = rows_module.rollout_measures
    monkeypatch.setattr(
        rows_module,
        "rollout_measures",
        lambda folder, *a: resimulated.append(folder.name) or real(folder, *a),
    )
    played = evaluate(["recordings/sample"], tmp_path / "out", **keywords)
    assert resimulated == []
    assert played[1].discriminator_reward is not None
    resumed = evaluate(["recordings/sample"], tmp_path / "out", resume=True, **keywords)
    assert resimulated == ["hybrid_lam_0.000", "hybrid_lam_1.000"]
    for a, b in zip(played, resumed, strict=True):
        assert a.discriminator_reward == pytest.approx(b.discriminator_reward, rel=1e-6)
        assert (a.name, a.episode_score, a.action_pair_kl) == (
            b.name,
            b.episode_score,
            b.action_pair_kl,
        )
