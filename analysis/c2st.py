"""The classifier two-sample test (Lopez-Paz & Oquab, "Revisiting Classifier Two-Sample Tests",
ICLR 2017): can a classifier tell a row's play from people's? NOT from the thesis (issue 20).

Both samples are cut into clips, a classifier learns to tell sample A's clips from sample B's,
and its held-out accuracy is the statistic: 0.5 means it cannot tell them apart, 1.0 that it
always can.

* **Clips.** A clip is ``clip_steps`` (32, ~2 s of play) consecutive agent steps of one episode;
  an episode gives its non-overlapping clips, at most ``clips_per_episode`` of them (a seeded
  choice). Episodes shorter than one clip give none.
* **Features** (:func:`clip_features`, :data:`FEATURE_NAMES`; 94 per clip), all from the agent
  view and the actions, so recorded people, imported data and rollouts are treated alike:
  the clip's action histogram (6), its action-pair histogram (36) and how often the action
  changes (1); the ship's track over the clip, read from the ship's rows of the newest 84x84
  frames (share of steps with no ship, mean and spread of x, mean speed, share of steps
  moving, a 6-bin histogram of x: 11); and the screen at the clip's last step: the 84x84
  frame pooled to 6x6 (36) and the lit share of the aliens', shields' rows and the leftmost and
  rightmost lit alien columns (4). The last part tells where in a game a clip is (how many
  aliens are left), so that the action features are compared at like moments.
* **Classifier.** L2-regularised logistic regression (Newton's method, float64, features
  standardised on the training folds, the bias not penalised, classes weighted equally). It
  takes milliseconds, which is what makes a refit per permutation affordable; a linear model
  on these features is the measured choice (see ``benchmarks/RESULTS.md``, "The classifier
  two-sample test").
* **Folds** are grouped: every episode has a group (its player where one is given, else the
  episode itself) and a group's clips are all in one fold, so no episode, and no given player,
  is in both a training and a test fold. Groups are dealt to ``folds`` folds per sample,
  largest first, each to the fold with the fewest clips of its sample. The larger sample is
  first subsampled (uniformly over its clips) to as many clips as the smaller, and training
  weighs both classes equally, so chance is exactly 0.5.
* **Accuracy interval** (issue 31): the permutation null's spread moved to the observed
  accuracy, ``[accuracy - (q_high - 0.5), accuracy + (0.5 - q_low)]`` (clipped to [0, 1]), where
  ``q_low`` / ``q_high`` are the permutation accuracies' k-th smallest and k-th largest,
  ``k = max(1, floor(0.025 (permutations + 1)))`` (the 2nd of 100). It is the inversion of the
  permutation test under a shift model: the accuracies ``0.5 + d`` for which ``accuracy - d``
  lies inside the null's central 95%. Each permutation refits the whole test, so the spread
  holds the classifier's training noise as well as the test clips'; under no difference the
  interval contains 0.5 exactly when the observed accuracy lies inside the null's central
  range, i.e. in at least ``1 - 2k / (permutations + 1)`` of draws (96% at 100). Under a real
  difference it takes the null's spread, which is wider than the spread near 1.0 (so it is, if
  anything, too wide there). The cluster bootstrap over groups used before (it resamples the
  test clips without refitting, so it misses the training noise and excluded 0.5 in ~20% of
  scripted null pairs, ``benchmarks/RESULTS.md``, "A calibrated c2st") is what the interval
  falls back to only with ``permutations=0``, where there is no null to read.
* **p**: a permutation test; the sample labels are permuted over the groups (for groups that
  are episodes: at the episode level), the whole test is refitted on each of ``permutations``
  relabellings, and ``p = (1 + #{accuracy* >= accuracy}) / (1 + permutations)`` (one-sided: a
  classifier that does better than the relabelled ones).

* **Behaviour only** (:func:`c2st_behaviour`, issue 31): the same test on the action and ship-track
  features alone (the first 54 of :data:`FEATURE_NAMES`, :data:`BEHAVIOUR_FEATURES`; no screen
  features), with every clip's game phase held equal between the samples: each clip falls in a
  cell of ``phase_bins`` x ``phase_bins`` bins, by the aliens' lit share at its last step (how
  many aliens are left) and by its last step's index in its episode, the bins' edges being the
  pooled clips' quantiles (both samples together, whatever their labels; tertiles by default);
  within each cell both samples keep as many clips as the smaller has there (a seeded choice).
  Every permutation redoes this matching under its own labels, so ``p`` and the interval stay
  those of the permutation null. It asks whether the two play differently at like moments of
  the game, not whether one reaches other moments (a longer game's late clips).

Seeded: the same episodes, groups and config give the same result.
"""

