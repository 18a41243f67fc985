"""Generative adversarial imitation learning (thesis 2.3.2, 3.1, B.2; mixed reward 5.3).

Reads top to bottom as one iteration (:meth:`GAIL.update`): ``g_steps`` generator updates, each
on a fresh batch with the reward ``-ln(1 - D(s,a) + alpha)`` (2.3.2) plus ``beta`` x the shaped
game reward (5.3); then ``d_steps`` discriminator updates, each on the generator's pairs from
those batches and as many pairs drawn from the dataset (B.2; label 1 = human/data,
0 = generated); the reward's discriminator pass is the first discriminator update's pass over
the generated pairs, and that update's backward passes run in a second thread while the
generator works (:class:`_DiscriminatorStep`). The generator is any learner in
:data:`GENERATORS`: A2C (the thesis's modification, 3.1.2, default) or TRPO (the original
GAIL). A new generator (PPO, say) is one class with ``logits`` / ``update(batch, rewards)`` /
``state_dict`` / ``load_state_dict``, one config dataclass in ``models/configs.py``, and one
line in the table.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Protocol

import numpy as np
import torch
from torch.nn import functional as F

from collector.env import EnvConfig
from collector.errors import InvadersError
from models.a2c import A2CLearner, Batch, EnvRunner
from models.bc import evaluate
from models.checkpoint import load_state
from models.common import RunDir
from models.configs import GAILConfig
from models.data import RecordingDataset
from models.loop import Kept, Trained, check_finite, fit
from models.networks import Discriminator, gail_reward, network_for, slot
from models.trpo import TRPOLearner

__all__ = [
    "GAIL",
    "GENERATORS",
    "BCAnchor",
    "GAILConfig",
    "Generator",
    "discriminator_update",
    "train",
]


class Generator(Protocol):
    """A policy learner that GAIL trains on its own reward."""

    def logits(self, obs: torch.Tensor) -> torch.Tensor: ...

    def update(self, batch: Batch, rewards: torch.Tensor) -> dict[str, float]: ...

    def state_dict(self) -> dict[str, Any]: ...

    def published(self) -> dict[str, dict]:
        """Its policy network as a checkpoint slot (:func:`models.networks.slot`)."""
        ...

    def load_state_dict(self, state: dict[str, Any], where: str = ...) -> None: ...


#: ``--generator NAME``: the learner, built from ``GAILConfig.generator_config()``.
GENERATORS: dict[str, Callable[[Any, torch.device], Generator]] = {
    "a2c": A2CLearner,
    "trpo": TRPOLearner,
}


class BCAnchor:
    """GAIL anchored to BC (``--bc-coef C``; NOT from the thesis: Jena et al. 2020, "Augmenting
    GAIL with BC for sample efficient imitation learning"): each generator update adds
    ``C x NLL``, the BC loss ``-(1/M) sum ln pi(a|s)`` (2.3.1) on ``M = --bc-batch-size`` pairs
    drawn from the data's training split, to the generator's loss. The A2C generator adds it to
    its loss (:meth:`models.a2c.A2CLearner.update`); TRPO's step is a constrained step on a
    surrogate with no loss to add it to, so for TRPO :meth:`step` takes a separate Adam step on
    the policy's ``C x NLL`` after each TRPO step, with an optimiser of its own (the TRPO step
    stays within its KL limit; the BC step is outside it, as a second, supervised update)."""

    def __init__(self, split, coef: float, batch_size: int, device, rng: np.random.Generator):
        self.split, self.coef, self.batch_size = split, coef, batch_size
        self.device, self.rng = device, rng

    def nll(self, logits_fn) -> torch.Tensor:
        """The BC loss of ``logits_fn`` on a fresh minibatch of data pairs, with its graph."""
        obs, act = self.split.sample(self.batch_size, self.rng)
        logits = logits_fn(torch.from_numpy(obs).to(self.device))
        return F.cross_entropy(logits, torch.from_numpy(act).to(self.device))

    def step(self, policy: torch.nn.Module, optimizer: torch.optim.Optimizer) -> float:
        """TRPO's separate supervised step: one Adam step on ``C x NLL``; returns the NLL."""
        nll = self.nll(policy)
        check_finite(nll, "the BC loss")
        optimizer.zero_grad(set_to_none=True)
        (self.coef * nll).backward()
        optimizer.step()
        return float(nll.detach())


