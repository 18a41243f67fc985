"""The judged findings: each of the thesis's findings as comparisons between rows of the table
(:func:`compare`, :func:`trend`, :func:`average_against`), judged by significance rules
(:func:`judge`), with the episodes per row that would give 80% power
(:func:`episodes_for_power`); :func:`thesis_findings` judges the seven, :func:`findings_appendix`
lists every comparison."""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

# -- the verdicts -------------------------------------------------------------------------------
# Each finding is the thesis's sentence turned into comparisons between rows of the table. A
# comparison "left is above (or below) right" is judged at ALPHA, two-sided:
#   holds               p < ALPHA and the difference has the claimed sign;
#   does not hold       p < ALPHA / m and the opposite sign (m: the finding's comparisons,
#                       Bonferroni, since one such comparison suffices to refute the finding);
#   not distinguishable otherwise.
# A finding holds when every one of its comparisons holds (an intersection-union test, level
# ALPHA without correction), does not hold when any does not, and is not distinguishable at
# n = (episodes per row) otherwise. p: the table's permutation test where the comparison is
# against the data on score or length (analysis.statistics.permutation_pvalues); else a normal
# approximation from each side's standard error: the episodes' standard deviation / sqrt(n - 1)
# for score and length, the 95% bootstrap interval's width / (2 * 1.96) for the other
# statistics. Policy likelihoods are measured on the same recorded episodes for every row, so
# their errors are positively correlated and treating them as independent is conservative.
ALPHA = 0.05
POWER = 0.8
GAUSS = NormalDist()
Z95 = GAUSS.inv_cdf(0.975)
HOLDS, FAILS, UNDECIDED = "holds", "does not hold", "not distinguishable"
MARK = {HOLDS: "✓", FAILS: "✗", UNDECIDED: "~"}
#: Per-episode standard deviation columns of the table (population moments, ddof 0).
SD_COLUMNS = {"episode_score": "episode_score_std", "length_mean": "length_std"}


def normal_p(diff: float, se: float) -> float:
    """Two-sided p of a normal test of ``diff`` with standard error ``se`` (nan: no error)."""
    if not (math.isfinite(diff) and math.isfinite(se)):
        return float("nan")
    if se <= 0:
        return 1.0 if diff == 0 else 0.0
    return 2.0 * (1.0 - GAUSS.cdf(abs(diff) / se))


def episodes_for_power(
    effect: float,
    per_episode_var: float,
    fixed_var: float = 0.0,
    alpha: float = ALPHA,
    power: float = POWER,
) -> int | None:
    """Episodes per row at which a two-sided level-``alpha`` normal (two-sample) test of a true
    difference ``effect`` has ``power``. The difference's variance at n episodes per row is
    ``per_episode_var / n + fixed_var``: ``per_episode_var`` sums the per-episode variances of
    the rollout rows that n grows (for a slope, weighted by the regression weights squared),
    ``fixed_var`` the variance that more rollouts leave (the recorded episodes'). So

        n = ceil(per_episode_var / ((|effect| / (z_{1 - alpha/2} + z_power))^2 - fixed_var))

    e.g. effect 1, two rows of standard deviation 1: n = ceil(2 x 2.8016^2) = 16. None when no
    n reaches the power (a zero effect, nothing that n grows, or the fixed variance alone too
    large)."""
    z = GAUSS.inv_cdf(1 - alpha / 2) + GAUSS.inv_cdf(power)
    room = (abs(effect) / z) ** 2 - fixed_var
    if not (math.isfinite(room) and room > 0 and per_episode_var > 0):
        return None
    return max(2, math.ceil(per_episode_var / room - 1e-9))


def _rollout_row(row: dict) -> bool:
    return row.get("row") is not None


def estimate(row: dict, column: str) -> tuple[float, float, bool]:
    """``(value, standard error, whether more rollout episodes shrink the error)`` of a row's
    ``column``. The data's own row and the policy likelihood (measured on the recorded
    episodes) do not shrink with rollouts."""
    value = row.get(column)
    n = row.get("episodes") or 0
    sd = row.get(SD_COLUMNS.get(column, ""))
    if sd is not None and n >= 2:
        se = sd / math.sqrt(n - 1)  # ddof-0 sd to the ddof-1 standard error
    elif column in row.get("ci", {}):
        low, high = row["ci"][column]
        se = (high - low) / (2 * Z95)
    else:
        se = float("nan")
    grows = _rollout_row(row) and column != "policy_likelihood"
    return (float("nan") if value is None else float(value)), se, grows


