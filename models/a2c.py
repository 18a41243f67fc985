"""Advantage actor-critic on the shaped reward (thesis 2.2.2, appendix B.3).

Reads top to bottom as one update: play ``N = num_envs`` envs for ``T = num_steps`` steps
(:class:`EnvRunner`, on ALE's native vector env, whose observations and shaped rewards are the
project's agent env's, see ``tests/test_env.py``), compute the n-step returns
(:func:`nstep_returns`), then one Adam step on the loss (:class:`A2CLearner`). :class:`A2C` is
that update as an :class:`models.loop.Algorithm`; :func:`models.loop.fit` runs it. The GAIL
generator (``models/gail.py``) is the same learner on another reward.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.distributions import Categorical
from torch.nn import functional as F

from collector.env import EnvConfig, make_agent_vector_env
from collector.errors import InvadersError
from models.checkpoint import load_state
from models.common import RunDir
from models.configs import A2CConfig
from models.loop import Kept, Trained, check_finite, fit
from models.networks import ActorCritic, TrunkActivations, network_for, replay_trunk, slot

__all__ = [
    "A2C",
    "A2CConfig",
    "A2CLearner",
    "Acted",
    "Batch",
    "EnvRunner",
    "kl_to_reference",
    "nstep_returns",
    "train",
]


@dataclass
class Batch:
    """``T`` steps of ``N`` envs, on the training device (a training batch, not a recording)."""

    obs: torch.Tensor  # uint8 (T, N, 4, 84, 84): observation before each step
    actions: torch.Tensor  # int64 (T, N)
    rewards: torch.Tensor  # float32 (T, N): shaped reward (thesis B.1)
    terminated: torch.Tensor  # float32 (T, N): 1 if the step ended the game (no future)
    truncated: torch.Tensor  # float32 (T, N): 1 if the step hit the frame limit (a future)
    valid: torch.Tensor  # float32 (T, N): 0 for the reset step that follows an episode's end
    last_obs: torch.Tensor  # uint8 (N, 4, 84, 84): observation after the last step
    #: what the acting function returned beside each step's logits (its forward pass, which an
    #: A2C update reuses: :class:`Acted`), one per step; empty if it returned logits only
    acted: list[Any] = field(default_factory=list)

    @property
    def steps(self) -> int:
        return int(self.valid.sum())


class EnvRunner:
    """Steps ``N`` agent envs with a policy, ``T`` steps at a time.

    The vector env resets an ended episode on the *next* step (ignoring that step's action), so
    that step is marked invalid and masked out of every loss. Finished episodes are counted by
    Gymnasium's ``RecordEpisodeStatistics`` inside :func:`collector.env.make_agent_vector_env`.
    """

    def __init__(
        self,
        env_config: EnvConfig,
        num_envs: int,
        device: torch.device,
        seed: int,
        observation: str = "pixels",
    ):
        self.envs = make_agent_vector_env(env_config, num_envs, observation=observation)
        self.obs, _ = self.envs.reset(seed=seed)
        self.resetting = np.zeros(num_envs, dtype=bool)
        self.device = device
        self.num_envs = num_envs

    def collect(self, logits_fn, num_steps: int) -> Batch:
        """Run ``num_steps`` steps; ``logits_fn(obs uint8 (N,4,84,84))`` returns the logits
        ``(N, 6)``, or ``(logits, extra)``: each step's ``extra`` goes into ``Batch.acted``."""
        n, dev = self.num_envs, self.device
        obs_buf = torch.empty(  # uint8 pixels, float32 objects: the env's own dtype
            (num_steps, n, *self.obs.shape[1:]), dtype=torch.from_numpy(self.obs).dtype, device=dev
        )
        act_buf = torch.empty((num_steps, n), dtype=torch.int64, device=dev)
        rew = np.zeros((num_steps, n), dtype=np.float32)
        term = np.zeros((num_steps, n), dtype=np.float32)
        trunc = np.zeros((num_steps, n), dtype=np.float32)
        valid = np.ones((num_steps, n), dtype=np.float32)
        acted = []
        for t in range(num_steps):
            obs_t = torch.from_numpy(self.obs).to(dev, non_blocking=True)
            obs_buf[t] = obs_t
            with torch.no_grad():  # not inference_mode: an update may backpropagate the pass
                out = logits_fn(obs_t)
                if isinstance(out, tuple):
                    out, extra = out
                    acted.append(extra)
                actions = Categorical(logits=out).sample()
            act_buf[t] = actions
            self.obs, rew[t], terminated, truncated, _ = self.envs.step(actions.cpu().numpy())
            live = ~self.resetting
            valid[t] = live
            term[t], trunc[t] = terminated & live, truncated & live
            self.resetting = (terminated | truncated) & live
        as_tensor = lambda a: torch.from_numpy(a).to(dev)  # noqa: E731
        return Batch(
            obs_buf,
            act_buf,
            as_tensor(rew),
            as_tensor(term),
            as_tensor(trunc),
            as_tensor(valid),
            as_tensor(self.obs),
            acted,
        )

    def stats(self) -> dict[str, Any]:
        """Episodes finished, and the mean game score, shaped score and length (agent steps) of
        the last 20 ("" before the first)."""

        def mean(d) -> float | str:
            return float(np.mean(d)) if d else ""

        return {
            "episodes": int(self.envs.episode_count),
            "score": mean(self.envs.game_scores),
            "shaped_score": mean(self.envs.return_queue),
            "length": mean(self.envs.length_queue),
        }

    def close(self) -> None:
        self.envs.close()


def nstep_returns(
    rewards: torch.Tensor,
    dones: torch.Tensor,
    bootstrap: torch.Tensor,
    gamma: float,
    truncated: torch.Tensor | None = None,
    next_values: torch.Tensor | None = None,
) -> torch.Tensor:
    """The n-step returns of 2.2.2, ``R_t = r_t + gamma R_{t+1}`` with ``R_T = V(s_T)``, shape
    ``(T, N)``.

    An episode that ended (``dones``: terminated) has no future: ``R_t = r_t``. One that was cut
    off by the frame limit (``truncated``) does: ``R_t = r_t + gamma V(s_{t+1})``, with
    ``next_values[t] = V(s_{t+1})`` the value of the last observation of the cut episode.
    """
    returns = torch.empty_like(rewards)
    running = bootstrap
    for t in range(rewards.shape[0] - 1, -1, -1):
        if truncated is not None and next_values is not None:
            running = torch.where(truncated[t] > 0, next_values[t], running)
        running = rewards[t] + gamma * (1.0 - dones[t]) * running
        returns[t] = running
    return returns


def kl_to_reference(logits: torch.Tensor, reference_logits: torch.Tensor) -> torch.Tensor:
    """``KL(pi || pi_ref)`` at each state ``(B,)``: ``sum_a pi(a|s) (ln pi(a|s) - ln pi_ref(a|s))``,
    exact over the actions, from both networks' logits ``(B, A)`` (NOT from the thesis).

    The direction is the reverse KL of piKL (Jacob et al., ICML 2022) and of KL-regularised
    fine-tuning: the expectation is under the learner's ``pi``, so ``pi`` may drop actions
    ``pi_ref`` takes but pays heavily for actions ``pi_ref`` does not take. ``--kl-coef`` adds
    ``beta`` x its masked mean over the batch's visited states to the A2C loss, with the
    gradient through ``pi`` only (``pi_ref`` frozen). A term in the loss rather than a penalty
    ``-beta ln(pi(a_t|s_t) / pi_ref(a_t|s_t))`` in the reward: with 6 actions the exact KL at
    each visited state costs one more forward pass and has no sampling noise, where the reward
    form's single-sample estimate is noisy and also moves the critic; and it is the same kind of
    per-state regulariser as B.3's entropy bonus, which is this KL to the uniform policy up to a
    constant (``-H(pi) = KL(pi || U) - ln 6``). What it leaves out: the reward form would also
    steer toward states where ``pi`` can stay close to ``pi_ref`` later (the KL-regularised
    return); the loss form only keeps ``pi`` close at the states it visits."""
    log_p = F.log_softmax(logits.float(), dim=-1)
    log_ref = F.log_softmax(reference_logits.float(), dim=-1)
    return (log_p.exp() * (log_p - log_ref)).sum(-1)


@dataclass
class Acted:
    """One acting pass of :meth:`A2CLearner.act`: the trunk's activations and the weights'
    version they were computed with."""

    version: int
    trunk: TrunkActivations


class A2CLearner:
    """The actor-critic network and its Adam step on a batch with any reward (2.2.2, B.3)."""

    def __init__(self, cfg: A2CConfig, device: torch.device):
        self.cfg = cfg
        # on objects (issue 32) the same heads on a small MLP (models.networks.ObjectsMLP)
        self.model = network_for(ActorCritic, cfg.observation)(precision=cfg.precision).to(
            device, memory_format=torch.channels_last
        )
        # foreach: one kernel per step over all weights, the same numbers as the loop over them
        self.optimizer = torch.optim.Adam(
            self.model.parameters(), lr=cfg.learning_rate, eps=cfg.adam_eps, foreach=True
        )
        self.version = 0  # moves whenever the weights change
        #: NOT from the thesis (issue 32): the frozen pi_BC of ``--kl-to`` (its network, eval
        #: mode; the update adds ``kl_coef`` x the mean KL(pi || pi_BC) and logs it), and the BC
        #: anchor of GAIL's ``--bc-coef`` (``models.gail.BCAnchor``: adds ``C`` x its NLL)
        self.reference: torch.nn.Module | None = None
        self.anchor: Any = None
        #: beta of the KL term at this update (``kl_coef``, or ``--kl-coef-end``'s schedule)
        self.kl_coef = cfg.kl_coef

    def logits(self, obs: torch.Tensor) -> torch.Tensor:
        return self.model.logits(obs)

    def act(self, obs: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, Acted]:
        """:meth:`logits` (the same numbers), and the pass's activations, with which
        :meth:`update` backpropagates the batch without a second forward pass over it (in
        float32; under bfloat16 autocast, or on objects, the update passes the batch again)."""
        if self.model.precision != "fp32" or self.model.observation != "pixels":
            return self.model.logits(obs)
        h, trunk = self.model.trunk.forward_saving(obs)
        return self.model.policy(h), Acted(self.version, trunk)

    def _forward(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """Logits ``(T*N, 6)`` and values ``(T*N,)`` of the batch, with their graph: from the
        acting passes when they ran with these weights (the same function of the weights:
        ``replay_trunk``), else by a forward pass over the batch."""
        acted = batch.acted
        if len(acted) == batch.actions.shape[0] and all(
            isinstance(a, Acted) and a.version == self.version for a in acted
        ):
            # step-major, as batch.obs.flatten(0, 1)
            features = replay_trunk(
                self.model.trunk, TrunkActivations.cat([a.trunk for a in acted])
            )
            return self.model.heads(features)
        return self.model(batch.obs.flatten(0, 1))

    def update(self, batch: Batch, rewards: torch.Tensor) -> dict[str, float]:
        cfg, model = self.cfg, self.model
        t, n = batch.actions.shape
        logits, values = self._forward(batch)
        kl_each = None
        if self.reference is not None:  # KL(pi || pi_BC) at each visited state, see kl_to_reference
            with torch.no_grad():
                reference_logits = self.reference.logits(batch.obs.flatten(0, 1))
            kl_each = kl_to_reference(logits, reference_logits)
            if cfg.kl_in_reward:  # r_t - beta KL_t: the KL-regularised return (--kl-in-reward)
                rewards = rewards - self.kl_coef * kl_each.detach().view(t, n) * batch.valid
        with torch.no_grad():
            _, bootstrap = model(batch.last_obs)  # V(s_T)
            # V(s_{t+1}) for every step: a truncated episode's return starts from it.
            next_values = torch.cat([values.detach().view(t, n)[1:], bootstrap[None]])
        returns = nstep_returns(
            rewards, batch.terminated, bootstrap, cfg.gamma, batch.truncated, next_values
        ).flatten()
        mask = batch.valid.flatten()
        count = mask.sum().clamp(min=1.0)
        adv = (returns - values).detach()  # A(s_t) = R_t - V(s_t)  (2.2.2)
        if cfg.normalize_advantages:  # GAIL's dense positive reward, see configs.GAILConfig
            valid = mask > 0
            adv = (adv - adv[valid].mean()) / (adv[valid].std() + 1e-8)
        dist = Categorical(logits=logits)
        # L_pi = -(1/T) sum ln pi(a_t|s_t) A(s_t) - beta H(pi(.|s_t));  L_V = (1/T) sum A^2 (2.2.2)
        pg = -(dist.log_prob(batch.actions.flatten()) * adv * mask).sum() / count
        vf = (((returns - values) ** 2) * mask).sum() / count
        ent = (dist.entropy() * mask).sum() / count
        loss = pg + cfg.vf_coef * vf - cfg.ent_coef * ent  # B.3: policy + 0.5 value - 0.01 H
        extra: dict[str, float] = {}
        if kl_each is not None:  # + beta KL(pi || pi_BC), see kl_to_reference
            kl = (kl_each * mask).sum() / count
            if self.kl_coef > 0:
                loss = loss + self.kl_coef * kl
            extra["kl_to_bc"] = float(kl.detach())
            if cfg.kl_coef_end >= 0:
                extra["kl_coef"] = self.kl_coef
        if self.anchor is not None:  # + C NLL on a minibatch of the data (GAIL's --bc-coef)
            nll = self.anchor.nll(model.logits)
            loss = loss + self.anchor.coef * nll
            extra["bc_loss"] = float(nll.detach())
        check_finite(loss, "the A2C loss")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.max_grad_norm)
        self.optimizer.step()
        self.version += 1
        return {
            "loss": float(loss.detach()),
            "pg_loss": float(pg.detach()),
            "vf_loss": float(vf.detach()),
            "entropy": float(ent.detach()),
            **extra,
        }

    def state_dict(self) -> dict[str, Any]:
        return {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict()}

    def published(self) -> dict[str, dict]:
        return {"policy": slot(self.model)}

    def load_state_dict(self, state: dict[str, Any], where: str = "the checkpoint") -> None:
        load_state(self.model, state["model"], where)
        self.optimizer.load_state_dict(state["optimizer"])
        self.version += 1


class A2C:
    """Plain A2C on the shaped game reward, as a :class:`models.loop.Algorithm`."""

    kind = "a2c"
    unit = "steps"
    optimizers = {"optimizer": "model"}  # noqa: RUF012 - read only
    figures = ("score", "loss")
    finished = False  # runs to --steps

    def __init__(
        self,
        cfg: A2CConfig,
        env_config: EnvConfig,
        device: torch.device,
        init: Any = None,
        reference: Any = None,
        validation: Any = None,
    ):
        """``init``: the BC policy a new run starts from (``--init-from``); ``reference``: the
        frozen BC policy of ``--kl-to`` (both :func:`models.bc.bc_reference`'s);
        ``validation``: the episodes of ``--val-every`` (:func:`models.bc.validation_split`)."""
        self.cfg, self.env_config, self.device = cfg, env_config, device
        self.steps_per_update = cfg.num_envs * cfg.num_steps
        self.learner = A2CLearner(cfg, device)
        if init is not None:
            from models.bc import start_from

            start_from(self.learner.model, init, "--init-from", cfg.init_from or "")
        if reference is not None:
            self.learner.reference = reference.net
        self.validation = validation
        self.runner: EnvRunner | None = None
        self.updates = 0

    def kl_coef_at(self, step: int) -> float:
        """beta at agent step ``step``: ``--kl-coef``, or with ``--kl-coef-end`` the line from
        it (step 0) to that (``--steps``)."""
        cfg = self.cfg
        if cfg.kl_coef_end < 0:
            return cfg.kl_coef
        return cfg.kl_coef + (cfg.kl_coef_end - cfg.kl_coef) * min(1.0, step / cfg.steps)

    def start(self, game_seed: int) -> None:
        self.runner = EnvRunner(
            self.env_config, self.cfg.num_envs, self.device, game_seed, self.cfg.observation
        )
        self._t = time.perf_counter()

    def update(self) -> dict[str, Any]:
        assert self.runner is not None
        batch = self.runner.collect(self.learner.act, self.cfg.num_steps)
        self.learner.kl_coef = self.kl_coef_at(self.updates * self.steps_per_update)
        losses = self.learner.update(batch, batch.rewards)
        self.updates += 1
        now = time.perf_counter()
        fps, self._t = self.steps_per_update / (now - self._t), now
        row = {
            "update": self.updates,
            "steps": self.updates * self.steps_per_update,
            "fps": fps,
            **losses,
            **self.runner.stats(),
        }
        if self.validation is not None:  # --val-every: BC's validation log-likelihood (eq. 4.5)
            row.update(val_loglik="", val_acc="")
            steps = self.updates * self.steps_per_update
            if self.updates % self.cfg.val_every == 0 or steps >= self.cfg.steps:
                from models.bc import evaluate

                val = evaluate(self.learner.logits, self.validation, self.device, VAL_MAX_STEPS)
                row.update(val_loglik=val["loglik"], val_acc=val["acc"])
        return row

    def state_dict(self) -> dict[str, Any]:
        return self.learner.state_dict()

    def published(self) -> dict[str, dict]:
        return self.learner.published()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.learner.load_state_dict(state)
        self.updates = int(state["update"])

    def kept(self) -> Kept:
        return Kept(f"the last weights (update {self.updates:,})")  # A2C keeps no best

    def close(self) -> None:
        if self.runner is not None:
            self.runner.close()


#: the validation steps ``--val-every`` scores (BC's own default ``--val-max-steps``)
VAL_MAX_STEPS = 4_000


def train(
    cfg: A2CConfig,
    run: RunDir,
    device: torch.device,
    resume: bool = False,
    env_config: EnvConfig | None = None,
    record: dict[str, Any] | None = None,
) -> Trained:
    """Train A2C into ``run`` in ``env_config`` (default: thesis B.1); returns the agent steps
    done. Ctrl-C saves after the update in progress and raises :class:`models.loop.Interrupted`.

    ``cfg.init_from`` (a new run) starts from a bc run's policy; ``cfg.kl_to`` names the frozen
    bc policy of ``cfg.kl_coef``. ``config.json`` records each one's sha256 beside its path
    (``init_from_sha256``, ``kl_to_sha256``), and a resumed run loads the same ``kl_to`` again,
    refusing it if its sha256 has changed."""
    from models.bc import bc_reference, validation_split

    env = env_config or EnvConfig()
    if (cfg.kl_coef > 0 or cfg.kl_coef_end > 0) and cfg.kl_to is None:
        raise InvadersError("--kl-coef needs --kl-to BC_RUN: the policy the KL is taken to")
    if cfg.kl_in_reward and cfg.kl_coef <= 0 and cfg.kl_coef_end <= 0:
        raise InvadersError("--kl-in-reward needs --kl-coef (or --kl-coef-end) above 0")
    if cfg.val_every and cfg.kl_to is None and cfg.init_from is None:
        raise InvadersError(
            "--val-every needs --kl-to or --init-from BC_RUN: its validation episodes are scored"
        )
    record = dict(record or {})
    saved = run.read_config() if resume else {}
    observation = cfg.observation
    init = reference = None
    if cfg.init_from is not None:
        if resume:  # the run's own checkpoint holds the weights; keep the record
            if isinstance(saved.get("init_from_sha256"), str):
                record["init_from_sha256"] = saved["init_from_sha256"]
        else:
            init, ref = bc_reference(cfg.init_from, "--init-from", env, device, observation)
            record["init_from_sha256"] = ref.sha256
    if cfg.kl_to is not None:
        recorded = saved.get("kl_to_sha256") if resume else None
        if resume and not isinstance(recorded, str):
            raise InvadersError(f"{run.config_path} does not record the sha256 of its --kl-to")
        if init is not None and Path(cfg.kl_to).resolve() == Path(cfg.init_from).resolve():
            # the same run, checked a moment ago: loaded once (A2C copies its weights)
            reference, kl_sha = init, record["init_from_sha256"]
        else:
            reference, ref = bc_reference(cfg.kl_to, "--kl-to", env, device, observation, recorded)
            kl_sha = ref.sha256
        record["kl_to_sha256"] = kl_sha
    validation = None
    if cfg.val_every:
        flag = "--kl-to" if cfg.kl_to is not None else "--init-from"
        validation = validation_split(cfg.kl_to or cfg.init_from, flag, observation)
    return fit(
        lambda rng: A2C(cfg, env, device, init, reference, validation),
        run,
        config=cfg,
        total=cfg.steps,
        env_config=env,
        resume=resume,
        record=record,
    )
