"""The report of a human-or-agent judging study (``invaders judge``): how often people took each
source's clips for a person's, and how well each judge told them apart.

* Per source (``human``, ``agent:a2c``, ``scripted:shield_shoot``, ...): the share of its clips
  judged human, with a Wilson score 95% interval, and the number of answers. A source that
  people cannot tell from humans has a share near the human clips' own share.
* Per judge: accuracy (answers equal to the truth) and the signal-detection sensitivity
  ``d' = z(H) - z(F)``, where the hit rate ``H`` is the share of human clips answered "human"
  and the false-alarm rate ``F`` the share of agent clips answered "human"; ``z`` is the inverse
  standard normal CDF. Rates use the log-linear correction (Hautus 1995: add 0.5 to each count
  and 1 to each total), so a perfect judge gets a finite d'. ``d' = 0``: no better than chance.
* Matched (a study of ``invaders judge --matched``, whose answers name their start): per agent
  source, the accuracy on its continuations and on the person's own clips from the same starts,
  grouped by start (each start's accuracy, averaged over starts, with an interval over starts).
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from statistics import NormalDist

from collector.answers import read_answers
from collector.errors import InvadersError
from collector.outputs import writable_folder, write_text

Z95 = NormalDist().inv_cdf(0.975)  # 1.959963984540054


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion ``k / n`` (95% for the default ``z``):
    ``(p + z^2/2n -+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)``. ``n = 0`` gives (0, 1)."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    centre = p + z * z / (2 * n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    scale = 1 + z * z / n
    low = 0.0 if k == 0 else (centre - half) / scale  # exactly 0 (1) at k = 0 (k = n)
    high = 1.0 if k == n else (centre + half) / scale
    return (low, high)


def d_prime(hits: int, signals: int, false_alarms: int, noises: int) -> float:
    """``z(H) - z(F)`` with log-linear corrected rates ``H = (hits + 0.5) / (signals + 1)`` and
    ``F = (false_alarms + 0.5) / (noises + 1)``."""
    z = NormalDist().inv_cdf
    return z((hits + 0.5) / (signals + 1)) - z((false_alarms + 0.5) / (noises + 1))


@dataclass(frozen=True)
class SourceShare:
    source: str
    truth: str  # "human" or "agent": the side its clips were shown as
    judged_human: int
    answers: int

    @property
    def share(self) -> float:
        return self.judged_human / self.answers if self.answers else math.nan

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.judged_human, self.answers)


@dataclass(frozen=True)
class JudgeScore:
    judge: str
    human_clips: int
    said_human_of_human: int  # hits
    agent_clips: int
    said_human_of_agent: int  # false alarms

    @property
    def answers(self) -> int:
        return self.human_clips + self.agent_clips

    @property
    def accuracy(self) -> float:
        correct = self.said_human_of_human + (self.agent_clips - self.said_human_of_agent)
        return correct / self.answers if self.answers else math.nan

    @property
    def d_prime(self) -> float:
        return d_prime(
            self.said_human_of_human, self.human_clips, self.said_human_of_agent, self.agent_clips
        )


@dataclass(frozen=True)
class MatchedScore:
    """A matched study's answers on one agent source's continuations and on the person's own
    clips from the same starts (docs/takeover.md "Matched judging"), grouped by start:
    ``per_start`` holds each start's (correct answers, answers)."""

    source: str
    per_start: tuple[tuple[int, int], ...]
    person_said_human: int
    person_answers: int
    agent_said_human: int
    agent_answers: int

    @property
    def answers(self) -> int:
        return self.person_answers + self.agent_answers

    @property
    def accuracy(self) -> float:
        """The mean over starts of each start's accuracy (every start weighs the same)."""
        return sum(c / n for c, n in self.per_start) / len(self.per_start)

    @property
    def interval(self) -> tuple[float, float]:
        """95% interval of :attr:`accuracy` with the starts as the units (normal, by the
        spread of the per-start accuracies; (0, 1) with fewer than 2 starts), clipped."""
        s = len(self.per_start)
        if s < 2:
            return (0.0, 1.0)
        mean = self.accuracy
        var = sum((c / n - mean) ** 2 for c, n in self.per_start) / (s - 1)
        half = Z95 * math.sqrt(var / s)
        return (max(0.0, mean - half), min(1.0, mean + half))