def overlap_discriminator(setting: str) -> bool:
    """``--disc-overlap``: ``on``, ``off``, or ``auto``: on when the cores this process may use
    are at least twice torch's threads, so that the second thread's kernels have cores of their
    own (on 2 cores with 2 torch threads both streams ran slower than one; benchmarks/RESULTS.md).
    """
    if setting != "auto":
        return setting == "on"
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return cores >= 2 * torch.get_num_threads()


class _Inline:
    """An executor that runs each job at once, in the caller's thread (``--disc-overlap off``)."""

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        done: Future = Future()
        try:
            done.set_result(fn(*args))
        except BaseException as exc:  # handed to .result(), as a thread's would be
            done.set_exception(exc)
        return done

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        pass


class _DiscriminatorStep:
    """GAIL's first discriminator update of an iteration, its backward passes run as jobs.

    The BCE mean over ``2M`` pairs (``M`` generated, ``M`` data) is a sum of per-pair terms, so
    its gradient is the sum of each half's ``backward`` of its summed terms, divided by ``2M`` at
    the end (``M`` is known only once the last batch is in). D's weights do not change until
    :meth:`step`, so each generator batch's half can be backpropagated as soon as its reward pass
    is done, and the data half as soon as ``M`` is known, while the generator collects and
    updates (torch releases the GIL in its kernels, and ALE's env stepping in C++). Jobs run one
    at a time in submission order, so the sums, and the weights, are the same in either executor.
    """

    def __init__(self, disc: Discriminator, opt: torch.optim.Optimizer, executor) -> None:
        self.disc, self.opt, self.executor = disc, opt, executor
        self.jobs: list[Future] = []
        opt.zero_grad(set_to_none=True)

    def _backward(self, logits: torch.Tensor, label: float) -> tuple[torch.Tensor, torch.Tensor]:
        loss = F.binary_cross_entropy_with_logits(
            logits, torch.full_like(logits, label), reduction="sum"
        )
        loss.backward()
        return loss.detach(), logits.detach()

    def generated(self, logits: torch.Tensor) -> None:
        """D's logits on one batch's generated pairs (label 0), with their graph."""
        self.jobs.append(self.executor.submit(self._backward, logits, 0.0))

    def data(self, obs: torch.Tensor, actions: torch.Tensor) -> None:
        """Dataset pairs (label 1): their forward pass is part of the job."""
        self.jobs.append(self.executor.submit(lambda: self._backward(self.disc(obs, actions), 1.0)))

    def step(self) -> dict[str, float]:
        """Wait for the jobs, then one Adam step on the mean loss; returns the step's figures."""
        results = [job.result() for job in self.jobs]
        data_loss, data_logits = results[-1]
        gen_logits = torch.cat([logits for _, logits in results[:-1]])
        total = len(data_logits) + len(gen_logits)
        loss = (data_loss + sum(loss for loss, _ in results[:-1])) / total
        check_finite(loss, "the discriminator loss")
        for p in self.disc.parameters():
            if p.grad is not None:
                p.grad.div_(total)
        self.opt.step()
        return {
            "disc_loss": float(loss),
            "disc_acc_data": float((data_logits > 0).float().mean()),
            "disc_acc_gen": float((gen_logits <= 0).float().mean()),
        }


def discriminator_update(
    disc: Discriminator,
    opt: torch.optim.Optimizer,
    gen_obs: torch.Tensor,
    gen_act: torch.Tensor,
    data_obs: torch.Tensor,
    data_act: torch.Tensor,
) -> dict[str, float]:
    """One BCE step: data pairs labelled 1, generator pairs labelled 0 (GAIL's second and later
    steps of an iteration, which pass every pair again; the first reuses the reward pass)."""
    step = _DiscriminatorStep(disc, opt, _Inline())
    step.generated(disc(gen_obs, gen_act))
    step.data(data_obs, data_act)
    return step.step()


