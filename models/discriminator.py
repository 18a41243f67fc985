"""The standalone discriminator of the hybrid agent (thesis 5.4.1, B.4).

Reads top to bottom as one update (:meth:`StandaloneDiscriminator.update`): 240 fresh pairs from
a trained agent playing (label 0) and 240 pairs drawn uniformly from the dataset (label 1), the
mean squared error of ``D = sigmoid(logit)`` against the labels, one Adam step. The agent is
any trained policy run (the thesis uses A2C, 5.4.1); the run's ``config.json`` and checkpoint
record which one.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from models.a2c import EnvRunner
from models.common import RunDir, load_state
from models.configs import DiscriminatorConfig
from models.data import RecordingDataset
from models.loop import check_finite, fit
from models.networks import Discriminator
from models.policy import NetworkPolicy

__all__ = ["DiscriminatorConfig", "StandaloneDiscriminator", "accuracy", "train"]


@torch.inference_mode()
def accuracy(disc: Discriminator, obs: torch.Tensor, act: torch.Tensor, label: float) -> float:
    pred = torch.sigmoid(disc(obs, act)) > 0.5
    return float((pred == bool(label)).float().mean())


class StandaloneDiscriminator:
    """B.4's discriminator training as a :class:`models.loop.Algorithm` (one update = one
    iteration of ``batch_size`` + ``batch_size`` pairs)."""

    kind = "discriminator"
    unit = "iterations"
    steps_per_update = 1
    figures = ("loss", "accuracy")

    def __init__(
        self,
        cfg: DiscriminatorConfig,
        data: RecordingDataset,
        agent: NetworkPolicy,
        device: torch.device,
        rng: np.random.Generator,
    ):
        self.cfg, self.data, self.agent, self.device, self.rng = cfg, data, agent, device, rng
        self.disc = Discriminator().to(device, memory_format=torch.channels_last)
        self.opt = torch.optim.Adam(self.disc.parameters(), lr=cfg.learning_rate)
        self.steps_per_batch = -(-cfg.batch_size // cfg.num_envs)
        self.runner: EnvRunner | None = None
        self.updates = 0

    def start(self, game_seed: int) -> None:
        self.runner = EnvRunner(self.data.env_config, self.cfg.num_envs, self.device, game_seed)

    def _agent_pairs(self) -> tuple[torch.Tensor, torch.Tensor]:
        assert self.runner is not None
        batch = self.runner.collect(self.agent.net.logits, self.steps_per_batch)
        keep = batch.valid.flatten() > 0
        n = self.cfg.batch_size
        return batch.obs.flatten(0, 1)[keep][:n], batch.actions.flatten()[keep][:n]

    def update(self) -> dict[str, Any]:
        cfg, dev = self.cfg, self.device
        a_obs, a_act = self._agent_pairs()
        obs, act = self.data.train.sample(len(a_act), self.rng)  # uniform over the data (B.4)
        d_obs, d_act = torch.from_numpy(obs).to(dev), torch.from_numpy(act).to(dev)
        prob = torch.sigmoid(self.disc(torch.cat([d_obs, a_obs]), torch.cat([d_act, a_act])))
        labels = torch.cat([torch.ones(len(d_act)), torch.zeros(len(a_act))]).to(dev)
        loss = ((prob - labels) ** 2).mean()  # B.4: mean squared error
        check_finite(loss, "the discriminator loss")
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.updates += 1
        with torch.no_grad():
            acc = float(((prob > 0.5) == labels.bool()).float().mean())
        row: dict[str, Any] = {
            "steps": self.updates,
            "loss": float(loss.detach()),
            "accuracy": acc,
            "val_acc_data": "",
            "val_acc_agent": "",
        }
        if self.updates % cfg.val_every == 0 or self.updates == cfg.iterations:
            self.disc.eval()
            if len(self.data.val):
                vo, va = self.data.val.sample(cfg.batch_size, np.random.default_rng(self.updates))
                row["val_acc_data"] = accuracy(
                    self.disc, torch.from_numpy(vo).to(dev), torch.from_numpy(va).to(dev), 1.0
                )
            fresh_obs, fresh_act = self._agent_pairs()  # pairs the discriminator has not seen
            row["val_acc_agent"] = accuracy(self.disc, fresh_obs, fresh_act, 0.0)
            self.disc.train()
        return row

    def state_dict(self) -> dict[str, Any]:
        return {"discriminator": self.disc.state_dict(), "optimizer": self.opt.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        load_state(self.disc, state["discriminator"], "the checkpoint")
        self.opt.load_state_dict(state["optimizer"])
        self.updates = int(state["update"])

    def close(self) -> None:
        if self.runner is not None:
            self.runner.close()


def train(
    cfg: DiscriminatorConfig,
    data: RecordingDataset,
    agent: NetworkPolicy,
    run: RunDir,
    device: torch.device,
    resume: bool = False,
    record: dict[str, Any] | None = None,
) -> int:
    """Train the discriminator against ``agent`` (see :func:`models.policy.load_policy`) into
    ``run``; returns the iterations done (see :func:`models.loop.fit`)."""
    return fit(
        lambda rng: StandaloneDiscriminator(cfg, data, agent, device, rng),
        run,
        config=cfg,
        total=cfg.iterations,
        env_config=data.env_config,
        resume=resume,
        record=record,
    )
