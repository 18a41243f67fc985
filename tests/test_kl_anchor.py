"""KL-regularised A2C from BC and BC-anchored GAIL (issue 32, items 3-5; NOT from the thesis).

Each recipe is tested on both observation kinds: on objects (small MLPs, a second or two) in
the default suite, on pixels (the Nature CNN) with ``-m slow``."""

import copy
import csv
import dataclasses
import json
import math
import shutil
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from collector.env import observation_shape
from collector.errors import InvadersError
from collector.outputs import write_json
from models.a2c import A2C, Batch, kl_to_reference
from models.a2c import train as train_a2c
from models.bc import BCConfig, bc_reference
from models.bc import train as train_bc
from models.common import RunDir, file_sha256
from models.configs import A2CConfig, GAILConfig, TRPOConfig
from models.data import RecordingDataset
from models.gail import GAIL
from models.gail import train as train_gail
from models.policy import AgentSpec, CheckpointRef, trained_episodes

from .conftest import SHORT, run_cli

CPU = torch.device("cpu")
#: a tiny A2C: 2 envs x 5 steps an update
TINY = {"num_envs": 2, "num_steps": 5, "save_every": 1000}
#: objects in the default suite; pixels (the CNN, ~10x the time) with -m slow
BOTH = [pytest.param("pixels", marks=pytest.mark.slow), "objects"]


@pytest.fixture(scope="module")
def bc(recording_path, tmp_path_factory):
    """``bc(observation)``: a BC run of a few updates on the tiny recording (SHORT's
    environment) with the data.json ``invaders train`` writes, its dataset, and its frozen
    policy as ``--init-from`` / ``--kl-to`` load it; made once per observation kind."""
    made = {}

    def get(observation: str) -> SimpleNamespace:
        if observation not in made:
            data = RecordingDataset(recording_path, val_fraction=0.5, observation=observation)
            run = tmp_path_factory.mktemp(f"bc-{observation}") / "bc"
            cfg = BCConfig(updates=4, batch_size=16, val_every=4, observation=observation)
            train_bc(cfg, data, RunDir(run, resume=False), CPU)
            write_json(run / "data.json", data.describe())
            policy, _ = bc_reference(str(run), "--kl-to", SHORT, CPU, observation)
            made[observation] = SimpleNamespace(run=run, data=data, policy=policy)
        return made[observation]

    return get