def matched_scores(answers: Sequence[dict]) -> list[MatchedScore]:
    """Per agent source of a matched study's answers (those that name their start), its
    matched accuracy grouped by start: at each start it continues (its clip's answers name it,
    or the person's clip's ``start_agents`` list it), its clips' answers and the person's. In
    an unpaired study a judge sees one clip of a start, so with few judges a start may hold
    answers on one kind only; it still counts (each start is the person's for about half the
    judges). Empty for answers of whole-game studies."""
    by_start: dict[tuple, list[dict]] = defaultdict(list)
    for a in answers:
        if "start_file" in a:
            by_start[(a["start_file"], a["start_episode"], a["start_frame"])].append(a)
    sources = sorted({a["source"] for g in by_start.values() for a in g if a["truth"] == "agent"})
    out = []
    for source in sources:
        per_start, person, agent = [], [0, 0], [0, 0]
        for group in by_start.values():
            if not any(
                a["source"] == source
                if a["truth"] == "agent"
                else source in a.get("start_agents", ())
                for a in group
            ):
                continue
            mine = [a for a in group if a["truth"] == "human" or a["source"] == source]
            per_start.append((sum(a["answer"] == a["truth"] for a in mine), len(mine)))
            for a in mine:
                cell = person if a["truth"] == "human" else agent
                cell[0] += a["answer"] == "human"
                cell[1] += 1
        out.append(MatchedScore(source, tuple(per_start), *person, *agent))
    return out