from __future__ import annotations

import time
from collections.abc import Hashable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from typing import ClassVar

import numpy as np
import torch

from analysis.statistics import CONFIDENCE, percentile_interval
from collector.errors import InvadersError
from collector.settings import Settings, option
from models.clips import FEATURE_NAMES, ClipSource, clip_features, ship_x

__all__ = [
    "BEHAVIOUR_FEATURES",
    "FEATURE_NAMES",
    "C2STConfig",
    "C2STResult",
    "ClipSource",
    "c2st_behaviour",
    "classifier_two_sample_test",
    "clip_features",
    "players_of",
    "ship_x",
]

#: The behaviour-only test's features: the action and ship-track ones (no ``screen_*``, no
#: ``aliens_*`` / ``shields_*``), which are the first 54 of :data:`FEATURE_NAMES`.
BEHAVIOUR_FEATURES: tuple[str, ...] = FEATURE_NAMES[: FEATURE_NAMES.index("screen_0_0")]
#: The phase bins per axis (aliens left, step in the episode) of :func:`c2st_behaviour`.
PHASE_BINS = 3


@dataclass(frozen=True)
class C2STConfig(Settings):
    unflagged: ClassVar[str] = "the c2st's "

    clip_steps: int = option(32, "agent steps per clip", minimum=2, flag=False)
    clips_per_episode: int = option(64, "most clips drawn from an episode", minimum=1, flag=False)
    folds: int = option(5, "cross-validation folds", minimum=2, flag=False)
    permutations: int = option(100, "permutations of the labels (0: none)", minimum=0, flag=False)
    resamples: int = option(1000, "bootstrap resamples", minimum=1, flag=False)
    #: L2 penalty on the standardised weights (the loss is summed over clips)
    l2: float = option(10.0, "L2 penalty on the standardised weights", above=0.0, flag=False)
    seed: int = option(0, "seed of the clips, folds and permutations", minimum=0, flag=False)


@dataclass(frozen=True)
class C2STResult:
    """A classifier two-sample test of sample A against sample B."""

    accuracy: float  # held-out accuracy over both samples' test clips (balanced: chance 0.5)
    # 95%: the permutation null's spread moved to the accuracy (the module docstring); with
    # permutations=0 a cluster bootstrap over groups (test-clip noise only: not calibrated)
    accuracy_low: float
    accuracy_high: float
    p: float  # permutation p-value (1 / (1 + permutations) at best); nan without permutations
    accuracy_a: float  # share of A's test clips called A
    accuracy_b: float
    clips: int  # test clips, both samples (half each)
    episodes: int  # episodes that gave at least one of them
    groups: int  # fold groups (players or episodes) among them
    folds: int
    permutations: int
    seconds: float

    def columns(self, prefix: str = "c2st_") -> dict[str, float | int]:
        """The table's columns: ``c2st_accuracy``, ``c2st_accuracy_low``, ... ``c2st_p``."""
        return {f"{prefix}{k}": v for k, v in asdict(self).items()}


def clip_ends(length: int, clip_steps: int, most: int, rng: np.random.Generator) -> np.ndarray:
    """The last steps of an episode's non-overlapping clips, at most ``most`` of them (a seeded
    choice), in order."""
    ends = np.arange(clip_steps - 1, length, clip_steps, dtype=np.int64)
    if len(ends) > most:
        ends = np.sort(rng.choice(ends, most, replace=False))
    return ends


