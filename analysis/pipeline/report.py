"""The thesis pipeline's report, ``OUT/report.md`` (:func:`write_report`): the settings against
the thesis's, Tables 5.1 and A.1 beside the thesis's, issue 20's c2st tables, the judged
findings and their appendix, the participants against each other, the wall times and the
projected full-scale time. It reads what the stages wrote and the data folder."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from analysis.pipeline import likeness_table as hl
from analysis.pipeline.findings import ALPHA, findings_appendix, thesis_findings
from analysis.pipeline.presets import (
    SCALES,
    THESIS_TABLE_5_1,
    THESIS_TABLE_A_1,
    settings_rows,
    settings_table,
)
from analysis.pipeline.results import fmt, fmt_ci, interval, read_metrics, read_table
from analysis.pipeline.stages import HELDOUT
from collector.outputs import write_text

if TYPE_CHECKING:
    from analysis.pipeline.stages import Pipeline


def selected_episodes(data: Path, args: argparse.Namespace) -> dict[tuple[str, str], list]:
    """``{(source, player): [EpisodeSummary]}`` of the recordings ``--source/--player`` select
    (the same rule as the training and evaluation commands)."""
    from analysis import statistics as st
    from collector.recording import Recording, find_recordings

    out: dict[tuple[str, str], list] = {}
    for path in find_recordings(data)[0]:
        with Recording(path) as rec:
            if args.player and rec.player not in args.player:
                continue
            if args.source and not any(
                rec.source == s or rec.source.startswith(f"{s}:") for s in args.source
            ):
                continue
            out.setdefault((rec.source, rec.player), []).extend(
                st.summarise(e) for e in rec if e.agent_steps > 0
            )
    return out


def participants_table(data: Path, args: argparse.Namespace) -> list[str]:
    """Each participant against the others: do they differ the way people do?"""
    from analysis import statistics as st

    by_player: dict[str, list] = {}
    for (_, player), episodes in selected_episodes(data, args).items():
        by_player.setdefault(player, []).extend(episodes)
    if len(by_player) < 2:
        return []
    lines = [
        "| participant | episodes | shaped score | length | reward Z | length Z | action KL "
        "| action-pair KL |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for player, eps in sorted(by_player.items()):
        rest = [e for p, es in by_player.items() if p != player for e in es]
        m = st.moments(eps)
        lines.append(
            f"| {player} | {len(eps)} | {m['shaped_score_mean']:.1f} ± {m['shaped_score_std']:.1f}"
            f" | {m['length_mean']:.0f} ± {m['length_std']:.0f}"
            f" | {st.reward_score(eps, rest, shaped=True):.2f}"
            f" | {st.length_score(eps, rest):.2f} | {st.action_kl(eps, rest):.3f}"
            f" | {st.action_pair_kl(eps, rest):.3f} |"
        )
    every = [e for es in by_player.values() for e in es]
    m = st.moments(every)
    lines.append(
        f"| all | {len(every)} | {m['shaped_score_mean']:.1f} ± {m['shaped_score_std']:.1f} | "
        f"{m['length_mean']:.0f} ± {m['length_std']:.0f} | | | | |"
    )
    return lines


# issue 20's stages that --thesis-only skips (bc stays: the thesis's evaluation has its row)
NOT_THESIS_STAGES = ("disc-bc", "evaluate-bc", "heldout-*")


def write_report(p: Pipeline, data: Path, results: Path) -> Path:
    rows = read_table(results)
    s = p.scale
    lines = [f"# Reproducing the thesis: {p.args.scale} scale", ""]
    sources = sorted({source for source, _ in selected_episodes(data, p.args)})
    scripted = [x for x in sources if not x.startswith("human")]
    if scripted:
        lines += [
            f"**The data is SYNTHETIC, not people** (sources {', '.join(scripted)}; "
            "`scripted:cohort` is the 12-participant cohort of `invaders cohort`, standing in "
            "for the thesis's 12 people). Nothing here is a statement about human players.",
            "",
        ]
    lines += [
        f"Data: `{data}` (sources {', '.join(sources)})"
        + (f", --source {' '.join(p.args.source)}" if p.args.source else "")
        + (f", --player {' '.join(p.args.player)}" if p.args.player else ""),
        "",
        "## Settings against the thesis's",
        "",
        "Every setting of this run that is not the thesis's, or that the thesis does not state "
        "(generated from the script's presets and the training commands' defaults; "
        "`--print-plan` prints each stage's command):",
        "",
        *settings_table(
            settings_rows(
                s,
                p.args.scale,
                set(p.state.get("_scale", {}).get("overridden", [])),
                ("cohort" if sources == ["scripted:cohort"] else True) if scripted else False,
            )
        ),
        "",
        "Scores are the shaped return of B.1 (+1 per alien, -5 per life lost), as in the thesis's "
        "tables; lengths are agent steps. Intervals are the table's 95% bootstrap intervals "
        "(normal intervals of the mean where it has none).",
        "",
        "## Table 5.1",
        "",
        "| | thesis score | thesis length | score here [95%] | length here [95%] |",
        "|---|---|---|---|---|",
    ]
    for thesis_name, ours in (("Human", "human"), ("A2C-GAIL", "gail-a2c"), ("A2C", "a2c")):
        r = rows[ours]
        ts, tl = THESIS_TABLE_5_1[thesis_name]
        lines.append(
            f"| {thesis_name} | {ts} | {tl} | {r['shaped_score_mean']:.2f} "
            f"{fmt_ci(interval(r, 'score'))} | {r['length_mean']:.1f} "
            f"{fmt_ci(interval(r, 'length'))} |"
        )
    for name in ["gail-trpo", *[f"gail-beta{b:g}" for b in s.betas]]:
        r = rows[name]
        lines.append(
            f"| {name} (not in 5.1) | | | {r['shaped_score_mean']:.2f} "
            f"{fmt_ci(interval(r, 'score'))} | {r['length_mean']:.1f} "
            f"{fmt_ci(interval(r, 'length'))} |"
        )
    lines += [
        "",
        "## Table A.1",
        "",
        "Each cell: this run [its 95% bootstrap interval, from `invaders evaluate`] / the "
        "thesis (the thesis prints 27 of its 51 rows). The reward Z-score and the episode score "
        "are on the shaped return. `human` is the data itself.",
        "",
        "| name | policy likelihood | reward Z | episode score | length Z | disc. reward "
        "| action-pair KL |",
        "|---|---|---|---|---|---|---|",
    ]
    keys = (
        "policy_likelihood",
        "reward_score",
        "shaped_score_mean",
        "length_score",
        "discriminator_reward",
        "action_pair_kl",
    )
    for name, r in rows.items():
        thesis = THESIS_TABLE_A_1.get("a2c_model" if name == "a2c" else name)
        cells = []
        for i, k in enumerate(keys):
            digits = 1 if k == "shaped_score_mean" else 3
            ours = fmt(r[k], digits)
            ci = r.get("ci", {}).get("episode_score" if k == "shaped_score_mean" else k)
            if ci and r["row"] is not None:
                ours += f" [{fmt(ci[0], digits)}, {fmt(ci[1], digits)}]"
            cells.append(f"{ours} / {thesis[i]:g}" if thesis else ours)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if p.args.thesis_only:
        lines += [
            "",
            f"Not run (`--thesis-only`): {', '.join(f'`{n}`' for n in NOT_THESIS_STAGES)}, "
            "so issue 20's in-sample c2st table and its held-out tables are not here.",
        ]
    lines += issue_20_sections(p, results)
    found = thesis_findings(rows, s.betas)
    lines += [
        "",
        "## The thesis's findings",
        "",
        f"Each finding: the thesis's claim, the rule that judges it here, and the verdict: "
        f"holds (every comparison significant at {ALPHA:g} in the claimed direction), does not "
        f"hold (a comparison significant the other way at {ALPHA:g} / m, m the finding's "
        "comparisons), or not distinguishable at n episodes per row. GAIL means every GAIL run "
        "of the table (A2C and TRPO generators, mixed reward). Every comparison is listed in "
        "the appendix.",
        "",
    ]
    for f in found:
        lines.append(
            f"- **{f.number}. {f.claim}: {f.verdict_text()}.** Rule: {f.rule} "
            f"Here: {f.evidence}. {f.power_text()}".rstrip()
        )
    sel_path = p.out / "disc-selection.json"
    if sel_path.exists():
        sel = json.loads(sel_path.read_text())
        lines += [
            "",
            "## Discriminator early stopping (not from the thesis)",
            "",
            "Held-out accuracy (mean of held-out data episodes and held-out agent pairs) after "
            "each chunk: "
            + ", ".join(f"{h['iterations']}: {fmt(h['accuracy'])}" for h in sel["history"])
            + f". Used: the checkpoint at {sel['best']['iterations']} iterations.",
        ]
    part = participants_table(data, p.args)
    if part:
        lines += [
            "",
            "## Participants against each other",
            "",
            "Each participant's episodes against all the others' (Z-scores divide by the "
            "others' standard deviation; KLs are D_KL(others || participant)).",
            "",
            *part,
        ]
    lines += ["", "## Wall time", "", "| stage | wall s |", "|---|---|"]
    for name, entry in p.state.items():
        if name.startswith("_"):
            continue
        lines.append(f"| {name} | {entry['wall_s']:.0f} |")
    lines += ["", *projection(p), "", *findings_appendix(found)]
    report = p.out / "report.md"
    write_text(report, "\n".join(lines) + "\n")
    return report


def issue_20_sections(p: Pipeline, results: Path) -> list[str]:
    """The report's tables of issue 20 (not from the thesis), where their evaluations exist:
    every row with its ``in_sample`` column and classifier two-sample test, in-sample (the
    rows above, the uniform and BC rows, the BC-hybrid) and on the held-out players; the
    held-out c2st figure is written to ``OUT/c2st-heldout.png``."""
    lines = []
    intro = (
        "Not from the thesis (issues 20, 31). `c2st accuracy`: a classifier's held-out accuracy "
        "at telling the row's clips from the data's (`analysis.c2st`), with its 95% interval "
        "and permutation p; `behaviour c2st` the same on actions and the ship's track at like "
        "game phases. On held-out players each row is read against `human-reference` (the "
        "other players' own recordings: what a perfect imitator of the training players "
        "scores) and `human-null` (the scored episodes against each other: chance at this "
        "sample size), not against 0.5. `a2c-hybrid_lam_X` is the thesis's hybrid, "
        "`bc-hybrid_lam_X` the same eq. 5.1 on the BC agent, with a discriminator trained "
        "against BC."
    )
    if (p.out / "evaluate-bc" / "table.csv").exists():
        rows = hl.merged_rows(results, p.out / "evaluate-bc")
        lines += ["", *hl.table_lines(rows, "## Reference rows and the c2st (in-sample)")]
        lines += ["", intro + " Every trained row here saw the data it is scored on."]
    heldout = [p.out / f"{HELDOUT}evaluate-{base}" for base in ("a2c", "bc")]
    if all((r / "table.csv").exists() for r in heldout):
        rows = hl.merged_rows(*heldout, prefix=HELDOUT)
        players = " ".join(p.args.holdout_players or [])
        lines += ["", *hl.table_lines(rows, f"## Held-out players ({players})")]
        lines += [
            "",
            intro + f" Every component was trained without {players} (`--exclude-player`) "
            "and the rows are scored on their recordings alone; figure: `c2st-heldout.png`.",
        ]
        hl.plot_c2st(rows, p.out / "c2st-heldout.png")
    return lines


def projection(p: Pipeline) -> list[str]:
    """Full-scale hours projected from this run's measured training rates."""
    full = SCALES["full"]

    def rate(run: str) -> float | None:
        path = p.out / run / "metrics.csv"
        if not path.exists():
            return None
        fps = [float(r["fps"]) for r in read_metrics(p.out / run) if r.get("fps")]
        return float(np.median(fps)) if fps else None

    a2c, gail, trpo = rate("a2c"), rate("gail-a2c"), rate("gail-trpo")
    disc_entry = p.state.get("disc", {})
    sel_path = p.out / "disc-selection.json"
    if sel_path.exists():  # early stopping: the chunks done
        disc_its = json.loads(sel_path.read_text())["history"][-1]["iterations"]
    elif (p.out / "disc" / "metrics.csv").exists():  # one run: its last logged iteration
        disc_its = max((int(r["steps"]) for r in read_metrics(p.out / "disc")), default=0)
    else:
        disc_its = 0
    out = [
        "Projected full-scale time from the rates measured in this run (median fps of each "
        "run's updates; startup excluded):",
        "",
    ]
    total = 0.0
    if a2c:
        h = full.a2c_steps / a2c / 3600
        total += h
        out.append(f"- A2C {full.a2c_steps:,} steps at {a2c:.0f} steps/s: {h:.1f} h")
    if gail:
        h = full.gail_steps * (1 + len(full.betas)) / gail / 3600
        total += h
        out.append(
            f"- A2C-GAIL and {len(full.betas)} mixed-reward runs, {full.gail_steps:,} steps each "
            f"at {gail:.0f} steps/s: {h:.1f} h"
        )
    if trpo:
        h = full.trpo_steps / trpo / 3600
        total += h
        out.append(f"- TRPO-GAIL {full.trpo_steps:,} steps at {trpo:.0f} steps/s: {h:.1f} h")
    if disc_its and disc_entry.get("wall_s"):
        per_it = disc_entry["wall_s"] / disc_its  # includes startups: an upper bound
        h = full.disc_max * per_it / 3600
        total += h
        out.append(
            f"- discriminator, at most {full.disc_max:,} iterations at {1 / per_it:.1f} it/s "
            f"(startups included): {h:.1f} h"
        )
    ev = p.state.get("evaluate", {}).get("wall_s")
    if ev and (p.out / "results" / "table.csv").exists():
        rows = read_table(p.out / "results")
        steps = sum(r["length_mean"] * r["episodes"] for n, r in rows.items() if n != "human")
        per_step = ev / max(steps, 1)
        n_rows_full = 4 + len(full.betas) + 51
        human_len = rows["human"]["length_mean"]
        length = max(human_len, 900)
        h = per_step * n_rows_full * full.episodes * length / 3600
        total += h
        out.append(
            f"- evaluate, {n_rows_full} rows x {full.episodes} episodes of ~{length:.0f}"
            f" steps at {1 / per_step:.0f} agent steps/s (all costs included): {h:.1f} h"
        )
    out.append(f"- total: {total:.1f} h on this machine")
    return out
