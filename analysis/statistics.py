"""The comparison statistics of thesis chapter 4, comparing a candidate set of episodes (an
agent's rollouts) with a target set (usually human recordings).

Conventions, used by every table this project writes:

* Episodes are seen at the agent's timescale: actions are the per-decision actions
  (``Episode.agent_view().actions``) and lengths are agent steps.
* Reward and length distribution scores (4.1, 4.2). The text calls them mean Z-scores, but the
  printed formulas divide by the variance. ``z_score`` (the default everywhere) divides by the
  target's standard deviation; ``printed`` divides by its variance, as printed. Both use the
  population moments of the target episodes (``ddof=0``). They are means over the candidate's
  episodes of ``|x_i - E[x_H]| / scale``, so a candidate whose episodes all score the target's
  mean gets 0. A candidate distributed like the target gets about 0.8 (``E|Z|`` for a normal).
* Action KL (4.3) and action-pair KL (4.4) are ``D_KL(target || candidate)``, in nats. Both
  empirical distributions get ``ACTION_SMOOTHING`` (0.5) pseudo-counts in every cell before
  normalising, so an action the candidate never takes gives a large but finite divergence.
  Pairs are consecutive decisions within an episode.
* Discriminator reward (eq. 4.4) and log policy likelihood (eq. 4.5) are means over episodes of
  per-episode means of ``-ln(1 - D(s, a))`` and ``ln pi(a | s)``.
* The table's "Episode Score" and "Reward Z-Score" (Tables 5.1 and A.1) are on the shaped
  return of B.1 (``reward_score(..., shaped=True)``); raw game points get their own columns.
* Uncertainty (:func:`bootstrap_intervals`, :func:`permutation_pvalues`): percentile bootstrap
  95% intervals from resampled episodes, and two-sample permutation tests that shuffle episode
  labels, both seeded and vectorised over resamples.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from collector.env import ACTION_NAMES

N_ACTIONS = len(ACTION_NAMES)
ACTION_SMOOTHING = 0.5
SCALES = ("z_score", "printed")


@dataclass(frozen=True)
class EpisodeSummary:
    """What the statistics need of one episode."""

    score: float  # raw game score
    shaped_score: float  # thesis B.1 shaped return
    length: int  # agent steps
    actions: np.ndarray  # int (length,): the action of each agent step


def summarise(episode) -> EpisodeSummary:
    """An :class:`EpisodeSummary` of a :class:`collector.recording.Episode`."""
    view = episode.agent_view()
    return EpisodeSummary(
        float(episode.score),
        float(episode.shaped_score),
        int(episode.agent_steps),
        view.actions.astype(np.int64),
    )


def distribution_score(
    candidate: Sequence[float], target: Sequence[float], scale: str = "z_score"
) -> float:
    """Eq. 4.1 / 4.2: mean over candidate episodes of ``|x_i - E[x_H]| / s``.

    ``s`` is the target's standard deviation (``z_score``) or its variance (``printed``).
    """
    x = np.asarray(candidate, dtype=np.float64)
    h = np.asarray(target, dtype=np.float64)
    if x.size == 0 or h.size == 0:
        raise ValueError("both episode sets must be non-empty")
    if scale not in SCALES:
        raise ValueError(f"scale must be one of {SCALES}, not {scale!r}")
    spread = h.std() if scale == "z_score" else h.var()
    deviation = np.abs(x - h.mean())
    if spread == 0:  # a constant target: 0 where equal, infinite elsewhere
        return float(np.mean(np.where(deviation == 0, 0.0, np.inf)))
    return float(np.mean(deviation / spread))


def reward_score(
    candidate: Sequence[EpisodeSummary],
    target: Sequence[EpisodeSummary],
    scale: str = "z_score",
    shaped: bool = False,
) -> float:
    """Reward distribution score (eq. 4.1) on raw game scores (or shaped returns)."""
    key = (lambda e: e.shaped_score) if shaped else (lambda e: e.score)
    return distribution_score([key(e) for e in candidate], [key(e) for e in target], scale)


def length_score(
    candidate: Sequence[EpisodeSummary], target: Sequence[EpisodeSummary], scale: str = "z_score"
) -> float:
    """Length distribution score (eq. 4.2) on episode lengths in agent steps."""
    return distribution_score([e.length for e in candidate], [e.length for e in target], scale)


def action_counts(episodes: Sequence[EpisodeSummary]) -> np.ndarray:
    """Counts of each action over all agent steps, int64 ``(6,)``."""
    counts = np.zeros(N_ACTIONS, dtype=np.int64)
    for e in episodes:
        counts += np.bincount(e.actions, minlength=N_ACTIONS)[:N_ACTIONS]
    return counts


def action_pair_counts(episodes: Sequence[EpisodeSummary]) -> np.ndarray:
    """Counts of consecutive action pairs ``(a_t, a_t+1)`` within episodes, int64 ``(6, 6)``."""
    counts = np.zeros((N_ACTIONS, N_ACTIONS), dtype=np.int64)
    for e in episodes:
        if len(e.actions) > 1:
            np.add.at(counts, (e.actions[:-1], e.actions[1:]), 1)
    return counts


def kl_divergence(
    target_counts: np.ndarray, candidate_counts: np.ndarray, smoothing: float = ACTION_SMOOTHING
) -> float:
    """``D_KL(p || q) = sum p ln(p / q)`` (eq. 4.3) of smoothed empirical distributions, nats."""
    p = np.asarray(target_counts, dtype=np.float64).ravel() + smoothing
    q = np.asarray(candidate_counts, dtype=np.float64).ravel() + smoothing
    p, q = p / p.sum(), q / q.sum()
    mask = p > 0
    return float(np.sum(p[mask] * np.log(p[mask] / q[mask])))


def action_kl(
    candidate: Sequence[EpisodeSummary],
    target: Sequence[EpisodeSummary],
    smoothing: float = ACTION_SMOOTHING,
) -> float:
    """Action-distribution KL (4.2.3), ``D_KL(target || candidate)``."""
    return kl_divergence(action_counts(target), action_counts(candidate), smoothing)


def action_pair_kl(
    candidate: Sequence[EpisodeSummary],
    target: Sequence[EpisodeSummary],
    smoothing: float = ACTION_SMOOTHING,
) -> float:
    """Action-pair KL (4.2.4), ``D_KL(target_2 || candidate_2)`` over the 36 pairs."""
    return kl_divergence(action_pair_counts(target), action_pair_counts(candidate), smoothing)


def mean_of_episode_means(per_episode: Sequence[np.ndarray]) -> float:
    """``(1/N) sum_i (1/M_i) sum_j x_ij``: the form of eq. 4.4 and 4.5."""
    means = [float(np.mean(x)) for x in per_episode if len(x)]
    if not means:
        raise ValueError("no non-empty episodes")
    return float(np.mean(means))


def discriminator_reward_score(per_episode_rewards: Sequence[np.ndarray]) -> float:
    """Eq. 4.4, given each episode's ``-ln(1 - D(s_ij, a_ij))`` for its steps."""
    return mean_of_episode_means(per_episode_rewards)


