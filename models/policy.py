"""Policy objects: one interface for every trained agent (and the hybrid of eq. 5.1).

Every policy answers, for a batch of uint8 observations ``(B, 4, 84, 84)``:
``probabilities`` ``(B, 6)``, ``sample`` ``(B,)`` and ``log_likelihood`` of given actions ``(B,)``
(natural log). Evaluation and viewing use only this interface. A loaded policy also carries the
``env_config`` it was trained in (from its checkpoint): rollouts, evaluation and views play it
there, and :func:`require_env` refuses to compare it with data of another environment.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from collector.env import EnvConfig
from collector.errors import InvadersError
from models.common import load_checkpoint, load_state
from models.networks import ActorCritic, Discriminator, PolicyNet, discriminator_reward


class Policy:
    """Base class: subclasses implement :meth:`probabilities_t` on tensors."""

    name = "policy"
    device = torch.device("cpu")
    #: the environment the policy was trained in (and is played in)
    env_config: EnvConfig = EnvConfig()

    def probabilities_t(self, obs: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _tensor(self, obs) -> torch.Tensor:
        t = obs if isinstance(obs, torch.Tensor) else torch.from_numpy(np.asarray(obs))
        return t.to(self.device)

    @torch.inference_mode()
    def probabilities(self, obs) -> np.ndarray:
        """Action distribution, float64 ``(B, 6)`` (rows sum to 1)."""
        return self.probabilities_t(self._tensor(obs)).double().cpu().numpy()

    def sample(self, obs, rng: np.random.Generator) -> np.ndarray:
        """One action per observation, int64 ``(B,)``, drawn with ``rng``."""
        p = self.probabilities(obs)
        return sample_actions(p, rng.random(p.shape[0]))

    def log_likelihood(self, obs, actions) -> np.ndarray:
        """``ln pi(a|s)`` for the given actions, float64 ``(B,)``."""
        p = self.probabilities(obs)
        a = np.asarray(actions, dtype=np.int64)
        return np.log(np.maximum(p[np.arange(len(a)), a], 1e-300))


class NetworkPolicy(Policy):
    """A softmax over a network's logits (A2C, BC, a GAIL generator)."""

    def __init__(
        self,
        net: torch.nn.Module,
        name: str,
        device: torch.device | None = None,
        env_config: EnvConfig | None = None,
    ):
        self.net = net.eval()
        self.name = name
        self.device = device or next(net.parameters()).device
        self.env_config = env_config or EnvConfig()

    def probabilities_t(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.net.logits(obs).float(), dim=-1)


class HybridPolicy(Policy):
    """Eq. 5.1: ``pi_l(a|s) = (l pi(a|s) + r(s,a)) / sum_j (l pi(a_j|s) + r(s,a_j))`` with
    ``r = -ln(1 - D(s, a))``. ``lam`` is a plain attribute: changing it costs nothing.

    ``temperature`` (NOT from the thesis; 1 is the thesis's hybrid): ``r`` is computed from
    ``D_T = sigmoid(logit / T)``, see :func:`hybrid_reward`."""

    def __init__(
        self, policy: Policy, discriminator: Discriminator, lam: float, temperature: float = 1.0
    ):
        if not (isinstance(temperature, int | float) and 0 < temperature < float("inf")):
            raise InvadersError(f"the temperature must be a positive number, not {temperature}")
        self.policy = policy
        self.discriminator = discriminator.eval()
        self.lam = float(lam)
        self.temperature = float(temperature)
        self.device = policy.device
        self.env_config = policy.env_config

    @property
    def name(self) -> str:
        return hybrid_name(self.lam, self.temperature)

    def probabilities_t(self, obs: torch.Tensor) -> torch.Tensor:
        pi = self.policy.probabilities_t(obs)
        r = hybrid_reward(self.discriminator.all_actions(obs).float(), self.temperature)
        return hybrid_distribution(pi, r, self.lam)