@dataclass
class Comparison:
    """One judged comparison of a finding: ``left - right`` (or a slope) against its claim."""

    label: str  # e.g. "hybrid_lam_0.400 vs a2c"
    column: str
    claim: int  # +1: left above right (a rising slope); -1: below (falling)
    diff: float
    se: float
    p: float
    test: str  # "permutation" or "normal"
    per_episode_var: float  # see episodes_for_power
    fixed_var: float
    episodes: int  # episodes per rollout row now
    pivot: tuple[str, str] | None = None  # (row, column) of the appendix's table
    rollouts: bool = True  # some side's error shrinks with more rollout episodes
    verdict: str = UNDECIDED

    def power_episodes(self) -> int | None:
        return episodes_for_power(self.diff, self.per_episode_var, self.fixed_var)


def _variances(parts: list[tuple[float, float, bool, int]]) -> tuple[float, float]:
    """``(per_episode_var, fixed_var)`` from ``(weight, se, grows, n)`` terms."""
    per_episode, fixed = 0.0, 0.0
    for w, se, grows, n in parts:
        if grows:
            per_episode += (w * se) ** 2 * n
        else:
            fixed += (w * se) ** 2
    return per_episode, fixed


def compare(left: dict, right: dict, column: str, claim: int, pivot=None) -> Comparison:
    """``left``'s ``column`` above (claim +1) or below (-1) ``right``'s."""
    lv, ls, lg = estimate(left, column)
    rv, rs, rg = estimate(right, column)
    diff, se = lv - rv, math.hypot(ls, rs)
    p, test = normal_p(diff, se), "normal"
    permutation = {"episode_score": "score_p", "length_mean": "length_p"}.get(column)
    if permutation and not _rollout_row(right) and left.get(permutation) is not None:
        p, test = float(left[permutation]), "permutation"
    n = int(left.get("episodes") or 0)
    per_episode, fixed = _variances(
        [(1.0, ls, lg, n), (1.0, rs, rg, int(right.get("episodes") or 0))]
    )
    label = f"{left['name']} vs {right['name']}"
    return Comparison(
        label, column, claim, diff, se, p, test, per_episode, fixed, n, pivot, lg or rg
    )


def trend(rows: list[dict], xs: list[float], column: str, claim: int, what: str) -> Comparison:
    """The least-squares slope of ``column`` on ``xs`` over ``rows``, rising (claim +1) or
    falling (-1); its standard error from the rows' own, taken as independent."""
    x = np.asarray(xs, dtype=np.float64)
    est = [estimate(r, column) for r in rows]
    y = np.array([v for v, _, _ in est])
    sxx = float(((x - x.mean()) ** 2).sum())
    if len(rows) < 2 or sxx == 0:
        nan = float("nan")
        return Comparison(what, column, claim, nan, nan, nan, "normal", 0.0, 0.0, 0)
    w = (x - x.mean()) / sxx
    slope = float(w @ y)
    se = math.sqrt(sum((wi * s) ** 2 for wi, (_, s, _) in zip(w, est, strict=True)))
    ns = [int(r.get("episodes") or 0) for r in rows]
    parts = [(wi, s, g, n) for wi, (_, s, g), n in zip(w, est, ns, strict=True)]
    per_episode, fixed = _variances(parts)
    n = min(ns)
    p = normal_p(slope, se)
    grows = any(g for _, _, g in est)
    return Comparison(
        what, column, claim, slope, se, p, "normal", per_episode, fixed, n, None, grows
    )


def average_against(rows: list[dict], reference: dict, column: str, claim: int, label: str):
    """The average over ``rows`` of their ``column`` against ``reference``'s, by a normal test.
    The average's error is taken as the mean of the rows' errors, as if the rows were fully
    correlated: an upper bound, so a significant result is not an artefact of the bound."""
    est = [estimate(r, column) for r in rows]
    ref, ref_se, _ = estimate(reference, column)
    diff = float(np.mean([v for v, _, _ in est])) - ref
    se_avg = float(np.mean([s for _, s, _ in est]))
    se = math.hypot(se_avg, ref_se)
    n = min(int(r.get("episodes") or 0) for r in rows)
    return Comparison(
        f"{label} vs the data's",
        column,
        claim,
        diff,
        se,
        normal_p(diff, se),
        "normal",
        se_avg**2 * n,
        ref_se**2,
        n,
    )