def log_policy_likelihood(per_episode_loglik: Sequence[np.ndarray]) -> float:
    """Eq. 4.5, given each episode's ``ln pi(a_ij | s_ij)`` for its steps."""
    return mean_of_episode_means(per_episode_loglik)


def moments(episodes: Sequence[EpisodeSummary]) -> dict[str, float]:
    """Plain means and standard deviations (ddof=0) of score, shaped score and length."""
    out = {}
    for name, values in (
        ("score", [e.score for e in episodes]),
        ("shaped_score", [e.shaped_score for e in episodes]),
        ("length", [e.length for e in episodes]),
    ):
        v = np.asarray(values, dtype=np.float64)
        out[f"{name}_mean"], out[f"{name}_std"] = float(v.mean()), float(v.std())
    return out


# --------------------------------------------------------------------------------------------
# Uncertainty: bootstrap intervals and permutation tests (resampling episodes)
# --------------------------------------------------------------------------------------------
#: Table A.1's six columns, by the thesis's names and definitions (on the B.1 shaped reward).
TABLE_A1 = (
    "policy_likelihood",
    "reward_score",
    "episode_score",
    "length_score",
    "discriminator_reward",
    "action_pair_kl",
)
#: The statistics that get a bootstrap interval, by their table column.
INTERVAL_KEYS = (*TABLE_A1, "action_kl", "raw_score_mean", "length_mean")
CONFIDENCE = 0.95