def fit_logistic(x: torch.Tensor, y: torch.Tensor, l2: float, iterations: int = 50) -> torch.Tensor:
    """L2-regularised logistic regression by Newton's method on float64 tensors ``x (n, d)``,
    ``y (n,)`` in {0, 1}: weights ``(d + 1,)`` (the last is the bias, not penalised) minimising
    ``sum_i c_i logloss_i + l2 / 2 |w|^2``, where ``c_i`` weighs both classes equally
    (``n / (2 n_class)``). In torch, under one thread (see :func:`classifier_two_sample_test`):
    numpy's OpenBLAS threads made these small products 30x slower on a busy 2-core machine."""
    n, d = x.shape
    xb = torch.cat([x, torch.ones(n, 1, dtype=x.dtype)], dim=1)
    n1 = y.sum()
    c = torch.where(y > 0, n / (2 * n1), n / (2 * (n - n1)))
    penalty = torch.full((d + 1,), float(l2), dtype=x.dtype)
    penalty[-1] = 0.0
    # the Hessian's constant part, made once (the same sums as adding each in every step);
    # a separable bias direction stays solvable
    ridge = torch.diag(penalty)
    ridge[-1, -1] += 1e-9
    xt = xb.T
    w = torch.zeros(d + 1, dtype=x.dtype)
    for _ in range(iterations):
        p = torch.sigmoid(xb @ w)
        grad = xt @ (c * (p - y)) + penalty * w
        hess = (xt * (c * p * (1 - p))) @ xb + ridge
        step = torch.linalg.solve(hess, grad)
        w -= step
        if float(step.abs().max()) < 1e-8:
            break
    return w


def _deal_folds(sizes: np.ndarray, folds: int, rng: np.random.Generator) -> np.ndarray:
    """Each group's fold: largest group first (ties in a seeded order), each to the fold
    holding the fewest clips so far."""
    order = rng.permutation(len(sizes))
    order = order[np.argsort(-sizes[order], kind="stable")]
    load = np.zeros(folds, dtype=np.int64)
    fold = np.empty(len(sizes), dtype=np.int64)
    for g in order:
        fold[g] = int(np.argmin(load))
        load[fold[g]] += sizes[g]
    return fold


@dataclass(frozen=True)
class _Fit:
    """Held-out predictions of one cross-validated fit."""

    kept: np.ndarray  # indices of the clips used
    correct: np.ndarray  # bool, per kept clip
    accuracy: float


def _balance(label: np.ndarray, strata: np.ndarray | None, rng: np.random.Generator) -> np.ndarray:
    """The clips a fit uses, sorted: within each stratum (all clips: one) both classes keep as
    many clips as the smaller has there, a uniform choice."""
    cells = [None] if strata is None else np.unique(strata)
    kept = []
    for cell in cells:
        where = np.ones(len(label), bool) if cell is None else strata == cell
        idx = [np.flatnonzero(where & (label == k)) for k in (0, 1)]
        n = min(len(i) for i in idx)
        if n:
            kept += [np.sort(rng.choice(i, n, replace=False)) for i in idx]
    return np.sort(np.concatenate(kept)) if kept else np.zeros(0, np.int64)


def _cross_validate(
    x: torch.Tensor,
    label: np.ndarray,
    group: np.ndarray,
    cfg: C2STConfig,
    rng: np.random.Generator,
    strata: np.ndarray | None = None,
) -> _Fit:
    """Balance the classes (within each stratum), deal grouped folds per class, fit and score
    every fold."""
    kept = _balance(label, strata, rng)
    y, g = label[kept], group[kept]
    fold = np.empty(len(kept), dtype=np.int64)
    for k in (0, 1):
        sel = y == k
        _, inverse, sizes = np.unique(g[sel], return_inverse=True, return_counts=True)
        fold[sel] = _deal_folds(sizes, cfg.folds, rng)[inverse]
    pred = np.zeros(len(kept), dtype=bool)
    xk = x[torch.from_numpy(kept)]
    yk = torch.from_numpy(y.astype(np.float64))
    for f in range(cfg.folds):
        test = fold == f
        train = ~test
        if not test.any():
            continue
        if len(np.unique(y[train])) < 2:  # a class wholly in this fold: guess the other
            pred[test] = y[train][0] == 1
            continue
        tr, te = torch.from_numpy(train), torch.from_numpy(test)
        x_train = xk[tr]  # one gather of the training rows, not three
        mean, std = x_train.mean(dim=0), x_train.std(dim=0, correction=0)
        std[std == 0] = 1.0
        w = fit_logistic((x_train - mean) / std, yk[tr], cfg.l2)
        pred[test] = (((xk[te] - mean) / std) @ w[:-1] + w[-1] > 0).numpy()
    correct = pred == (y == 1)
    return _Fit(kept, correct, float(correct.mean()) if len(kept) else float("nan"))


