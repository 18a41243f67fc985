"""The discriminator's diagnostics and the remedies NOT from the thesis (issue 15), on worked
values: each remedy changes exactly what it says, and off (the default) is the thesis's B.4."""

import math

import numpy as np
import pytest
import torch

from collector.errors import InvadersError
from models.checkpoint import load_checkpoint
from models.common import RunDir
from models.configs import DiscriminatorConfig
from models.data import RecordingDataset
from models.discriminator import (
    StandaloneDiscriminator,
    calibration,
    expected_calibration_error,
    reward_scale,
    train,
)
from models.networks import ActorCritic, Discriminator
from models.policy import (
    HybridPolicy,
    NetworkPolicy,
    Policy,
    hybrid_distribution,
    load_discriminator,
)

from .conftest import run_cli

CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def data(recording_path):
    return RecordingDataset(recording_path, val_fraction=0.5)


@pytest.fixture(scope="module")
def agent():
    torch.manual_seed(3)
    return NetworkPolicy(ActorCritic(), "random", CPU)


def fixed_pairs(n: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(11)
    obs = torch.randint(0, 256, (n, 4, 84, 84), generator=g, dtype=torch.uint8)
    return obs, torch.arange(n) % 6


def one_update(cfg, data, agent, pairs):
    """The weights before, the row of one update and the algorithm after it."""
    torch.manual_seed(0)
    algo = StandaloneDiscriminator(cfg, data, agent, CPU, np.random.default_rng(5))
    algo._agent_pairs = lambda: pairs  # fixed agent pairs: no env, exact arithmetic
    before = {k: v.clone() for k, v in algo.disc.state_dict().items()}
    return before, algo.update(), algo


def reference_step(before, data, pairs, targets, weight_decay=0.0):
    """B.4's update written out: MSE of sigmoid(logit) against the targets, one Adam step."""
    disc = Discriminator()
    disc.load_state_dict(before)
    obs, act = data.train.sample(len(pairs[1]), np.random.default_rng(5))
    all_obs = torch.cat([torch.from_numpy(obs), pairs[0]])
    all_act = torch.cat([torch.from_numpy(act), pairs[1]])
    opt = torch.optim.Adam(disc.parameters(), lr=1e-4, weight_decay=weight_decay)
    loss = ((torch.sigmoid(disc(all_obs, all_act)) - targets) ** 2).mean()
    opt.zero_grad()
    loss.backward()
    opt.step()
    return disc, float(loss.detach())


def hard_targets(n):
    return torch.cat([torch.ones(n), torch.zeros(n)])


def test_default_update_is_b4_bit_for_bit(data, agent):
    pairs = fixed_pairs()
    before, row, algo = one_update(DiscriminatorConfig(), data, agent, pairs)
    ref, ref_loss = reference_step(before, data, pairs, hard_targets(8))
    assert row["loss"] == ref_loss
    for k, v in ref.state_dict().items():
        assert torch.equal(v, algo.disc.state_dict()[k]), k


def test_label_smoothing_targets_are_one_minus_e_and_e(data, agent):
    pairs = fixed_pairs()
    before, row, algo = one_update(DiscriminatorConfig(label_smoothing=0.1), data, agent, pairs)
    smoothed = torch.cat([torch.full((8,), 0.9), torch.full((8,), 0.1)])
    ref, ref_loss = reference_step(before, data, pairs, smoothed)
    _, hard_loss = reference_step(before, data, pairs, hard_targets(8))
    assert row["loss"] == ref_loss and ref_loss != hard_loss
    for k, v in ref.state_dict().items():
        assert torch.equal(v, algo.disc.state_dict()[k]), k
    assert row["accuracy"] == one_update(DiscriminatorConfig(), data, agent, pairs)[1]["accuracy"]
    with pytest.raises(InvadersError, match=r"--label-smoothing must be below 0\.5"):
        DiscriminatorConfig(label_smoothing=0.5)


def test_weight_decay_is_adams_l2_penalty(data, agent):
    pairs = fixed_pairs()
    before, _, algo = one_update(DiscriminatorConfig(weight_decay=0.5), data, agent, pairs)
    ref, _ = reference_step(before, data, pairs, hard_targets(8), weight_decay=0.5)
    plain, _ = reference_step(before, data, pairs, hard_targets(8))
    w = "head.2.weight"
    assert torch.equal(algo.disc.state_dict()[w], ref.state_dict()[w])
    assert not torch.equal(algo.disc.state_dict()[w], plain.state_dict()[w])


def test_expected_calibration_error_worked_values():
    assert expected_calibration_error(np.full(10, 0.9), np.r_[np.ones(5), np.zeros(5)]) == (
        pytest.approx(0.4)
    )
    # four bins of one pair each: |0 - 0.05|, |0 - 0.15|, |1 - 0.95|, |1 - 0.85|
    p, y = np.array([0.05, 0.15, 0.95, 0.85]), np.array([0, 0, 1, 1])
    assert expected_calibration_error(p, y) == pytest.approx(0.1)
    assert expected_calibration_error(np.array([1.0, 0.0]), np.array([1, 0])) == 0.0


def test_calibration_columns_worked_values():
    # data logits 0 (D = 0.5, counted as agent) and ln 3 (D = 0.75); agent logit -ln 3 (D 0.25)
    row = calibration(torch.tensor([0.0, math.log(3)]), torch.tensor([-math.log(3)]))
    assert row["val_acc_data"] == 0.5 and row["val_acc_agent"] == 1.0 and row["val_acc"] == 0.75
    assert row["val_d_data"] == pytest.approx(0.625) and row["val_d_agent"] == pytest.approx(0.25)
    assert row["val_r_data"] == pytest.approx((math.log(2) + math.log(4)) / 2)  # -ln(1 - D)
    assert row["val_r_agent"] == pytest.approx(math.log(4 / 3))
    # bins: D 0.25 (label 0), D 0.5 (label 1), D 0.75 (label 1): (0.25 + 0.5 + 0.25) / 3
    assert row["val_ece"] == pytest.approx(1 / 3)
    empty = calibration(torch.zeros(0), torch.tensor([0.0]))
    assert empty["val_acc_data"] == "" and empty["val_acc"] == 1.0  # D = 0.5 reads as agent


class FixedPolicy(Policy):
    name = "fixed"  # every Policy carries a name (a hybrid's messages name its policy)

    def __init__(self, pi: torch.Tensor):
        self.pi = pi

    def probabilities_t(self, obs: torch.Tensor) -> torch.Tensor:
        return self.pi.expand(len(obs), -1)


def action_logit_discriminator(logits: list[float]) -> Discriminator:
    """A discriminator whose logit is ``logits[a]`` for action ``a`` on every observation."""
    disc = Discriminator()
    with torch.no_grad():
        for p in disc.head.parameters():
            p.zero_()
        for a, v in enumerate(logits):  # hidden unit a carries action a's one-hot, scaled by v
            disc.head[0].weight[a, 512 + a] = abs(v)
            disc.head[2].weight[0, a] = math.copysign(1.0, v)
    return disc.eval()


def test_temperature_changes_the_hybrid_exactly_per_formula():
    logits = [0.0, 1.0, -2.0, 3.0, 0.5, -4.0]
    pi = torch.tensor([[0.1, 0.2, 0.3, 0.2, 0.1, 0.1]])
    obs = torch.zeros((2, 4, 84, 84), dtype=torch.uint8)
    disc = action_logit_discriminator(logits)
    for lam, t in ((1.0, 1.0), (1.0, 2.0), (0.25, 4.0), (3.0, 0.5)):
        got = HybridPolicy(FixedPolicy(pi), disc, lam, temperature=t).probabilities(obs)
        # r = -ln(1 - sigmoid(logit / T)) = ln(1 + e^(logit / T)); eq. 5.1 normalises lam*pi + r
        w = [lam * float(pi[0, a]) + math.log1p(math.exp(v / t)) for a, v in enumerate(logits)]
        np.testing.assert_allclose(got, np.tile(np.array(w) / sum(w), (2, 1)), rtol=1e-6)
    # T = 1 is the thesis's hybrid, bit for bit
    r = torch.nn.functional.softplus(disc.all_actions(obs).double())  # eq. 5.1 is float64
    thesis = hybrid_distribution(pi.double().expand(2, -1), r, 0.5)
    assert torch.equal(HybridPolicy(FixedPolicy(pi), disc, 0.5).probabilities_t(obs), thesis)
    assert HybridPolicy(FixedPolicy(pi), disc, 0.5, 2.0).name == "hybrid_lam_0.500_T_2"
    with pytest.raises(InvadersError, match="--hybrid-temperature must be above 0, not 0"):
        HybridPolicy(FixedPolicy(pi), disc, 0.5, 0.0)


def test_reward_scale_reports_r_against_lam_pi():
    disc = action_logit_discriminator([-30.0] * 6)  # D ~ 0: r ~ 1e-13, the hybrid is pi
    pi = torch.tensor([[0.5, 0.1, 0.1, 0.1, 0.1, 0.1]])
    obs = torch.zeros((3, 4, 84, 84), dtype=torch.uint8)
    s = reward_scale(FixedPolicy(pi), disc, obs, 2.0)
    assert s["mean_lam_pi"] == pytest.approx(2.0 / 6)
    assert s["mean_r"] == pytest.approx(math.log1p(math.exp(-30.0)))
    assert s["r_share"] < 1e-11 and s["tv_from_pi"] < 1e-7  # pi is float32
    hot = reward_scale(FixedPolicy(pi), disc, obs, 2.0, temperature=1e3)
    assert hot["mean_r"] == pytest.approx(math.log1p(math.exp(-0.03)))  # T softens D to ~0.5


def test_early_stopping_keeps_the_best_weights(data, agent):
    algo = StandaloneDiscriminator(
        DiscriminatorConfig(early_stop_patience=2), data, agent, CPU, np.random.default_rng(0)
    )
    seen = []
    for acc in (0.6, 0.7, 0.65, 0.7):
        with torch.no_grad():
            next(algo.disc.parameters()).add_(1.0)  # each validation sees other weights
        seen.append(next(algo.disc.parameters()).clone())
        algo._track_best(acc)
    assert algo.stopped and algo.best_acc == 0.7  # 0.65 and a tie are not better
    assert torch.equal(next(iter(algo.best_state.values())), seen[1])
    assert algo.finished  # fit makes no more updates


def test_early_stopping_run_stops_saves_best_and_resumes_stopped(tmp_path, data, agent):
    # a vanishing learning rate keeps the weights still: the held-out accuracy stops improving
    cfg = DiscriminatorConfig(
        iterations=10,
        batch_size=8,
        num_envs=2,
        val_every=1,
        val_pairs=16,
        val_agent_pairs=16,
        learning_rate=1e-30,
        early_stop_patience=1,
    )
    run = RunDir(tmp_path / "disc", resume=False)
    done = train(cfg, data, agent, run, CPU)
    assert 2 <= done < 10
    rows = (tmp_path / "disc" / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + done and "val_ece" in rows[0] and "val_r_agent" in rows[0]
    ckpt = load_checkpoint(run.checkpoint, "discriminator")
    assert ckpt["update"] == done and ckpt["early_stop"]["stopped"] is True
    best = load_discriminator(run.checkpoint)
    for k, v in best.state_dict().items():
        assert torch.equal(v, ckpt["best_discriminator"][k])
    again = RunDir(tmp_path / "disc", resume=True)
    assert train(cfg, data, agent, again, CPU, resume=True) == done


def losses(tmp_path, data, agent, name, **options) -> list[str]:
    cfg = DiscriminatorConfig(iterations=4, batch_size=8, num_envs=2, val_pairs=16, **options)
    train(cfg, data, agent, RunDir(tmp_path / name, resume=False), CPU)
    rows = (tmp_path / name / "metrics.csv").read_text().splitlines()
    head = rows[0].split(",")
    return [(r.split(",")[head.index("loss")], r.split(",")[head.index("val_acc")]) for r in rows]


def test_validation_scores_fixed_agent_pairs_without_touching_training(tmp_path, data, agent):
    # the fixed agent set: validating every update leaves the training batches as they are
    quiet = losses(tmp_path, data, agent, "quiet", val_every=100, val_agent_pairs=24)
    busy = losses(tmp_path, data, agent, "busy", val_every=1, val_agent_pairs=24)
    assert [loss for loss, _ in busy] == [loss for loss, _ in quiet]
    assert all(acc for _, acc in busy[1:])  # every update validated
    # the old way (val_agent_pairs 0) plays the validation pairs in the training envs, so the
    # batches after the first validation differ
    old = losses(tmp_path, data, agent, "old", val_every=1, val_agent_pairs=0)
    assert old[1][0] == quiet[1][0] and [loss for loss, _ in old] != [loss for loss, _ in quiet]


def test_agent_probe_is_the_same_pairs_every_time(data, agent):
    cfg = DiscriminatorConfig(batch_size=8, num_envs=2, val_agent_pairs=96)
    algo = StandaloneDiscriminator(cfg, data, agent, CPU, np.random.default_rng(0))
    torch.manual_seed(123)
    state = torch.get_rng_state()
    obs, act = algo._agent_probe()
    assert torch.equal(torch.get_rng_state(), state)  # the training's stream is untouched
    assert obs.shape == (96, 4, 84, 84) and obs.dtype == torch.uint8 and act.shape == (96,)
    again = StandaloneDiscriminator(cfg, data, agent, CPU, np.random.default_rng(9))
    obs2, act2 = again._agent_probe()  # e.g. after a resume
    assert torch.equal(obs, obs2) and torch.equal(act, act2)
    # every 16th step of 8 games: most pairs are other screens (only the games' still, alike
    # opening screens repeat; 74 of 96 differ)
    distinct = {bytes(o.numpy()) for o in obs}
    assert len(distinct) >= 0.6 * len(obs)


def test_remedy_flags_say_not_from_the_thesis():
    r = run_cli("train", "discriminator", "--help")
    assert r.returncode == 0, r.stderr
    text = " ".join(r.stdout.split())
    for flag in ("--label-smoothing", "--weight-decay", "--early-stop-patience", "--val-pairs"):
        assert flag in text
    assert text.count("NOT from the thesis") >= 3


def test_rollout_passes_the_hybrid_temperature():
    from invaders.cli import build_parser

    argv = ["rollout", "--hybrid", "a2c", "disc", "--out", "o", "--hybrid-temperature", "2.5"]
    assert build_parser().parse_args(argv).hybrid_temperature == 2.5
    assert build_parser().parse_args(argv[:-2]).hybrid_temperature == 1.0  # the thesis's r
