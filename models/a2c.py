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
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.distributions import Categorical

from collector.env import EnvConfig, make_agent_vector_env
from models.common import RunDir, load_state
from models.configs import A2CConfig
from models.loop import check_finite, fit
from models.networks import ActorCritic, slot

__all__ = ["A2C", "A2CConfig", "A2CLearner", "Batch", "EnvRunner", "nstep_returns", "train"]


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

    @property
    def steps(self) -> int:
        return int(self.valid.sum())


class EnvRunner:
    """Steps ``N`` agent envs with a policy, ``T`` steps at a time.

    The vector env resets an ended episode on the *next* step (ignoring that step's action), so
    that step is marked invalid and masked out of every loss. Finished episodes are counted by
    Gymnasium's ``RecordEpisodeStatistics`` inside :func:`collector.env.make_agent_vector_env`.
    """

    def __init__(self, env_config: EnvConfig, num_envs: int, device: torch.device, seed: int):
        self.envs = make_agent_vector_env(env_config, num_envs)
        self.obs, _ = self.envs.reset(seed=seed)
        self.resetting = np.zeros(num_envs, dtype=bool)
        self.device = device
        self.num_envs = num_envs

    def collect(self, logits_fn, num_steps: int) -> Batch:
        """Run ``num_steps`` steps; ``logits_fn(obs uint8 (N,4,84,84)) -> logits (N, 6)``."""
        n, dev = self.num_envs, self.device
        obs_buf = torch.empty((num_steps, n, *self.obs.shape[1:]), dtype=torch.uint8, device=dev)
        act_buf = torch.empty((num_steps, n), dtype=torch.int64, device=dev)
        rew = np.zeros((num_steps, n), dtype=np.float32)
        term = np.zeros((num_steps, n), dtype=np.float32)
        trunc = np.zeros((num_steps, n), dtype=np.float32)
        valid = np.ones((num_steps, n), dtype=np.float32)
        for t in range(num_steps):
            obs_t = torch.from_numpy(self.obs).to(dev, non_blocking=True)
            obs_buf[t] = obs_t
            with torch.inference_mode():
                actions = Categorical(logits=logits_fn(obs_t)).sample()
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


class A2CLearner:
    """The actor-critic network and its Adam step on a batch with any reward (2.2.2, B.3)."""

    def __init__(self, cfg: A2CConfig, device: torch.device):
        self.cfg = cfg
        self.model = ActorCritic().to(device, memory_format=torch.channels_last)
        self.optimizer = torch.optim.Adam(
            self.model.parameters(), lr=cfg.learning_rate, eps=cfg.adam_eps
        )

    def logits(self, obs: torch.Tensor) -> torch.Tensor:
        return self.model.logits(obs)

    def update(self, batch: Batch, rewards: torch.Tensor) -> dict[str, float]:
        cfg, model = self.cfg, self.model
        t, n = batch.actions.shape
        logits, values = model(batch.obs.flatten(0, 1))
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
        check_finite(loss, "the A2C loss")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.max_grad_norm)
        self.optimizer.step()
        return {
            "loss": float(loss.detach()),
            "pg_loss": float(pg.detach()),
            "vf_loss": float(vf.detach()),
            "entropy": float(ent.detach()),
        }

    def state_dict(self) -> dict[str, Any]:
        return {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict()}

    def published(self) -> dict[str, dict]:
        return {"policy": slot(self.model)}

    def load_state_dict(self, state: dict[str, Any], where: str = "the checkpoint") -> None:
        load_state(self.model, state["model"], where)
        self.optimizer.load_state_dict(state["optimizer"])


class A2C:
    """Plain A2C on the shaped game reward, as a :class:`models.loop.Algorithm`."""

    kind = "a2c"
    unit = "steps"
    optimizers = {"optimizer": "model"}  # noqa: RUF012 - read only
    figures = ("score", "loss")
    finished = False  # runs to --steps

    def __init__(self, cfg: A2CConfig, env_config: EnvConfig, device: torch.device):
        self.cfg, self.env_config, self.device = cfg, env_config, device
        self.steps_per_update = cfg.num_envs * cfg.num_steps
        self.learner = A2CLearner(cfg, device)
        self.runner: EnvRunner | None = None
        self.updates = 0

    def start(self, game_seed: int) -> None:
        self.runner = EnvRunner(self.env_config, self.cfg.num_envs, self.device, game_seed)
        self._t = time.perf_counter()

    def update(self) -> dict[str, Any]:
        assert self.runner is not None
        batch = self.runner.collect(self.learner.logits, self.cfg.num_steps)
        losses = self.learner.update(batch, batch.rewards)
        self.updates += 1
        now = time.perf_counter()
        fps, self._t = self.steps_per_update / (now - self._t), now
        return {
            "update": self.updates,
            "steps": self.updates * self.steps_per_update,
            "fps": fps,
            **losses,
            **self.runner.stats(),
        }

    def state_dict(self) -> dict[str, Any]:
        return self.learner.state_dict()

    def published(self) -> dict[str, dict]:
        return self.learner.published()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.learner.load_state_dict(state)
        self.updates = int(state["update"])

    def close(self) -> None:
        if self.runner is not None:
            self.runner.close()


def train(
    cfg: A2CConfig,
    run: RunDir,
    device: torch.device,
    resume: bool = False,
    env_config: EnvConfig | None = None,
    record: dict[str, Any] | None = None,
) -> int:
    """Train A2C into ``run`` in ``env_config`` (default: thesis B.1); returns the agent steps
    done. Ctrl-C saves after the update in progress and raises :class:`models.loop.Interrupted`."""
    env = env_config or EnvConfig()
    return fit(
        lambda rng: A2C(cfg, env, device),
        run,
        config=cfg,
        total=cfg.steps,
        env_config=env,
        resume=resume,
        record=record,
    )
