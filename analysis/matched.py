"""``invaders evaluate --matched N:K`` (issue 37): each row's policy continues the scored
people's games from ``N`` recorded moments for ``K`` agent steps (:mod:`analysis.takeover`), and
its continuations are compared with the people's own next ``K`` steps from the same starts, so
that no difference in survival before a start (which game phases a row reaches) enters them.

* **Starts** (:class:`MatchedStarts`): :func:`collector.takeover.sample_starts` of the scored
  people's recordings (uniform, seeded with the evaluation's ``--seed``), the same for every
  row; their emulator states (:func:`collector.takeover.start_states`, one verified replay per
  episode) are made once, when the first row plays.
* **A window** (:class:`Window`) is one side's ``K`` steps from one start: the person's own
  (:func:`collector.takeover.recorded_next_steps`, the newest frames from the people's agent
  view) or a continuation's (read back from its recording; its frames taken while it played, or
  re-simulated from the start in a pixels env for a policy that reads objects or a file kept
  from an earlier run: :class:`collector.takeover.StartView`).
* **Statistics** (:func:`matched_statistics`), the row's windows against the people's:
  ``matched_likelihood``, eq. 4.5's form on the person's next ``K`` actions only (the mean over
  starts of each window's mean ``ln pi(a | s)``); ``matched_action_kl`` / ``matched_pair_kl``,
  :func:`analysis.statistics.action_kl` / ``action_pair_kl`` of the windows' actions (pairs
  within a window); ``matched_lives_lost`` and ``matched_score``, the mean lives lost and game
  points over the ``K`` steps; 95% percentile bootstrap intervals over starts (both sides of a
  start redrawn together); and ``c2st_matched_accuracy``, :func:`paired_c2st`.
* **The paired c2st** (:func:`paired_c2st`): the features of :mod:`analysis.c2st` on the
  windows' 32-step clips (a start's clips on both sides, as many on each as the shorter side
  has); folds dealt by groups of starts (:func:`overlap_groups`: starts whose windows share a
  recorded step are one group), so a start's clips (both sides) and the person's overlapping
  windows are never split between training and test; the same logistic regression; the
  permutation null swaps the two sides' labels within each group (kept or exchanged, with
  probability 1/2), refitting and re-dealing the folds each time; ``p`` and the calibrated
  interval as in
  :mod:`analysis.c2st`. Two clips of one start share the game state, so the screen features
  carry almost nothing: what is left to tell them apart is the behaviour.
* **The human-reference row's matched twin** (:func:`human_twin`): other players'
  continuations from these starts do not exist (they did not play from them), so its matched
  columns are the null of the people's own windows split in two: the fold groups of starts
  (:func:`overlap_groups`) are split at random (seeded) into halves A and B, and B's windows
  stand as the row against A's (the KLs; the c2st of :mod:`analysis.c2st` on the same clips,
  two samples of groups, since the halves share no start to pair by); its lives lost and score
  are the people's own over ``K`` (what an imitator that survives as people do shows there).
"""

from __future__ import annotations

import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from analysis import statistics as st
from analysis.c2st import (
    C2STConfig,
    C2STResult,
    classifier_two_sample_test,
    fit_logistic,
    permutation_interval,
)
from analysis.rollout import safe_name
from analysis.takeover import play_continuations
from collector.errors import InvadersError
from collector.recording import Recording
from collector.takeover import (
    NextSteps,
    StartMoment,
    StartState,
    StartView,
    continuation_steps,
    recorded_next_steps,
    sample_starts,
    start_states,
)
from models.clips import clip_features

#: the name that seeds the human-reference twin's split
TWIN = "human-reference matched"


@dataclass
class Window:
    """One side's agent steps from one start (a :class:`models.clips.ClipSource`): the
    actions, the newest 84x84 frame of each observation acted on (None until needed), the game
    points and the lives lost over them."""

    actions: np.ndarray
    score: int
    lives_lost: int
    newest: np.ndarray | None = None

    @staticmethod
    def of(steps: NextSteps, newest: np.ndarray | None = None) -> Window:
        return Window(steps.actions, steps.score, steps.lives_lost, newest)


