"""Generative adversarial imitation learning (thesis 2.3.2, 3.1, B.2; mixed reward 5.3).

Each iteration: ``g_steps`` generator updates on the reward ``-ln(1 - D(s,a) + alpha)``
(plus ``beta`` x the shaped game reward, 5.3), then ``d_steps`` discriminator updates, each on
the generator's pairs from those rollouts and as many pairs drawn from the dataset (label 1 =
human/data, 0 = generated). The generator is A2C (the thesis's modification, default) or TRPO
(the original GAIL).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from torch.nn import functional as F

from collector.env import EnvConfig
from collector.errors import InvadersError
from models.a2c import A2CConfig, RolloutCollector, a2c_loss, a2c_step, make_model
from models.bc import evaluate
from models.common import (
    Progress,
    RunDir,
    check_finite,
    load_checkpoint,
    load_state,
    restore_rng,
    rng_state,
    save_checkpoint,
    save_on_interrupt,
)
from models.data import RecordingDataset
from models.networks import Discriminator, gail_reward
from models.trpo import TRPOGenerator, TRPOSettings


@dataclass
class GAILConfig:
    steps: int = 2_000_000  # generator agent steps
    generator: str = "a2c"  # "a2c" (thesis 3.1.2) or "trpo" (original GAIL)
    num_envs: int = 4
    num_steps: int = 20
    g_steps: int = 3  # generator updates per iteration (B.2)
    d_steps: int = 1  # discriminator updates per iteration (B.2)
    alpha: float = 1e-8  # keeps the log finite
    beta: float = 0.0  # mixed reward r + beta * R_true (5.3)
    gamma: float | None = None  # None: 0.99 for A2C (B.3), 0.995 for TRPO (B.2)
    # A2C generator. Lower than plain A2C's 7e-4: at 7e-4 Adam collapses the generator's entropy
    # within ~10 updates on the GAIL reward (measured; the thesis gives no rate).
    learning_rate: float = 1e-4
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    disc_learning_rate: float = 2.5e-4
    max_kl: float = 0.01  # TRPO generator (B.2)
    # The GAIL reward is dense and always positive (~0.7 a step at D = 0.5), so raw A2C
    # advantages are tens of times larger than on the game reward and the generator's entropy
    # collapses within a few updates. Normalising them per batch (as TRPO does) prevents that.
    normalize_advantages: bool = True
    val_every: int = 10  # iterations between validation log-likelihoods
    val_max_steps: int = 2_000
    seed: int = 0
    save_every: int = 50  # iterations
    env: dict = field(default_factory=lambda: dataclasses.asdict(EnvConfig()))

    def __post_init__(self) -> None:
        if self.generator not in ("a2c", "trpo"):
            raise InvadersError(f"--generator must be a2c or trpo, not {self.generator!r}")
        if self.gamma is None:
            self.gamma = 0.99 if self.generator == "a2c" else 0.995


def discriminator_update(
    disc: Discriminator,
    opt: torch.optim.Optimizer,
    gen_obs: torch.Tensor,
    gen_act: torch.Tensor,
    data_obs: torch.Tensor,
    data_act: torch.Tensor,
) -> dict[str, float]:
    """One BCE step: data pairs labelled 1, generator pairs labelled 0."""
    logits = disc(torch.cat([data_obs, gen_obs]), torch.cat([data_act, gen_act]))
    labels = torch.cat([torch.ones(len(data_act)), torch.zeros(len(gen_act))]).to(logits.device)
    loss = F.binary_cross_entropy_with_logits(logits, labels)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    with torch.no_grad():
        pred = logits > 0
        n = len(data_act)
        return {
            "disc_loss": float(loss.detach()),
            "disc_acc_data": float(pred[:n].float().mean()),
            "disc_acc_gen": float((~pred[n:]).float().mean()),
        }


def train(
    cfg: GAILConfig, data: RecordingDataset, run: RunDir, device: torch.device, resume: bool = False
) -> int:
    env_config = data.env_config
    cfg.env = dataclasses.asdict(env_config)
    rng = np.random.default_rng(cfg.seed)
    torch.manual_seed(cfg.seed)
    if cfg.generator == "a2c":
        model = make_model(device)
        gen_opt = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate, eps=1e-5)
        logits_fn = model.logits
        a2c_cfg = A2CConfig(gamma=cfg.gamma, ent_coef=cfg.ent_coef, vf_coef=cfg.vf_coef)
        a2c_cfg.normalize_advantages = cfg.normalize_advantages
    else:
        trpo = TRPOGenerator(TRPOSettings(gamma=cfg.gamma, max_kl=cfg.max_kl), device)
        logits_fn = trpo.logits
    disc = Discriminator().to(device, memory_format=torch.channels_last)
    disc_opt = torch.optim.Adam(disc.parameters(), lr=cfg.disc_learning_rate)
    step = iteration = 0

    def generator_state() -> dict:
        if cfg.generator == "a2c":
            return {"model": model.state_dict(), "optimizer": gen_opt.state_dict()}
        return {"policy": trpo.policy.state_dict(), "trpo": trpo.state_dict()}

    if resume:
        ckpt = load_checkpoint(run.checkpoint, "gail", env_config.agent_obs_shape)
        if ckpt.get("generator") != cfg.generator:
            raise InvadersError(f"{run.checkpoint} has a {ckpt.get('generator')} generator")
        if cfg.generator == "a2c":
            load_state(model, ckpt["model"], run.checkpoint)
            gen_opt.load_state_dict(ckpt["optimizer"])
        else:
            trpo.load_state_dict(ckpt["trpo"])
        load_state(disc, ckpt["discriminator"], run.checkpoint)
        disc_opt.load_state_dict(ckpt["disc_optimizer"])
        step, iteration = int(ckpt["step"]), int(ckpt["iteration"])
        restore_rng(rng, ckpt["rng"])
        run.truncate_metrics(step)

    def save() -> None:
        save_checkpoint(
            run.checkpoint,
            "gail",
            {
                **generator_state(),
                "generator": cfg.generator,
                "discriminator": disc.state_dict(),
                "disc_optimizer": disc_opt.state_dict(),
                "step": step,
                "iteration": iteration,
                "rng": rng_state(rng),
                "obs_shape": list(env_config.agent_obs_shape),
                "env_config": env_config.to_json(),
            },
        )

    collector = RolloutCollector(env_config, cfg.num_envs, device, seed=cfg.seed + iteration * 1009)
    progress = Progress(cfg.steps, start=step)
    batch = cfg.num_envs * cfg.num_steps
    val = {"loglik": float("nan"), "acc": float("nan")}
    t_last = time.perf_counter()
    with save_on_interrupt(save, progress.close, collector.close, run.close):
        while step < cfg.steps:
            gen_pairs = []
            gen_stats: dict[str, float] = {}
            rewards_seen = []
            for _ in range(cfg.g_steps):
                ro = collector.collect(logits_fn, cfg.num_steps)
                with torch.no_grad():
                    d_logit = disc(ro.obs.flatten(0, 1), ro.actions.flatten()).view_as(ro.rewards)
                    reward = gail_reward(d_logit, cfg.alpha) + cfg.beta * ro.rewards  # 2.3.2, 5.3
                    reward = reward * ro.valid
                rewards_seen.append(float(reward.sum() / ro.valid.sum().clamp(min=1)))
                if cfg.generator == "a2c":
                    losses = a2c_loss(model, ro, reward, a2c_cfg)
                    check_finite(losses["loss"], "the generator loss", step, run)
                    a2c_step(model, gen_opt, losses, cfg.max_grad_norm)
                    gen_stats = {k: float(v.detach()) for k, v in losses.items()}
                else:
                    gen_stats = trpo.update(ro, reward)
                    check_finite(torch.tensor(gen_stats["loss"]), "the TRPO surrogate", step, run)
                keep = ro.valid.flatten() > 0
                gen_pairs.append((ro.obs.flatten(0, 1)[keep], ro.actions.flatten()[keep]))
                step += batch
            gen_obs = torch.cat([o for o, _ in gen_pairs])
            gen_act = torch.cat([a for _, a in gen_pairs])
            for _ in range(cfg.d_steps):
                obs, act = data.train.sample(len(gen_act), rng)  # as many data pairs (B.2)
                d_stats = discriminator_update(
                    disc,
                    disc_opt,
                    gen_obs,
                    gen_act,
                    torch.from_numpy(obs).to(device),
                    torch.from_numpy(act).to(device),
                )
                check_finite(
                    torch.tensor(d_stats["disc_loss"]), "the discriminator loss", step, run
                )
            iteration += 1
            now = time.perf_counter()
            fps, t_last = batch * cfg.g_steps / (now - t_last), now
            row = {
                "iteration": iteration,
                "steps": step,
                "fps": fps,
                **gen_stats,
                **d_stats,
                "gail_reward": float(np.mean(rewards_seen)),
                **collector.stats(),
                "val_loglik": "",
                "val_acc": "",
            }
            if iteration % cfg.val_every == 0 or step >= cfg.steps:
                val = evaluate(logits_fn, data.val, device, cfg.val_max_steps)
                row.update(val_loglik=val["loglik"], val_acc=val["acc"])
            run.log(row)
            progress.update(step, val_loglik=val["loglik"], disc_acc=d_stats["disc_acc_gen"])
            if iteration % cfg.save_every == 0:
                save()
            t_last = time.perf_counter()
        save()
    return step
