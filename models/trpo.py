"""Trust-region policy optimisation (Schulman et al. 2015), the original GAIL generator
(thesis 2.2.1, B.2).

Reads top to bottom as one update (:meth:`TRPOLearner.update`): advantages from the critic
(a CNN of its own, or with ``critic="shared"`` a value head on the policy's trunk), the
surrogate of eq. 2.1, a natural-gradient step by conjugate gradient on the Fisher-vector
product (of every ``fvp_subsample``-th sample, as in OpenAI baselines) scaled to the KL limit
of eq. 2.2, a backtracking line search that keeps ``KL <= max_kl`` and an improving surrogate,
then Adam steps on the critic (only its head when shared). It has the same interface as
:class:`models.a2c.A2CLearner`, so GAIL picks either from one table.
"""

from __future__ import annotations

from typing import Any

import torch
from torch.distributions import Categorical, kl_divergence
from torch.func import functional_call, jvp, vjp

from collector.errors import InvadersError
from models.a2c import Batch, nstep_returns
from models.checkpoint import load_state
from models.configs import TRPOConfig
from models.loop import check_finite
from models.networks import PolicyNet, ValueHead, ValueNet, network_for, slot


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

    Computed in its Gauss-Newton form ``F = mean_i m_i J_i^T (diag p_i - p_i p_i^T) J_i``, with
    ``J_i`` the Jacobian of sample i's logits: ``J v`` by one forward-mode pass (``jvp``) and
    ``J^T u`` by a backward pass through one forward kept for the whole update (``vjp``). That
    is cheaper than differentiating the KL gradient again in every product (double backward
    through the convolutions; benchmarks/bench_fvp.py).
    """
    params = {name: p.detach() for name, p in policy.named_parameters()}
    shapes = [p.shape for p in params.values()]

    def logits_of(ps: dict[str, torch.Tensor]) -> torch.Tensor:
        return functional_call(policy, ps, (obs,))

    _, pullback = vjp(logits_of, params)
    p_old = torch.softmax(old_logits.detach(), dim=-1)
    weight = (mask / mask.sum().clamp(min=1.0))[:, None]

    def fvp(v: torch.Tensor) -> torch.Tensor:
        tangent, offset = {}, 0
        for name, shape in zip(params, shapes, strict=True):
            tangent[name] = v[offset : offset + shape.numel()].reshape(shape)
            offset += shape.numel()
        _, jv = jvp(logits_of, (params,), (tangent,))  # J v, (B, 6)
        u = weight * p_old * (jv - (p_old * jv).sum(-1, keepdim=True))  # (diag p - p p^T) J v
        (hv,) = pullback(u)
        return torch.cat([hv[name].reshape(-1) for name in params]) + damping * v

    return fvp


class TRPOLearner:
    """Policy + critic updated by TRPO on a batch with any reward."""

    def __init__(self, settings: TRPOConfig, device: torch.device):
        self.s = settings
        on = settings.observation  # on objects (issue 32): the same heads on a small MLP
        self.policy = network_for(PolicyNet, on)().to(device, memory_format=torch.channels_last)
        self.shared_critic = settings.critic == "shared"
        # shared: V is a linear head on the policy's trunk features, and only the head learns
        # (sb3-contrib's TRPO with a shared extractor drops the critic's gradient on the actor's
        # parameters: "otherwise it defeats the purpose of the KL constraint").
        self.value: torch.nn.Module = (
            ValueHead(self.policy.trunk.width).to(device)
            if self.shared_critic
            else network_for(ValueNet, on)().to(device, memory_format=torch.channels_last)
        )
        self.value_opt = torch.optim.Adam(self.value.parameters(), lr=settings.value_lr)

    def logits(self, obs: torch.Tensor) -> torch.Tensor:
        return self.policy(obs)

    def update(self, batch: Batch, rewards: torch.Tensor) -> dict[str, float]:
        s = self.s
        t, n = batch.actions.shape
        obs = batch.obs.flatten(0, 1)
        actions = batch.actions.flatten()
        mask = batch.valid.flatten()
        count = mask.sum().clamp(min=1.0)
        policy_features: torch.Tensor | None = None
        if self.shared_critic:
            # One trunk pass over the batch and s_T gives the policy's logits (with their graph,
            # for the surrogate's gradient) and, through the head, V(s_t) and V(s_T).
            features = self.policy.trunk(torch.cat([obs, batch.last_obs]))
            policy_features = features[:-n]
            with torch.no_grad():
                all_values = self.value(features)
        else:
            # One critic pass over the batch and s_T: its graph is the first critic step's below.
            all_values = self.value(torch.cat([obs, batch.last_obs]))
        with torch.no_grad():
            values, bootstrap = all_values[:-n].detach(), all_values[-n:].detach()  # V(s_T)
            next_values = torch.cat([values.view(t, n)[1:], bootstrap[None]])  # V(s_{t+1})
            returns = nstep_returns(
                rewards, batch.terminated, bootstrap, s.gamma, batch.truncated, next_values
            ).flatten()
            adv = returns - values  # A = R_t - V(s_t) (2.2.2), normalised per batch
            adv = (adv - adv[mask > 0].mean()) / (adv[mask > 0].std() + 1e-8)

        params = [p for p in self.policy.parameters()]
        # At theta = theta_old the surrogate's value and gradient come from the same forward
        # pass as the old policy: ratio exp(ln pi - ln pi_old) = 1, gradient grad ln pi.
        if policy_features is None:
            logits = self.policy(obs)
        else:
            logits = self.policy.policy(policy_features)
        old_logits = logits.detach()
        old = Categorical(logits=old_logits)
        old_logp = old.log_prob(actions)

        def surrogate(logits: torch.Tensor) -> torch.Tensor:  # L_old(theta) of eq. 2.1 (IS)
            logp = Categorical(logits=logits).log_prob(actions)
            return ((logp - old_logp).exp() * adv * mask).sum() / count

        loss = surrogate(logits)
        check_finite(loss, "the TRPO surrogate")
        grads = torch.autograd.grad(loss, params)
        g = torch.cat([gr.reshape(-1) for gr in grads])

        # The Fisher products use every k-th sample (OpenAI baselines' trpo_mpi uses k = 5):
        # the Fisher is an average over states, and k times fewer states make each of the
        # cg_iters + 1 products about k times cheaper (benchmarks/bench_fvp.py).
        k = s.fvp_subsample
        fvp = fisher_vector_product(self.policy, obs[::k], old_logits[::k], mask[::k], s.cg_damping)
        step_dir = conjugate_gradient(fvp, g, s.cg_iters)
        shs = 0.5 * step_dir @ fvp(step_dir)
        del fvp  # frees the KL gradient's graph before the line search
        full_step = step_dir * torch.sqrt(s.max_kl / shs.clamp(min=1e-12))  # KL(step) ~ max_kl
        old_params = _flat(params)
        expected = g @ full_step
        accepted, kl_value = 0.0, 0.0
        final = old  # the policy after the step, for its entropy
        # the shared critic learns on the trunk's features after the step (as sb3-contrib,
        # which runs the critic after the policy's update)
        final_features = None if policy_features is None else policy_features.detach()
        with torch.no_grad():
            base = float(loss.detach())
            for step in range(s.line_search_steps):
                frac = 0.5**step
                _assign(params, old_params + frac * full_step)
                # one pass gives the surrogate and the KL of eq. 2.2
                trial_features = self.policy.trunk(obs)
                trial = self.policy.policy(trial_features)
                improve = float(surrogate(trial)) - base
                new = Categorical(logits=trial)
                kl_value = float((kl_divergence(old, new) * mask).sum() / count)
                if kl_value <= s.max_kl * 1.5 and improve > 0 and expected > 0:
                    accepted, final = frac, new
                    if final_features is not None:
                        final_features = trial_features
                    break
            else:
                _assign(params, old_params)
                kl_value = 0.0
        values = all_values[:-n]
        for i in range(s.value_iters):
            if final_features is not None:
                values = self.value(final_features)  # the head alone: cheap
            elif i > 0:
                values = self.value(obs)
            v_loss = (((values - returns) ** 2) * mask).sum() / count
            self.value_opt.zero_grad(set_to_none=True)
            v_loss.backward()
            self.value_opt.step()
        entropy = (final.entropy() * mask).sum() / count
        return {
            "loss": float(loss.detach()),
            "vf_loss": float(v_loss.detach()),
            "kl": kl_value,
            "step_fraction": accepted,
            "accepted": float(accepted > 0),  # 0: the line search kept the old policy
            "entropy": float(entropy),
        }

    def published(self) -> dict[str, dict]:
        return {"policy": slot(self.policy)}

    def state_dict(self) -> dict[str, Any]:
        return {
            "trpo": {
                "critic": self.s.critic,
                "policy": self.policy.state_dict(),
                "value": self.value.state_dict(),
                "value_opt": self.value_opt.state_dict(),
            },
        }

    def load_state_dict(self, state: dict[str, Any], where: str = "the checkpoint") -> None:
        trpo = state["trpo"]
        critic = trpo.get("critic", "own")  # checkpoints before the shared critic had their own
        if critic != self.s.critic:
            raise InvadersError(
                f"{where} holds a TRPO generator with the {critic!r} critic, not {self.s.critic!r} "
                f"(--critic {critic} continues it)"
            )
        load_state(self.policy, trpo["policy"], where)
        load_state(self.value, trpo["value"], where)
        self.value_opt.load_state_dict(trpo["value_opt"])