@dataclass
class MatchedStarts:
    """The ``n`` starts of ``files`` (the scored people's recordings) for ``steps`` agent steps,
    the people's own windows there, and (made on first use) the emulator state at each."""

    moments: list[StartMoment]
    steps: int
    seed: int
    people: list[Window]
    _states: list[StartState] | None = field(default=None, repr=False)

    @classmethod
    def draw(cls, files: Sequence[Path], n: int, steps: int, seed: int, views=None):
        """``views``: ``(path, index) -> EpisodeSteps`` of the people's pixels agent view (e.g.
        a :class:`models.data.RecordingDataset`'s), for their windows' frames."""
        moments = sample_starts(list(files), n, steps=steps, seed=seed)
        people = []
        by_file: dict[Path, list[StartMoment]] = {}
        for m in moments:
            by_file.setdefault(Path(m.file), []).append(m)
        for path, group in by_file.items():
            with Recording(path) as rec:
                for m in group:
                    window = Window.of(recorded_next_steps(rec.episode(m.episode), m, steps))
                    if views is not None:
                        seen = views(Path(m.file).resolve(), m.episode)
                        window.newest = np.asarray(seen.newest[m.step : m.step + steps])
                    people.append(window)
        return cls(moments, steps, seed, people)

    def states(self) -> list[StartState]:
        if self._states is None:
            self._states = start_states(self.moments)
        return self._states

    def groups(self) -> list[int]:
        """Each start's fold group for the paired c2st (:func:`overlap_groups`)."""
        return overlap_groups(self.moments, self.steps)

    def keys(self) -> list[tuple[Path, int]]:
        """Each start's episode, as ``(resolved file, index)``."""
        return [(Path(m.file).resolve(), m.episode) for m in self.moments]


def views_of(split) -> Callable:
    """``(resolved path, index) -> EpisodeSteps`` over a :class:`models.data.Split`."""
    found = {(Path(e.path).resolve(), int(e.index)): e for e in split.episodes}
    return lambda path, index: found[(Path(path).resolve(), int(index))]


def play_matched(
    policy,
    starts: MatchedStarts,
    path: Path,
    config,
    *,
    label: str | None = None,
    streams=None,
    overwrite: bool = False,
) -> list[Window]:
    """``policy``'s continuations from ``starts`` into ``path`` (kept as it is where it holds
    exactly them already), as windows with their frames."""
    taken: dict[int, list[np.ndarray]] = {}

    def watch(c: int, obs, _action) -> None:
        obs = np.asarray(obs)
        if obs.ndim == 3:  # pixels; an objects view has no frame
            taken.setdefault(c, []).append(obs[-1].copy())

    play_continuations(
        policy,
        starts.moments,
        starts.states,
        path,
        config,
        seed=starts.seed,
        steps=starts.steps,
        label=safe_name(label or policy.name),
        streams=streams,
        watch=watch,
        overwrite=overwrite,
        progress=False,
    )
    with Recording(path) as rec:
        windows = [Window.of(continuation_steps(ep)) for ep in rec]
    view = None
    try:
        for c, window in enumerate(windows):
            frames = taken.get(c)
            if frames is not None and len(frames) == len(window.actions):
                window.newest = np.array(frames, dtype=np.uint8)
                continue
            view = view or StartView(config)
            window.newest = view.newest(starts.states()[c], window.actions)
    finally:
        if view is not None:
            view.close()
    return windows


# -- the statistics ------------------------------------------------------------------------------
@dataclass
class MatchedResult:
    """A row's matched columns (:data:`analysis.table.MATCHED_COLUMNS`) and their intervals."""

    values: dict[str, float | None]
    intervals: dict[str, tuple[float, float]]
    c2st: C2STResult | None = None
    seconds: float = 0.0


def _summaries(windows: Sequence[Window]) -> list[st.EpisodeSummary]:
    return [st.EpisodeSummary(float(w.score), 0.0, len(w.actions), w.actions) for w in windows]


