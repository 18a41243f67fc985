"""The standalone discriminator of the hybrid agent (thesis 5.4.1, B.4).

It learns to tell a trained A2C agent's state-action pairs (label 0) from a dataset's (label 1):
each iteration, 240 fresh pairs from the agent playing and 240 pairs drawn uniformly from the
dataset, mean squared error of ``D = sigmoid(logit)`` against the labels, Adam.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from models.a2c import RolloutCollector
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
from models.networks import Discriminator
from models.policy import load_policy


@dataclass
class DiscriminatorConfig:
    iterations: int = 30_000  # the thesis's discriminator converged by 30,000 (fig. 5.4)
    batch_size: int = 240  # agent pairs and dataset pairs each (B.4)
    learning_rate: float = 1e-4
    num_envs: int = 8  # envs the agent plays in to produce its pairs
    val_every: int = 100
    seed: int = 0
    save_every: int = 500


@torch.inference_mode()
def accuracy(disc: Discriminator, obs: torch.Tensor, act: torch.Tensor, label: float) -> float:
    pred = torch.sigmoid(disc(obs, act)) > 0.5
    return float((pred == bool(label)).float().mean())


def train(
    cfg: DiscriminatorConfig,
    data: RecordingDataset,
    agent_path: str,
    run: RunDir,
    device: torch.device,
    resume: bool = False,
) -> int:
    env_config = data.env_config
    torch.manual_seed(cfg.seed)  # before building networks: their init is seeded too
    rng = np.random.default_rng(cfg.seed)
    agent = load_policy(agent_path, device, env_config)
    disc = Discriminator().to(device, memory_format=torch.channels_last)
    opt = torch.optim.Adam(disc.parameters(), lr=cfg.learning_rate)
    it = 0
    if resume:
        ckpt = load_checkpoint(run.checkpoint, "discriminator", env_config.agent_obs_shape)
        load_state(disc, ckpt["discriminator"], run.checkpoint)
        opt.load_state_dict(ckpt["optimizer"])
        it = int(ckpt["step"])
        restore_rng(rng, ckpt["rng"])
        run.truncate_metrics(it)

    def save() -> None:
        save_checkpoint(
            run.checkpoint,
            "discriminator",
            {
                "discriminator": disc.state_dict(),
                "optimizer": opt.state_dict(),
                "step": it,
                "rng": rng_state(rng),
                "obs_shape": list(env_config.agent_obs_shape),
                "env_config": env_config.to_json(),
                "agent": str(agent_path),
            },
        )

    collector = RolloutCollector(env_config, cfg.num_envs, device, seed=cfg.seed + it * 1009)
    steps_per_batch = -(-cfg.batch_size // cfg.num_envs)
    progress = Progress(cfg.iterations, unit="iterations", start=it)
    with save_on_interrupt(save, progress.close, collector.close, run.close):
        while it < cfg.iterations:
            ro = collector.collect(agent.net.logits, steps_per_batch)
            keep = ro.valid.flatten() > 0
            a_obs = ro.obs.flatten(0, 1)[keep][: cfg.batch_size]
            a_act = ro.actions.flatten()[keep][: cfg.batch_size]
            obs, act = data.train.sample(len(a_act), rng)
            d_obs, d_act = torch.from_numpy(obs).to(device), torch.from_numpy(act).to(device)
            prob = torch.sigmoid(disc(torch.cat([d_obs, a_obs]), torch.cat([d_act, a_act])))
            labels = torch.cat([torch.ones(len(d_act)), torch.zeros(len(a_act))]).to(device)
            loss = ((prob - labels) ** 2).mean()  # B.4: mean squared error
            check_finite(loss, "the discriminator loss", it, run)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            it += 1
            with torch.no_grad():
                pred = prob > 0.5
                acc = float((pred == labels.bool()).float().mean())
            row = {
                "steps": it,
                "loss": float(loss.detach()),
                "accuracy": acc,
                "val_acc_data": "",
                "val_acc_agent": "",
            }
            if it % cfg.val_every == 0 or it == cfg.iterations:
                disc.eval()
                if len(data.val):
                    vo, va = data.val.sample(cfg.batch_size, np.random.default_rng(it))
                    row["val_acc_data"] = accuracy(
                        disc, torch.from_numpy(vo).to(device), torch.from_numpy(va).to(device), 1.0
                    )
                fresh = collector.collect(agent.net.logits, steps_per_batch)  # unseen pairs
                ok = fresh.valid.flatten() > 0
                row["val_acc_agent"] = accuracy(
                    disc, fresh.obs.flatten(0, 1)[ok], fresh.actions.flatten()[ok], 0.0
                )
                disc.train()
            run.log(row)
            progress.update(it, loss=row["loss"], acc=acc)
            if it % cfg.save_every == 0:
                save()
        save()
    return it
