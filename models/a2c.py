"""Advantage actor-critic on the shaped reward (thesis 2.2.2, appendix B.3).

Reads top to bottom: hyperparameters, rollout collection on ALE's native vector env (whose
observations are byte-identical to the project's agent env, see ``tests/test_env.py``), the
n-step returns, the loss, and the training loop with checkpoints, resume and progress. The GAIL
generator (``models/gail.py``) reuses the collector, the returns and the update with its own
reward.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import torch
from torch.distributions import Categorical

from collector.env import EnvConfig, make_vector_env, shaped_rewards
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
from models.networks import ActorCritic


@dataclass
class A2CConfig:
    """Defaults are thesis B.3 (4 envs x 20 steps, gamma 0.99, entropy 0.01, value 0.5, Adam)."""

    steps: int = 2_000_000  # agent steps, summed over envs
    num_envs: int = 4
    num_steps: int = 20  # steps per env per update
    gamma: float = 0.99
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    learning_rate: float = 7e-4
    adam_eps: float = 1e-5
    max_grad_norm: float = 0.5
    seed: int = 0
    save_every: int = 250  # updates between checkpoints
    env: dict = field(default_factory=lambda: dataclasses.asdict(EnvConfig()))

    @property
    def env_config(self) -> EnvConfig:
        return EnvConfig(**self.env)


@dataclass
class Rollout:
    """``T = num_steps`` steps of ``N = num_envs`` envs, on the training device."""

    obs: torch.Tensor  # uint8 (T, N, 4, 84, 84): observation before each step
    actions: torch.Tensor  # int64 (T, N)
    rewards: torch.Tensor  # float32 (T, N): shaped reward (thesis B.1)
    dones: torch.Tensor  # float32 (T, N): 1 if the step ended the episode
    valid: torch.Tensor  # float32 (T, N): 0 for the reset step that follows an episode's end
    last_obs: torch.Tensor  # uint8 (N, 4, 84, 84): observation after the last step


class RolloutCollector:
    """Steps ``N`` envs with a policy, ``T`` steps at a time, and tracks finished episodes.

    The vector env resets an ended episode on the *next* step (ignoring that step's action), so
    that step is marked invalid and masked out of every loss.
    """

    def __init__(self, env_config: EnvConfig, num_envs: int, device: torch.device, seed: int):
        self.env_config = env_config
        self.envs = make_vector_env(env_config, num_envs)
        obs, info = self.envs.reset(seed=seed)
        self.obs = obs
        self.lives = info["lives"].astype(np.int64)
        self.resetting = np.zeros(num_envs, dtype=bool)
        self.device = device
        self.num_envs = num_envs
        self.ep_raw = np.zeros(num_envs)
        self.ep_shaped = np.zeros(num_envs)
        self.ep_len = np.zeros(num_envs, dtype=np.int64)
        self.scores: deque[float] = deque(maxlen=20)  # raw game score of recent episodes
        self.shaped_scores: deque[float] = deque(maxlen=20)
        self.lengths: deque[int] = deque(maxlen=20)
        self.episodes = 0

    def collect(self, logits_fn, num_steps: int) -> Rollout:
        """Run ``num_steps`` steps; ``logits_fn(obs uint8 (N,4,84,84)) -> logits (N, 6)``."""
        n, dev = self.num_envs, self.device
        obs_buf = torch.empty((num_steps, n, *self.obs.shape[1:]), dtype=torch.uint8, device=dev)
        act_buf = torch.empty((num_steps, n), dtype=torch.int64, device=dev)
        rew = np.zeros((num_steps, n), dtype=np.float32)
        done = np.zeros((num_steps, n), dtype=np.float32)
        valid = np.ones((num_steps, n), dtype=np.float32)
        for t in range(num_steps):
            obs_t = torch.from_numpy(self.obs).to(dev, non_blocking=True)
            obs_buf[t] = obs_t
            with torch.inference_mode():
                actions = Categorical(logits=logits_fn(obs_t)).sample()
            act_buf[t] = actions
            obs, raw, term, trunc, info = self.envs.step(actions.cpu().numpy())
            lives = info["lives"].astype(np.int64)
            shaped = shaped_rewards(raw, self.lives - lives, self.env_config)
            shaped[self.resetting] = 0.0
            valid[t] = ~self.resetting
            ended = (term | trunc) & ~self.resetting
            rew[t], done[t] = shaped, ended
            live = ~self.resetting
            self.ep_raw[live] += raw[live]
            self.ep_shaped[live] += shaped[live]
            self.ep_len[live] += 1
            for i in np.flatnonzero(ended):
                self.scores.append(float(self.ep_raw[i]))
                self.shaped_scores.append(float(self.ep_shaped[i]))
                self.lengths.append(int(self.ep_len[i]))
                self.episodes += 1
                self.ep_raw[i] = self.ep_shaped[i] = self.ep_len[i] = 0
            self.resetting = ended
            self.obs, self.lives = obs, lives
        return Rollout(
            obs_buf,
            act_buf,
            torch.from_numpy(rew).to(dev),
            torch.from_numpy(done).to(dev),
            torch.from_numpy(valid).to(dev),
            torch.from_numpy(self.obs).to(dev),
        )

    def stats(self) -> dict[str, float]:
        def mean(d):
            return float(np.mean(d)) if d else float("nan")

        return {
            "episodes": self.episodes,
            "score": mean(self.scores),
            "shaped_score": mean(self.shaped_scores),
            "length": mean(self.lengths),
        }

    def close(self) -> None:
        self.envs.close()


def nstep_returns(
    rewards: torch.Tensor, dones: torch.Tensor, bootstrap: torch.Tensor, gamma: float
) -> torch.Tensor:
    """``R_t = r_t + gamma * (1 - done_t) * R_{t+1}``, ``R_T = V(s_T)`` (eq. 2.x of 2.2.2)."""
    returns = torch.empty_like(rewards)
    running = bootstrap
    for t in range(rewards.shape[0] - 1, -1, -1):
        running = rewards[t] + gamma * (1.0 - dones[t]) * running
        returns[t] = running
    return returns


def a2c_loss(
    model: ActorCritic, ro: Rollout, rewards: torch.Tensor, cfg
) -> dict[str, torch.Tensor]:
    """Policy-gradient loss + ``vf_coef`` x value loss - ``ent_coef`` x entropy (thesis B.3)."""
    with torch.no_grad():
        _, bootstrap = model(ro.last_obs)
    returns = nstep_returns(rewards, ro.dones, bootstrap, cfg.gamma)
    _t, _n = ro.actions.shape
    logits, values = model(ro.obs.flatten(0, 1))
    dist = Categorical(logits=logits)
    mask = ro.valid.flatten()
    count = mask.sum().clamp(min=1.0)
    adv = (returns.flatten() - values).detach()
    if getattr(cfg, "normalize_advantages", False):  # GAIL: dense positive rewards, see gail.py
        valid = mask > 0
        adv = (adv - adv[valid].mean()) / (adv[valid].std() + 1e-8)
    pg = -(dist.log_prob(ro.actions.flatten()) * adv * mask).sum() / count
    vf = (((returns.flatten() - values) ** 2) * mask).sum() / count
    ent = (dist.entropy() * mask).sum() / count
    loss = pg + cfg.vf_coef * vf - cfg.ent_coef * ent
    return {"loss": loss, "pg_loss": pg, "vf_loss": vf, "entropy": ent}


def a2c_step(model, optimizer, losses: dict[str, torch.Tensor], max_grad_norm: float) -> None:
    optimizer.zero_grad(set_to_none=True)
    losses["loss"].backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), max_grad_norm)
    optimizer.step()


def make_model(device: torch.device) -> ActorCritic:
    return ActorCritic().to(device, memory_format=torch.channels_last)


def train(cfg: A2CConfig, run: RunDir, device: torch.device, resume: bool = False) -> int:
    """Train A2C into ``run``; returns the agent steps done. Ctrl-C saves and re-raises."""
    env_config = cfg.env_config
    torch.manual_seed(cfg.seed)  # before building networks: their init is seeded too
    rng = np.random.default_rng(cfg.seed)
    model = make_model(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate, eps=cfg.adam_eps)
    step = update = 0
    if resume:
        ckpt = load_checkpoint(run.checkpoint, "a2c", env_config.agent_obs_shape)
        load_state(model, ckpt["model"], run.checkpoint)
        optimizer.load_state_dict(ckpt["optimizer"])
        step, update = int(ckpt["step"]), int(ckpt["update"])
        restore_rng(rng, ckpt["rng"])
        run.truncate_metrics(step)
    else:
        run.write_config("a2c", cfg)

    def save() -> None:
        save_checkpoint(
            run.checkpoint,
            "a2c",
            {
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "step": step,
                "update": update,
                "rng": rng_state(rng),
                "obs_shape": list(env_config.agent_obs_shape),
                "env_config": env_config.to_json(),
            },
        )

    # A resumed run starts new games rather than replaying the first ones.
    collector = RolloutCollector(env_config, cfg.num_envs, device, seed=cfg.seed + update * 1009)
    progress = Progress(cfg.steps, start=step)
    batch = cfg.num_envs * cfg.num_steps
    t_last = time.perf_counter()
    with save_on_interrupt(save, progress.close, collector.close, run.close):
        while step < cfg.steps:
            ro = collector.collect(model.logits, cfg.num_steps)
            losses = a2c_loss(model, ro, ro.rewards, cfg)
            check_finite(losses["loss"], "the A2C loss", step, run)
            a2c_step(model, optimizer, losses, cfg.max_grad_norm)
            step += batch
            update += 1
            now = time.perf_counter()
            fps, t_last = batch / (now - t_last), now
            stats = collector.stats()
            run.log(
                {
                    "update": update,
                    "steps": step,
                    "fps": fps,
                    **{k: float(v.detach()) for k, v in losses.items()},
                    **stats,
                }
            )
            progress.update(step, score=stats["score"], loss=float(losses["loss"].detach()))
            if update % cfg.save_every == 0:
                save()
        save()
    return step
