"""Issue 20's pieces outside the two-sample test: players left out of training
(``--exclude-player``), the action-aware discriminator (NOT from the thesis) and the spread of
``r`` across actions."""

import json
import math

import numpy as np
import pytest
import torch

from analysis.human_likeness import reward_spread, spread_of_rewards
from collector.errors import InvadersError
from collector.scripted import record_scripted
from models.configs import DiscriminatorConfig
from models.data import RecordingDataset
from models.discriminator import StandaloneDiscriminator
from models.networks import ActorCritic, Discriminator
from models.policy import NetworkPolicy

from .conftest import SHORT, run_cli
from .test_remedies import CPU, action_logit_discriminator, fixed_pairs


@pytest.fixture(scope="module")
def two_players(tmp_path_factory):
    """Two short recordings of two players: ``shield_shoot`` (2 episodes) and ``random`` (1)."""
    folder = tmp_path_factory.mktemp("players")
    record_scripted(
        "shield_shoot",
        str(folder / "a.h5"),
        episodes=2,
        epsilon=0.1,
        store_frames=False,
        config=SHORT,
    )
    record_scripted("random", str(folder / "b.h5"), episodes=1, store_frames=False, config=SHORT)
    return folder


def test_exclude_players_leaves_them_out_and_says_so(two_players, tmp_path):
    data = RecordingDataset(
        two_players, exclude_players=["random"], val_fraction=0.0, cache_dir=tmp_path
    )
    assert {f["player"] for f in data.files} == {"shield_shoot"}
    assert {e.path.name for e in data.all.episodes} == {"a.h5"}
    assert len(data.all.episodes) == 2
    described = data.describe()
    assert described["exclude_players"] == ["random"]
    assert (
        RecordingDataset(two_players, val_fraction=0.0, cache_dir=tmp_path).describe()[
            "exclude_players"
        ]
        == []
    )


@pytest.mark.parametrize(
    ("kwargs", "want"),
    [
        (
            {"players": ["random", "shield_shoot"], "exclude_players": ["random"]},
            "--player and --exclude-player both name random",
        ),
        ({"exclude_players": ["random", "shield_shoot"]}, "leaves out every player"),
        ({"exclude_players": ["P99"]}, "--exclude-player P99: no matching recording"),
    ],
)
def test_exclude_players_refuses_what_cannot_be_meant(two_players, tmp_path, kwargs, want):
    with pytest.raises(InvadersError, match=want):
        RecordingDataset(two_players, cache_dir=tmp_path, **kwargs)


