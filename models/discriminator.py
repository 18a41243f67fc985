"""The standalone discriminator of the hybrid agent (thesis 5.4.1, B.4).

Reads top to bottom as one update (:meth:`StandaloneDiscriminator.update`): 240 fresh pairs from
a trained agent playing (label 0) and 240 pairs drawn uniformly from the dataset (label 1), the
mean squared error of ``D = sigmoid(logit)`` against the labels, one Adam step. The agent is
any trained policy run (the thesis uses A2C, 5.4.1); the run's ``config.json`` and checkpoint
record which one.

Diagnostics (issue 15): at the validation cadence the row also holds the held-out accuracy on a
fixed set of validation-episode pairs and on a fixed set of the agent's pairs played in games of
its own (``val_agent_pairs``), their balanced mean
``val_acc``, the expected calibration error ``val_ece`` and the mean ``D`` and ``r = -ln(1 - D)``
on either. Options NOT from the thesis (off by default, see :class:`DiscriminatorConfig`): label
smoothing, weight decay, early stopping on ``val_acc`` and action negatives (issue 20: the
data's states paired with actions the person did not take, as further label-0 pairs).
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from collector.errors import InvadersError
from models.a2c import EnvRunner
from models.checkpoint import load_state
from models.common import RunDir
from models.configs import DiscriminatorConfig
from models.data import RecordingDataset
from models.loop import Kept, Trained, check_finite, fit
from models.networks import N_ACTIONS, Discriminator, discriminator_reward, network_for, slot
from models.policy import HybridPolicy, NetworkPolicy, Policy, hybrid_distribution

__all__ = [
    "DiscriminatorConfig",
    "StandaloneDiscriminator",
    "accuracy",
    "calibration",
    "expected_calibration_error",
    "reward_scale",
    "train",
]

#: Validation columns of ``metrics.csv`` ("" on rows without a validation).
VAL_COLUMNS = (
    "val_acc_data",
    "val_acc_agent",
    "val_acc",
    "val_ece",
    "val_d_data",
    "val_d_agent",
    "val_r_data",
    "val_r_agent",
)


@torch.inference_mode()
def accuracy(disc: Discriminator, obs: torch.Tensor, act: torch.Tensor, label: float) -> float:
    pred = torch.sigmoid(disc(obs, act)) > 0.5
    return float((pred == bool(label)).float().mean())


def expected_calibration_error(prob: np.ndarray, label: np.ndarray, bins: int = 10) -> float:
    """ECE of ``D``: the pairs are put in ``bins`` equal-width bins of ``D`` over [0, 1]; the
    ECE is the pair-weighted mean over bins of ``|share of data pairs - mean D|``. 0 when ``D``
    is calibrated; e.g. ``D = 0.9`` on 10 pairs of which 5 are data gives 0.4."""
    prob, label = np.asarray(prob, np.float64), np.asarray(label, np.float64)
    which = np.minimum((prob * bins).astype(np.int64), bins - 1)
    total = 0.0
    for b in np.unique(which):
        sel = which == b
        total += sel.sum() * abs(label[sel].mean() - prob[sel].mean())
    return float(total / len(prob))


def calibration(data_logit: torch.Tensor, agent_logit: torch.Tensor) -> dict[str, float | str]:
    """The validation columns from ``D``'s logits on held-out data pairs ``(N,)`` and on agent
    pairs ``(M,)`` (either may be empty: its columns are then "")."""
    d_logit = data_logit.detach().double().cpu()
    a_logit = agent_logit.detach().double().cpu()
    d, a = torch.sigmoid(d_logit).numpy(), torch.sigmoid(a_logit).numpy()
    row: dict[str, float | str] = dict.fromkeys(VAL_COLUMNS, "")
    accs = []
    for name, p, logit, label in (("data", d, d_logit, 1.0), ("agent", a, a_logit, 0.0)):
        if len(p):
            acc = float(((p > 0.5) == bool(label)).mean())
            accs.append(acc)
            row[f"val_acc_{name}"] = acc
            row[f"val_d_{name}"] = float(p.mean())
            row[f"val_r_{name}"] = float(discriminator_reward(logit).mean())
    if accs:
        row["val_acc"] = float(np.mean(accs))  # balanced: each side counts half
        row["val_ece"] = expected_calibration_error(
            np.concatenate([d, a]), np.concatenate([np.ones(len(d)), np.zeros(len(a))])
        )
    return row


@torch.inference_mode()
def reward_scale(
    policy: Policy, disc: Discriminator, obs, lam: float, temperature: float = 1.0
) -> dict[str, float]:
    """How ``r(s, a)`` compares with ``lam * pi(a|s)`` in eq. 5.1 on observations ``obs``
    (uint8 ``(B, 4, 84, 84)``), over all actions: their means, the mean share of ``r`` in the
    weight ``lam * pi + r``, and the hybrid's mean total variation from ``pi``. A share near 0
    means the hybrid is ``pi`` (as when ``D`` is near 0 on these states)."""
    pi, r = HybridPolicy(policy, disc, lam, temperature).parts(obs)
    w = lam * pi + r
    hybrid = hybrid_distribution(pi, r, lam)
    return {
        "mean_lam_pi": float((lam * pi).mean()),
        "mean_r": float(r.mean()),
        "median_r": float(r.median()),
        "r_share": float((r / w).mean()),
        "tv_from_pi": float(0.5 * (hybrid - pi).abs().sum(-1).mean()),
    }


def _head_logits(disc: Discriminator, h: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """``disc``'s logits ``(B,)`` from its trunk's features ``h`` and actions, as its
    ``forward`` computes them after the trunk."""
    onehot = F.one_hot(actions.long(), disc.n_actions).to(h.dtype)
    return disc.head(torch.cat([h, onehot], dim=1)).squeeze(-1)


class StandaloneDiscriminator:
    """B.4's discriminator training as a :class:`models.loop.Algorithm` (one update = one
    iteration of ``batch_size`` + ``batch_size`` pairs)."""

    kind = "discriminator"
    optimizers = {"optimizer": "discriminator"}  # noqa: RUF012 - read only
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
        self.disc = network_for(Discriminator, cfg.observation)(precision=cfg.precision).to(
            device, memory_format=torch.channels_last
        )
        # weight_decay 0 is Adam's own default: the thesis's optimiser exactly
        self.opt = torch.optim.Adam(
            self.disc.parameters(), lr=cfg.learning_rate, weight_decay=cfg.weight_decay
        )
        self.steps_per_batch = -(-cfg.batch_size // cfg.num_envs)
        self.runner: EnvRunner | None = None
        self.updates = 0
        # A fixed held-out set, drawn from its own stream so that the training batches are the
        # same as without it.
        self.val_obs: torch.Tensor | None = None
        self.val_act: torch.Tensor | None = None
        if len(data.val):
            pick = np.random.default_rng([cfg.seed, 15]).integers(0, len(data.val), cfg.val_pairs)
            vo, va = data.val.get(np.sort(pick))
            self.val_obs, self.val_act = torch.from_numpy(vo).to(device), torch.from_numpy(va)
            self.val_act = self.val_act.to(device)
        # the fixed held-out agent pairs, played on the first validation (see _agent_probe)
        self.val_agent: tuple[torch.Tensor, torch.Tensor] | None = None
        # early stopping (NOT from the thesis)
        self.best_acc = -1.0
        self.best_state: dict[str, torch.Tensor] | None = None
        self.best_update: int | None = None  # the iteration of best_state (None: not recorded)
        self.bad_validations = 0
        self.stopped = False

    @property
    def finished(self) -> bool:
        return self.stopped

    def start(self, game_seed: int) -> None:
        self.runner = EnvRunner(
            self.data.env_config, self.cfg.num_envs, self.device, game_seed, self.cfg.observation
        )

    def _agent_pairs(self) -> tuple[torch.Tensor, torch.Tensor]:
        assert self.runner is not None
        batch = self.runner.collect(self.agent.net.logits, self.steps_per_batch)
        keep = batch.valid.flatten() > 0
        n = self.cfg.batch_size
        return batch.obs.flatten(0, 1)[keep][:n], batch.actions.flatten()[keep][:n]

    #: games and step spacing of the fixed held-out agent pairs
    PROBE_ENVS, PROBE_STRIDE = 8, 16

    def _agent_probe(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``val_agent_pairs`` agent pairs, the same on every call and after a resume: the agent
        plays ``PROBE_ENVS`` games of its own (game seeds ``seed + 1_000_000 + i``, its own torch
        generator, so the training envs and the training's random stream are untouched) and
        every ``PROBE_STRIDE``-th valid step is kept. Consecutive steps of one game are nearly
        the same screen; the spacing makes the set closer to independent pairs."""
        n, k = self.cfg.val_agent_pairs, self.PROBE_ENVS
        steps = -(-n // k) * self.PROBE_STRIDE
        runner = EnvRunner(
            self.data.env_config, k, self.device, self.cfg.seed + 1_000_000, self.cfg.observation
        )
        try:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(self.cfg.seed + 1_000_000)
                batch = runner.collect(self.agent.net.logits, steps)
        finally:
            runner.close()
        obs = batch.obs[:: self.PROBE_STRIDE].flatten(0, 1)
        act = batch.actions[:: self.PROBE_STRIDE].flatten()
        keep = batch.valid[:: self.PROBE_STRIDE].flatten() > 0
        return obs[keep][:n].contiguous(), act[keep][:n].contiguous()

    def update(self) -> dict[str, Any]:
        cfg, dev = self.cfg, self.device
        a_obs, a_act = self._agent_pairs()
        obs, act = self.data.train.sample(len(a_act), self.rng)  # uniform over the data (B.4)
        d_obs, d_act = torch.from_numpy(obs).to(dev), torch.from_numpy(act).to(dev)
        weight = cfg.action_negatives
        if weight:
            prob, neg_prob = self._with_action_negatives(d_obs, d_act, a_obs, a_act)
        else:
            prob = torch.sigmoid(self.disc(torch.cat([d_obs, a_obs]), torch.cat([d_act, a_act])))
        labels = torch.cat([torch.ones(len(d_act)), torch.zeros(len(a_act))]).to(dev)
        # label smoothing (NOT from the thesis): targets 1 - e and e; e = 0 leaves 1 and 0
        eps = cfg.label_smoothing
        targets = torch.where(labels > 0, 1.0 - eps, eps) if eps else labels
        loss = ((prob - targets) ** 2).mean()  # B.4: mean squared error
        if weight:  # action negatives (NOT from the thesis): targets e (0), as the agent's pairs
            loss = loss + weight * ((neg_prob - eps) ** 2).mean()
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
            **dict.fromkeys(VAL_COLUMNS, ""),
        }
        if weight:
            row["action_negative_d"] = float(neg_prob.detach().mean())
        if self.updates % cfg.val_every == 0 or self.updates == cfg.iterations:
            row.update(self.validate())
            if cfg.early_stop_patience:
                self._track_best(float(row["val_acc"]))
        return row

    def _with_action_negatives(
        self, d_obs: torch.Tensor, d_act: torch.Tensor, a_obs: torch.Tensor, a_act: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``D`` on the B.4 pairs (data then agent, ``(2B,)``) and on the data states paired
        with an action the person did not take, ``a' = (a + k) mod 6`` with ``k`` uniform in
        1..5 (``(B,)``); the data states' trunk pass is shared. NOT from the thesis."""
        k = torch.from_numpy(self.rng.integers(1, N_ACTIONS, len(d_act))).to(d_act.device)
        other = (d_act + k) % N_ACTIONS
        h = self.disc.features(torch.cat([d_obs, a_obs]))
        prob = torch.sigmoid(_head_logits(self.disc, h, torch.cat([d_act, a_act])))
        return prob, torch.sigmoid(_head_logits(self.disc, h[: len(d_act)], other))

    @torch.inference_mode()
    def validate(self) -> dict[str, Any]:
        """The validation columns on the fixed held-out data pairs and the fixed held-out agent
        pairs (``val_agent_pairs`` 0: ``batch_size`` fresh pairs from the training envs); the
        discriminator is trained on neither."""
        self.disc.eval()
        empty = torch.zeros(0, device=self.device)
        data_logit = empty if self.val_obs is None else self.disc(self.val_obs, self.val_act)
        if self.cfg.val_agent_pairs:
            if self.val_agent is None:
                self.val_agent = self._agent_probe()
            agent_obs, agent_act = self.val_agent
        else:
            agent_obs, agent_act = self._agent_pairs()
        row = calibration(data_logit, self.disc(agent_obs, agent_act))
        self.disc.train()
        return row

    def _track_best(self, val_acc: float) -> None:
        if val_acc > self.best_acc:
            self.best_acc, self.bad_validations = val_acc, 0
            self.best_update = self.updates
            self.best_state = {k: v.detach().clone() for k, v in self.disc.state_dict().items()}
        else:
            self.bad_validations += 1
            self.stopped = self.bad_validations >= self.cfg.early_stop_patience

    def state_dict(self) -> dict[str, Any]:
        state: dict[str, Any] = {
            "discriminator": self.disc.state_dict(),
            "optimizer": self.opt.state_dict(),
        }
        if self.best_state is not None:  # early stopping: the weights the hybrid will use
            state["best_discriminator"] = self.best_state
            state["early_stop"] = {
                "best_acc": self.best_acc,
                "bad_validations": self.bad_validations,
                "stopped": self.stopped,
                "best_update": self.best_update,
            }
        return state

    def published(self) -> dict[str, dict]:
        # with early stopping, the best weights are the discriminator the hybrid uses
        return {"discriminator": slot(self.disc, self.best_state)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        load_state(self.disc, state["discriminator"], "the checkpoint")
        self.opt.load_state_dict(state["optimizer"])
        self.updates = int(state["update"])
        if "best_discriminator" in state:
            best = type(self.disc)()
            load_state(best, state["best_discriminator"], "the checkpoint")
            self.best_state = best.state_dict()
            stop = state.get("early_stop")
            if not isinstance(stop, dict) or not isinstance(stop.get("stopped"), bool):
                raise InvadersError("the checkpoint's early-stopping state is unreadable")
            self.best_acc = float(stop["best_acc"])
            self.bad_validations = int(stop["bad_validations"])
            self.stopped = stop["stopped"]
            best_update = stop.get("best_update")  # (absent from older checkpoints)
            self.best_update = best_update if isinstance(best_update, int) else None

    def kept(self) -> Kept:
        if self.best_state is None:
            return Kept(f"the last weights (iteration {self.updates:,})")
        if self.best_update is None:  # a checkpoint from before it was recorded
            return Kept(f"the weights with the best held-out accuracy ({self.best_acc:.3f})")
        return Kept(
            f"the weights of iteration {self.best_update:,} (best held-out accuracy "
            f"{self.best_acc:.3f})"
        )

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
) -> Trained:
    """Train the discriminator against ``agent`` (see :func:`models.policy.load_policy`) into
    ``run``; returns the iterations done (see :func:`models.loop.fit`), fewer than
    ``cfg.iterations`` when early stopping ended the run."""
    made: list[StandaloneDiscriminator] = []

    def make(rng: np.random.Generator) -> StandaloneDiscriminator:
        made.append(StandaloneDiscriminator(cfg, data, agent, device, rng))
        return made[-1]

    done = fit(
        make,
        run,
        config=cfg,
        total=cfg.iterations,
        env_config=data.env_config,
        resume=resume,
        record=record,
    )
    algo = made[-1]
    if algo.stopped:  # fit saved the checkpoint with the best weights; a resume stops too
        print(
            f"\nearly stopping: no better held-out accuracy in {cfg.early_stop_patience} "
            f"validations after {algo.updates:,} iterations",
            file=sys.stderr,
        )
    return done