def judge(comparisons: list[Comparison], alpha: float = ALPHA) -> str:
    """Each comparison's verdict (set on it), and the finding's: see the rules above."""
    m = max(1, len(comparisons))
    for c in comparisons:
        right_way = math.isfinite(c.diff) and c.diff * c.claim > 0
        if math.isfinite(c.p) and c.p < alpha and right_way:
            c.verdict = HOLDS
        elif math.isfinite(c.p) and c.p < alpha / m and not right_way and c.diff != 0:
            c.verdict = FAILS
        else:
            c.verdict = UNDECIDED
    if comparisons and all(c.verdict == HOLDS for c in comparisons):
        return HOLDS
    if any(c.verdict == FAILS for c in comparisons):
        return FAILS
    return UNDECIDED


@dataclass
class Finding:
    number: int
    claim: str  # the thesis's sentence, shortened, with where it says it
    rule: str  # how the numbers here judge it, as a sentence
    verdict: str  # HOLDS, FAILS or UNDECIDED
    evidence: str
    comparisons: list[Comparison]
    episodes: int  # episodes per rollout row the verdict rests on

    def verdict_text(self) -> str:
        if self.verdict == UNDECIDED:
            return f"not distinguishable at n = {self.episodes}"
        return self.verdict

    def power_text(self) -> str:
        """For an undecided finding: the episodes per row that give each undecided comparison
        80% power at the effect seen here (:func:`episodes_for_power`)."""
        if self.verdict != UNDECIDED:
            return ""
        needs = [(c.power_episodes(), c) for c in self.comparisons if c.verdict == UNDECIDED]
        reachable = [(k, c) for k, c in needs if k is not None]
        recorded = sum(1 for k, c in needs if k is None and not c.rollouts)
        noisy = sum(1 for k, c in needs if k is None and c.rollouts)
        parts = []
        if reachable:
            k, c = max(reachable, key=lambda t: t[0])
            parts.append(
                f"{k:,} episodes per row give {100 * POWER:.0f}% power to each of "
                f"{_comparisons(len(reachable))} that more rollouts can decide "
                f"(the largest need: {c.label}, {c.column}, difference {c.diff:+.3g})"
            )
        if recorded:
            parts.append(
                f"{_comparisons(recorded)} measured on the recorded episodes alone, which more "
                "rollouts do not change"
            )
        if noisy:
            parts.append(
                f"no number of rollouts gives {_comparisons(noisy)} that power (at the effect "
                "and spread seen, the recorded episodes' own noise alone is too large, or the "
                "rollouts show no spread to scale)"
            )
        if not parts:  # nothing measurable: no estimate of the effect or of its error
            return (
                "Episodes for 80% power: not computable (no estimate of the effect or its error)."
            )
        return (
            "Episodes for 80% power (two-sample normal approximation, two-sided 5%, at the "
            "effect seen): " + "; ".join(parts) + "."
        )


def _comparisons(k: int) -> str:
    return "1 undecided comparison" if k == 1 else f"{k} undecided comparisons"


def fmt_p(p: float) -> str:
    if not math.isfinite(p):
        return "p n/a"
    return "p < 0.001" if p < 0.001 else f"p {p:.3f}"


def _count(comparisons: list[Comparison]) -> str:
    n = {v: sum(c.verdict == v for c in comparisons) for v in (HOLDS, FAILS, UNDECIDED)}
    return (
        f"of {len(comparisons)} comparisons {n[HOLDS]} hold, {n[FAILS]} do not, "
        f"{n[UNDECIDED]} are not distinguishable"
    )


def _line(c: Comparison, digits: int = 3) -> str:
    return f"{c.label}: {c.diff:+.{digits}f} ({fmt_p(c.p)}, {c.verdict})"