class JudgementReport:
    """Answers from one or more answers files, summarised per source and per judge (and, for a
    matched study, per agent source grouped by start: :func:`matched_scores`)."""

    def __init__(self, answers: Sequence[dict]):
        self.answers = list(answers)
        by_source: dict[tuple[str, str], list[int]] = defaultdict(lambda: [0, 0])
        by_judge: dict[str, list[int]] = defaultdict(lambda: [0, 0, 0, 0])
        for a in self.answers:
            said_human = a["answer"] == "human"
            cell = by_source[(a["source"], a["truth"])]
            cell[0] += said_human
            cell[1] += 1
            j = by_judge[a["judge"]]
            if a["truth"] == "human":
                j[0] += 1
                j[1] += said_human
            else:
                j[2] += 1
                j[3] += said_human
        self.sources = [SourceShare(*key, *kn) for key, kn in sorted(by_source.items())]
        self.judges = [JudgeScore(judge, *v) for judge, v in sorted(by_judge.items())]
        self.matched = matched_scores(self.answers)

    def share_of(self, sources: Sequence[str]) -> SourceShare | None:
        """The pooled answers on clips of any of ``sources`` (None if there are none)."""
        cells = [s for s in self.sources if s.source in sources]
        if not cells:
            return None
        k, n = sum(c.judged_human for c in cells), sum(c.answers for c in cells)
        return SourceShare("+".join(sources), cells[0].truth, k, n)

    def attach(self, rows) -> None:
        """Fill the ``judged_human`` columns of table rows whose source people judged."""
        for row in rows:
            share = self.share_of(row.source.split("+"))
            if share is not None:
                row.judged_human = share.share
                row.judgements = share.answers
                row.intervals["judged_human"] = share.interval

    def markdown(self) -> str:
        lines = [
            "| source | shown as | judged human | Wilson 95% | answers |",
            "|---|---|---|---|---|",
        ]
        for s in self.sources:
            low, high = s.interval
            lines.append(
                f"| {s.source} | {s.truth} | {s.share:.3f} | [{low:.3f}, {high:.3f}] | "
                f"{s.answers} |"
            )
        lines += [
            "",
            "| judge | answers | accuracy | d' | human clips said human | agent clips said human |",
            "|---|---|---|---|---|---|",
        ]
        for j in self.judges:
            lines.append(
                f"| {j.judge} | {j.answers} | {j.accuracy:.3f} | {j.d_prime:.3f} | "
                f"{j.said_human_of_human}/{j.human_clips} | "
                f"{j.said_human_of_agent}/{j.agent_clips} |"
            )
        note = (
            'Judged human: the share of a source\'s clips answered "human", with its Wilson '
            "score 95% interval. d' = z(H) - z(F): H the share of human clips answered human, F "
            "the share of agent clips answered human, with the log-linear correction (+0.5 per "
            "count, +1 per total); 0 is chance."
        )
        text = "\n".join(lines) + "\n\n" + note + "\n"
        if self.matched:
            text += "\n" + self._matched_markdown()
        return text

    def _matched_markdown(self) -> str:
        lines = [
            'Matched (the same starts; docs/takeover.md "Matched judging"):',
            "",
            "| agent source | starts | answers | matched accuracy | 95% by start | "
            "person's clips said human | agent's clips said human |",
            "|---|---|---|---|---|---|---|",
        ]
        for m in self.matched:
            low, high = m.interval
            lines.append(
                f"| {m.source} | {len(m.per_start)} | {m.answers} | {m.accuracy:.3f} | "
                f"[{low:.3f}, {high:.3f}] | {m.person_said_human}/{m.person_answers} | "
                f"{m.agent_said_human}/{m.agent_answers} |"
            )
        note = (
            "Matched accuracy: the answers on an agent's continuations and on the person's own "
            "clips from the same starts, the accuracy of each start averaged over the starts "
            "(every start weighs the same), with a normal 95% interval over starts; 0.5 is "
            "chance."
        )
        return "\n".join(lines) + "\n\n" + note + "\n"

    def csv_text(self) -> str:
        """``judgements.csv``: one row per source and one per judge (and, for a matched study,
        one per agent source: its clips' share judged human with its Wilson interval, its
        matched accuracy, and that accuracy's starts and interval by start)."""
        buf = io.StringIO(newline="")
        w = csv.writer(buf)
        more = ["starts", "accuracy_low", "accuracy_high"] if self.matched else []
        blank = [""] * len(more)
        w.writerow(["kind", "name", "shown_as", "answers", "judged_human", "low", "high",
                    "accuracy", "d_prime", *more])  # fmt: skip
        for s in self.sources:
            low, high = s.interval
            w.writerow(["source", s.source, s.truth, s.answers, f"{s.share:.6g}",
                        f"{low:.6g}", f"{high:.6g}", "", "", *blank])  # fmt: skip
        for j in self.judges:
            w.writerow(["judge", j.judge, "", j.answers, "", "", "",
                        f"{j.accuracy:.6g}", f"{j.d_prime:.6g}", *blank])  # fmt: skip
        for m in self.matched:
            share = SourceShare(m.source, "agent", m.agent_said_human, m.agent_answers)
            low, high = share.interval
            a_low, a_high = m.interval
            w.writerow(["matched", m.source, "agent", m.answers, f"{share.share:.6g}",
                        f"{low:.6g}", f"{high:.6g}", f"{m.accuracy:.6g}", "",
                        len(m.per_start), f"{a_low:.6g}", f"{a_high:.6g}"])  # fmt: skip
        return buf.getvalue()

    def write(self, out: Path) -> list[Path]:
        """``judgements.md`` (both tables) and ``judgements.csv`` (per source and per judge),
        each written atomically (:mod:`collector.outputs`). If either cannot be written (a full
        disk), neither is left, nor a folder made for them."""
        created = not out.exists()
        writable_folder(out)
        files = {out / "judgements.md": self.markdown(), out / "judgements.csv": self.csv_text()}
        existed = {path for path in files if path.exists()}
        written: list[Path] = []
        try:
            for path, text in files.items():
                write_text(path, text)
                written.append(path)
        except InvadersError:
            for path in written:
                if path not in existed:
                    path.unlink(missing_ok=True)
            if created:
                with contextlib.suppress(OSError):
                    out.rmdir()
            raise
        return written


def read_judgements(paths: Sequence[str | Path]) -> JudgementReport:
    """The answers of every answers file in ``paths`` (each validated as it is read), as one
    study; a folder stands for every ``judgements.jsonl`` below it (the --out folders of several
    study servers)."""
    answers = []
    for p in paths:
        if not Path(p).is_dir():
            answers += read_answers(p).answers()
            continue
        found = sorted(Path(p).rglob("judgements.jsonl"))
        if not found:
            raise InvadersError(f"{p} holds no answers file (judgements.jsonl)")
        for f in found:
            answers += read_answers(f).answers()
    if not answers:
        raise InvadersError(f"{', '.join(map(str, paths))} hold no answers yet")
    return JudgementReport(answers)