@dataclass(frozen=True)
class _Clips:
    """Both samples' clips: features ``x (n, 94)``, sample ``label`` (0: A, 1: B), fold
    ``group``, ``episode`` and the ``step`` (in its episode) of each clip's last step."""

    x: np.ndarray
    label: np.ndarray
    group: np.ndarray
    episode: np.ndarray
    step: np.ndarray


def _cut_clips(a, b, groups_a, groups_b, names, cfg: C2STConfig) -> _Clips:
    """Every episode's clips and features; refuses samples too small for ``cfg.folds``."""
    feats, labels, groups, episode_of, steps = [], [], [], [], []
    keys: dict[tuple[int, Hashable], int] = {}
    for k, (sample, given) in enumerate(((a, groups_a), (b, groups_b))):
        if given is not None and len(given) != len(sample):
            raise InvadersError(f"{names[k]}: {len(sample)} episodes but {len(given)} group labels")
        for i, ep in enumerate(sample):
            key = ("episode", k, i) if given is None else ("group", given[i])
            if given is not None and (1 - k, key) in keys:
                raise InvadersError(
                    f"the group {given[i]!r} is in both samples; a group (a player) must be in "
                    "one, or its episodes cannot be kept out of each other's folds"
                )
            rng = np.random.default_rng([cfg.seed, 7, k, i])
            ends = clip_ends(len(ep.actions), cfg.clip_steps, cfg.clips_per_episode, rng)
            if not len(ends):
                continue
            feats.append(clip_features(ep, ends, cfg.clip_steps))
            labels.append(np.full(len(ends), k))
            groups.append(np.full(len(ends), keys.setdefault((k, key), len(keys))))
            episode_of.append(np.full(len(ends), len(episode_of)))
            steps.append(ends)
    label = np.concatenate(labels) if labels else np.zeros(0, np.int64)
    group = np.concatenate(groups) if groups else np.zeros(0, np.int64)
    for k in (0, 1):
        n_groups = len(np.unique(group[label == k]))
        n_clips = int(np.sum(label == k))
        what = "episodes" if (groups_a, groups_b)[k] is None else "players (groups)"
        if n_groups < cfg.folds or n_clips < 2 * cfg.folds:
            raise InvadersError(
                f"the classifier two-sample test needs, in each sample, {cfg.folds} {what} "
                f"(one per fold) with episodes of at least {cfg.clip_steps} agent steps and "
                f"{2 * cfg.folds} clips; {names[k]} has {n_groups} with {n_clips} clips"
            )
    return _Clips(
        np.concatenate(feats), label, group, np.concatenate(episode_of), np.concatenate(steps)
    )


def classifier_two_sample_test(
    a: Sequence[ClipSource],
    b: Sequence[ClipSource],
    *,
    groups_a: Sequence[Hashable] | None = None,
    groups_b: Sequence[Hashable] | None = None,
    names: tuple[str, str] = ("A", "B"),
    config: C2STConfig | None = None,
) -> C2STResult:
    """Test whether episodes ``a`` and ``b`` (e.g. a cohort's :class:`models.data.EpisodeSteps`
    and a row's rollouts) come from the same play, as the module docstring describes: on all
    94 features, behaviour and game state together.

    ``groups_a`` / ``groups_b``: each episode's group (e.g. its player, see
    :func:`players_of`); ``None``: every episode its own. A group's episodes are kept in one
    fold; a group may be in one sample only. ``names`` name the samples in errors.
    """
    cfg = config or C2STConfig()
    started = time.perf_counter()
    clips = _cut_clips(a, b, groups_a, groups_b, names, cfg)
    return _run(torch.from_numpy(clips.x), clips, None, cfg, started)