def resample_weights(n: int, resamples: int, rng: np.random.Generator) -> np.ndarray:
    """How often each of ``n`` episodes is drawn in each of ``resamples`` bootstrap samples of
    size ``n`` (drawn with replacement): float64 ``(resamples, n)``, each row summing to ``n``."""
    return rng.multinomial(n, np.full(n, 1.0 / n), size=resamples).astype(np.float64)


def percentile_interval(samples: np.ndarray, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The percentile bootstrap interval: the ``(1 - c) / 2`` and ``(1 + c) / 2`` quantiles."""
    s = np.asarray(samples, dtype=np.float64)
    s = s[~np.isnan(s)]
    if s.size == 0:
        return (float("nan"), float("nan"))
    tail = 100 * (1 - confidence) / 2
    # Sample quantiles without interpolation, so an infinite score (a resample of a constant
    # target, see distribution_score) gives an infinite bound rather than nan.
    low, high = np.percentile(s, [tail, 100 - tail], method="inverted_cdf")
    return float(low), float(high)


def _weighted_distribution_scores(x: np.ndarray, wx: np.ndarray, h: np.ndarray, wh: np.ndarray):
    """Eq. 4.1 / 4.2 (``z_score``) for each bootstrap sample: ``(B,)``."""
    mean_h = wh @ h / len(h)
    std_h = np.sqrt(np.maximum(wh @ (h * h) / len(h) - mean_h**2, 0.0))
    deviation = np.abs(x[None, :] - mean_h[:, None])
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(deviation == 0, 0.0, deviation / std_h[:, None])
        return np.where(wx > 0, wx * z, 0.0).sum(axis=1) / len(x)  # 0 * inf: not drawn


def _kl_rows(p_counts: np.ndarray, q_counts: np.ndarray, smoothing: float) -> np.ndarray:
    """:func:`kl_divergence` for each row of two ``(B, K)`` count arrays: ``(B,)``."""
    p = p_counts + smoothing
    q = q_counts + smoothing
    p = p / p.sum(axis=1, keepdims=True)
    q = q / q.sum(axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(p > 0, p * np.log(p / q), 0.0)
    return terms.sum(axis=1)


def _episode_action_counts(episodes: Sequence[EpisodeSummary]) -> tuple[np.ndarray, np.ndarray]:
    """Per episode: action counts ``(E, 6)`` and action-pair counts ``(E, 36)``."""
    single = np.stack([action_counts([e]) for e in episodes]).astype(np.float64)
    pairs = np.stack([action_pair_counts([e]).ravel() for e in episodes]).astype(np.float64)
    return single, pairs


def bootstrap_intervals(
    candidate: Sequence[EpisodeSummary],
    target: Sequence[EpisodeSummary],
    *,
    loglik: Sequence[np.ndarray] | None = None,
    disc_rewards: Sequence[np.ndarray] | None = None,
    resamples: int = 1000,
    seed: int = 0,
    confidence: float = CONFIDENCE,
) -> dict[str, tuple[float, float]]:
    """95% percentile bootstrap intervals of a table row's statistics, keyed as
    :data:`INTERVAL_KEYS` (a statistic with no data is left out).

    Each bootstrap sample redraws the candidate's episodes and, independently, the target's
    (with replacement, as many as there are), so an interval holds both sets' sampling noise.
    The policy likelihood (eq. 4.5) redraws the target episodes it is measured on, the
    discriminator reward (eq. 4.4) the candidate's. Seeded: the same inputs and ``seed`` give
    the same intervals.
    """
    rng = np.random.default_rng(seed)
    nc, nh = len(candidate), len(target)
    wc, wh = resample_weights(nc, resamples, rng), resample_weights(nh, resamples, rng)
    samples: dict[str, np.ndarray] = {}
    for key, field in (("reward_score", "shaped_score"), ("length_score", "length")):
        x = np.array([getattr(e, field) for e in candidate], dtype=np.float64)
        h = np.array([getattr(e, field) for e in target], dtype=np.float64)
        samples[key] = _weighted_distribution_scores(x, wc, h, wh)
    shaped = np.array([e.shaped_score for e in candidate], dtype=np.float64)
    samples["episode_score"] = wc @ shaped / nc
    samples["raw_score_mean"] = wc @ np.array([e.score for e in candidate], np.float64) / nc
    samples["length_mean"] = wc @ np.array([e.length for e in candidate], np.float64) / nc
    c_single, c_pairs = _episode_action_counts(candidate)
    h_single, h_pairs = _episode_action_counts(target)
    samples["action_kl"] = _kl_rows(wh @ h_single, wc @ c_single, ACTION_SMOOTHING)
    samples["action_pair_kl"] = _kl_rows(wh @ h_pairs, wc @ c_pairs, ACTION_SMOOTHING)
    for key, per_episode in (("policy_likelihood", loglik), ("discriminator_reward", disc_rewards)):
        if per_episode:
            means = np.array([np.mean(x) for x in per_episode if len(x)], dtype=np.float64)
            w = resample_weights(len(means), resamples, rng)
            samples[key] = w @ means / len(means)
    return {k: percentile_interval(samples[k], confidence) for k in INTERVAL_KEYS if k in samples}


def permutation_pvalues(
    candidate: Sequence[EpisodeSummary],
    target: Sequence[EpisodeSummary],
    *,
    permutations: int = 1000,
    seed: int = 0,
) -> dict[str, float]:
    """Two-sample permutation tests of candidate against target episodes, two-sided:
    ``score_p`` (|difference of mean shaped scores|), ``length_p`` (|difference of mean
    lengths|) and ``action_pair_p`` (the action-pair KL, 4.2.4). Episode labels are shuffled
    ``permutations`` times; ``p = (1 + #{T* >= T}) / (1 + permutations)``."""
    rng = np.random.default_rng(seed)
    episodes = [*candidate, *target]
    n, nc = len(episodes), len(candidate)
    # Each row: which pooled episodes form the candidate group in that permutation.
    in_cand = np.zeros((permutations, n), dtype=np.float64)
    order = np.argsort(rng.random((permutations, n)), axis=1)[:, :nc]
    np.put_along_axis(in_cand, order, 1.0, axis=1)
    observed = np.zeros((1, n))
    observed[0, :nc] = 1.0
    masks = np.concatenate([observed, in_cand])  # row 0: the observed split

    def p_value(stat: np.ndarray) -> float:
        tolerance = 1e-12 * max(1.0, abs(stat[0]))
        return float((1 + np.sum(stat[1:] >= stat[0] - tolerance)) / (1 + permutations))

    out = {}
    for key, field in (("score_p", "shaped_score"), ("length_p", "length")):
        v = np.array([getattr(e, field) for e in episodes], dtype=np.float64)
        cand_mean = masks @ v / nc
        target_mean = (1 - masks) @ v / (n - nc)
        out[key] = p_value(np.abs(cand_mean - target_mean))
    _, pairs = _episode_action_counts(episodes)
    out["action_pair_p"] = p_value(_kl_rows((1 - masks) @ pairs, masks @ pairs, ACTION_SMOOTHING))
    return out
