"""Networks of thesis 3.1.1: the Nature-DQN trunk, actor-critic heads, and the discriminator;
and the same heads on a small MLP over the object-state vector read from RAM (issue 32, NOT
from the thesis): each network says the ``observation`` it reads, ``pixels`` or ``objects``."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

N_ACTIONS = 6
OBS_SHAPE = (4, 84, 84)


def _init(layer: nn.Module, gain: float = 2**0.5) -> nn.Module:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


class NatureCNN(nn.Module):
    """3 conv layers + fc 512 (Mnih et al. 2015): uint8 ``(B, 4, 84, 84)`` -> float ``(B, 512)``.

    Pixels are scaled to [0, 1] inside, so callers pass the env's uint8 observations as they are.
    """

    observation = "pixels"
    width = 512  # the features' size

    def __init__(self, in_channels: int = OBS_SHAPE[0]):
        super().__init__()
        self.conv = nn.Sequential(
            _init(nn.Conv2d(in_channels, 32, 8, stride=4)),
            nn.ReLU(),
            _init(nn.Conv2d(32, 64, 4, stride=2)),
            nn.ReLU(),
            _init(nn.Conv2d(64, 64, 3, stride=1)),
            nn.ReLU(),
        )
        self.fc = _init(nn.Linear(64 * 7 * 7, 512))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.forward_saving(obs)[0]

    def forward_saving(self, obs: torch.Tensor) -> tuple[torch.Tensor, TrunkActivations]:
        """The features ``(B, 512)`` and what :func:`replay_trunk` needs to backpropagate
        through this pass later: the scaled input and each layer's output."""
        x = obs.float().div_(255.0).contiguous(memory_format=torch.channels_last)
        a1 = self.conv[1](self.conv[0](x))
        a2 = self.conv[3](self.conv[2](a1))
        a3 = self.conv[5](self.conv[4](a2))
        h = F.relu(self.fc(a3.flatten(1)))
        return h, TrunkActivations(x, a1, a2, a3, h)


class TrunkActivations(NamedTuple):
    """One :class:`NatureCNN` pass: the scaled input, the three conv layers' outputs (after
    their ReLU, channels-last) and the features, each with the batch first."""

    x: torch.Tensor
    a1: torch.Tensor
    a2: torch.Tensor
    a3: torch.Tensor
    h: torch.Tensor

    @classmethod
    def cat(cls, parts: Sequence[TrunkActivations]) -> TrunkActivations:
        return cls(*(torch.cat(tensors) for tensors in zip(*parts, strict=True)))


def replay_trunk(trunk: NatureCNN, saved: TrunkActivations) -> torch.Tensor:
    """``trunk``'s features on the observations of ``saved``, taken from ``saved`` instead of
    computed again, with the graph that backpropagates into ``trunk``'s weights.

    The gradients are those of ``trunk(obs)`` (the same backward kernels), so a learner that
    saved the activations while acting (under ``no_grad``, with the weights it updates now)
    skips the batch's second forward pass. Only valid while the weights are those of the pass.
    """
    c1, c2, c3 = trunk.conv[0], trunk.conv[2], trunk.conv[4]
    params = (c1.weight, c1.bias, c2.weight, c2.bias, c3.weight, c3.bias)
    return _ReplayTrunk.apply(saved, (c1, c2, c3), *params, trunk.fc.weight, trunk.fc.bias)


class _ReplayTrunk(torch.autograd.Function):
    """Forward: the saved features. Backward: the trunk's own, layer by layer (ReLU, linear,
    then each convolution's weight, bias and input gradients), from the saved activations."""

    @staticmethod
    def forward(ctx, saved, convs, w1, b1, w2, b2, w3, b3, wf, bf):
        ctx.saved, ctx.convs = saved, convs
        ctx.save_for_backward(w1, w2, w3, wf)
        return saved.h.clone()

    @staticmethod
    def backward(ctx, grad_h):
        saved, convs = ctx.saved, ctx.convs
        w1, w2, w3, wf = ctx.saved_tensors
        g = torch.ops.aten.threshold_backward(grad_h, saved.h, 0)  # ReLU of fc
        flat = saved.a3.flatten(1)
        grad_wf, grad_bf = g.t().mm(flat), g.sum(0)
        g = torch.ops.aten.threshold_backward(g.mm(wf).view(saved.a3.shape), saved.a3, 0)
        grads = []
        for conv, weight, inp, relu_below in (
            (convs[2], w3, saved.a2, True),
            (convs[1], w2, saved.a1, True),
            (convs[0], w1, saved.x, False),  # the input: no gradient wanted
        ):
            g_in, g_w, g_b = torch.ops.aten.convolution_backward(
                g,
                inp,
                weight,
                [weight.shape[0]],
                list(conv.stride),
                list(conv.padding),
                list(conv.dilation),
                False,
                [0, 0],
                conv.groups,
                [relu_below, True, True],
            )
            grads = [g_w, g_b, *grads]
            if relu_below:
                g = torch.ops.aten.threshold_backward(g_in, inp, 0)  # ReLU of the layer below
        return None, None, *grads, grad_wf, grad_bf


