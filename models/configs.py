"""Every training algorithm's hyperparameters, as typed, frozen dataclasses.

This module does not import torch, so ``invaders train ALGORITHM --help`` is built from these
classes without loading it: each field becomes a flag (``--num-envs``; booleans ``--x/--no-x``;
``Literal`` fields list their choices), with the field's ``help`` and its default, which is the
thesis's value where the thesis gives one. A value read back from a run's ``config.json`` is
checked against the same declarations (type and range) before use. The declarations are
:mod:`collector.settings`'s (``option``, ``nested``, ``Settings``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from collector.env_config import FRAME_RATE, EnvConfig
from collector.errors import InvadersError
from collector.settings import Settings, nested, option

#: the base of every config below (the settings layer's :class:`collector.settings.Settings`)
Config = Settings


Observation = Literal["pixels", "objects", "objects-action", "objects-action-danger"]


OBSERVATION_HELP = (
    "what the networks read: pixels (the thesis's 4x84x84 agent view), objects (the object "
    "state read from RAM, with small MLPs; NOT from the thesis; docs/objects.md) or "
    "objects-action (the object state and the action taken at the step before) or "
    "objects-action-danger (those and where the alien shots coming down are beside the cannon)"
)


# -- A2C (thesis 2.2.2, B.3) ---------------------------------------------------------------------
@dataclass(frozen=True)
class A2CConfig(Config):
    """Defaults are thesis B.3 (4 envs x 20 steps, gamma 0.99, entropy 0.01, value 0.5, Adam)."""

    steps: int = option(2_000_000, "agent steps to train for, summed over envs", minimum=1)
    num_envs: int = option(4, "envs played at once (B.3)", minimum=1)
    num_steps: int = option(20, "steps per env in each update (B.3)", minimum=1)
    gamma: float = option(0.99, "discount rate (B.3)", above=0.0, maximum=1.0)
    ent_coef: float = option(0.01, "entropy coefficient, beta of 2.2.2 (B.3)", minimum=0.0)
    vf_coef: float = option(0.5, "value-loss coefficient (B.3)", minimum=0.0)
    learning_rate: float = option(7e-4, "Adam learning rate", above=0.0)
    adam_eps: float = option(1e-5, "Adam epsilon", above=0.0)
    max_grad_norm: float = option(0.5, "gradient norm clip", above=0.0)
    normalize_advantages: bool = option(
        False, "normalise the advantages of each batch to mean 0, std 1"
    )
    # Not from the thesis. float32 is the default and its results do not depend on this
    # option's existence; bfloat16 changes the numbers (benchmarks/RESULTS.md, "Training speed,
    # issue 26"): faster only where bfloat16 is native.
    precision: Literal["fp32", "bf16"] = option(
        "fp32",
        "the network's trunk in float32 or under bfloat16 autocast (not from the thesis; other "
        "numbers than fp32's; fast only with native bfloat16: AMX / AVX512-BF16 CPUs, GPUs)",
    )
    observation: Observation = option("pixels", OBSERVATION_HELP)
    seed: int = option(0, "seed of the networks, the action sampling and the games", minimum=0)
    save_every: int = option(250, "updates between checkpoints", minimum=1)
    # NOT from the thesis (issue 32): RL regularised toward a BC policy, piKL's idea (Jacob et
    # al., ICML 2022) as a KL term in the loss (models.a2c.kl_to_reference says why the loss).
    init_from: str | None = option(
        None,
        "NOT from the thesis: start from the policy of this bc run (its trunk and policy head; "
        "the value head starts fresh); same environment and observation kind",
        metavar="BC_RUN",
    )
    kl_to: str | None = option(
        None,
        "NOT from the thesis: the frozen bc run pi_BC of --kl-coef; the mean KL(pi || pi_BC) "
        "is logged (kl_to_bc) even at --kl-coef 0",
        metavar="BC_RUN",
    )
    kl_coef: float = option(
        0.0,
        "NOT from the thesis: beta of the loss term beta * KL(pi || pi_BC) (the reverse KL, "
        "an expectation under pi), the exact KL over the 6 actions at each visited state "
        "(masked mean over the batch), in the loss, not the reward; gradient through pi only; "
        "needs --kl-to (0: plain A2C; docs/training.md)",
        minimum=0.0,
    )
    kl_in_reward: bool = option(
        False,
        "NOT from the thesis: also take beta * KL(pi || pi_BC) of each visited state from that "
        "step's reward, so the return counts the KL of the states to come (the KL-regularised "
        "return; with the loss term, its exact gradient); needs --kl-coef above 0",
    )
    kl_coef_end: float = option(
        -1.0,
        "NOT from the thesis: beta at the run's last step, beta moving linearly from "
        "--kl-coef at step 0 (-1: constant --kl-coef)",
        minimum=0.0,
        also=(-1.0,),
    )
    val_every: int = option(
        0,
        "NOT from the thesis: updates between validation log-likelihoods (val_loglik in "
        "metrics.csv) of the policy on the validation episodes of the --kl-to (else "
        "--init-from) bc run (0: none)",
        minimum=0,
    )


# -- TRPO, the original GAIL generator (thesis 2.2.1, B.2) ---------------------------------------
@dataclass(frozen=True)
class TRPOConfig(Config):
    gamma: float = option(0.995, "discount rate (B.2)", above=0.0, maximum=1.0)
    max_kl: float = option(0.01, "KL limit of each step, delta of eq. 2.2 (B.2)", above=0.0)
    # Not from the thesis (it gives none of these): the rest are OpenAI baselines' trpo_mpi
    # values (its GAIL script, run_mujoco.py); cg_iters is half of trpo_mpi's 10,
    # which kept the learning curve on three seeds and is faster (benchmarks/RESULTS.md, "GAIL
    # speed against A2C").
    cg_iters: int = option(
        5, "conjugate-gradient iterations (not from the thesis; trpo_mpi uses 10)", minimum=1
    )
    cg_damping: float = option(
        0.1, "damping added to the Fisher matrix (not from the thesis; trpo_mpi's)", minimum=0.0
    )
    fvp_subsample: int = option(
        5,
        "Fisher-vector products on every k-th sample of the batch (1: all; not from the thesis; "
        "trpo_mpi's)",
        minimum=1,
    )
    line_search_steps: int = option(
        10, "backtracking line-search halvings (not from the thesis; trpo_mpi's)", minimum=1
    )
    value_lr: float = option(
        1e-3, "Adam learning rate of the critic (not from the thesis; trpo_mpi's GAIL)", above=0.0
    )
    value_iters: int = option(
        5, "critic Adam steps per batch (not from the thesis; trpo_mpi's GAIL uses 5)", minimum=1
    )
    # "shared" is sb3-contrib's TRPO with its CnnPolicy (one features extractor): the critic is a
    # linear head on the policy's trunk and its steps train only that head, so the policy moves
    # only by the KL-limited step. It skips the critic's own CNN (its passes were ~40% of an
    # update): TRPO-GAIL ran at 0.39x A2C against 0.23x, with the same learning curves over 6
    # seeds and on the GAIL learning benchmark over 4 (benchmarks/RESULTS.md). Runs saved before
    # the option had their own critic.
    critic: Literal["own", "shared"] = option(
        "shared",
        "the critic: shared (a value head on the policy's trunk, trained alone, as sb3-contrib's "
        "CnnPolicy) or own (a CNN of its own, as trpo_mpi); not from the thesis",
        absent="own",
    )
    observation: Observation = option("pixels", OBSERVATION_HELP)


# -- behavioural cloning (thesis 2.3.1) ----------------------------------------------------------
@dataclass(frozen=True)
class BCConfig(Config):
    updates: int = option(5_000, "gradient updates to train for", minimum=1, formerly="steps")
    batch_size: int = option(64, "recorded (s, a) pairs per update, M of 2.3.1", minimum=1)
    learning_rate: float = option(2.5e-4, "Adam learning rate", above=0.0)
    val_every: int = option(100, "updates between validation passes", minimum=1)
    val_max_steps: int = option(
        4_000, "validation steps used (a fixed random subset if there are more)", minimum=1
    )
    observation: Observation = option("pixels", OBSERVATION_HELP)
    seed: int = option(0, "seed of the network and of the batches", minimum=0)
    save_every: int = option(500, "updates between checkpoints", minimum=1)
    init_from: str | None = option(
        None,
        "NOT from the thesis: start from the policy of this bc, gail or a2c run (e.g. a pooled "
        "imitator, fine-tuned on one player with --player, as Maia's per-player models are); "
        "its validation score is the first best",
        metavar="RUN",
    )


# -- GAIL (thesis 2.3.2, 3.1, B.2; mixed reward 5.3) ---------------------------------------------
@dataclass(frozen=True)
class GAILConfig(Config):
    steps: int = option(2_000_000, "generator agent steps to train for", minimum=1)
    num_envs: int = option(4, "envs the generator plays at once (B.3)", minimum=1)
    num_steps: int = option(20, "steps per env in each generator update (B.2, B.3)", minimum=1)
    g_steps: int = option(3, "generator updates per iteration, g of 2.3.2 (B.2)", minimum=1)
    d_steps: int = option(1, "discriminator updates per iteration, d of 2.3.2 (B.2)", minimum=1)
    alpha: float = option(1e-8, "alpha of the reward -ln(1 - D + alpha) (2.3.2)", above=0.0)
    beta: float = option(0.0, "mixed reward r + beta * R_true (5.3)", minimum=0.0)
    # The generator's own settings, an A2CConfig or a TRPOConfig (their flags: --gamma,
    # --learning-rate, --max-kl, ...); what GAIL sets for both (its length, envs, seed,
    # observation) is shared from the fields of the same name here.
    generator: A2CConfig | TRPOConfig = nested(
        {
            # Lower than plain A2C's 7e-4: at 7e-4 Adam collapses the generator's entropy
            # within ~10 updates on the GAIL reward (measured; the thesis gives no rate). The
            # GAIL reward is dense and always positive (~0.7 a step at D = 0.5), so raw A2C
            # advantages are tens of times larger than on the game reward and the entropy
            # collapses within a few updates; normalising them per batch (as TRPO does)
            # prevents that.
            "a2c": A2CConfig(learning_rate=1e-4, normalize_advantages=True),
            "trpo": TRPOConfig(),
        },
        "a2c",
        "the generator: a2c (the thesis's modification, 3.1.2) or trpo (original GAIL)",
        shared=("steps", "num_envs", "num_steps", "seed", "save_every", "observation"),
        hide=("init_from", "kl_to", "kl_coef", "kl_in_reward", "kl_coef_end", "val_every"),
    )
    disc_learning_rate: float = option(2.5e-4, "discriminator Adam learning rate", above=0.0)
    # Not an algorithm setting: where the discriminator's backward passes run. Every way runs the
    # same passes in the same order and gives the same weights, bit for bit
    # (tests/test_speed_paths.py). A second thread pays only with a core to spare for it: on 2
    # cores with 2 torch threads GAIL ran at 0.66x A2C with it against 0.69x in turn, and with 1
    # torch thread at 0.72x against 0.62x (benchmarks/RESULTS.md).
    disc_overlap: Literal["auto", "on", "off"] = option(
        "auto",
        "run the discriminator's backward passes in a second thread beside the generator's work "
        "(same result, bit for bit); auto: when the cores are at least twice the torch threads",
    )
    # Not from the thesis. Mixed precision for the discriminator's trunk only (its head, loss
    # and weights stay float32): about 2x faster on CPUs with AMX / AVX512-BF16 and on GPUs;
    # slower where bfloat16 is emulated.
    disc_precision: Literal["fp32", "bf16"] = option(
        "fp32",
        "the discriminator's trunk in float32 or under bfloat16 autocast (not from the thesis; "
        "fast only with native bfloat16: AMX / AVX512-BF16 CPUs, recent GPUs)",
    )
    val_every: int = option(10, "iterations between validation log-likelihoods", minimum=1)
    val_max_steps: int = option(2_000, "validation steps used", minimum=1)
    observation: Observation = option("pixels", OBSERVATION_HELP)
    seed: int = option(
        0, "seed of the networks, the action sampling, the batches and the games", minimum=0
    )
    save_every: int = option(50, "iterations between checkpoints", minimum=1)
    # NOT from the thesis (issue 32): GAIL anchored to BC (Jena et al. 2020, "Augmenting GAIL
    # with BC for sample efficient imitation learning"); models.gail.BCAnchor.
    init_from: str | None = option(
        None,
        "NOT from the thesis: start the generator from the policy of this bc run (its trunk "
        "and policy head; value and discriminator fresh); same environment and observation kind",
        metavar="BC_RUN",
    )
    bc_coef: float = option(
        0.0,
        "NOT from the thesis: C of the term C * NLL, the BC loss -mean ln pi(a|s) on a "
        "minibatch of the data's (s, a) pairs per generator update: added to the a2c "
        "generator's loss; for trpo a separate Adam step on the policy after each TRPO step "
        "(0: plain GAIL)",
        minimum=0.0,
    )
    bc_batch_size: int = option(
        64, "NOT from the thesis: data pairs in each --bc-coef minibatch (BC's M)", minimum=1
    )
    bc_learning_rate: float = option(
        2.5e-4,
        "NOT from the thesis: Adam learning rate of the trpo generator's BC step (BC's)",
        above=0.0,
    )

    @property
    def generator_name(self) -> str:
        """``a2c`` or ``trpo``: the kind of :attr:`generator` (``models.gail.GENERATORS``)."""
        return "a2c" if isinstance(self.generator, A2CConfig) else "trpo"

    def generator_config(self) -> A2CConfig | TRPOConfig:
        """The generator's own settings (GAIL's length, envs, seed and observation in it)."""
        return self.generator


# -- the hybrid's standalone discriminator (thesis 5.4.1, B.4) -----------------------------------
@dataclass(frozen=True)
class DiscriminatorConfig(Config):
    iterations: int = option(
        30_000, "updates to train for (the thesis's converged by 30,000, fig. 5.4)", minimum=1
    )
    batch_size: int = option(240, "agent pairs and dataset pairs in each update (B.4)", minimum=1)
    learning_rate: float = option(1e-4, "Adam learning rate", above=0.0)
    num_envs: int = option(8, "envs the agent plays in to produce its pairs", minimum=1)
    val_every: int = option(100, "updates between validation accuracies", minimum=1)
    val_pairs: int = option(
        480,
        "held-out data pairs in the fixed validation set (drawn once from the validation episodes)",
        minimum=1,
    )
    val_agent_pairs: int = option(
        480,
        "held-out agent pairs in the fixed validation set: the agent plays 8 games of its own "
        "(seeds apart from the training games) once, and every 16th step is kept, so that each "
        "validation scores the same, weakly correlated pairs; 0: each validation plays "
        "batch-size fresh pairs in the training envs instead (consecutive steps of 8 games)",
        minimum=0,
    )
    precision: Literal["fp32", "bf16"] = option(
        "fp32",
        "the trunk in float32 or under bfloat16 autocast (not from the thesis; fast only with "
        "native bfloat16: AMX / AVX512-BF16 CPUs, recent GPUs)",
    )
    observation: Observation = option("pixels", OBSERVATION_HELP)
    seed: int = option(0, "seed of the network, the batches and the games", minimum=0)
    save_every: int = option(500, "updates between checkpoints", minimum=1)
    # Remedies for an overconfident discriminator (issue 15). NOT from the thesis, which trains
    # the plain B.4 discriminator; each is off by default, and off is bit-identical to B.4.
    label_smoothing: float = option(
        0.0,
        "NOT from the thesis: MSE targets 1 - e for data pairs and e for agent pairs instead of "
        "1 and 0 (two-sided label smoothing; keeps D in about [e, 1 - e]); must be below 0.5",
        minimum=0.0,
        below=0.5,
    )
    weight_decay: float = option(
        0.0, "NOT from the thesis: L2 penalty of Adam (torch's weight_decay)", minimum=0.0
    )
    early_stop_patience: int = option(
        0,
        "NOT from the thesis: stop after this many validations without a better held-out "
        "accuracy, keeping the best weights as the discriminator (0: off)",
        minimum=0,
    )
    # NOT from the thesis (issue 20): B.4's negatives are the agent's pairs only, so nothing
    # asks D to tell the person's action from the others on the data's own states, and r came
    # out nearly the same for all six actions there (the lambda-0 hybrid ~ uniform).
    action_negatives: float = option(
        0.0,
        "NOT from the thesis: weight w of a second MSE term, w * mean(D(s, a')^2), on the batch's "
        "data states s paired with an action a' the person did not take (uniform among the other "
        "5), so that r differs between actions on people's states (0: off, B.4 exactly)",
        minimum=0.0,
    )


def hybrid_name(lam: float, temperature: float = 1.0) -> str:
    """A hybrid's name, and its row's in a sweep: ``hybrid_lam_0.080``, with ``_T_2`` where its
    temperature (NOT from the thesis) is not 1."""
    return f"hybrid_lam_{lam:.3f}" + ("" if temperature == 1.0 else f"_T_{temperature:g}")


# -- player identification (NOT from the thesis; issue 21) ---------------------------------------
#: The longest clip (and stride) of ``identify``: the longest episode of the default environment
#: (108,000 frames, 30 minutes of game time); no clip of the project's recordings is longer.
MAX_CLIP_SECONDS = EnvConfig().max_episode_frames / FRAME_RATE


@dataclass(frozen=True)
class IdentifyConfig(Config):
    """Who played this clip? A multinomial logistic regression on clip features
    (:mod:`models.identify`). Not from the thesis: there is none to follow."""

    clip_seconds: float = option(
        15.0,
        "clip length in seconds of game time (60 emulator frames a second; at most "
        f"{MAX_CLIP_SECONDS:g}, the longest episode of the default environment)",
        above=0.0,
        maximum=MAX_CLIP_SECONDS,
    )
    stride_seconds: float = option(
        1.0,
        "seconds between the starts of the (overlapping) training clips (at most "
        f"{MAX_CLIP_SECONDS:g})",
        above=0.0,
        maximum=MAX_CLIP_SECONDS,
    )
    updates: int = option(500, "full-batch gradient updates to train for", minimum=1)
    learning_rate: float = option(0.05, "Adam learning rate", above=0.0)
    l2: float = option(
        0.015, "L2 penalty: the loss adds l2 / 2 |W|^2 (standardised features)", minimum=0.0
    )
    val_every: int = option(
        50, "updates between held-out passes (logged, not chosen on)", minimum=1
    )
    seed: int = option(0, "seed of the network and of the training order", minimum=0)
    save_every: int = option(100, "updates between checkpoints", minimum=1)


# -- the algorithm registry ------------------------------------------------------------------
@dataclass(frozen=True)
class Algorithm:
    """What the commands know of a kind of run: its config class, its one-line help, the field
    that says how long to train (the one setting ``--resume`` may change) and its unit, whether
    it publishes a policy (a ``policy`` slot that rollouts and evaluations play), and its module,
    whose ``train`` runs it (imported when a run starts)."""

    name: str
    config: type[Settings]
    help: str
    length: str
    unit: str
    publishes_policy: bool
    module: str


#: ``invaders train ALGORITHM``, in the order its help lists them. Add an algorithm here.
ALGORITHMS: dict[str, Algorithm] = {
    a.name: a
    for a in (
        Algorithm(
            "a2c",
            A2CConfig,
            "advantage actor-critic on the shaped reward (thesis 2.2.2, B.3)",
            "steps",
            "step",
            True,
            "models.a2c",
        ),
        Algorithm(
            "bc",
            BCConfig,
            "behavioural cloning from recordings (2.3.1)",
            "updates",
            "update",
            True,
            "models.bc",
        ),
        Algorithm(
            "gail",
            GAILConfig,
            "GAIL with an A2C or TRPO generator (2.3.2, 3.1, B.2; --beta for 5.3)",
            "steps",
            "step",
            True,
            "models.gail",
        ),
        Algorithm(
            "discriminator",
            DiscriminatorConfig,
            "the hybrid agent's discriminator: a trained agent vs data (5.4.1, B.4)",
            "iterations",
            "iteration",
            False,
            "models.discriminator",
        ),
    )
}
#: ``invaders identify train``'s runs (not a ``train`` algorithm; trained by its own command)
IDENTIFY = Algorithm(
    "identify",
    IdentifyConfig,
    "the player identifier (NOT from the thesis)",
    "updates",
    "update",
    False,
    "models.identify",
)
#: the kinds of run whose checkpoint holds a policy
POLICY_KINDS = tuple(name for name, a in ALGORITHMS.items() if a.publishes_policy)


def algorithm(kind: str) -> Algorithm:
    """The registry entry of a kind of run (a ``train`` algorithm or ``identify``)."""
    found = ALGORITHMS.get(kind) or (IDENTIFY if kind == IDENTIFY.name else None)
    if found is None:
        raise InvadersError(f"{kind!r} is not a kind of run this version knows")
    return found