def phase_strata(clips_x: np.ndarray, step: np.ndarray, bins: int = PHASE_BINS) -> np.ndarray:
    """Each clip's game-phase cell (0 .. bins**2 - 1) for :func:`c2st_behaviour`: its bin of the
    aliens' lit share at its last step (``aliens_lit``) times ``bins`` plus its bin of that
    step's index in the episode; a bin's edges are the pooled clips' quantiles ``1/bins, ...``
    (ties fall in the upper bin)."""
    if not isinstance(bins, int) or isinstance(bins, bool) or bins < 1:
        raise InvadersError(f"the phase bins must be a whole number >= 1, not {bins!r}")
    aliens = clips_x[:, FEATURE_NAMES.index("aliens_lit")]
    cells = np.zeros(len(step), np.int64)
    for value in (aliens, np.asarray(step, np.float64)):
        edges = np.quantile(value, np.arange(1, bins) / bins) if len(value) else []
        cells = cells * bins + np.searchsorted(edges, value, side="right")
    return cells


def c2st_behaviour(
    a: Sequence[ClipSource],
    b: Sequence[ClipSource],
    *,
    groups_a: Sequence[Hashable] | None = None,
    groups_b: Sequence[Hashable] | None = None,
    names: tuple[str, str] = ("A", "B"),
    config: C2STConfig | None = None,
    phase_bins: int = PHASE_BINS,
) -> C2STResult:
    """The behaviour-only classifier two-sample test of episodes ``a`` against ``b``: the
    arguments and the result (:class:`C2STResult`: ``accuracy``, its 95% ``accuracy_low`` /
    ``accuracy_high``, the permutation ``p``, ``clips``, ...) are those of
    :func:`classifier_two_sample_test`, but the classifier sees only
    :data:`BEHAVIOUR_FEATURES` (actions and the ship's track, no screen) and both samples'
    clips are matched by game phase: ``phase_bins`` x ``phase_bins`` cells of aliens left and
    step in the episode (:func:`phase_strata`), each sample keeping as many clips per cell as
    the other has there. ``clips`` counts the matched clips. Refused in one sentence where the
    matched clips are too few for the folds (samples that share too few game phases)."""
    cfg = config or C2STConfig()
    started = time.perf_counter()
    clips = _cut_clips(a, b, groups_a, groups_b, names, cfg)
    strata = phase_strata(clips.x, clips.step, phase_bins)
    # the observed fit's own matching (the same seed as _run's), checked before any fit
    kept = _balance(clips.label, strata, np.random.default_rng([cfg.seed, 0]))
    for k in (0, 1):
        mine = kept[clips.label[kept] == k]
        n_groups = len(np.unique(clips.group[mine]))
        if n_groups < cfg.folds or len(mine) < 2 * cfg.folds:
            raise InvadersError(
                f"the behaviour-only c2st needs, after matching clips of like game phase, "
                f"{cfg.folds} groups and {2 * cfg.folds} clips in each sample; {names[k]} keeps "
                f"{n_groups} groups with {len(mine)} clips (the samples share too few phases)"
            )
    x = torch.from_numpy(np.ascontiguousarray(clips.x[:, : len(BEHAVIOUR_FEATURES)]))
    return _run(x, clips, strata, cfg, started)


def _run(x: torch.Tensor, clips: _Clips, strata, cfg: C2STConfig, started: float) -> C2STResult:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        label, group, episode = clips.label, clips.group, clips.episode
        return _test(x, label, group, episode, cfg, started, strata, workers=threads)
    finally:
        torch.set_num_threads(threads)


def permutation_interval(
    accuracy: float, null: np.ndarray, confidence: float = CONFIDENCE
) -> tuple[float, float]:
    """The permutation null's spread moved to ``accuracy``: ``[accuracy - (q_high - 0.5),
    accuracy + (0.5 - q_low)]`` clipped to [0, 1], ``q_low`` / ``q_high`` the ``null``
    accuracies' k-th smallest / largest, ``k = max(1, floor((1 - confidence) / 2 * (B + 1)))``
    (see the module docstring)."""
    s = np.sort(np.asarray(null, dtype=np.float64))
    k = max(1, int(np.floor((1 - confidence) / 2 * (len(s) + 1) + 1e-9)))
    q_low, q_high = s[k - 1], s[len(s) - k]
    return float(max(0.0, accuracy - (q_high - 0.5))), float(min(1.0, accuracy + (0.5 - q_low)))


