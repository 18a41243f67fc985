"""How much a discriminator's ``r(s, a) = -ln(1 - D(s, a))`` depends on the action, on people's
states (issue 20; NOT from the thesis).

The hybrid of eq. 5.1 at lambda 0 is ``r(s, .)`` normalised over actions. Where ``r`` is about
the same for all six actions, as the thesis's B.4 discriminator gives on the data's states (its
Table A.1: a lambda-0 likelihood 0.048 nats above uniform play), the hybrid plays uniformly
whatever its weights. :func:`reward_spread` measures that on a set of states, typically the
states of held-out players:

* ``r_std_across_actions``: the mean over states of the standard deviation (``ddof=0``) of
  ``r(s, .)`` across the 6 actions (0: ``r`` ignores the action);
* ``hybrid0_kl_uniform``: the mean over states of ``KL(q_s || uniform)`` in nats, where
  ``q_s = r(s, .) / sum_a r(s, a)`` is the lambda-0 hybrid (0: uniform play; ``ln 6`` at most);
* with the people's own actions: ``hybrid0_loglik``, the mean of ``ln q_s(a_s)`` (compare
  ``ln(1/6) = -1.792``), and ``human_action_top``, the share of states where the person's
  action has the largest ``r``.

All are means over states (not over episodes' means, as eq. 4.5 is).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from collector.errors import InvadersError
from models.networks import N_ACTIONS, Discriminator, discriminator_reward


@dataclass(frozen=True)
class RewardSpread:
    states: int
    r_mean: float  # mean r over states and actions
    r_std_across_actions: float
    hybrid0_kl_uniform: float  # nats
    hybrid0_loglik: float | None  # nats; None without the people's actions
    human_action_top: float | None


def spread_of_rewards(r: np.ndarray, actions: np.ndarray | None = None) -> RewardSpread:
    """:class:`RewardSpread` of rewards ``r`` ``(S, 6)`` (``>= 0``, as ``softplus`` gives; a
    state whose six are all 0 counts as uniform) and, optionally, the action taken in each
    state ``(S,)``."""
    r = np.asarray(r, dtype=np.float64)
    if r.ndim != 2 or r.shape[1] != N_ACTIONS or len(r) == 0:
        raise InvadersError(f"rewards must be (states, {N_ACTIONS}) with states > 0")
    if not np.all(np.isfinite(r)) or np.any(r < 0):
        raise InvadersError("rewards r = -ln(1 - D) must be finite and not negative")
    total = r.sum(axis=1, keepdims=True)
    q = np.where(total > 0, r / np.where(total > 0, total, 1.0), 1.0 / N_ACTIONS)
    with np.errstate(divide="ignore", invalid="ignore"):
        kl = np.where(q > 0, q * np.log(q * N_ACTIONS), 0.0).sum(axis=1)
    loglik = top = None
    if actions is not None:
        a = np.asarray(actions, dtype=np.int64)
        if a.shape != (len(r),) or a.min() < 0 or a.max() >= N_ACTIONS:
            raise InvadersError(f"actions must be ({len(r)},) in 0-{N_ACTIONS - 1}")
        rows = np.arange(len(r))
        with np.errstate(divide="ignore"):
            loglik = float(np.mean(np.log(q[rows, a])))
        top = float(np.mean(np.argmax(r, axis=1) == a))
    return RewardSpread(
        states=len(r),
        r_mean=float(r.mean()),
        r_std_across_actions=float(r.std(axis=1).mean()),
        hybrid0_kl_uniform=float(kl.mean()),
        hybrid0_loglik=loglik,
        human_action_top=top,
    )


@torch.inference_mode()
def reward_spread(
    disc: Discriminator,
    split,
    *,
    max_states: int = 4_000,
    seed: int = 0,
    batch: int = 256,
    device: torch.device | None = None,
) -> RewardSpread:
    """:func:`spread_of_rewards` of ``disc`` on the states of a :class:`models.data.Split`
    (e.g. held-out players' episodes) with the people's actions: all its states, or a fixed,
    seeded choice of ``max_states`` of them."""
    if len(split) == 0:
        raise InvadersError("the states to measure r on hold no steps")
    flat = np.arange(len(split))
    if len(flat) > max_states:
        flat = np.sort(np.random.default_rng(seed).choice(flat, max_states, replace=False))
    device = device or next(disc.parameters()).device
    was_training = disc.training
    disc.eval()
    rewards, actions = [], []
    for start in range(0, len(flat), batch):
        obs, act = split.get(flat[start : start + batch])
        logits = disc.all_actions(torch.from_numpy(obs).to(device))
        rewards.append(discriminator_reward(logits.double()).cpu().numpy())
        actions.append(act)
    disc.train(was_training)
    return spread_of_rewards(np.concatenate(rewards), np.concatenate(actions))
