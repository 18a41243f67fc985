"""Behavioural cloning (thesis 2.3.1): maximum likelihood of recorded actions given states.

``L = -(1/M) sum_t ln pi(a_t | s_t)`` over minibatches of recorded (s, a); the validation
log-likelihood (mean nats per step over held-out episodes) is the thesis's policy likelihood
(4.5) on unseen data. BC overfits noisy data (it grows confident where the data hold random
actions), so the checkpoint also keeps the weights with the best validation log-likelihood, and
those are the policy that ``load_policy`` returns for a BC run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional as F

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
from models.data import RecordingDataset, Split
from models.networks import PolicyNet


@dataclass
class BCConfig:
    steps: int = 5_000  # gradient updates
    batch_size: int = 64
    learning_rate: float = 2.5e-4
    val_every: int = 100  # updates between validation passes
    val_max_steps: int = 4_000  # validation steps used (a fixed random subset if more)
    seed: int = 0
    save_every: int = 500


@torch.inference_mode()
def evaluate(
    logits_fn, split: Split, device: torch.device, max_steps: int, batch: int = 256
) -> dict[str, float]:
    """Mean log-likelihood (nats/step) and accuracy of a policy on a split's recorded actions."""
    if len(split) == 0:
        return {"loglik": float("nan"), "acc": float("nan")}
    idx = np.arange(len(split))
    if len(idx) > max_steps:
        idx = np.sort(np.random.default_rng(12345).choice(idx, max_steps, replace=False))
    total, correct = 0.0, 0
    for start in range(0, len(idx), batch):
        obs, act = split.get(idx[start : start + batch])
        logits = logits_fn(torch.from_numpy(obs).to(device))
        a = torch.from_numpy(act).to(device)
        total += float(-F.cross_entropy(logits, a, reduction="sum"))
        correct += int((logits.argmax(-1) == a).sum())
    return {"loglik": total / len(idx), "acc": correct / len(idx)}


def train(
    cfg: BCConfig, data: RecordingDataset, run: RunDir, device: torch.device, resume: bool = False
) -> int:
    torch.manual_seed(cfg.seed)  # before building networks: their init is seeded too
    rng = np.random.default_rng(cfg.seed)
    model = PolicyNet().to(device, memory_format=torch.channels_last)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)
    step = 0
    best = {"val_loglik": -float("inf"), "step": 0, "policy": None}
    if resume:
        ckpt = load_checkpoint(run.checkpoint, "bc", data.obs_shape)
        load_state(model, ckpt["policy"], run.checkpoint)
        optimizer.load_state_dict(ckpt["optimizer"])
        step = int(ckpt["step"])
        best = {
            "val_loglik": float(ckpt["best_val_loglik"]),
            "step": int(ckpt["best_step"]),
            "policy": ckpt["best_policy"],
        }
        restore_rng(rng, ckpt["rng"])
        run.truncate_metrics(step)

    def save() -> None:
        save_checkpoint(
            run.checkpoint,
            "bc",
            {
                "policy": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "step": step,
                # early stopping: the weights with the best validation log-likelihood so far
                "best_policy": best["policy"] or model.state_dict(),
                "best_val_loglik": best["val_loglik"],
                "best_step": best["step"],
                "rng": rng_state(rng),
                "obs_shape": list(data.obs_shape),
                "env_config": data.env_config.to_json(),
            },
        )

    progress = Progress(cfg.steps, unit="updates", start=step)
    val = {"loglik": float("nan"), "acc": float("nan")}
    with save_on_interrupt(save, progress.close, run.close):
        while step < cfg.steps:
            obs, act = data.train.sample(cfg.batch_size, rng)
            logits = model(torch.from_numpy(obs).to(device))
            a = torch.from_numpy(act).to(device)
            loss = F.cross_entropy(logits, a)
            check_finite(loss, "the BC loss", step, run)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            step += 1
            row = {
                "steps": step,
                "loss": float(loss.detach()),
                "train_acc": float((logits.argmax(-1) == a).float().mean()),
                "val_loglik": "",
                "val_acc": "",
            }
            if step % cfg.val_every == 0 or step == cfg.steps:
                model.eval()
                val = evaluate(model, data.val, device, cfg.val_max_steps)
                model.train()
                row.update(val_loglik=val["loglik"], val_acc=val["acc"])
                if val["loglik"] > best["val_loglik"]:
                    state = model.state_dict()
                    best = {
                        "val_loglik": val["loglik"],
                        "step": step,
                        "policy": {k: v.detach().clone() for k, v in state.items()},
                    }
            run.log(row)
            progress.update(step, loss=row["loss"], val_loglik=val["loglik"])
            if step % cfg.save_every == 0:
                save()
        save()
    return step
