"""Trust-region policy optimisation (Schulman et al. 2015), the original GAIL generator
(thesis 2.2.1, B.2): natural-gradient step by conjugate gradient on the Fisher-vector product,
scaled to the KL limit, then a backtracking line search that keeps ``KL <= max_kl`` and an
improving surrogate. The critic is a separate network fitted by Adam.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.distributions import Categorical, kl_divergence

from models.a2c import Rollout, nstep_returns
from models.networks import PolicyNet, ValueNet


@dataclass
class TRPOSettings:
    gamma: float = 0.995  # B.2
    max_kl: float = 0.01  # B.2: delta
    cg_iters: int = 10
    cg_damping: float = 0.1
    line_search_steps: int = 10
    value_lr: float = 1e-3
    value_iters: int = 5


def _flat(params: list[torch.Tensor]) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1) for p in params])


def _assign(params: list[torch.Tensor], flat: torch.Tensor) -> None:
    """Write a flat vector into parameters (which may be channels-last, so no ``view``)."""
    offset = 0
    for p in params:
        n = p.numel()
        p.copy_(flat[offset : offset + n].reshape(p.shape))
        offset += n


def conjugate_gradient(fvp, b: torch.Tensor, iters: int, tol: float = 1e-10) -> torch.Tensor:
    """Solve ``F x = b`` for ``x`` with ``iters`` steps of CG, using only products ``F v``."""
    x = torch.zeros_like(b)
    r, p = b.clone(), b.clone()
    rr = r @ r
    for _ in range(iters):
        fp = fvp(p)
        alpha = rr / (p @ fp)
        x += alpha * p
        r -= alpha * fp
        new_rr = r @ r
        if new_rr < tol:
            break
        p = r + (new_rr / rr) * p
        rr = new_rr
    return x


def fisher_vector_product(
    policy: torch.nn.Module,
    obs: torch.Tensor,
    old_logits: torch.Tensor,
    mask: torch.Tensor,
    damping: float,
):
    """``v -> (F + damping I) v`` for the policy's parameters, F the Fisher of the masked mean
    ``KL(old || new)`` at ``new = old`` (its Hessian there).

    The KL gradient is built once, with its graph; each product is then one backward pass
    through it, rather than a fresh forward pass and two backward passes per CG step.
    """
    params = list(policy.parameters())
    old = Categorical(logits=old_logits.detach())
    new = Categorical(logits=policy(obs))
    kl = (kl_divergence(old, new) * mask).sum() / mask.sum().clamp(min=1.0)
    grads = torch.autograd.grad(kl, params, create_graph=True)
    flat = torch.cat([g.reshape(-1) for g in grads])

    def fvp(v: torch.Tensor) -> torch.Tensor:
        hv = torch.autograd.grad(flat @ v, params, retain_graph=True)
        return torch.cat([h.reshape(-1) for h in hv]) + damping * v

    return fvp


class TRPOGenerator:
    """Policy + critic updated by TRPO on a rollout with any reward."""

    def __init__(self, settings: TRPOSettings, device: torch.device):
        self.s = settings
        self.policy = PolicyNet().to(device, memory_format=torch.channels_last)
        self.value = ValueNet().to(device, memory_format=torch.channels_last)
        self.value_opt = torch.optim.Adam(self.value.parameters(), lr=settings.value_lr)

    def logits(self, obs: torch.Tensor) -> torch.Tensor:
        return self.policy(obs)

    def update(self, ro: Rollout, rewards: torch.Tensor) -> dict[str, float]:
        s = self.s
        obs = ro.obs.flatten(0, 1)
        actions = ro.actions.flatten()
        mask = ro.valid.flatten()
        count = mask.sum().clamp(min=1.0)
        with torch.no_grad():
            bootstrap = self.value(ro.last_obs)
            returns = nstep_returns(rewards, ro.dones, bootstrap, s.gamma).flatten()
            adv = returns - self.value(obs)
            adv = (adv - adv[mask > 0].mean()) / (adv[mask > 0].std() + 1e-8)
            old_logits = self.policy(obs)
            old = Categorical(logits=old_logits)
            old_logp = old.log_prob(actions)

        params = [p for p in self.policy.parameters()]

        def surrogate() -> torch.Tensor:
            logp = Categorical(logits=self.policy(obs)).log_prob(actions)
            return ((logp - old_logp).exp() * adv * mask).sum() / count

        def mean_kl() -> torch.Tensor:
            new = Categorical(logits=self.policy(obs))
            return (kl_divergence(old, new) * mask).sum() / count

        loss = surrogate()
        grads = torch.autograd.grad(loss, params)
        g = torch.cat([gr.reshape(-1) for gr in grads])

        fvp = fisher_vector_product(self.policy, obs, old_logits, mask, s.cg_damping)
        step_dir = conjugate_gradient(fvp, g, s.cg_iters)
        shs = 0.5 * step_dir @ fvp(step_dir)
        del fvp  # frees the KL gradient's graph before the line search
        full_step = step_dir * torch.sqrt(s.max_kl / shs.clamp(min=1e-12))  # KL(step) ~ max_kl
        old_params = _flat(params)
        expected = g @ full_step
        accepted, kl_value = 0.0, 0.0
        with torch.no_grad():
            base = float(loss.detach())
            for k in range(s.line_search_steps):
                frac = 0.5**k
                _assign(params, old_params + frac * full_step)
                improve = float(surrogate()) - base
                kl_value = float(mean_kl())
                if kl_value <= s.max_kl * 1.5 and improve > 0 and expected > 0:
                    accepted = frac
                    break
            else:
                _assign(params, old_params)
                kl_value = 0.0
        v_loss = torch.zeros(())
        for _ in range(s.value_iters):
            v_loss = (((self.value(obs) - returns) ** 2) * mask).sum() / count
            self.value_opt.zero_grad(set_to_none=True)
            v_loss.backward()
            self.value_opt.step()
        with torch.no_grad():
            entropy = (Categorical(logits=self.policy(obs)).entropy() * mask).sum() / count
        return {
            "loss": float(loss.detach()),
            "vf_loss": float(v_loss.detach()),
            "kl": kl_value,
            "step_fraction": accepted,
            "entropy": float(entropy),
        }

    def state_dict(self) -> dict:
        return {
            "policy": self.policy.state_dict(),
            "value": self.value.state_dict(),
            "value_opt": self.value_opt.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.value.load_state_dict(state["value"])
        self.value_opt.load_state_dict(state["value_opt"])
