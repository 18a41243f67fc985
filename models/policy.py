"""Policy objects: one interface for every trained agent (and the hybrid of eq. 5.1).

Every policy answers, for a batch of uint8 observations ``(B, 4, 84, 84)``:
``probabilities`` ``(B, 6)``, ``sample`` ``(B,)`` and ``log_likelihood`` of given actions ``(B,)``
(natural log). Evaluation and viewing use only this interface. A loaded policy also carries the
``env_config`` it was trained in (from its checkpoint): rollouts, evaluation and views play it
there, and :func:`require_env` refuses to compare it with data of another environment.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from collector.env import EnvConfig, observation_shape
from collector.errors import InvadersError
from collector.objects import kind_of_features
from collector.settings import MISSING, Settings, check_fields, option
from models.checkpoint import (
    checkpoint_file,
    load_checkpoint,
    load_state,
    read_data_json,
    read_run_config,
)
from models.common import file_sha256
from models.configs import POLICY_KINDS, hybrid_name
from models.networks import (
    N_ACTIONS,
    NETWORKS,
    Discriminator,
    discriminator_reward,
    observation_of,
)


class Policy:
    """Base class: subclasses implement :meth:`probabilities_t` on tensors, and carry ``name``,
    ``device`` and the ``env_config`` they were trained in (and are played in)."""

    name: str
    device = torch.device("cpu")  # where its networks are (one without any: the CPU)
    env_config: EnvConfig
    #: what it reads (issue 32): ``pixels`` or ``objects``; a rollout plays it in an env of that
    #: kind, and evaluation scores it on that view of the data
    observation: str = "pixels"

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
        self.env_config = EnvConfig() if env_config is None else env_config
        self.observation = observation_of(net)

    def probabilities_t(self, obs: torch.Tensor) -> torch.Tensor:
        require_observation(self.name, self.observation, observation_in(obs))
        return torch.softmax(self.net.logits(obs).float(), dim=-1)


class UniformPolicy(Policy):
    """The reference row every comparison needs: each of the six actions with probability 1/6,
    so its likelihood of any data is ``ln(1/6)`` exactly (NOT a row of the thesis's tables)."""

    name = "uniform"

    def __init__(self, env_config: EnvConfig, device: torch.device | None = None):
        self.env_config = env_config
        self.device = device or torch.device("cpu")

    def probabilities_t(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.full((obs.shape[0], N_ACTIONS), 1.0 / N_ACTIONS, device=obs.device)

    def probabilities(self, obs) -> np.ndarray:
        return np.full((len(obs), N_ACTIONS), 1.0 / N_ACTIONS)

    def log_likelihood(self, obs, actions) -> np.ndarray:
        return np.full(len(actions), -math.log(N_ACTIONS))


@dataclass(frozen=True, eq=False)
class HybridPolicy(Policy):
    """Eq. 5.1: ``pi_l(a|s) = (l pi(a|s) + r(s,a)) / sum_j (l pi(a_j|s) + r(s,a_j))`` with
    ``r = -ln(1 - D(s, a))``. Frozen: a lambda sweep builds one per lambda around the same two
    networks (which is free: :func:`build` shares them through its cache).

    ``temperature`` (NOT from the thesis; 1 is the thesis's hybrid): ``r`` is computed from
    ``D_T = sigmoid(logit / T)``, see :func:`hybrid_reward`."""

    policy: Policy
    discriminator: Discriminator
    lam: float
    temperature: float = 1.0

    def __post_init__(self) -> None:
        check_fields(HybridSpec, lam=self.lam, temperature=self.temperature)  # its spec's
        self.discriminator.eval()
        require_observation(
            f"the hybrid's discriminator (with the policy {self.policy.name})",
            observation_of(self.discriminator),
            self.policy.observation,
        )

    @property
    def name(self) -> str:
        return hybrid_name(self.lam, self.temperature)

    @property
    def device(self) -> torch.device:
        return self.policy.device

    @property
    def env_config(self) -> EnvConfig:
        return self.policy.env_config

    @property
    def observation(self) -> str:
        return self.policy.observation

    @torch.inference_mode()
    def parts(self, obs) -> tuple[torch.Tensor, torch.Tensor]:
        """Eq. 5.1's inputs on a batch of observations (array or tensor): ``pi(.|s)`` and
        ``r(s, .)``, each float64 ``(B, A)`` on the policy's device; neither depends on lambda.

        Float64 is the one precision of eq. 5.1 here (playing, sampling, the likelihoods of a
        sweep, the diagnostics): ``pi`` is the policy's own distribution (what it plays alone)
        widened, and ``r`` is computed from D's logits in float64, so that a small ``lam * pi``
        beside a large ``r`` keeps its digits at every lambda of a sweep."""
        t = self._tensor(obs)
        pi = self.policy.probabilities_t(t).double()
        r = hybrid_reward(self.discriminator.all_actions(t).double(), self.temperature)
        return pi, r

    def probabilities_t(self, obs: torch.Tensor) -> torch.Tensor:
        return hybrid_distribution(*self.parts(obs), self.lam)


def hybrid_reward(d_logit: torch.Tensor, temperature: float = 1.0) -> torch.Tensor:
    """``r = -ln(1 - D_T)`` with ``D_T = sigmoid(logit / T)`` (eq. 5.1's ``r`` at ``T = 1``).

    The temperature is NOT from the thesis. ``T > 1`` softens an overconfident ``D`` towards
    0.5 (temperature scaling of a classifier's logit), raising ``r`` where ``D`` is near 0 and
    lowering it where ``D`` is near 1, so ``r`` changes shape, not only size. (Dividing ``r``
    itself by ``T`` would be the same as multiplying ``lam`` by ``T``.)"""
    if temperature == 1.0:
        return discriminator_reward(d_logit)  # exactly the thesis's r
    return discriminator_reward(d_logit / temperature)


def hybrid_distribution(pi, r, lam: float):
    """Eq. 5.1, the one place it is computed: ``pi_lam(a|s) = (lam pi(a|s) + r(s, a)) /
    sum_j (lam pi(a_j|s) + r(s, a_j))`` on ``pi`` and ``r`` ``(B, A)`` from
    :meth:`HybridPolicy.parts` (torch tensors or numpy arrays; the result is of their kind)."""
    w = lam * pi + r
    return w / w.sum(-1)[..., None]


def hybrid_log_likelihood(pi: np.ndarray, r: np.ndarray, actions: np.ndarray, lam: float):
    """``ln pi_lam(a|s)`` of :func:`hybrid_distribution` at the actions taken ``(B,)``, from
    ``pi`` and ``r`` float64 ``(B, A)``: a lambda sweep computes them once for all lambdas."""
    a = np.asarray(actions, dtype=np.int64)
    return np.log(hybrid_distribution(pi, r, lam)[np.arange(len(a)), a])


def sample_actions(p: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The inverse-CDF draw: for distributions ``p`` ``(B, A)`` and uniforms ``u`` in [0, 1)
    ``(B,)``, the first action whose cumulative probability reaches ``u``, int64 ``(B,)``."""
    u = np.asarray(u, dtype=np.float64).reshape(-1, 1)
    return np.minimum((p.cumsum(axis=1) < u).sum(axis=1), p.shape[1] - 1).astype(np.int64)


@torch.inference_mode()
def batched_probabilities(
    policies: list[Policy], obs: list[np.ndarray], rewards: list | None = None
) -> list[np.ndarray]:
    """Each policy's action distribution on its own observations, float64 ``(B_i, 6)``.

    Hybrids that share one policy and one discriminator (the rows of a lambda sweep) cost ONE
    forward pass of each over all their observations: ``pi(.|s)`` and ``r(s, .)`` do not depend
    on lambda, and eq. 5.1 then mixes each row's slice with its own lambda. Any other policy
    answers its own :meth:`Policy.probabilities`. ``rewards``: a list of ``len(policies)``
    that receives each hybrid's ``r(s, .)`` float64 ``(B_i, 6)`` (None for any other policy),
    so that an evaluation takes eq. 4.4 from the pass that played (:mod:`analysis.rollout`).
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
        pi, r = policies[members[0]].parts(np.concatenate([obs[i] for i in members]))
        start = 0
        for i in members:
            rows = slice(start, start + len(obs[i]))
            out[i] = hybrid_distribution(pi[rows], r[rows], policies[i].lam).cpu().numpy()
            if rewards is not None:
                rewards[i] = r[rows].cpu().numpy()
            start += len(obs[i])
    return out


DISCRIMINATOR_KINDS = ("discriminator", "gail")


def checkpoint_env(ckpt: dict, path: str | Path) -> EnvConfig:
    """The environment a checkpoint was trained in (checked by :func:`load_checkpoint`)."""
    text = ckpt.get("env_config")
    if not isinstance(text, str):
        raise InvadersError(
            f"{path} does not record the environment it was trained in; it cannot be played"
        )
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


_READS = {
    "pixels": "pixels",
    "objects": "object state (--observation objects)",
    "objects-action": "object state with the previous action (--observation objects-action)",
    "objects-action-danger": "object state with the previous action and the danger map "
    "(--observation objects-action-danger)",
}


def observation_in(obs) -> str:
    """The kind of a batch of observations: ``objects`` ``(B, history, 56)`` or
    ``objects-action`` ``(B, history, 62)``, ``objects-action-danger`` ``(B, history, 70)``, else
    ``pixels`` ``(B, 4, 84, 84)``."""
    return kind_of_features(obs.shape[-1]) if obs.ndim == 3 else "pixels"


def require_observation(what: str, reads: str, given: str) -> None:
    """Refuse, in one sentence, to give ``what`` (trained on ``reads``) observations of the
    other kind (``given``): a pixels checkpoint never plays an objects env, nor the reverse."""
    if reads != given:
        raise InvadersError(
            f"{what} was trained on {_READS[reads]}, not {_READS[given]}; it plays and is "
            f"scored only on {reads}"
        )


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


def run_name(path: str | Path) -> str:
    """What a run is called in rows and rollouts: its folder's name (``runs/gail`` and
    ``runs/gail/checkpoint.pt`` are both ``gail``), or a lone checkpoint file's name."""
    p = Path(path)
    return p.resolve().parent.name if p.name == "checkpoint.pt" else p.name


def _published(path: str | Path, kinds: tuple[str, ...], role: str, env_config, device):
    """The network in ``role``'s slot of the checkpoint at ``path`` (one of ``kinds``), its
    weights loaded, and the environment it was trained in. The observations' shape is the one
    the slot's network reads (pixels or objects) in that environment (and in ``env_config``)."""
    ckpt = load_checkpoint(path, kinds)
    trained_in = checkpoint_env(ckpt, path)
    entry = ckpt["slots"].get(role)
    if entry is None:
        raise InvadersError(f"{path} holds no {role}")
    net = NETWORKS[entry["network"]]()
    shape = tuple(ckpt.get("obs_shape", ()))
    for env in (env_config, trained_in):
        expected = None if env is None else observation_shape(env, observation_of(net))
        if expected is not None and shape != expected:
            raise InvadersError(
                f"{path} was trained on observations of shape {shape}, not {expected}"
            )
    load_state(net, entry["state"], path)
    return net.to(device or torch.device("cpu")).eval(), trained_in


def load_policy(
    path: str | Path, device: torch.device | None = None, env_config: EnvConfig | None = None
) -> NetworkPolicy:
    """The policy in an A2C, BC or GAIL checkpoint (a file or a run folder), with the
    ``env_config`` it was trained in.

    ``env_config`` is only checked for its observation shape: the policy keeps its own
    environment; see :func:`require_env` to refuse a mismatch.
    """
    device = device or torch.device("cpu")
    net, trained_in = _published(path, POLICY_KINDS, "policy", env_config, device)
    return NetworkPolicy(net, name=run_name(path), device=device, env_config=trained_in)


def load_discriminator(
    path: str | Path, device: torch.device | None = None, env_config: EnvConfig | None = None
) -> Discriminator:
    """The discriminator of a standalone-discriminator or GAIL checkpoint (of a run trained
    with early stopping, its best weights)."""
    net, _ = _published(path, DISCRIMINATOR_KINDS, "discriminator", env_config, device)
    return net


# -- specs: a policy described by its files, built anywhere ---------------------------------------
@dataclass(frozen=True)
class CheckpointRef:
    """A checkpoint file by absolute path and sha256: building from it checks the file is the
    one the spec was made from."""

    path: str
    sha256: str

    @staticmethod
    def of(run: str | Path) -> CheckpointRef:
        p = checkpoint_file(run)
        if not p.is_file():
            raise InvadersError(f"{p}: no such checkpoint")
        return CheckpointRef(str(p.resolve()), file_sha256(p))

    def checked(self) -> Path:
        p = Path(self.path)
        if not p.is_file():
            raise InvadersError(f"{p}: no such checkpoint")
        if file_sha256(p) != self.sha256:
            raise InvadersError(f"{p} has changed since it was named (its sha256 differs)")
        return p


@dataclass(frozen=True)
class AgentSpec:
    """A trained a2c, bc or gail run."""

    policy: CheckpointRef

    @property
    def name(self) -> str:
        return run_name(self.policy.path)

    @property
    def checkpoints(self) -> tuple[CheckpointRef, ...]:
        return (self.policy,)


@dataclass(frozen=True)
class HybridSpec(Settings):
    """The eq. 5.1 hybrid of a policy run and a discriminator run at ``lam`` (``temperature``
    NOT from the thesis; see :func:`hybrid_reward`)."""

    policy: CheckpointRef = option(MISSING, "the policy run", flag=False)
    discriminator: CheckpointRef = option(MISSING, "the discriminator run", flag=False)
    lam: float = option(MISSING, "the hybrid's lambda", minimum=0.0, flag="--lam")
    temperature: float = option(
        1.0, "the hybrid's temperature (NOT from the thesis)", above=0.0,
        flag="--hybrid-temperature",
    )  # fmt: skip

    @property
    def name(self) -> str:
        return hybrid_name(self.lam, self.temperature)

    @property
    def checkpoints(self) -> tuple[CheckpointRef, ...]:
        return (self.policy, self.discriminator)

    @property
    def batch_key(self) -> tuple:
        """Hybrids with one key share both networks' forward passes (a lambda sweep)."""
        return (self.policy, self.discriminator, self.temperature)


@dataclass(frozen=True)
class UniformSpec:
    """The uniform random policy (the built-in ``--agent uniform``), played in ``env``."""

    env: EnvConfig
    name = "uniform"
    checkpoints = ()


#: The name ``--agent`` takes for :class:`UniformSpec` (not a run folder).
UNIFORM = "uniform"  # analysis.plan.UNIFORM


def trained_episodes(spec) -> set[tuple[str, int | None]] | None:
    """The recorded episodes any of ``spec``'s runs was trained on, as ``(file sha256, episode
    index)`` (index None: every episode of that file), from each run folder's ``data.json``
    (validation episodes included: a run chose its weights on them). An A2C run learned from
    the game alone (the empty set); None where it cannot be known (a checkpoint file outside
    its run folder) or the spec names no run (the uniform policy, a scripted player)."""
    if not spec.checkpoints:
        return None
    seen: set[tuple[str, int | None]] = set()
    for ref in spec.checkpoints:
        folder = Path(ref.path).parent
        config, data = folder / "config.json", folder / "data.json"
        if Path(ref.path).name != "checkpoint.pt" or not config.is_file():
            return None
        saved = read_run_config(config)
        config = saved["config"] if isinstance(saved["config"], dict) else {}
        # a fine-tuned run saw what its starting run saw, and a KL-regularised one (--kl-to)
        # learned toward a policy of what that saw
        for init in (config.get("init_from"), config.get("kl_to")):
            if not isinstance(init, str):
                continue
            try:
                started = trained_episodes(AgentSpec(CheckpointRef.of(init)))
            except InvadersError:  # the starting run is gone: what it saw is unknown
                return None
            if started is None:
                return None
            seen |= started
        if saved["kind"] == "a2c":
            continue
        if not data.is_file():
            return None
        for f in read_data_json(data)["files"]:
            episodes = f.get("episodes")
            if not (isinstance(episodes, list) and all(type(e) is int for e in episodes)):
                episodes = [None]
            seen.update((f["sha256"], e) for e in episodes)
    return seen


def agent_spec(run: str, env: EnvConfig) -> AgentSpec | UniformSpec:
    """``--agent RUN``: a run folder or checkpoint, or the built-in ``uniform`` (played in
    ``env``; write ``./uniform`` for a run folder of that name)."""
    return UniformSpec(env) if run == UNIFORM else AgentSpec(CheckpointRef.of(run))


def _build_agent(spec: AgentSpec, device, cache) -> Policy:
    return _cached(cache, (spec.policy, "policy", str(device)), lambda: _load_agent(spec, device))


def _load_agent(spec: AgentSpec, device) -> NetworkPolicy:
    policy = load_policy(spec.policy.checked(), device)
    policy.name = spec.name
    return policy


def _build_hybrid(spec: HybridSpec, device, cache) -> HybridPolicy:
    policy = _build_agent(AgentSpec(spec.policy), device, cache)
    disc = build_discriminator(spec.discriminator, device, cache, policy.env_config)
    return HybridPolicy(policy, disc, spec.lam, spec.temperature)


def build_discriminator(
    ref: CheckpointRef, device=None, cache: dict | None = None, env_config=None
) -> Discriminator:
    """The discriminator of the checkpoint ``ref`` names (checked against its sha256), shared
    through ``cache`` as :func:`build` shares it: an evaluation's eq. 4.4 and its hybrids use
    one network. ``env_config``: checked for its observation shape only."""
    device = device or torch.device("cpu")
    return _cached(
        cache,
        (ref, "discriminator", str(device)),
        lambda: load_discriminator(ref.checked(), device, env_config),
    )


def _cached(cache: dict | None, key, load):
    if cache is None:
        return load()
    if key not in cache:
        cache[key] = load()
    return cache[key]


#: How each kind of spec becomes a policy: a new kind of policy is one entry here (a builder
#: ``(spec, device, cache) -> Policy``); :mod:`analysis.rollout` adds the scripted players.
BUILDERS: dict[type, Any] = {
    AgentSpec: _build_agent,
    HybridSpec: _build_hybrid,
    UniformSpec: lambda spec, device, cache: UniformPolicy(spec.env, device),
}


def build(spec, device: torch.device | None = None, cache: dict | None = None) -> Policy:
    """The policy ``spec`` describes, on ``device``. Its checkpoints are checked against their
    sha256 and loaded with ``weights_only=True``. ``cache`` (a dict the caller keeps) shares
    loaded networks between specs that name the same checkpoint, e.g. every hybrid of a sweep."""
    builder = BUILDERS.get(type(spec))
    if builder is None:
        raise InvadersError(f"{type(spec).__name__} is not a kind of policy this version builds")
    return builder(spec, device or torch.device("cpu"), cache)