@dataclass(frozen=True)
class Table:
    """The rows the findings compare: :func:`~analysis.pipeline.results.read_table`'s, by name,
    and the betas of the mixed-reward runs."""

    rows: dict
    betas: tuple[float, ...]
    human: dict
    a2c: dict
    gails: list[dict]  # every GAIL run: A2C and TRPO generators, mixed reward
    hybrids: list[dict]  # by lambda
    lambdas: list[float]
    episodes: int  # episodes per rollout row (the fewest): what the verdicts rest on

    @classmethod
    def of(cls, rows: dict, betas: tuple[float, ...]) -> Table:
        gails = [r for name, r in rows.items() if name.startswith("gail-")]
        hyb = sorted((r for r in rows.values() if r.get("lam") is not None), key=lambda r: r["lam"])
        n = min((int(r["episodes"]) for r in rows.values() if _rollout_row(r)), default=0)
        lams = [r["lam"] for r in hyb]
        return cls(rows, betas, rows["human"], rows["a2c"], gails, hyb, lams, n)


def _finding(t: Table, number, claim, rule, comparisons, evidence, verdict=None) -> Finding:
    """The finding judged on ``comparisons`` (or given its ``verdict``); ``evidence``: a
    function, called once the comparisons are judged (its lines name their verdicts)."""
    v = judge(comparisons) if verdict is None else verdict
    return Finding(number, claim, rule, v, evidence(), comparisons, t.episodes)


def a2c_above_and_gail_below_the_data(t: Table) -> Finding:
    """Finding 1: Table 5.1, 5.5.1."""
    human = t.human
    sup = compare(t.a2c, human, "episode_score", +1)
    sub = compare(t.rows["gail-a2c"], human, "episode_score", -1)
    return _finding(
        t,
        1,
        "A2C plays at a superhuman level and A2C-GAIL below the human level (5.5.1, Table 5.1)",
        "A2C's mean shaped score is above the data's, and A2C-GAIL's below it.",
        [sup, sub],
        lambda: f"data {human['episode_score']:.2f}; {_line(sup, 2)}; {_line(sub, 2)}",
    )


def mixed_reward_scores(t: Table) -> Finding:
    """Finding 2: 5.5.2, fig. 5.3."""
    mixed = [(b, t.rows[f"gail-beta{b:g}"]) for b in t.betas]
    rising = trend(
        [r for _, r in mixed],
        [math.log10(b) for b, _ in mixed],
        "episode_score",
        +1,
        "slope of score on log10(beta)",
    )
    above = [compare(r, t.rows["gail-a2c"], "episode_score", +1) for _, r in mixed]
    below = [compare(r, t.human, "episode_score", -1) for _, r in mixed]
    return _finding(
        t,
        2,
        "a higher beta gives a higher score, mixing in the game reward scores above GAIL alone, "
        "and no beta reaches the human level (5.5.2, fig. 5.3)",
        "The score rises with log10(beta) (least-squares slope over the mixed-reward runs), "
        "every mixed-reward run scores above A2C-GAIL (beta 0), and every one below the data.",
        [rising, *above, *below],
        lambda: f"{_line(rising, 2)} per decade; " + "; ".join(_line(c, 2) for c in above + below),
    )


def hybrids_likelier(t: Table) -> Finding:
    """Finding 3: fig. 5.5."""
    hyb, a2c, gails = t.hybrids, t.a2c, t.gails
    ll = [
        compare(h, o, "policy_likelihood", +1, (f"{h['lam']:.2f}", o["name"]))
        for h in hyb
        for o in [a2c, *gails]
    ]
    falls = trend(
        hyb, t.lambdas, "policy_likelihood", -1, "slope of the hybrids' likelihood on lambda"
    )
    return _finding(
        t,
        3,
        "for every lambda the hybrids' policy likelihood is significantly higher than GAIL's "
        "and A2C's, and it falls with lambda (fig. 5.5)",
        "Every hybrid's policy likelihood of the data is above A2C's and above every GAIL "
        "run's (A2C and TRPO generators, mixed reward), and its least-squares slope on lambda "
        "is negative.",
        [*ll, falls],
        lambda: (
            f"{_count(ll)} (every hybrid against A2C and {len(gails)} GAIL runs; all in the "
            f"appendix); hybrids {min(r['policy_likelihood'] for r in hyb):.3f} to "
            f"{max(r['policy_likelihood'] for r in hyb):.3f}, A2C {a2c['policy_likelihood']:.3f}, "
            "GAIL runs "
            + ", ".join(f"{g['name']} {g['policy_likelihood']:.3f}" for g in gails)
            + f"; {_line(falls)} per unit lambda"
        ),
    )