def matched_statistics(
    row: Sequence[Window],
    people: Sequence[Window],
    *,
    loglik: Sequence[np.ndarray] | None = None,
    seed=0,
    resamples: int = 1000,
    c2st: C2STConfig | None = None,
    groups: Sequence[int] | None = None,
    name: str = "the row",
    report: Callable[[str], None] | None = None,
) -> MatchedResult:
    """The matched columns of ``row``'s windows against ``people``'s (start ``c`` of each side
    at position ``c``): see the module docstring. ``loglik``: ``ln pi(a | s)`` of each of the
    person's windows' steps under the row's policy (None: no likelihood, a scripted player);
    ``c2st``: the paired c2st's config (None: not run), ``groups`` its fold groups (each
    start's: :meth:`MatchedStarts.groups`); ``report``: where a c2st that cannot be run says
    why."""
    if len(row) != len(people) or not len(row):
        raise InvadersError(f"{name}: {len(row)} continuations for {len(people)} starts")
    cand, human = _summaries(row), _summaries(people)
    lives = np.array([w.lives_lost for w in row], dtype=np.float64)
    score = np.array([w.score for w in row], dtype=np.float64)
    values: dict[str, float | None] = {
        "matched_likelihood": st.log_policy_likelihood(loglik) if loglik else None,
        "matched_action_kl": st.action_kl(cand, human),
        "matched_pair_kl": st.action_pair_kl(cand, human),
        "matched_lives_lost": float(lives.mean()),
        "matched_score": float(score.mean()),
        "c2st_matched_accuracy": None,
        "c2st_matched_p": None,
    }
    intervals = {}
    if resamples:
        rng = np.random.default_rng(seed)
        w = st.resample_weights(len(row), resamples, rng)  # both sides of a start together
        samples = {
            "matched_lives_lost": w @ lives / len(row),
            "matched_score": w @ score / len(row),
        }
        c_single, c_pairs = st._episode_action_counts(cand)
        h_single, h_pairs = st._episode_action_counts(human)
        smoothing = st.ACTION_SMOOTHING
        samples["matched_action_kl"] = st._kl_rows(w @ h_single, w @ c_single, smoothing)
        samples["matched_pair_kl"] = st._kl_rows(w @ h_pairs, w @ c_pairs, smoothing)
        if loglik:
            means = np.array([np.mean(x) for x in loglik], dtype=np.float64)
            samples["matched_likelihood"] = w @ means / len(row)
        intervals = {k: st.percentile_interval(v) for k, v in samples.items()}
    result = MatchedResult(values, intervals)
    if c2st is not None:
        names = ("the people", name)
        _add_c2st(
            result, name, lambda: paired_c2st(people, row, groups=groups, config=c2st, names=names),
            report,
        )  # fmt: skip
    return result


def _add_c2st(result: MatchedResult, name: str, run, report) -> None:
    """``result`` gains the matched c2st ``run()`` gives; where it cannot be run (too few
    groups, say), ``report`` is told the one sentence why and the columns stay empty."""
    try:
        test = run()
    except InvadersError as exc:
        if report:
            report(f"row {name}: no matched c2st ({exc})")
        return
    result.c2st = test
    result.values["c2st_matched_accuracy"], result.values["c2st_matched_p"] = test.accuracy, test.p
    result.intervals["c2st_matched_accuracy"] = (test.accuracy_low, test.accuracy_high)


def window_loglik(
    loglik: Sequence[np.ndarray], episodes: Sequence, starts: MatchedStarts
) -> list[np.ndarray]:
    """Each start's slice of per-episode ``ln pi(a | s)`` arrays (``loglik[i]`` over every step
    of ``episodes[i]``, a :class:`models.data.Split`'s): the person's next ``K`` steps."""
    where = {(Path(e.path).resolve(), int(e.index)): i for i, e in enumerate(episodes)}
    out = []
    for (path, index), m in zip(starts.keys(), starts.moments, strict=True):
        values = np.asarray(loglik[where[(path, index)]])
        out.append(values[m.step : m.step + starts.steps])
    return out