def hybrid_name(lam: float, temperature: float = 1.0) -> str:
    """A hybrid's name, and its row's in a sweep: ``hybrid_lam_0.080``, with ``_T_2`` where its
    temperature is not the thesis's 1."""
    return f"hybrid_lam_{lam:.3f}" + ("" if temperature == 1.0 else f"_T_{temperature:g}")


def hybrid_reward(d_logit: torch.Tensor, temperature: float = 1.0) -> torch.Tensor:
    """``r = -ln(1 - D_T)`` with ``D_T = sigmoid(logit / T)`` (eq. 5.1's ``r`` at ``T = 1``).

    The temperature is NOT from the thesis. ``T > 1`` softens an overconfident ``D`` towards
    0.5 (temperature scaling of a classifier's logit), raising ``r`` where ``D`` is near 0 and
    lowering it where ``D`` is near 1, so ``r`` changes shape, not only size. (Dividing ``r``
    itself by ``T`` would be the same as multiplying ``lam`` by ``T``.)"""
    if temperature == 1.0:
        return discriminator_reward(d_logit)  # exactly the thesis's r
    return discriminator_reward(d_logit / temperature)


def hybrid_distribution(pi: torch.Tensor, r: torch.Tensor, lam: float) -> torch.Tensor:
    """Eq. 5.1 on tensors ``(B, A)``: ``(lam * pi + r)`` normalised over actions."""
    w = lam * pi + r
    return w / w.sum(dim=-1, keepdim=True)


