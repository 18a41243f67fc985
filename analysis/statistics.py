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
