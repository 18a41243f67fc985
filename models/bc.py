"""Behavioural cloning (thesis 2.3.1): maximum likelihood of recorded actions given states.

Reads top to bottom as one update (:meth:`BC.update`): draw ``M`` recorded (s, a) pairs, minimise
``L = -(1/M) sum_t ln pi(a_t | s_t)`` by one Adam step, and every ``val_every`` updates measure
the validation log-likelihood (mean nats per step over held-out episodes: the thesis's policy
likelihood, eq. 4.5, on unseen data). BC overfits noisy data (it grows confident where the data
hold random actions), so the checkpoint also keeps the weights with the best validation
log-likelihood, and those are the policy that ``load_policy`` returns for a BC run.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from collector.errors import InvadersError
from models.checkpoint import load_state
from models.common import RunDir
from models.configs import BCConfig
from models.data import RecordingDataset, Split
from models.loop import Kept, Trained, check_finite, fit
from models.networks import PolicyNet, network_for, slot

__all__ = ["BC", "BCConfig", "evaluate", "train"]


@torch.inference_mode()
def evaluate(
    logits_fn, split: Split, device: torch.device, max_steps: int, batch: int = 256
) -> dict[str, float | str]:
    """Mean log-likelihood (nats/step, eq. 4.5) and accuracy of a policy on a split's recorded
    actions; "" for both when the split is empty."""
    if len(split) == 0:
        return {"loglik": "", "acc": ""}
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


def initial_policy(run: str, env_config, observation: str = "pixels") -> dict[str, torch.Tensor]:
    """The policy weights of a bc, gail or a2c run as a :class:`PolicyNet` state dict (an A2C
    actor-critic's value head left out), refusing a run of another environment or observation
    kind."""
    from models.policy import load_policy, require_env, require_observation

    policy = load_policy(run, env_config=env_config)
    require_env(f"--init-from {run}", policy.env_config, env_config)
    require_observation(f"--init-from {run}", policy.observation, observation)
    wanted = network_for(PolicyNet, observation)().state_dict()
    state = policy.net.state_dict()
    if not set(wanted) <= set(state):
        raise InvadersError(f"--init-from {run}: its policy is not one BC can start from")
    return {k: state[k] for k in wanted}


def bc_reference(
    run: str,
    flag: str,
    env_config,
    device: torch.device,
    observation: str = "pixels",
    sha256: str | None = None,
):
    """The frozen policy of a bc run, for ``--init-from`` / ``--kl-to`` of an A2C or GAIL run:
    ``(NetworkPolicy in eval mode on device, its CheckpointRef)``, built through
    :func:`models.policy.build` (its sha256 checked: ``sha256``, the one a resumed run
    recorded, else the file's now). Refused in one sentence: a run of another kind, another
    environment or another observation kind."""
    from models.checkpoint import checkpoint_file, load_checkpoint
    from models.policy import (
        AgentSpec,
        CheckpointRef,
        build,
        checkpoint_env,
        env_difference,
        require_observation,
    )

    ref = CheckpointRef.of(run)
    if sha256 is not None:  # a resumed run: the BC it started with, unchanged
        ref = CheckpointRef(str(checkpoint_file(run).resolve()), sha256)
        try:
            ref.checked()
        except InvadersError as exc:
            raise InvadersError(f"{flag} {run}: {exc}; this run was trained against it") from None
    try:
        ckpt = load_checkpoint(ref.path, "bc")  # the kind (and the file) before anything else
    except InvadersError as exc:
        raise InvadersError(f"{flag} needs a bc run: {exc}") from None
    diff = env_difference(checkpoint_env(ckpt, ref.path), env_config)
    if diff:
        raise InvadersError(
            f"{flag} {run} was trained in another environment than this run ({diff})"
        )
    policy = build(AgentSpec(ref), device)
    require_observation(f"{flag} {run}", policy.observation, observation)
    for p in policy.net.parameters():
        p.requires_grad_(False)
    return policy, ref


def validation_split(run: str, flag: str, observation: str) -> Split:
    """The validation episodes of a bc run (its ``data.json``'s split), seen as
    ``observation``: for an A2C run's ``--val-every``, which scores its policy on the episodes
    its ``--kl-to`` (or ``--init-from``) BC chose its weights by. Refused in one sentence when
    the recordings are gone or changed, or the split they give is not the one recorded."""
    from pathlib import Path

    from models.checkpoint import read_data_json

    path = Path(run) / "data.json"
    if not path.is_file():
        raise InvadersError(f"{flag} {run} has no data.json: its validation episodes are unknown")
    saved = read_data_json(path)
    data = RecordingDataset(
        [f["path"] for f in saved["files"]],
        val_fraction=float(saved.get("val_fraction", 0.1)),
        split_by_player=saved.get("split_by") == "player",
        observation=observation,
    )
    described = data.describe()
    same_files = sorted(f["sha256"] for f in saved["files"]) == sorted(
        f["sha256"] for f in described["files"]
    )
    recorded = saved.get("split", {}).get("val") if isinstance(saved.get("split"), dict) else None
    if not same_files or (recorded is not None and recorded != described["split"]["val"]):
        raise InvadersError(
            f"{flag} {run}: its recordings have changed since it was trained (data.json), so "
            "its validation episodes cannot be scored"
        )
    return data.val


def start_from(model: torch.nn.Module, policy, flag: str, run: str) -> None:
    """Load a BC policy's weights (:func:`bc_reference`) into ``model``, a learner's network:
    every one of BC's tensors (the trunk and the policy head) must be one of ``model``'s, of the
    same shape, and ``model``'s others only its value head, which keeps its fresh weights."""
    own, theirs = model.state_dict(), policy.net.state_dict()
    fresh = set(own) - set(theirs)
    if (
        set(theirs) - set(own)
        or any(own[k].shape != theirs[k].shape for k in theirs)
        or any(not k.startswith("value.") for k in fresh)
    ):
        raise InvadersError(
            f"{flag} {run}: its {type(policy.net).__name__} is not the trunk and policy head of "
            f"this run's {type(model).__name__}"
        )
    with torch.no_grad():
        for name, tensor in model.state_dict(keep_vars=True).items():
            if name in theirs:
                tensor.copy_(theirs[name])


class BC:
    """Behavioural cloning as a :class:`models.loop.Algorithm` (one update = one minibatch)."""

    kind = "bc"
    unit = "updates"
    steps_per_update = 1
    figures = ("loss", "val_loglik")
    finished = False  # runs to --steps

    def __init__(
        self,
        cfg: BCConfig,
        data: RecordingDataset,
        device: torch.device,
        rng: np.random.Generator,
        init: dict[str, torch.Tensor] | None = None,
    ):
        self.cfg, self.data, self.device, self.rng = cfg, data, device, rng
        # on objects (issue 32) the same head on a small MLP (models.networks.ObjectsMLP)
        net = network_for(PolicyNet, cfg.observation)
        self.model = net().to(device, memory_format=torch.channels_last)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=cfg.learning_rate)
        self.updates = 0
        # early stopping: the weights with the best validation log-likelihood so far
        self.best: dict[str, Any] = {"val_loglik": -float("inf"), "step": 0, "policy": None}
        if init is not None:  # fine-tuning: the starting weights are the first to beat
            load_state(self.model, init, cfg.init_from)
            self._validate()

    def _validate(self) -> dict[str, Any]:
        """The validation pass; keeps the weights if they are the best so far."""
        self.model.eval()
        val = evaluate(self.model, self.data.val, self.device, self.cfg.val_max_steps)
        self.model.train()
        if val["loglik"] != "" and val["loglik"] > self.best["val_loglik"]:
            state = self.model.state_dict()
            self.best = {
                "val_loglik": val["loglik"],
                "step": self.updates,
                "policy": {k: v.detach().clone() for k, v in state.items()},
            }
        return val

    optimizers = {"optimizer": "policy"}  # noqa: RUF012 - read only

    def start(self, game_seed: int) -> None:
        pass  # BC plays no games

    def update(self) -> dict[str, Any]:
        cfg = self.cfg
        obs, act = self.data.train.sample(cfg.batch_size, self.rng)
        logits = self.model(torch.from_numpy(obs).to(self.device))
        a = torch.from_numpy(act).to(self.device)
        loss = F.cross_entropy(logits, a)  # -(1/M) sum ln pi(a_t|s_t)  (2.3.1)
        check_finite(loss, "the BC loss")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.updates += 1
        row = {
            "steps": self.updates,
            "loss": float(loss.detach()),
            "train_acc": float((logits.argmax(-1) == a).float().mean()),
            "val_loglik": "",
            "val_acc": "",
        }
        if self.updates % cfg.val_every == 0 or self.updates == cfg.updates:
            val = self._validate()
            row.update(val_loglik=val["loglik"], val_acc=val["acc"])
        return row

    def state_dict(self) -> dict[str, Any]:
        return {
            "policy": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "best_policy": self.best["policy"] or self.model.state_dict(),
            "best_val_loglik": self.best["val_loglik"],
            "best_step": self.best["step"],
        }

    def published(self) -> dict[str, dict]:
        return {"policy": slot(self.model, self.best["policy"])}  # the best validation weights

    def load_state_dict(self, state: dict[str, Any]) -> None:
        load_state(self.model, state["policy"], "the checkpoint")
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = int(state["update"])
        self.best = {
            "val_loglik": float(state["best_val_loglik"]),
            "step": int(state["best_step"]),
            "policy": state["best_policy"],
        }

    def kept(self) -> Kept:
        """The weights :meth:`published` holds: the best validation's."""
        best = self.best
        if best["policy"] is None:
            return Kept("the last weights (no held-out episodes to choose by)")
        loglik = best["val_loglik"]
        if best["step"] == 0:  # fine-tuning, and no update beat the starting weights
            return Kept(
                f"the starting weights of --init-from (validation log-likelihood {loglik:.3f}; "
                "no update beat them)",
                loglik,
            )
        last = ", the last" if best["step"] == self.updates else ""
        return Kept(
            f"the weights of update {best['step']:,}{last} (best validation log-likelihood "
            f"{loglik:.3f})",
            loglik,
        )

    def close(self) -> None:
        pass


def train(
    cfg: BCConfig,
    data: RecordingDataset,
    run: RunDir,
    device: torch.device,
    resume: bool = False,
    record: dict[str, Any] | None = None,
) -> Trained:
    """Train BC into ``run``; returns the updates done (see :func:`models.loop.fit`). With
    ``cfg.init_from``, a new run starts from that run's policy (a resumed one from its own
    checkpoint)."""
    init = None
    if cfg.init_from is not None and not resume:
        init = initial_policy(cfg.init_from, data.env_config, cfg.observation)
    return fit(
        lambda rng: BC(cfg, data, device, rng, init),
        run,
        config=cfg,
        total=cfg.updates,
        env_config=data.env_config,
        resume=resume,
        record=record,
    )