def sample_actions(p: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The inverse-CDF draw: for distributions ``p`` ``(B, A)`` and uniforms ``u`` in [0, 1)
    ``(B,)``, the first action whose cumulative probability reaches ``u``, int64 ``(B,)``."""
    u = np.asarray(u, dtype=np.float64).reshape(-1, 1)
    return np.minimum((p.cumsum(axis=1) < u).sum(axis=1), p.shape[1] - 1).astype(np.int64)


@torch.inference_mode()
def batched_probabilities(policies: list[Policy], obs: list[np.ndarray]) -> list[np.ndarray]:
    """Each policy's action distribution on its own observations, float64 ``(B_i, 6)``.

    Hybrids that share one policy and one discriminator (the rows of a lambda sweep) cost ONE
    forward pass of each over all their observations: ``pi(.|s)`` and ``r(s, .)`` do not depend
    on lambda, and eq. 5.1 then mixes each row's slice with its own lambda. Any other policy
    answers its own :meth:`Policy.probabilities`.
    """
    out: list[np.ndarray | None] = [None] * len(policies)
    groups: dict[tuple, list[int]] = {}
    for i, p in enumerate(policies):
        if isinstance(p, HybridPolicy):
            key = (id(p.policy), id(p.discriminator), p.temperature)
        else:
            key = ("own", i)
        groups.setdefault(key, []).append(i)
    for key, members in groups.items():
        if key[0] == "own":
            out[members[0]] = policies[members[0]].probabilities(obs[members[0]])
            continue
        first = policies[members[0]]
        t = first._tensor(np.concatenate([obs[i] for i in members]))
        pi = first.policy.probabilities_t(t)
        r = hybrid_reward(first.discriminator.all_actions(t).float(), first.temperature)
        start = 0
        for i in members:
            rows = slice(start, start + len(obs[i]))
            out[i] = hybrid_distribution(pi[rows], r[rows], policies[i].lam).double().cpu().numpy()
            start += len(obs[i])
    return out


POLICY_KINDS = ("a2c", "bc", "gail")


def checkpoint_env(ckpt: dict, path: str | Path) -> EnvConfig:
    """The environment a checkpoint was trained in (one that records none: the default one,
    thesis B.1)."""
    text = ckpt.get("env_config")
    if text is None:
        return EnvConfig()
    if not isinstance(text, str):
        raise InvadersError(f"{path} has an unreadable env_config")
    try:
        return EnvConfig.from_json(text)
    except InvadersError as exc:
        raise InvadersError(f"{path}: {exc}") from None


def env_difference(env: EnvConfig, other: EnvConfig) -> str:
    """The settings in which ``env`` differs from ``other``, e.g. ``max_episode_frames 500 (not
    108000)``; "" when they are the same."""
    a, b = dataclasses.asdict(env), dataclasses.asdict(other)
    # The decision interval says how a person's key presses latch; agents act every agent step
    # whatever it is, so it is no difference in the agent's MDP.
    keys = [k for k in a if k != "decision_interval"]
    return ", ".join(f"{k} {a[k]} (not {b[k]})" for k in keys if a[k] != b[k])


def require_env(
    what: str, env: EnvConfig, expected: EnvConfig, *, allow: bool = False, flag: str = ""
) -> str:
    """Refuse, in one sentence, to compare ``what`` (trained in ``env``) with recordings made in
    ``expected``, unless ``allow`` (the override ``flag``, named in the sentence); returns the
    difference ("" when none)."""
    diff = env_difference(env, expected)
    if diff and not allow:
        raise InvadersError(
            f"{what} was trained in another environment than the recordings ({diff})"
            + (f"; pass {flag} to compare them anyway" if flag else "")
        )
    return diff


def load_policy(
    path: str | Path, device: torch.device | None = None, env_config: EnvConfig | None = None
) -> NetworkPolicy:
    """The policy in an A2C, BC or GAIL checkpoint (a file or a run folder), with the
    ``env_config`` it was trained in.

    ``env_config`` is only checked for its observation shape: the policy keeps its own
    environment; see :func:`require_env` to refuse a mismatch.
    """
    device = device or torch.device("cpu")
    shape = env_config.agent_obs_shape if env_config is not None else None
    ckpt = load_checkpoint(path, POLICY_KINDS, shape)
    trained_in = checkpoint_env(ckpt, path)
    if tuple(ckpt.get("obs_shape", ())) != trained_in.agent_obs_shape:
        raise InvadersError(
            f"{path} was trained on observations of shape {tuple(ckpt.get('obs_shape', ()))}, "
            f"not {trained_in.agent_obs_shape}"
        )
    kind = ckpt["kind"]
    if kind == "bc" or ckpt.get("generator") == "trpo":
        net: torch.nn.Module = PolicyNet()
        state = ckpt.get("best_policy") or ckpt["policy"]  # BC: the best validation weights
    else:
        net = ActorCritic()
        state = ckpt["model"]
    load_state(net, state, path)
    return NetworkPolicy(
        net.to(device), name=f"{kind}:{Path(path).name}", device=device, env_config=trained_in
    )


def load_discriminator(
    path: str | Path, device: torch.device | None = None, env_config: EnvConfig | None = None
) -> Discriminator:
    """The discriminator of a standalone-discriminator or GAIL checkpoint (of a run trained
    with early stopping, its best weights)."""
    shape = (env_config or EnvConfig()).agent_obs_shape
    ckpt = load_checkpoint(path, ("discriminator", "gail"), shape)
    if "discriminator" not in ckpt:
        raise InvadersError(f"{path} holds no discriminator")
    disc = Discriminator()
    load_state(disc, ckpt.get("best_discriminator") or ckpt["discriminator"], path)
    return disc.to(device or torch.device("cpu")).eval()


def load_hybrid(
    a2c_path: str | Path,
    disc_path: str | Path,
    lam: float,
    device: torch.device | None = None,
    env_config: EnvConfig | None = None,
    temperature: float = 1.0,
) -> HybridPolicy:
    """The eq. 5.1 hybrid of an A2C (or any policy) run and a discriminator run, at ``lam``
    (``temperature``: see :func:`hybrid_reward`, NOT from the thesis)."""
    return HybridPolicy(
        load_policy(a2c_path, device, env_config),
        load_discriminator(disc_path, device, env_config),
        lam,
        temperature,
    )