class ObjectsMLP(nn.Module):
    """The trunk on object state (issue 32, NOT from the thesis): float32 ``(B, history,
    features)`` (:data:`collector.objects.OBSERVATION_SHAPE`, each feature in [0, 1]) flattened
    -> two fully connected ReLU layers -> ``(B, 256)``, initialised as :class:`NatureCNN`.

    About 125k weights against the CNN's 1.7M, on a few hundred inputs instead of 28,224
    pixels: a pass costs a small fraction of the CNN's (``benchmarks/bench_objects.py``)."""

    observation = "objects"
    width = 256

    def __init__(self, shape: tuple[int, ...] | None = None):
        super().__init__()
        if shape is None:
            from collector.objects import OBSERVATION_SHAPE as shape
        inputs = math.prod(shape)
        self.fc = nn.Sequential(
            _init(nn.Linear(inputs, self.width)),
            nn.ReLU(),
            _init(nn.Linear(self.width, self.width)),
            nn.ReLU(),
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.fc(obs.float().flatten(1))


class ObjectsActionMLP(ObjectsMLP):
    """:class:`ObjectsMLP` on ``objects-action`` (issue 32, NOT from the thesis): each step's
    object features and the one-hot of the action taken before it,
    :data:`collector.objects.ACTION_OBSERVATION_SHAPE` ``(4, 62)`` flattened to 248 inputs."""

    observation = "objects-action"

    def __init__(self, shape: tuple[int, ...] | None = None):
        if shape is None:
            from collector.objects import ACTION_OBSERVATION_SHAPE as shape
        super().__init__(shape)


class ObjectsDangerMLP(ObjectsMLP):
    """:class:`ObjectsMLP` on ``objects-action-danger`` (issue 32, round 6, NOT from the thesis):
    ``objects-action``'s 62 numbers of each step and the danger map (which 8-pixel bins beside
    the cannon hold an alien shot coming down), :data:`collector.objects.DANGER_OBSERVATION_SHAPE`
    ``(4, 70)`` flattened to 280 inputs."""

    observation = "objects-action-danger"

    def __init__(self, shape: tuple[int, ...] | None = None):
        if shape is None:
            from collector.objects import DANGER_OBSERVATION_SHAPE as shape
        super().__init__(shape)


def _checked_precision(precision: str) -> str:
    if precision not in ("fp32", "bf16"):
        raise ValueError(f"precision must be fp32 or bf16, not {precision!r}")
    return precision


def trunk_features(trunk: NatureCNN, obs: torch.Tensor, precision: str) -> torch.Tensor:
    """``trunk(obs)`` in float32, or under bfloat16 autocast (``precision="bf16"``) with the
    features cast back to float32 (training speed, not from the thesis)."""
    if precision == "fp32":
        return trunk(obs)
    with torch.autocast(obs.device.type, dtype=torch.bfloat16):
        return trunk(obs).float()


class OnTrunk(nn.Module):
    """A network on a trunk of ``trunk_class`` (:class:`NatureCNN` on pixels, :class:`ObjectsMLP`
    on objects): it reads the trunk's ``observation``. Each pixels network below has an objects
    twin that differs only in its trunk (same layer names, heads and interface)."""

    trunk_class: type[nn.Module] = NatureCNN
    trunk: nn.Module

    @property
    def observation(self) -> str:
        """What it reads: ``pixels`` or ``objects`` (its trunk's)."""
        return self.trunk_class.observation


class ActorCritic(OnTrunk):
    """Policy logits ``(B, 6)`` and state value ``(B,)`` on a shared trunk (A2C, GAIL generator).

    ``precision="bf16"`` runs the trunk under bfloat16 autocast (training speed, not from the
    thesis), as :class:`Discriminator`'s; the heads and the weights stay float32."""

    def __init__(self, n_actions: int = N_ACTIONS, precision: str = "fp32"):
        super().__init__()
        self.precision = _checked_precision(precision)
        self.trunk = self.trunk_class()
        self.policy = _init(nn.Linear(self.trunk.width, n_actions), gain=0.01)
        self.value = _init(nn.Linear(self.trunk.width, 1), gain=1.0)

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """The trunk's float32 features ``(B, width)``, under autocast when ``precision="bf16"``."""
        return trunk_features(self.trunk, obs, self.precision)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.heads(self.features(obs))

    def logits(self, obs: torch.Tensor) -> torch.Tensor:
        return self.policy(self.features(obs))

    def heads(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`forward` from the trunk's features."""
        return self.policy(features), self.value(features).squeeze(-1)


class PolicyNet(OnTrunk):
    """Policy logits only (behavioural cloning; the TRPO generator's policy)."""

    def __init__(self, n_actions: int = N_ACTIONS):
        super().__init__()
        self.trunk = self.trunk_class()
        self.policy = _init(nn.Linear(self.trunk.width, n_actions), gain=0.01)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.policy(self.trunk(obs))

    logits = forward


class ValueNet(OnTrunk):
    """State value ``(B,)`` (the TRPO generator's critic)."""

    def __init__(self):
        super().__init__()
        self.trunk = self.trunk_class()
        self.value = _init(nn.Linear(self.trunk.width, 1), gain=1.0)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.value(self.trunk(obs)).squeeze(-1)


class ValueHead(nn.Module):
    """State value ``(B,)`` from a trunk's ``width`` features (the TRPO generator's shared
    critic; 512: the CNN's)."""

    def __init__(self, width: int = NatureCNN.width):
        super().__init__()
        self.value = _init(nn.Linear(width, 1), gain=1.0)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.value(features).squeeze(-1)


class Discriminator(OnTrunk):
    """``D(s, a)``: the trunk's features (512) + one-hot action -> two fc layers -> one logit.

    ``forward`` returns the logit ``(B,)``; ``D = sigmoid(logit)`` is the probability that the
    pair is human (1) rather than generated (0). ``precision="bf16"`` runs the trunk under
    bfloat16 autocast (training speed, not from the thesis); the head, the logit and the weights
    stay float32, so a saved discriminator is the same kind of file either way.
    """

    def __init__(self, n_actions: int = N_ACTIONS, hidden: int = 512, precision: str = "fp32"):
        super().__init__()
        self.n_actions = n_actions
        self.precision = _checked_precision(precision)
        self.trunk = self.trunk_class()
        width = self.trunk.width
        self.head = nn.Sequential(
            _init(nn.Linear(width + n_actions, hidden)), nn.ReLU(), _init(nn.Linear(hidden, 1), 1.0)
        )

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """The trunk's float32 features ``(B, width)``, under autocast when ``precision="bf16"``."""
        return trunk_features(self.trunk, obs, self.precision)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        h = self.features(obs)
        onehot = F.one_hot(actions.long(), self.n_actions).to(h.dtype)
        return self.head(torch.cat([h, onehot], dim=1)).squeeze(-1)

    def all_actions(self, obs: torch.Tensor) -> torch.Tensor:
        """Logits for every action, ``(B, n_actions)``, sharing one trunk pass."""
        h = self.features(obs)
        b = h.shape[0]
        eye = torch.eye(self.n_actions, dtype=h.dtype, device=h.device)
        pairs = torch.cat([h.repeat_interleave(self.n_actions, 0), eye.repeat(b, 1)], dim=1)
        return self.head(pairs).view(b, self.n_actions)


class PlayerClassifier(nn.Module):
    """Who played a clip (NOT from the thesis; :mod:`models.identify`): a multinomial logistic
    regression on a clip's features ``(B, features)`` -> logits ``(B, players)``. The features
    are standardised inside by the training clips' mean and spread (kept in the weights, so a
    checkpoint carries them)."""

    def __init__(self, players: int = 2, features: int = 1):
        super().__init__()
        # fixed, not learned; parameters (not buffers) so that the optimiser's state names every
        # tensor of the network, as the checkpoint check expects
        self.mean = nn.Parameter(torch.zeros(features, dtype=torch.float64), requires_grad=False)
        self.std = nn.Parameter(torch.ones(features, dtype=torch.float64), requires_grad=False)
        self.linear = nn.Linear(features, players, dtype=torch.float64)
        nn.init.zeros_(self.linear.weight)
        nn.init.zeros_(self.linear.bias)

    @torch.no_grad()
    def standardise_by(self, features: torch.Tensor) -> None:
        std = features.std(dim=0, correction=0)
        self.mean.copy_(features.mean(dim=0))
        self.std.copy_(torch.where(std > 0, std, torch.ones_like(std)))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.linear((features.double() - self.mean) / self.std)


# -- the same networks on object state (issue 32, NOT from the thesis) --------------------------
class ObjectsActorCritic(ActorCritic):
    """:class:`ActorCritic` on :class:`ObjectsMLP` (A2C, GAIL's A2C generator on objects)."""

    trunk_class = ObjectsMLP


class ObjectsPolicyNet(PolicyNet):
    """:class:`PolicyNet` on :class:`ObjectsMLP` (BC, GAIL's TRPO generator on objects)."""

    trunk_class = ObjectsMLP


class ObjectsValueNet(ValueNet):
    """:class:`ValueNet` on :class:`ObjectsMLP` (the TRPO generator's own critic on objects)."""

    trunk_class = ObjectsMLP


class ObjectsDiscriminator(Discriminator):
    """:class:`Discriminator` on :class:`ObjectsMLP`, its hidden layer the trunk's width (GAIL's
    and the standalone discriminator on objects; the hybrid's ``r``)."""

    trunk_class = ObjectsMLP

    def __init__(
        self, n_actions: int = N_ACTIONS, hidden: int = ObjectsMLP.width, precision: str = "fp32"
    ):
        super().__init__(n_actions, hidden, precision)


# -- on objects-action: the objects twins with the previous action's one-hot as input too -----
class ObjectsActionActorCritic(ActorCritic):
    """:class:`ActorCritic` on :class:`ObjectsActionMLP`."""

    trunk_class = ObjectsActionMLP


class ObjectsActionPolicyNet(PolicyNet):
    """:class:`PolicyNet` on :class:`ObjectsActionMLP`."""

    trunk_class = ObjectsActionMLP


class ObjectsActionValueNet(ValueNet):
    """:class:`ValueNet` on :class:`ObjectsActionMLP`."""

    trunk_class = ObjectsActionMLP


class ObjectsActionDiscriminator(ObjectsDiscriminator):
    """:class:`ObjectsDiscriminator` on :class:`ObjectsActionMLP`."""

    trunk_class = ObjectsActionMLP


# -- on objects-action-danger: the objects-action twins with the danger map as input too ------
class ObjectsDangerActorCritic(ActorCritic):
    """:class:`ActorCritic` on :class:`ObjectsDangerMLP`."""

    trunk_class = ObjectsDangerMLP


class ObjectsDangerPolicyNet(PolicyNet):
    """:class:`PolicyNet` on :class:`ObjectsDangerMLP`."""

    trunk_class = ObjectsDangerMLP


class ObjectsDangerValueNet(ValueNet):
    """:class:`ValueNet` on :class:`ObjectsDangerMLP`."""

    trunk_class = ObjectsDangerMLP


class ObjectsDangerDiscriminator(ObjectsDiscriminator):
    """:class:`ObjectsDiscriminator` on :class:`ObjectsDangerMLP`."""

    trunk_class = ObjectsDangerMLP


#: the observation kinds a network may read (``--observation``; ``collector.env.OBSERVATIONS``)
OBSERVATIONS = ("pixels", "objects", "objects-action", "objects-action-danger")
_TWINS: dict[str, dict[type[nn.Module], type[nn.Module]]] = {
    "objects": {
        ActorCritic: ObjectsActorCritic,
        PolicyNet: ObjectsPolicyNet,
        ValueNet: ObjectsValueNet,
        Discriminator: ObjectsDiscriminator,
    },
    "objects-action": {
        ActorCritic: ObjectsActionActorCritic,
        PolicyNet: ObjectsActionPolicyNet,
        ValueNet: ObjectsActionValueNet,
        Discriminator: ObjectsActionDiscriminator,
    },
    "objects-action-danger": {
        ActorCritic: ObjectsDangerActorCritic,
        PolicyNet: ObjectsDangerPolicyNet,
        ValueNet: ObjectsDangerValueNet,
        Discriminator: ObjectsDangerDiscriminator,
    },
}


def network_for(network: type[OnTrunk], observation: str) -> type[OnTrunk]:
    """The network of ``network``'s role that reads ``observation``: ``network`` itself on
    pixels, its objects twin (:class:`ObjectsActorCritic`, ...) on objects, its objects-action
    twin (:class:`ObjectsActionActorCritic`, ...) on objects-action."""
    if observation not in OBSERVATIONS:
        raise ValueError(
            f"observation must be one of {', '.join(OBSERVATIONS)}, not {observation!r}"
        )
    return network if observation == "pixels" else _TWINS[observation][network]


def observation_of(net: nn.Module) -> str:
    """What ``net`` reads: ``pixels`` or ``objects`` (a network without a trunk: pixels)."""
    return getattr(net, "observation", "pixels")


def gail_reward(d_logit: torch.Tensor, alpha: float = 1e-8) -> torch.Tensor:
    """Generator reward ``-ln(1 - D(s, a) + alpha)`` (thesis 2.3.2), from D's logit.

    Computed as ``-ln(sigmoid(-x) + alpha) = -logaddexp(logsigmoid(-x), ln alpha)``: finite for
    every logit (at most ``-ln alpha``), where ``log1p(-sigmoid(x) + alpha)`` in float32 is
    infinite above ``x`` of about 16.7 (``sigmoid`` rounds to 1) and would end a run in NaN."""
    log_alpha = torch.tensor(math.log(alpha), dtype=d_logit.dtype, device=d_logit.device)
    return -torch.logaddexp(F.logsigmoid(-d_logit), log_alpha)


def discriminator_reward(d_logit: torch.Tensor) -> torch.Tensor:
    """``r(s, a) = -ln(1 - D(s, a))`` (eq. 4.4, 5.1), computed stably as ``softplus(logit)``."""
    return F.softplus(d_logit)


#: The networks a checkpoint may publish, by class name. A checkpoint's slot names its network,
#: so loading it needs no table of which algorithm saved what: a new network is one entry here.
NETWORKS: dict[str, type[nn.Module]] = {
    "ActorCritic": ActorCritic,
    "PolicyNet": PolicyNet,
    "Discriminator": Discriminator,
    "PlayerClassifier": PlayerClassifier,
    "ObjectsActorCritic": ObjectsActorCritic,
    "ObjectsPolicyNet": ObjectsPolicyNet,
    "ObjectsDiscriminator": ObjectsDiscriminator,
    "ObjectsActionActorCritic": ObjectsActionActorCritic,
    "ObjectsActionPolicyNet": ObjectsActionPolicyNet,
    "ObjectsActionDiscriminator": ObjectsActionDiscriminator,
    "ObjectsDangerActorCritic": ObjectsDangerActorCritic,
    "ObjectsDangerPolicyNet": ObjectsDangerPolicyNet,
    "ObjectsDangerDiscriminator": ObjectsDangerDiscriminator,
}
#: which networks may fill each slot: a policy answers ``logits``, a discriminator ``D(s, a)``
#: (a slot's network also says the observation it reads: the ``Objects`` ones read objects)
SLOT_NETWORKS: dict[str, tuple[str, ...]] = {
    "policy": (
        "ActorCritic",
        "PolicyNet",
        "ObjectsActorCritic",
        "ObjectsPolicyNet",
        "ObjectsActionActorCritic",
        "ObjectsActionPolicyNet",
        "ObjectsDangerActorCritic",
        "ObjectsDangerPolicyNet",
    ),
    "discriminator": (
        "Discriminator",
        "ObjectsDiscriminator",
        "ObjectsActionDiscriminator",
        "ObjectsDangerDiscriminator",
    ),
    "identifier": ("PlayerClassifier",),
}


def slot(net: nn.Module, state: dict[str, torch.Tensor] | None = None) -> dict:
    """A checkpoint slot: the network's class name and its weights (``state``, e.g. the best
    validation weights, else its current ones)."""
    name = type(net).__name__
    if NETWORKS.get(name) is not type(net):
        raise TypeError(f"{name} is not a network a checkpoint can publish (see NETWORKS)")
    return {"network": name, "state": net.state_dict() if state is None else state}