class GAIL:
    """GAIL as a :class:`models.loop.Algorithm` (one update = one iteration)."""

    kind = "gail"
    unit = "steps"
    figures = ("val_loglik", "disc_acc_gen")
    finished = False  # runs to --steps

    def __init__(
        self,
        cfg: GAILConfig,
        data: RecordingDataset,
        device: torch.device,
        rng: np.random.Generator,
        init: Any = None,
    ):
        """``init``: the BC policy a new run's generator starts from (``--init-from``,
        :func:`models.bc.bc_reference`)."""
        self.cfg, self.data, self.device, self.rng = cfg, data, device, rng
        self.env_config: EnvConfig = data.env_config
        self.generator = GENERATORS[cfg.generator_name](cfg.generator_config(), device)
        policy_net = self.generator.model if cfg.generator_name == "a2c" else self.generator.policy
        if init is not None:
            from models.bc import start_from

            start_from(policy_net, init, "--init-from", cfg.init_from or "")
        self.anchor: BCAnchor | None = None
        self.bc_opt: torch.optim.Optimizer | None = None
        if cfg.bc_coef > 0:
            self.anchor = BCAnchor(data.train, cfg.bc_coef, cfg.bc_batch_size, device, rng)
            if cfg.generator_name == "a2c":
                self.generator.anchor = self.anchor  # added to the A2C loss
            else:  # a separate supervised step after each TRPO step (BCAnchor)
                self.bc_opt = torch.optim.Adam(policy_net.parameters(), lr=cfg.bc_learning_rate)
        self.disc = network_for(Discriminator, cfg.observation)(precision=cfg.disc_precision).to(
            device, memory_format=torch.channels_last
        )
        self.disc_opt = torch.optim.Adam(self.disc.parameters(), lr=cfg.disc_learning_rate)
        self.steps_per_update = cfg.num_envs * cfg.num_steps * cfg.g_steps
        self.runner: EnvRunner | None = None
        self.updates = 0
        self.executor = (
            ThreadPoolExecutor(1, thread_name_prefix="gail-discriminator")
            if overlap_discriminator(cfg.disc_overlap)
            else _Inline()
        )

    def start(self, game_seed: int) -> None:
        self.runner = EnvRunner(
            self.env_config, self.cfg.num_envs, self.device, game_seed, self.cfg.observation
        )

    def update(self) -> dict[str, Any]:
        cfg, dev = self.cfg, self.device
        assert self.runner is not None
        t0 = time.perf_counter()
        gen_pairs, rewards_seen = [], []
        gen_stats: list[dict[str, float]] = []
        first = _DiscriminatorStep(self.disc, self.disc_opt, self.executor)
        for g in range(cfg.g_steps):
            # an A2C generator's acting passes also serve its update (A2CLearner.act)
            act = getattr(self.generator, "act", self.generator.logits)
            batch = self.runner.collect(act, cfg.num_steps)
            flat_obs, flat_act = batch.obs.flatten(0, 1), batch.actions.flatten()
            keep = batch.valid.flatten() > 0
            # D does not change until the discriminator step below, so this one pass (kept
            # with its graph) gives both the reward and that step's logits on these pairs.
            d_logit = self.disc(flat_obs, flat_act)
            with torch.no_grad():
                # r = -ln(1 - D(s,a) + alpha) (2.3.2) + beta R_true (5.3)
                d = d_logit.detach().view_as(batch.rewards)
                reward = (gail_reward(d, cfg.alpha) + cfg.beta * batch.rewards) * batch.valid
            first.generated(d_logit[keep])  # its backward runs beside the generator's update
            gen_pairs.append((flat_obs[keep], flat_act[keep]))
            if g == cfg.g_steps - 1:  # now M is known: as many data pairs (B.2)
                obs, act = self.data.train.sample(sum(len(a) for _, a in gen_pairs), self.rng)
                data_pairs = (torch.from_numpy(obs).to(dev), torch.from_numpy(act).to(dev))
                first.data(*data_pairs)
            rewards_seen.append(float(reward.sum() / batch.valid.sum().clamp(min=1)))
            stats = self.generator.update(batch, reward)
            if self.bc_opt is not None:
                assert self.anchor is not None
                stats["bc_loss"] = self.anchor.step(self.generator.policy, self.bc_opt)
            gen_stats.append(stats)
        d_stats = first.step()
        if cfg.d_steps > 1:
            gen_obs = torch.cat([o for o, _ in gen_pairs])
            gen_act = torch.cat([a for _, a in gen_pairs])
        for _ in range(cfg.d_steps - 1):  # D has moved: these pass the generated pairs again
            obs, act = self.data.train.sample(len(gen_act), self.rng)
            d_stats = discriminator_update(
                self.disc,
                self.disc_opt,
                gen_obs,
                gen_act,
                torch.from_numpy(obs).to(dev),
                torch.from_numpy(act).to(dev),
            )
        self.updates += 1
        row: dict[str, Any] = {
            "iteration": self.updates,
            "steps": self.updates * self.steps_per_update,
            "fps": self.steps_per_update / (time.perf_counter() - t0),
            **{k: float(np.mean([st[k] for st in gen_stats])) for k in gen_stats[0]},  # over g
            **d_stats,
            "gail_reward": float(np.mean(rewards_seen)),
            **self.runner.stats(),
            "val_loglik": "",
            "val_acc": "",
        }
        if self.updates % cfg.val_every == 0 or row["steps"] >= cfg.steps:
            val = evaluate(self.generator.logits, self.data.val, dev, cfg.val_max_steps)
            row.update(val_loglik=val["loglik"], val_acc=val["acc"])
        return row

    def state_dict(self) -> dict[str, Any]:
        return {
            **self.generator.state_dict(),
            "generator": self.cfg.generator_name,
            "discriminator": self.disc.state_dict(),
            "disc_optimizer": self.disc_opt.state_dict(),
            **({} if self.bc_opt is None else {"bc_optimizer": self.bc_opt.state_dict()}),
        }

    @property
    def optimizers(self) -> dict[str, str]:
        generator = (
            {"optimizer": "model"}
            if self.cfg.generator_name == "a2c"
            else {"trpo.value_opt": "trpo.value"}
        )
        bc = {} if self.bc_opt is None else {"bc_optimizer": "trpo.policy"}
        return {**generator, "disc_optimizer": "discriminator", **bc}

    def published(self) -> dict[str, dict]:
        return {**self.generator.published(), "discriminator": slot(self.disc)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("generator") != self.cfg.generator_name:
            raise InvadersError(f"the checkpoint has a {state.get('generator')} generator")
        self.generator.load_state_dict(state)
        load_state(self.disc, state["discriminator"], "the checkpoint")
        self.disc_opt.load_state_dict(state["disc_optimizer"])
        if self.bc_opt is not None:
            if "bc_optimizer" not in state:
                raise InvadersError("the checkpoint holds no optimiser of the --bc-coef step")
            self.bc_opt.load_state_dict(state["bc_optimizer"])
        self.updates = int(state["update"])

    def kept(self) -> Kept:
        return Kept(f"the last weights (iteration {self.updates:,})")  # GAIL keeps no best

    def close(self) -> None:
        # after a second Ctrl-C a job may still run: let it finish, start no other
        self.executor.shutdown(wait=True, cancel_futures=True)
        if self.runner is not None:
            self.runner.close()


def train(
    cfg: GAILConfig,
    data: RecordingDataset,
    run: RunDir,
    device: torch.device,
    resume: bool = False,
    record: dict[str, Any] | None = None,
) -> Trained:
    """Train GAIL into ``run``; returns the generator steps done (see :func:`models.loop.fit`).
    With ``cfg.init_from`` a new run's generator starts from that bc run's policy
    (``config.json`` records its sha256, ``init_from_sha256``)."""
    from models.bc import bc_reference

    record = dict(record or {})
    init = None
    if cfg.init_from is not None:
        if resume:  # the run's own checkpoint holds the weights; keep the record
            saved = run.read_config().get("init_from_sha256")
            if isinstance(saved, str):
                record["init_from_sha256"] = saved
        else:
            init, ref = bc_reference(
                cfg.init_from, "--init-from", data.env_config, device, cfg.observation
            )
            record["init_from_sha256"] = ref.sha256
    return fit(
        lambda rng: GAIL(cfg, data, device, rng, init),
        run,
        config=cfg,
        total=cfg.steps,
        env_config=data.env_config,
        resume=resume,
        record=record,
    )