def test_train_exclude_player_is_recorded_in_data_json_and_refused_with_player(
    two_players, tmp_path
):
    env = {"XDG_CACHE_HOME": str(tmp_path / "cache")}
    run = tmp_path / "bc"
    common = ("--updates", "2", "--batch-size", "4", "--val-every", "1", "--val-fraction", "0")
    r = run_cli(
        "train", "bc", "--data", str(two_players), "--exclude-player", "random",
        "--out", str(run), *common, env=env, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    saved = json.loads((run / "data.json").read_text())
    assert saved["exclude_players"] == ["random"]
    assert {f["player"] for f in saved["files"]} == {"shield_shoot"}
    # a resume keeps the run's own players left out, and refuses others
    r = run_cli(
        "train", "bc", "--out", str(run), "--resume", "--exclude-player", "shield_shoot",
        "--updates", "3", env=env, timeout=300,
    )  # fmt: skip
    assert r.returncode == 2 and "resume with the same players left out" in r.stderr, r.stderr
    r = run_cli(
        "train", "bc", "--data", str(two_players), "--player", "random", "--exclude-player",
        "random", "--out", str(tmp_path / "both"), *common, env=env,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("invaders: error: --player and --exclude-player both name random")
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "both").exists()  # a refused run leaves no folder


# -- the action-aware discriminator (NOT from the thesis) and the spread of r -----------------
# the helpers of the discriminator's other options (issue 15's tests)
@pytest.fixture(scope="module")
def held_out(recording_path):
    """Two short episodes: one to train on, one held out."""
    return RecordingDataset(recording_path, val_fraction=0.5)


@pytest.fixture(scope="module")
def random_agent():
    torch.manual_seed(3)
    return NetworkPolicy(ActorCritic(), "random", CPU)


def test_spread_of_rewards_worked_values():
    r = np.array([[1.0, 1.0, 1.0, 1.0, 1.0, 1.0], [3.0, 1.0, 0.5, 0.5, 0.5, 0.5]])
    s = spread_of_rewards(r, np.array([2, 0]))
    q = np.array([3.0, 1.0, 0.5, 0.5, 0.5, 0.5]) / 6.0
    assert s.states == 2 and s.r_mean == pytest.approx(r.mean())
    assert s.r_std_across_actions == pytest.approx((0.0 + np.std(r[1])) / 2)
    # KL(q || uniform) = sum q ln(6 q); 0 for the uniform first state
    assert s.hybrid0_kl_uniform == pytest.approx(np.sum(q * np.log(6 * q)) / 2)
    assert s.hybrid0_loglik == pytest.approx((math.log(1 / 6) + math.log(0.5)) / 2)
    assert s.human_action_top == 0.5  # state 0: a tie goes to action 0, not 2; state 1: yes
    assert spread_of_rewards(np.zeros((1, 6))).hybrid0_kl_uniform == 0.0  # no r: uniform
    with pytest.raises(InvadersError, match="must be finite and not negative"):
        spread_of_rewards(-r)
    with pytest.raises(InvadersError, match=r"actions must be \(2,\) in 0-5"):
        spread_of_rewards(r, np.array([0, 6]))


def test_reward_spread_of_a_discriminator_on_a_split(held_out):
    logits = [0.0, 1.0, -2.0, 3.0, 0.5, -4.0]
    disc = action_logit_discriminator(logits)
    got = reward_spread(disc, held_out.val, max_states=50)
    r = np.log1p(np.exp(np.array(logits)))  # r = -ln(1 - sigmoid(l)) = ln(1 + e^l)
    _, actions = held_out.val.get(
        np.sort(np.random.default_rng(0).choice(len(held_out.val), 50, False))
    )
    want = spread_of_rewards(np.tile(r, (50, 1)), actions)
    assert got.states == 50
    for k in ("r_mean", "r_std_across_actions", "hybrid0_kl_uniform", "hybrid0_loglik"):
        assert getattr(got, k) == pytest.approx(getattr(want, k), rel=1e-6), k
    assert got.human_action_top == want.human_action_top


def one_update(cfg, held_out, random_agent, pairs, disc=None):
    """The weights before and the row of one update, with fixed agent pairs."""
    torch.manual_seed(0)
    algo = StandaloneDiscriminator(cfg, held_out, random_agent, CPU, np.random.default_rng(5))
    if disc is not None:
        algo.disc = disc
        algo.opt = torch.optim.Adam(disc.parameters(), lr=cfg.learning_rate)
    algo._agent_pairs = lambda: pairs  # no env: exact arithmetic
    before = {k: v.clone() for k, v in algo.disc.state_dict().items()}
    return before, algo.update(), algo


def test_action_negatives_off_is_b4_bit_for_bit_over_several_updates(held_out, random_agent):
    pairs = fixed_pairs()
    cfg = DiscriminatorConfig(action_negatives=0.0)
    assert cfg == DiscriminatorConfig()  # off is the default
    torch.manual_seed(0)
    algo = StandaloneDiscriminator(cfg, held_out, random_agent, CPU, np.random.default_rng(5))
    algo._agent_pairs = lambda: pairs
    ref = Discriminator()
    ref.load_state_dict(algo.disc.state_dict())
    opt = torch.optim.Adam(ref.parameters(), lr=cfg.learning_rate)
    rng = np.random.default_rng(5)
    for _ in range(3):
        row = algo.update()
        # B.4 written out: data pairs (label 1), agent pairs (label 0), MSE, one Adam step
        obs, act = held_out.train.sample(8, rng)
        logit = ref(
            torch.cat([torch.from_numpy(obs), pairs[0]]),
            torch.cat([torch.from_numpy(act), pairs[1]]),
        )
        loss = ((torch.sigmoid(logit) - torch.cat([torch.ones(8), torch.zeros(8)])) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        assert row["loss"] == float(loss.detach()) and "action_negative_d" not in row
    for k, v in ref.state_dict().items():
        assert torch.equal(v, algo.disc.state_dict()[k]), k


def test_action_negatives_add_w_times_the_mse_of_unchosen_actions(held_out, random_agent):
    logits = [0.0, 1.0, -2.0, 3.0, 0.5, -4.0]
    pairs = fixed_pairs()
    d = 1 / (1 + np.exp(-np.array(logits)))  # D(s, a) = sigmoid(logits[a]) on every state
    rng = np.random.default_rng(5)  # the update's stream: the data batch, then the k's
    _, act = held_out.train.sample(8, rng)
    other = (act + rng.integers(1, 6, 8)) % 6
    assert np.all(other != act)
    b4 = (np.sum((d[act] - 1) ** 2) + np.sum(d[pairs[1].numpy()] ** 2)) / 16
    for w, eps in ((0.5, 0.0), (2.0, 0.0), (1.0, 0.1)):
        cfg = DiscriminatorConfig(action_negatives=w, label_smoothing=eps)
        _, row, _ = one_update(
            cfg, held_out, random_agent, pairs, action_logit_discriminator(logits)
        )
        if eps == 0:
            assert row["loss"] == pytest.approx(b4 + w * np.mean(d[other] ** 2), rel=1e-6)
        else:  # targets 1 - e, e and e
            smooth = (
                np.sum((d[act] - 1 + eps) ** 2) + np.sum((d[pairs[1].numpy()] - eps) ** 2)
            ) / 16
            assert row["loss"] == pytest.approx(
                smooth + w * np.mean((d[other] - eps) ** 2), rel=1e-6
            )
        assert row["action_negative_d"] == pytest.approx(np.mean(d[other]), rel=1e-6)
    _, off, _ = one_update(
        DiscriminatorConfig(), held_out, random_agent, pairs, action_logit_discriminator(logits)
    )
    assert off["loss"] == pytest.approx(b4, rel=1e-6)
    with pytest.raises(InvadersError, match="--action-negatives must be at least 0"):
        DiscriminatorConfig(action_negatives=-1.0)


def trained_spread(held_out, random_agent, weight: float, updates: int, env: bool):
    """``r``'s spread on the held-out episode after a tiny training run: the agent playing
    (``env``) or fixed noise screens as its pairs."""
    cfg = DiscriminatorConfig(
        batch_size=16, num_envs=2, learning_rate=1e-3, val_every=10_000, action_negatives=weight
    )
    torch.manual_seed(0)
    algo = StandaloneDiscriminator(cfg, held_out, random_agent, CPU, np.random.default_rng(0))
    if env:
        algo.start(0)
    else:
        pairs = fixed_pairs(16)
        algo._agent_pairs = lambda: pairs
    try:
        for _ in range(updates):
            algo.update()
    finally:
        algo.close()
    return reward_spread(algo.disc, held_out.val, max_states=200)


def test_action_negatives_spread_r_across_actions_on_held_out_states(held_out, random_agent):
    # Without them D learns "data screen or not" and r is ~9 for all six actions (the hybrid is
    # uniform: KL ~1e-4); with them the person's action stands out. The std of r scales with r
    # itself, so the scale-free KL and the likelihood are what is compared.
    off = trained_spread(held_out, random_agent, 0.0, 12, env=False)
    on = trained_spread(held_out, random_agent, 1.0, 12, env=False)
    assert on.hybrid0_kl_uniform > 10 * off.hybrid0_kl_uniform, (off, on)
    assert on.hybrid0_loglik > off.hybrid0_loglik + 0.1, (off, on)


@pytest.mark.slow
def test_action_negatives_spread_r_with_the_agent_playing(held_out, random_agent):
    off = trained_spread(held_out, random_agent, 0.0, 30, env=True)
    on = trained_spread(held_out, random_agent, 1.0, 30, env=True)
    assert on.r_std_across_actions > off.r_std_across_actions, (off, on)
    assert on.hybrid0_kl_uniform > 10 * off.hybrid0_kl_uniform, (off, on)
    assert on.hybrid0_loglik > off.hybrid0_loglik + 0.2, (off, on)


def test_action_negatives_help_says_not_from_the_thesis():
    r = run_cli("train", "discriminator", "--help")
    flat = " ".join(r.stdout.split())
    assert "--action-negatives X NOT from the thesis" in flat and "(0: off, B.4 exactly)" in flat