def hybrids_centred_on_the_data(t: Table) -> Finding:
    """Finding 4: fig. 5.7, centred on the human mean: a claim of no difference."""
    human, hyb = t.human, t.hybrids
    h_score = estimate(human, "episode_score")[0]
    scores = [estimate(r, "episode_score") for r in hyb]
    centre = average_against(hyb, human, "episode_score", 0, "the hybrids' average score")
    n_above = sum(v > h_score for v, _, _ in scores)
    n_below = sum(v < h_score for v, _, _ in scores)
    each = [
        compare(h, human, "episode_score", 0, (f"{h['lam']:.2f}", "score vs the data")) for h in hyb
    ]
    for c in each:  # the appendix's rows: below / above the data, or not distinguishable
        c.verdict = UNDECIDED if c.p >= ALPHA else ("below" if c.diff < 0 else "above")
    if centre.p < ALPHA:
        centre.verdict = verdict = FAILS
    elif n_above and n_below:
        centre.verdict = verdict = HOLDS
    else:
        centre.verdict, verdict = UNDECIDED, UNDECIDED
    same = [c.pivot[0] for c in each if c.verdict == UNDECIDED]
    found = _finding(
        t,
        4,
        "the hybrids' mean episode score is centred on the human mean, with some variance "
        "(fig. 5.7)",
        "The hybrid rows' mean scores lie on both sides of the data's mean, and their average "
        "is not significantly off it (normal test; the average's error taken as the mean of "
        "the rows' errors, as if the rows were fully correlated, which can only widen it). "
        "Significantly off: does not hold; all on one side but not significantly off: not "
        "distinguishable.",
        [centre],
        lambda: (
            f"data {h_score:.2f}; the {len(hyb)} hybrids' means {min(v for v, _, _ in scores):.2f} "
            f"to {max(v for v, _, _ in scores):.2f}, {n_above} above and {n_below} below it; "
            f"{_line(centre, 2)}. Each row alone ("
            + " / ".join(sorted({c.test for c in each}))
            + " test against the data, a different claim from the thesis's): "
            + f"{len(same)} of {len(hyb)} not distinguishable from the data"
            + (f" (lambda {', '.join(same)})" if same else "")
            + f", {sum(c.verdict == 'below' for c in each)} significantly below, "
            f"{sum(c.verdict == 'above' for c in each)} significantly above"
        ),
        verdict=verdict,
    )
    found.comparisons = [centre, *each]
    return found


def hybrids_closer_in_action_pairs(t: Table) -> Finding:
    """Finding 5: fig. 5.9."""
    hyb, a2c, gails = t.hybrids, t.a2c, t.gails
    low = [h for h in hyb if h["lam"] < 1.5]
    kl = [
        compare(h, o, "action_pair_kl", -1, (f"{h['lam']:.2f}", o["name"]))
        for h in low
        for o in [a2c, *gails]
    ]
    rises = trend(
        hyb, t.lambdas, "action_pair_kl", +1, "slope of the hybrids' action-pair KL on lambda"
    )
    return _finding(
        t,
        5,
        "the hybrids' action-pair KL rises with lambda and is lower than GAIL's and A2C's "
        "for lambda < 1.5 (fig. 5.9)",
        "Every hybrid with lambda < 1.5 has an action-pair KL below A2C's and below every "
        "GAIL run's, and the KL's least-squares slope on lambda (all hybrids) is positive.",
        [*kl, rises],
        lambda: (
            f"{_count(kl)} ({len(low)} hybrids against A2C and {len(gails)} GAIL runs; all in "
            f"the appendix); hybrids {min(r['action_pair_kl'] for r in hyb):.3f} to "
            f"{max(r['action_pair_kl'] for r in hyb):.3f}, A2C {a2c['action_pair_kl']:.3f}, GAIL "
            "runs "
            + ", ".join(f"{g['name']} {g['action_pair_kl']:.3f}" for g in gails)
            + f"; {_line(rises)} per unit lambda"
        ),
    )