def human_twin(
    starts: MatchedStarts, *, seed, resamples: int, c2st: C2STConfig | None, report=None
) -> MatchedResult:
    """The human-reference row's matched columns: the people's windows split in two by their
    fold groups (:meth:`MatchedStarts.groups`, a seeded half of the groups against the other),
    compared by the same KLs and, as two samples of groups (a group wholly on one side), by
    :func:`analysis.c2st.classifier_two_sample_test` on the same clips; its lives lost and score
    are the people's own (module docstring)."""
    people = starts.people
    seeds = [int(x) for x in np.atleast_1d(seed)]
    rng = np.random.default_rng([*seeds, zlib.crc32(TWIN.encode())])
    group = np.asarray(starts.groups(), dtype=np.int64)
    names = np.unique(group)
    chosen = set(rng.permutation(names)[: len(names) // 2].tolist())
    a = [i for i in range(len(people)) if group[i] in chosen]
    b = [i for i in range(len(people)) if group[i] not in chosen]
    if not a or not b:
        raise InvadersError(
            f"{len(names)} group of starts cannot be split in two for the matched twin"
        )
    side_a, side_b = [people[i] for i in a], [people[i] for i in b]
    own = own_columns(people, seed=seed, resamples=resamples)
    values = dict(own.values)
    intervals = dict(own.intervals)
    cand, human = _summaries(side_b), _summaries(side_a)
    values["matched_action_kl"] = st.action_kl(cand, human)
    values["matched_pair_kl"] = st.action_pair_kl(cand, human)
    if resamples:
        boot = st.bootstrap_intervals(cand, human, resamples=resamples, seed=[*seeds, 1])
        intervals["matched_action_kl"] = boot["action_kl"]
        intervals["matched_pair_kl"] = boot["action_pair_kl"]
    result = MatchedResult(values, intervals)
    if c2st is not None:

        def twin_test():
            return classifier_two_sample_test(
                side_a, side_b, groups_a=group[a].tolist(), groups_b=group[b].tolist(),
                names=("half of the people's windows", TWIN), config=c2st,
            )  # fmt: skip

        _add_c2st(result, TWIN, twin_test, report)
    return result


def own_columns(people: Sequence[Window], *, seed, resamples: int) -> MatchedResult:
    """The people's own lives lost and score over the ``K`` steps (the reference row's)."""
    result = matched_statistics(people, people, seed=seed, resamples=resamples)
    keep = ("matched_lives_lost", "matched_score")
    values = {k: (v if k in keep else None) for k, v in result.values.items()}
    return MatchedResult(values, {k: v for k, v in result.intervals.items() if k in keep})


# -- the paired c2st ------------------------------------------------------------------------------
def _paired_clips(a: Sequence[Window], b: Sequence[Window], clip_steps: int):
    """Both sides' clip features: at each start, the first ``n`` clips of each window, ``n``
    as many as the shorter window holds. Returns features, labels (0: a, 1: b) and starts."""
    feats, labels, starts = [], [], []
    for c, (wa, wb) in enumerate(zip(a, b, strict=True)):
        n = min(len(wa.actions), len(wb.actions)) // clip_steps
        if not n:
            continue
        ends = np.arange(clip_steps - 1, n * clip_steps, clip_steps, dtype=np.int64)
        for k, w in enumerate((wa, wb)):
            if w.newest is None:
                raise InvadersError("a window has no frames for the matched c2st")
            feats.append(clip_features(w, ends, clip_steps))
            labels.append(np.full(n, k))
            starts.append(np.full(n, c))
    if not feats:
        return np.zeros((0, 0)), np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(feats), np.concatenate(labels), np.concatenate(starts)


def _deal(group: np.ndarray, folds: int, rng: np.random.Generator) -> np.ndarray:
    """Each clip's fold: the groups in a seeded order, largest first, each to the fold that
    holds the fewest clips so far."""
    unique, sizes = np.unique(group, return_counts=True)
    order = rng.permutation(len(unique))
    order = order[np.argsort(-sizes[order], kind="stable")]
    load = np.zeros(folds, dtype=np.int64)
    fold_of = np.empty(unique.max() + 1, dtype=np.int64)
    for g in order:
        fold_of[unique[g]] = int(np.argmin(load))
        load[fold_of[unique[g]]] += sizes[g]
    return fold_of[group]


def overlap_groups(moments: Sequence[StartMoment], steps: int) -> list[int]:
    """Each start's fold group: starts of one episode whose windows of ``steps`` agent steps
    share a step (or chain through others that do) form one group. The person's windows from
    such starts hold the same recorded steps, so apart in training and test folds the
    classifier would learn the person's one realisation of them and know it again."""
    order = sorted(
        range(len(moments)),
        key=lambda c: (str(moments[c].file), moments[c].episode, moments[c].step),
    )
    group = [0] * len(moments)
    current, last = -1, None
    for c in order:
        m = moments[c]
        key = (str(m.file), m.episode)
        if last is None or last[0] != key or m.step - last[1] >= steps:
            current += 1
        group[c] = current
        last = (key, m.step)
    return group


def _fit(x, label: np.ndarray, fold: np.ndarray, folds: int, l2: float) -> np.ndarray:
    """Held-out correctness of each clip, cross-validated over ``fold``."""
    import torch

    correct = np.zeros(len(label), dtype=bool)
    y = torch.from_numpy(label.astype(np.float64))
    for f in range(folds):
        test = fold == f
        train = ~test
        if not test.any():
            continue
        tr, te = torch.from_numpy(train), torch.from_numpy(test)
        x_train = x[tr]
        mean, std = x_train.mean(dim=0), x_train.std(dim=0, correction=0)
        std[std == 0] = 1.0
        w = fit_logistic((x_train - mean) / std, y[tr], l2)
        pred = (((x[te] - mean) / std) @ w[:-1] + w[-1] > 0).numpy()
        correct[test] = pred == (label[test] == 1)
    return correct


def paired_c2st(
    a: Sequence[Window],
    b: Sequence[Window],
    *,
    groups: Sequence[int] | None = None,
    config: C2STConfig | None = None,
    names: tuple[str, str] = ("A", "B"),
) -> C2STResult:
    """The classifier two-sample test of windows ``a`` against ``b``, window ``c`` of each from
    the same start ``c``: folds by ``groups`` (each start's group, e.g.
    :meth:`MatchedStarts.groups`; None: each start its own), the null by swapping the sides
    within groups (module docstring). Refused in one sentence where fewer groups than folds
    give a clip."""
    import torch

    cfg = config or C2STConfig()
    started = time.perf_counter()
    x_np, label, starts = _paired_clips(a, b, cfg.clip_steps)
    group_of = np.arange(len(a)) if groups is None else np.asarray(groups, dtype=np.int64)
    if len(group_of) != len(a):
        raise InvadersError(f"{len(a)} starts but {len(group_of)} fold groups")
    group = group_of[starts] if len(starts) else starts
    n_starts, n_groups = len(np.unique(starts)), len(np.unique(group))
    if n_groups < cfg.folds:
        shortest = min((len(w.actions) for w in (*a, *b)), default=0)
        raise InvadersError(
            f"the matched c2st needs {cfg.folds} groups of starts (starts whose windows share "
            f"no step are apart) whose windows on both sides hold a clip of {cfg.clip_steps} "
            f"agent steps; {n_groups} do ({names[0]} against {names[1]}, {n_starts} starts, "
            f"the shortest window {shortest} steps)"
        )
    x = torch.from_numpy(np.ascontiguousarray(x_np))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small products: one thread is fastest (see analysis.c2st)
    try:
        fold = _deal(group, cfg.folds, np.random.default_rng([cfg.seed, 0]))
        correct = _fit(x, label, fold, cfg.folds, cfg.l2)
        accuracy = float(correct.mean())
        null = []
        for j in range(cfg.permutations):
            rng = np.random.default_rng([cfg.seed, 1, j])
            swap = rng.random(group.max() + 1) < 0.5
            relabelled = np.where(swap[group], 1 - label, label)
            fold_j = _deal(group, cfg.folds, rng)
            null.append(float(_fit(x, relabelled, fold_j, cfg.folds, cfg.l2).mean()))
    finally:
        torch.set_num_threads(threads)
    if null:
        null = np.array(null)
        p = (1 + int(np.sum(null >= accuracy - 1e-12))) / (1 + len(null))
        low, high = permutation_interval(accuracy, null)
    else:
        p, low, high = float("nan"), float("nan"), float("nan")
    return C2STResult(
        accuracy=accuracy,
        accuracy_low=low,
        accuracy_high=high,
        p=p,
        accuracy_a=float(correct[label == 0].mean()),
        accuracy_b=float(correct[label == 1].mean()),
        clips=len(label),
        episodes=n_starts,
        groups=n_groups,
        folds=cfg.folds,
        permutations=cfg.permutations,
        seconds=time.perf_counter() - started,
    )