def _test(
    x, label, group, episode, cfg: C2STConfig, started: float, strata=None, workers: int = 1
) -> C2STResult:
    """The fit, its interval and its permutations, on the clips' features ``x``. The
    permutations' fits are independent (each its own seeded stream), so ``workers`` threads
    share them out, each torch op on one thread as in a sequential run: the same accuracies,
    in their own order, on the cores a single-threaded fit leaves idle (torch's ops release
    the GIL)."""
    observed = _cross_validate(x, label, group, cfg, np.random.default_rng([cfg.seed, 0]), strata)
    y_kept, g_kept = label[observed.kept], group[observed.kept]
    per_class = []
    for k in (0, 1):
        sel = y_kept == k
        per_class.append(float(observed.correct[sel].mean()))

    p = float("nan")
    if cfg.permutations:
        # groups are numbered 0..G-1 in order of appearance; each is in one sample
        group_label = np.zeros(group.max() + 1, dtype=np.int64)
        group_label[group] = label

        def permuted(j: int) -> float:
            rng = np.random.default_rng([cfg.seed, 1, j])
            relabelled = rng.permutation(group_label)[group]
            return _cross_validate(x, relabelled, group, cfg, rng, strata).accuracy

        workers = max(1, min(workers, cfg.permutations))
        if workers > 1:
            # set_num_threads holds for the thread that calls it: each worker sets its own
            one_thread = dict(initializer=torch.set_num_threads, initargs=(1,))
            with ThreadPoolExecutor(workers, **one_thread) as pool:
                null = np.array(list(pool.map(permuted, range(cfg.permutations))), np.float64)
        else:
            null = np.array([permuted(j) for j in range(cfg.permutations)], np.float64)
        null = null[~np.isnan(null)]  # a relabelling that shares no phase: no fit
        beaten = int(np.sum(null >= observed.accuracy - 1e-12))
        p = (1 + beaten) / (1 + cfg.permutations)
        low, high = permutation_interval(observed.accuracy, null) if len(null) else (np.nan, np.nan)
    else:
        low, high = _cluster_bootstrap(observed, y_kept, g_kept, cfg)
    return C2STResult(
        accuracy=observed.accuracy,
        accuracy_low=low,
        accuracy_high=high,
        p=p,
        accuracy_a=per_class[0],
        accuracy_b=per_class[1],
        clips=len(observed.kept),
        episodes=len(np.unique(episode[observed.kept])),
        groups=len(np.unique(g_kept)),
        folds=cfg.folds,
        permutations=cfg.permutations,
        seconds=time.perf_counter() - started,
    )


def _cluster_bootstrap(observed: _Fit, y_kept, g_kept, cfg: C2STConfig) -> tuple[float, float]:
    """The interval before issue 31: each sample's groups redrawn with replacement over the
    observed fit's test clips, ``resamples`` times, percentile 95%. It holds the test clips'
    noise only (no refit), so under no difference it is too narrow; used only without
    permutations."""
    boot = np.random.default_rng([cfg.seed, 2])
    resampled = []
    for k in (0, 1):
        sel = y_kept == k
        _, inverse = np.unique(g_kept[sel], return_inverse=True)
        totals = np.bincount(inverse).astype(np.float64)
        hits = np.bincount(inverse, weights=observed.correct[sel].astype(np.float64))
        w = boot.multinomial(len(totals), np.full(len(totals), 1 / len(totals)), cfg.resamples)
        # sums, not w @ hits: numpy's threaded BLAS is slow on a busy machine (see fit_logistic)
        resampled.append((w * hits).sum(axis=1) / (w * totals).sum(axis=1))
    return percentile_interval(0.5 * (resampled[0] + resampled[1]), CONFIDENCE)


def players_of(dataset, episodes: Sequence | None = None) -> list[str]:
    """The player of each episode of a :class:`models.data.RecordingDataset` (``episodes``:
    e.g. ``dataset.val.episodes``; default ``dataset.all.episodes``), to pass as groups."""
    by_path = {str(f["path"]): str(f["player"]) for f in dataset.files}
    return [by_path[str(e.path)] for e in (dataset.all.episodes if episodes is None else episodes)]