def hybrids_higher_discriminator_reward(t: Table) -> Finding:
    """Finding 6: fig. 5.6."""
    hyb, a2c, gails, human = t.hybrids, t.a2c, t.gails, t.human
    dr = [
        compare(h, o, "discriminator_reward", +1, (f"{h['lam']:.2f}", o["name"]))
        for h in hyb
        for o in [a2c, *gails]
    ]
    return _finding(
        t,
        6,
        "the hybrids achieve a much higher mean discriminator reward than GAIL and A2C (fig. 5.6)",
        "Every hybrid's mean discriminator reward is above A2C's and above every GAIL run's.",
        dr,
        lambda: (
            f"{_count(dr)} (every hybrid against A2C and {len(gails)} GAIL runs; all in the "
            f"appendix); hybrids {min(r['discriminator_reward'] for r in hyb):.3f} to "
            f"{max(r['discriminator_reward'] for r in hyb):.3f}, A2C "
            f"{a2c['discriminator_reward']:.4f}, GAIL runs "
            + ", ".join(f"{g['name']} {g['discriminator_reward']:.3f}" for g in gails)
            + f"; the data itself {human['discriminator_reward']:.3f} (thesis: hybrids 3.3-6.8, "
            "A2C 0.0023)"
        ),
    )


def hybrids_shorter(t: Table) -> Finding:
    """Finding 7: fig. 5.10."""
    lengths = [estimate(r, "length_mean") for r in t.hybrids]
    h_len = estimate(t.human, "length_mean")[0]
    shorter = average_against(t.hybrids, t.human, "length_mean", -1, "the hybrids' average length")
    return _finding(
        t,
        7,
        "the hybrids tend to have shorter episodes than the human data (fig. 5.10)",
        "The average of the hybrid rows' mean lengths is below the data's mean length (normal "
        "test, the average's error as in finding 4).",
        [shorter],
        lambda: (
            f"data {h_len:.0f} agent steps; hybrids {min(v for v, _, _ in lengths):.0f} to "
            f"{max(v for v, _, _ in lengths):.0f}; {_line(shorter, 0)}"
        ),
    )


#: the thesis's findings in the report's order, each judged by one function of a :class:`Table`
FINDINGS = (
    a2c_above_and_gail_below_the_data,
    mixed_reward_scores,
    hybrids_likelier,
    hybrids_centred_on_the_data,
    hybrids_closer_in_action_pairs,
    hybrids_higher_discriminator_reward,
    hybrids_shorter,
)


def thesis_findings(rows: dict, betas: tuple[float, ...]) -> list[Finding]:
    """The thesis's findings judged on ``rows`` (:func:`read_table`): see the rules above."""
    table = Table.of(rows, betas)
    return [judged(table) for judged in FINDINGS]


def findings_appendix(found: list[Finding]) -> list[str]:
    """Every comparison each finding was judged on: a table per finding, hybrids by lambda
    against each comparator where the finding compares rows, a list otherwise."""
    lines = [
        "## Appendix: every comparison the findings are judged on",
        "",
        f"Cells: difference (left minus right), its two-sided p, and {MARK[HOLDS]} holds, "
        f"{MARK[FAILS]} does not hold (the other way at p < {ALPHA:g} / m, m the finding's "
        f"comparisons), {MARK[UNDECIDED]} not distinguishable (finding 4's rows: below / above "
        "the data at p < 0.05, or ~).",
    ]
    for f in found:
        lines += ["", f"### Finding {f.number}", ""]
        pivoted = [c for c in f.comparisons if c.pivot]
        listed = [c for c in f.comparisons if not c.pivot]
        for c in listed:
            lines.append(
                f"- {c.label} ({c.column}, {c.test}): {c.diff:+.4g}, se {c.se:.3g}, "
                f"{fmt_p(c.p)}: {c.verdict}"
            )
        if pivoted:
            cols = list(dict.fromkeys(c.pivot[1] for c in pivoted))
            by_row: dict[str, dict[str, Comparison]] = {}
            for c in pivoted:
                by_row.setdefault(c.pivot[0], {})[c.pivot[1]] = c
            lines += [
                *([""] if listed else []),
                f"{pivoted[0].column}: each hybrid (by lambda) minus each row named above it",
                "",
                "| lambda | " + " | ".join(cols) + " |",
                "|---|" + "---|" * len(cols),
            ]
            for lam, cells in by_row.items():
                text = []
                for col in cols:
                    c = cells.get(col)
                    if c is None:
                        text.append("")
                        continue
                    mark = MARK.get(c.verdict, c.verdict)
                    text.append(f"{c.diff:+.3g} ({fmt_p(c.p)}) {mark}")
                lines.append(f"| {lam} | " + " | ".join(text) + " |")
    return lines