def metrics(run) -> list[dict[str, str]]:
    with open(run / "metrics.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def test_the_kl_term_is_the_exact_kl_from_pi_to_the_reference():
    """KL(pi || pi_BC) for pi uniform and pi_BC = (0.5, 0.1 x 5): (1/6)(ln(1/3) + 5 ln(10/6))
    = 0.242586 (the other direction would be 0.5 ln 3 + 0.5 ln 0.6 = 0.293893)."""
    pi = torch.zeros(1, 6)
    ref = torch.log(torch.tensor([[0.5, 0.1, 0.1, 0.1, 0.1, 0.1]]))
    worked = (math.log(1 / 3) + 5 * math.log(10 / 6)) / 6
    assert kl_to_reference(pi, ref).item() == pytest.approx(worked, abs=1e-6)
    assert worked == pytest.approx(0.242586, abs=1e-6)
    assert kl_to_reference(ref, pi).item() == pytest.approx(0.293893, abs=1e-6)
    assert kl_to_reference(ref, ref).item() == pytest.approx(0.0, abs=1e-7)


@pytest.mark.parametrize("observation", BOTH)
def test_kl_a2c_at_coef_0_starts_with_the_bc_distribution(bc, observation):
    made = bc(observation)
    policy, run = made.policy, str(made.run)
    assert not policy.net.training and not any(p.requires_grad for p in policy.net.parameters())
    cfg = A2CConfig(**TINY, observation=observation, init_from=run, kl_to=run, kl_coef=0.0)
    algo = A2C(cfg, SHORT, CPU, init=policy, reference=policy)
    obs, _ = made.data.val.get(np.arange(64))
    obs = torch.from_numpy(obs)
    with torch.no_grad():
        ours = torch.softmax(algo.learner.logits(obs), -1)
        theirs = policy.probabilities_t(obs)
    torch.testing.assert_close(ours, theirs, atol=1e-6, rtol=0)
    # the value head is A2C's fresh one; the trunk and the policy head are BC's exactly
    bc_state = policy.net.state_dict()
    for name, tensor in algo.learner.model.state_dict().items():
        if name in bc_state:
            assert torch.equal(tensor, bc_state[name]), name
        else:
            assert name.startswith("value.")
    algo.close()


@pytest.mark.parametrize("observation", BOTH)
def test_a_kl_coefficient_keeps_the_run_nearer_bc(bc, observation, tmp_path):
    """The same seed from BC's weights: the mean KL to BC over the updates after the first is
    smaller with beta = 1 than with beta = 0 (the first update's is 0 for both: it is measured
    on BC's own weights)."""
    run_bc = str(bc(observation).run)
    mean_kl = {}
    for beta in (0.0, 1.0):
        run = tmp_path / f"beta{beta:g}"
        cfg = A2CConfig(
            **TINY, steps=40, learning_rate=3e-3, observation=observation, init_from=run_bc,
            kl_to=run_bc, kl_coef=beta,
        )  # fmt: skip
        train_a2c(cfg, RunDir(run, resume=False), CPU, env_config=SHORT)
        rows = metrics(run)
        assert len(rows) == 4 and float(rows[0]["kl_to_bc"]) == pytest.approx(0.0, abs=1e-6)
        mean_kl[beta] = np.mean([float(r["kl_to_bc"]) for r in rows[1:]])
    assert mean_kl[0.0] > 0 and mean_kl[1.0] < mean_kl[0.0], mean_kl


@pytest.mark.parametrize("observation", BOTH)
def test_resuming_a_kl_run_loads_the_same_frozen_bc(bc, observation, tmp_path):
    made = bc(observation)
    frozen = tmp_path / "bc"
    shutil.copytree(made.run, frozen)
    run = tmp_path / "kl"
    cfg = A2CConfig(**TINY, steps=10, observation=observation, kl_to=str(frozen), kl_coef=0.5)
    train_a2c(cfg, RunDir(run, resume=False), CPU, env_config=SHORT)
    saved = json.loads((run / "config.json").read_text())
    assert saved["config"]["kl_to"] == str(frozen) and saved["config"]["kl_coef"] == 0.5
    assert saved["kl_to_sha256"] == file_sha256(frozen / "checkpoint.pt")
    # the KL run learned toward a policy of BC's episodes: it counts them as seen (in_sample)
    seen = trained_episodes(AgentSpec(CheckpointRef.of(run)))
    assert seen and seen == trained_episodes(AgentSpec(CheckpointRef.of(frozen)))
    train_a2c(cfg.replace(steps=20), RunDir(run, resume=True), CPU, env_config=SHORT, resume=True)
    rows = metrics(run)
    assert [r["update"] for r in rows] == ["1", "2"] and all(r["kl_to_bc"] for r in rows)
    # the frozen BC changed under the run: its resume is refused, in one sentence
    ckpt = torch.load(frozen / "checkpoint.pt", weights_only=True)
    ckpt["update"] += 1
    torch.save(ckpt, frozen / "checkpoint.pt")
    with pytest.raises(InvadersError, match="has changed since it was named"):
        train_a2c(
            cfg.replace(steps=30), RunDir(run, resume=True), CPU, env_config=SHORT, resume=True
        )
    assert len(metrics(run)) == 2


def test_an_init_from_that_is_not_a_bc_run_of_this_run_is_refused(bc, tmp_path):
    made = bc("objects")
    with pytest.raises(InvadersError, match="another environment than this run"):
        other = dataclasses.replace(SHORT, max_episode_frames=800)
        bc_reference(str(made.run), "--init-from", other, CPU, "objects")
    with pytest.raises(InvadersError, match=r"trained on object state.*not pixels"):
        bc_reference(str(made.run), "--init-from", SHORT, CPU, "pixels")
    # a resumed run names the sha256 it recorded: a BC file that differs is refused
    with pytest.raises(InvadersError, match=r"has changed since it was named.*trained against"):
        bc_reference(str(made.run), "--kl-to", SHORT, CPU, "objects", sha256="0" * 64)
    with pytest.raises(InvadersError, match="--kl-coef needs --kl-to"):
        train_a2c(A2CConfig(**TINY, kl_coef=1.0), RunDir(tmp_path / "x", resume=False), CPU)
    # a run of another kind (the BC run's files relabelled a2c: refused on its kind alone)
    a2c = tmp_path / "a2c"
    shutil.copytree(made.run, a2c)
    ckpt = torch.load(a2c / "checkpoint.pt", weights_only=True)
    torch.save({**ckpt, "kind": "a2c"}, a2c / "checkpoint.pt")
    config = json.loads((a2c / "config.json").read_text())
    (a2c / "config.json").write_text(json.dumps({**config, "kind": "a2c"}))
    r = run_cli(
        "train", "a2c", "--init-from", str(a2c), "--max-frames", "700", "--observation",
        "objects", "--out", str(tmp_path / "refused"), "--steps", "10", "--device", "cpu",
    )  # fmt: skip
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "--init-from needs a bc run" in r.stderr and "'a2c'" in r.stderr
    assert not (tmp_path / "refused").exists()


def _batch(observation: str, t: int = 3, n: int = 2, seed: int = 0) -> Batch:
    """Random observations, actions and rewards: what an update reads of a batch."""
    g = torch.Generator().manual_seed(seed)
    shape = observation_shape(SHORT, observation)

    def observations(*lead: int) -> torch.Tensor:
        if observation == "pixels":
            return torch.randint(0, 256, (*lead, *shape), dtype=torch.uint8, generator=g)
        return torch.rand((*lead, *shape), generator=g)

    return Batch(
        obs=observations(t, n),
        actions=torch.randint(0, 6, (t, n), generator=g),
        rewards=torch.rand((t, n), generator=g),
        terminated=torch.zeros(t, n),
        truncated=torch.zeros(t, n),
        valid=torch.ones(t, n),
        last_obs=observations(n),
    )


def test_kl_in_reward_takes_beta_kl_of_each_state_from_that_steps_reward(bc):
    """--kl-in-reward: the update equals the loss-only update on the rewards
    ``r_t - beta KL(pi(.|s_t) || pi_BC(.|s_t))``, the KL from the weights before the step, and
    0 taken from a step masked out (the reset step after a game's end)."""
    made = bc("objects")
    beta, run = 0.4, str(made.run)
    cfg = A2CConfig(**TINY, observation="objects", kl_to=run, kl_coef=beta, kl_in_reward=True)
    algo = A2C(cfg, SHORT, CPU, init=made.policy, reference=made.policy)
    learner = algo.learner
    with torch.no_grad():  # move pi off BC, so that the KL is not 0
        for p in learner.model.policy.parameters():
            p.add_(0.3 * torch.randn_like(p))
    plain = copy.deepcopy(learner)
    plain.cfg = cfg.replace(kl_in_reward=False)
    batch = _batch("objects")
    batch.valid[1, 0] = 0.0
    with torch.no_grad():
        flat = batch.obs.flatten(0, 1)
        kl = kl_to_reference(learner.logits(flat), made.policy.net.logits(flat)).view(3, 2)
    assert float(kl.min()) > 1e-3
    taken = batch.rewards - beta * kl * batch.valid
    assert taken[1, 0] == batch.rewards[1, 0]
    in_reward = learner.update(batch, batch.rewards)
    as_plain = plain.update(batch, taken)
    assert in_reward == pytest.approx(as_plain, abs=1e-6)
    for (name, ours), theirs in zip(
        learner.model.state_dict().items(), plain.model.state_dict().values(), strict=True
    ):
        torch.testing.assert_close(ours, theirs, atol=1e-6, rtol=0, msg=name)
    algo.close()


def test_kl_coef_end_moves_beta_on_a_line_and_bad_pairs_are_refused(bc, tmp_path):
    run = str(bc("objects").run)
    cfg = A2CConfig(**TINY, steps=100, observation="objects", kl_to=run, kl_coef=1.0)
    scheduled = A2C(cfg.replace(kl_coef_end=0.2), SHORT, CPU)
    assert [scheduled.kl_coef_at(s) for s in (0, 50, 100, 500)] == pytest.approx(
        [1.0, 0.6, 0.2, 0.2]
    )
    assert A2C(cfg, SHORT, CPU).kl_coef_at(50) == 1.0  # -1: constant
    with pytest.raises(InvadersError, match="--kl-in-reward needs --kl-coef"):
        train_a2c(
            A2CConfig(**TINY, kl_in_reward=True, kl_to=run),
            RunDir(tmp_path / "a", resume=False),
            CPU,
        )
    with pytest.raises(InvadersError, match="--val-every needs --kl-to or --init-from"):
        train_a2c(A2CConfig(**TINY, val_every=5), RunDir(tmp_path / "b", resume=False), CPU)
    bare = tmp_path / "bare"
    shutil.copytree(run, bare)
    (bare / "data.json").unlink()
    with pytest.raises(InvadersError, match=r"has no data\.json"):
        train_a2c(
            A2CConfig(**TINY, observation="objects", init_from=str(bare), val_every=5),
            RunDir(tmp_path / "c", resume=False), CPU, env_config=SHORT,
        )  # fmt: skip


def test_val_every_scores_the_validation_episodes_of_the_bc_run(bc):
    from models.bc import validation_split

    made = bc("objects")
    val = validation_split(str(made.run), "--kl-to", "objects")
    assert len(val) == len(made.data.val) > 0
    ours, theirs = val.get(np.arange(len(val))), made.data.val.get(np.arange(len(val)))
    assert all(np.array_equal(a, b) for a, b in zip(ours, theirs, strict=True))


@pytest.mark.slow
def test_val_every_logs_the_likelihood_of_bcs_validation_episodes(bc, tmp_path):
    """--val-every 3 on a run of 4 updates: val_loglik at updates 3 and 4 (the last) only, the
    last one the final policy's log-likelihood on the BC run's validation episodes, and the
    scheduled beta in kl_coef."""
    from models.bc import evaluate as evaluate_bc
    from models.policy import load_policy

    made = bc("objects")
    run, out = str(made.run), tmp_path / "kl"
    cfg = A2CConfig(
        **TINY, steps=40, observation="objects", init_from=run, kl_to=run, kl_coef=0.5,
        kl_coef_end=0.1, val_every=3,
    )  # fmt: skip
    train_a2c(cfg, RunDir(out, resume=False), CPU, env_config=SHORT)
    rows = metrics(out)
    assert [bool(r["val_loglik"]) for r in rows] == [False, False, True, True]
    assert [float(r["kl_coef"]) for r in rows] == pytest.approx([0.5, 0.4, 0.3, 0.2])
    final = load_policy(str(out), CPU)
    val = evaluate_bc(final.net.logits, made.data.val, CPU, 4_000)
    assert float(rows[-1]["val_loglik"]) == pytest.approx(val["loglik"], abs=1e-5)
    assert -math.log(6) - 1 < val["loglik"] < 0


@pytest.mark.parametrize("observation", BOTH)
def test_bc_anchored_gail_starts_at_bc_and_adds_c_times_the_nll(bc, observation):
    """The generator starts at BC's trunk and policy head; with the policy head zeroed (every
    action 1/6) the BC loss is ln 6 on any minibatch, and the A2C loss with --bc-coef C is the
    loss without it plus C ln 6."""
    made = bc(observation)
    c = 0.7
    cfg = GAILConfig(
        num_envs=2, num_steps=3, observation=observation, init_from=str(made.run), bc_coef=c,
        bc_batch_size=8,
    )  # fmt: skip
    gail = GAIL(cfg, made.data, CPU, np.random.default_rng(0), init=made.policy)
    model = gail.generator.model
    bc_state = made.policy.net.state_dict()
    own = model.state_dict()
    assert all(torch.equal(own[k], bc_state[k]) for k in bc_state)
    with torch.no_grad():
        model.policy.weight.zero_()
        model.policy.bias.zero_()
    plain = copy.deepcopy(gail.generator)
    plain.anchor = None
    batch = _batch(observation)
    anchored = gail.generator.update(batch, batch.rewards)
    without = plain.update(batch, batch.rewards)
    assert anchored["bc_loss"] == pytest.approx(math.log(6), abs=1e-6)
    assert anchored["loss"] == pytest.approx(without["loss"] + c * math.log(6), abs=1e-5)
    gail.close()


@pytest.mark.parametrize("observation", BOTH)
def test_trpo_gail_takes_a_bc_step_of_its_own_and_resumes(bc, observation, tmp_path):
    made = bc(observation)
    run = tmp_path / "gail"
    cfg = GAILConfig(
        generator=TRPOConfig(), num_envs=1, num_steps=4, g_steps=1, steps=4, save_every=1000,
        observation=observation, init_from=str(made.run), bc_coef=1.0, bc_batch_size=8,
        disc_overlap="off",
    )  # fmt: skip
    train_gail(cfg, made.data, RunDir(run, resume=False), CPU)
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    assert "bc_optimizer" in ckpt
    saved = json.loads((run / "config.json").read_text())
    assert saved["init_from_sha256"] == file_sha256(made.run / "checkpoint.pt")
    train_gail(cfg.replace(steps=8), made.data, RunDir(run, resume=True), CPU, resume=True)
    rows = metrics(run)
    assert len(rows) == 2 and all(0 < float(r["bc_loss"]) < 10 for r in rows)


@pytest.mark.slow
def test_per_player_recipes_start_from_the_pooled_run(identify_players, tmp_path):
    """The per-player forms, as a user runs them: GAIL on one player's episodes (--player)
    anchored to BC and started from the pooled BC run; A2C started from the pooled run and
    regularised toward that player's BC run. Each counts what its BC runs saw as seen."""
    common = ["--data", str(identify_players), "--val-per-player", "--observation", "objects"]
    device = ["--device", "cpu"]
    pooled, steady, gail, kl = (tmp_path / n for n in ("pooled", "bc-steady", "gail", "kl"))
    r = run_cli("train", "bc", *common, "--out", str(pooled), "--updates", "5", *device)
    assert r.returncode == 0, r.stderr
    r = run_cli(
        "train", "bc", *common, "--player", "steady", "--init-from", str(pooled), "--out",
        str(steady), "--updates", "5", *device,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    r = run_cli(
        "train", "gail", *common, "--player", "steady", "--init-from", str(pooled), "--bc-coef",
        "1", "--out", str(gail), "--steps", "20", "--num-envs", "2", "--num-steps", "5", *device,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    players = {f["player"] for f in json.loads((gail / "data.json").read_text())["files"]}
    assert players == {"steady"} and all(row["bc_loss"] for row in metrics(gail))
    r = run_cli(
        "train", "a2c", "--observation", "objects", "--max-frames", "2400", "--init-from",
        str(pooled), "--kl-to", str(steady), "--kl-coef", "0.1", "--out", str(kl), "--steps",
        "20", "--num-envs", "2", "--num-steps", "5", *device,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    saved = json.loads((kl / "config.json").read_text())
    assert saved["init_from_sha256"] == file_sha256(pooled / "checkpoint.pt")
    assert saved["kl_to_sha256"] == file_sha256(steady / "checkpoint.pt")
    seen = {run: trained_episodes(AgentSpec(CheckpointRef.of(run))) for run in (pooled, gail, kl)}
    assert seen[gail] >= seen[pooled] and seen[kl] >= seen[pooled]
