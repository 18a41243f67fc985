"""``invaders identify train|predict``: who played this, and the report of how well a trained
identifier tells players apart (NOT from the thesis; issue 21). The model is
:mod:`models.identify`.

The report (``RUN/report.json``, ``RUN/report.md``, ``RUN/confusion.png``) scores the last
weights on the held-out clips: every non-overlapping full clip of each held-out episode (see
:func:`models.data.held_out_by_player`). Accuracies have 95% cluster-bootstrap intervals over
held-out episodes (clips of one episode are not independent), the episodes redrawn
with replacement. Top-1 is given closed-set (the top answer, as if every clip were one of the
players') and open-set (a clip called ``unknown`` counts as wrong); ``unknown_rate`` is the
share of held-out clips called unknown. The open-set threshold is calibrated on these same
held-out clips (one number, their 95th percentile of novelty), so the held-out unknown rate is
about 5% by construction; a new cohort's clips (``benchmarks/bench_identify.py --cross``) are
the honest test.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from analysis.statistics import CONFIDENCE, percentile_interval
from collector.errors import InvadersError
from collector.outputs import atomic_write, write_json, write_text
from collector.text import PLAYER_NAME_RULE, is_player_name, plural
from models.data import RecordingDataset
from models.identify import UNKNOWN, Identifier, load_identifier

RESAMPLES = 1000


@dataclass
class ClipVerdicts:
    """The identifier's answers on a set of clips, each of a known player."""

    truth: np.ndarray  # int (clips,): index of the clip's player
    probs: np.ndarray  # float (clips, players)
    episode: np.ndarray  # int (clips,): the clip's episode (a cluster of the bootstrap)
    named: np.ndarray  # int (clips,): the open-set answer (-1: unknown)

    def ranks(self) -> np.ndarray:
        """Rank of the true player among the answers (0: the top answer)."""
        own = self.probs[np.arange(len(self.truth)), self.truth][:, None]
        return (self.probs > own).sum(axis=1)


def held_out_verdicts(identifier: Identifier, data: RecordingDataset) -> ClipVerdicts:
    """The identifier's answers on the held-out clips of ``data.val``'s episodes of its
    players (non-overlapping clips; see :func:`models.identify.clip_ends`)."""
    index = {p: k for k, p in enumerate(identifier.players)}
    player_of = dict(zip(map(id, data.all.episodes), data.episode_players, strict=True))
    truth, probs, episode, named = [], [], [], []
    for i, ep in enumerate(data.val.episodes):
        player = player_of[id(ep)]
        if player not in index:
            continue
        p, answer = identifier.episode_answers(ep)
        truth.append(np.full(len(p), index[player]))
        probs.append(p)
        episode.append(np.full(len(p), i))
        named.append(answer)
    if not any(len(t) for t in truth):
        raise InvadersError(
            "no held-out episode of the identifier's players is long enough to score it on; "
            "record more episodes (each player needs two to hold one out)"
        )
    return ClipVerdicts(*map(np.concatenate, (truth, probs, episode, named)))


def accuracy_interval(hits: np.ndarray, episode: np.ndarray, seed: int = 0) -> tuple[float, float]:
    """95% percentile interval of the share of ``hits`` under a cluster bootstrap over
    episodes: the held-out episodes redrawn with replacement, each with all its clips."""
    rng = np.random.default_rng([seed, 21])
    episodes, inverse = np.unique(episode, return_inverse=True)
    hit_sum = np.bincount(inverse, weights=hits.astype(np.float64))
    count = np.bincount(inverse).astype(np.float64)
    drawn = rng.integers(0, len(episodes), size=(RESAMPLES, len(episodes)))
    return percentile_interval(hit_sum[drawn].sum(1) / count[drawn].sum(1), CONFIDENCE)


def write_report(run: Path, identifier: Identifier, data: RecordingDataset) -> dict:
    """``report.json``, ``report.md`` and ``confusion.png`` of the identifier in ``run``, on
    the held-out clips of ``data``; returns the report."""
    verdicts = held_out_verdicts(identifier, data)
    ranks = verdicts.ranks()
    players = identifier.players
    n = len(players)
    top1, top3 = ranks == 0, ranks < 3
    open_top1, unknown = verdicts.named == verdicts.truth, verdicts.named < 0
    open_set = identifier.open_set
    confusion = np.zeros((n, n), dtype=np.int64)
    np.add.at(confusion, (verdicts.truth, verdicts.probs.argmax(axis=1)), 1)
    per_player = {}
    for k, p in enumerate(players):
        mine = verdicts.truth == k
        per_player[p] = {
            "clips": int(mine.sum()),
            "episodes": len(np.unique(verdicts.episode[mine])),
            "top1_accuracy": float(top1[mine].mean()) if mine.any() else None,
            "unknown_rate": float(unknown[mine].mean()) if mine.any() and open_set else None,
        }
    report = {
        "top1_accuracy": float(top1.mean()),
        "top1_interval": list(accuracy_interval(top1, verdicts.episode)),
        "top3_accuracy": float(top3.mean()),
        "top3_interval": list(accuracy_interval(top3, verdicts.episode)),
        "open_set": open_set is not None,
        "open_set_threshold": open_set.threshold if open_set else None,
        "open_set_keep": open_set.keep if open_set else None,
        "open_top1_accuracy": float(open_top1.mean()) if open_set else None,
        "open_top1_interval": (
            list(accuracy_interval(open_top1, verdicts.episode)) if open_set else None
        ),
        "unknown_rate": float(unknown.mean()) if open_set else None,
        "chance": 1.0 / n,
        "players": n,
        "player_names": players,
        "clips": len(verdicts.truth),
        "episodes": len(np.unique(verdicts.episode)),
        "clip_steps": identifier.clip_steps,
        "clip_seconds": identifier.clip_steps * identifier.env_config.frame_skip / 60.0,
        "held_out_mean_log_probability": float(
            np.log(np.maximum(verdicts.probs[np.arange(len(ranks)), verdicts.truth], 1e-300)).mean()
        ),
        "per_player": per_player,
        "confusion": confusion.tolist(),
        "note": "held-out clips only: the non-overlapping clips of each held-out episode (an "
        "episode shorter than one clip is one clip); intervals: 95% percentile cluster "
        "bootstrap over held-out episodes; open set: a clip is unknown when its novelty for "
        "the top player is above the threshold, the 95th percentile of the held-out clips' "
        "novelty for their own player (calibrated on these clips, so about 5% of them are "
        "unknown by construction)",
    }
    write_json(run / "report.json", report)
    _confusion_png(run / "confusion.png", confusion, players)
    write_text(run / "report.md", _markdown(report))
    return report


def _confusion_png(path: Path, confusion: np.ndarray, players: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = confusion / np.maximum(confusion.sum(axis=1, keepdims=True), 1)
    size = 2.5 + 0.45 * len(players)
    fig, ax = plt.subplots(figsize=(size, size * 0.9))
    im = ax.imshow(rows, cmap="Blues", vmin=0, vmax=1)
    ax.set_xticks(range(len(players)), players, rotation=90)
    ax.set_yticks(range(len(players)), players)
    ax.set_xlabel("predicted player")
    ax.set_ylabel("true player (held-out clips)")
    for i in range(len(players)):
        for j in range(len(players)):
            if confusion[i, j]:
                colour = "white" if rows[i, j] > 0.5 else "black"
                ax.text(j, i, str(confusion[i, j]), ha="center", va="center", color=colour)
    fig.colorbar(im, ax=ax, label="share of the true player's clips")
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    plt.close(fig)


def _markdown(r: dict) -> str:
    lo1, hi1 = r["top1_interval"]
    lo3, hi3 = r["top3_interval"]
    lines = [
        "# Player identification: held-out clips",
        "",
        f"{r['players']} players; {r['clips']} held-out clips of {r['clip_seconds']:g} s "
        f"({r['clip_steps']} agent steps) from {r['episodes']} held-out episodes.",
        "",
        "| measure | value | 95% interval |",
        "|---|---|---|",
        f"| top-1 accuracy | {r['top1_accuracy']:.3f} | [{lo1:.3f}, {hi1:.3f}] |",
        f"| top-3 accuracy | {r['top3_accuracy']:.3f} | [{lo3:.3f}, {hi3:.3f}] |",
        *_open_set_lines(r),
        f"| chance (1 / players) | {r['chance']:.3f} | |",
        f"| mean ln p(true player) | {r['held_out_mean_log_probability']:.3f} | |",
        "",
        "| player | held-out episodes | clips | top-1 | unknown |",
        "|---|---|---|---|---|",
    ]
    for p, v in r["per_player"].items():
        acc = "" if v["top1_accuracy"] is None else f"{v['top1_accuracy']:.2f}"
        unknown = "" if v["unknown_rate"] is None else f"{v['unknown_rate']:.2f}"
        lines.append(f"| {p} | {v['episodes']} | {v['clips']} | {acc} | {unknown} |")
    lines += [
        "",
        "![confusion matrix](confusion.png)",
        "",
        "Rows: the true player; columns: the identifier's top answer; counts of held-out "
        "clips. " + r["note"] + ".",
        "",
    ]
    return "\n".join(lines)


def _open_set_lines(r: dict) -> list[str]:
    if not r["open_set"]:
        return ["| open set | none: closed-set identifier | |"]
    lo, hi = r["open_top1_interval"]
    return [
        f"| open-set top-1 (unknown counts wrong) | {r['open_top1_accuracy']:.3f} | "
        f"[{lo:.3f}, {hi:.3f}] |",
        f"| called unknown | {r['unknown_rate']:.3f} | |",
        f"| open-set threshold (novelty, held-out {r['open_set_keep']:.0%} quantile) | "
        f"{r['open_set_threshold']:.3f} | |",
    ]


# -- the commands --------------------------------------------------------------------------------
def check_train_flags(args: argparse.Namespace) -> None:
    """What ``identify train`` can tell of its flags alone, checked before it reads any
    recording (the config's ranges, --clip-seconds at most an episode, are checked with the
    config, also before)."""
    if args.val_fraction is not None and args.val_fraction == 0:
        raise InvadersError(
            "identify train needs a --val-fraction above 0: its report scores the identifier "
            "on held-out episodes"
        )
    for flag, names in (("--player", args.player), ("--exclude-player", args.exclude_player)):
        for name in names or ():
            if not is_player_name(name):
                raise InvadersError(
                    f"{flag} {name[:80]!r} is not a player name: a player name is "
                    f"{PLAYER_NAME_RULE}"
                )
    if args.player is not None and len(set(args.player)) < 2:
        raise InvadersError(
            f"identify train tells players apart, so --player must name at least two, not "
            f"only {args.player[0]}"
        )


def cmd_identify_train(args: argparse.Namespace) -> int:
    from models import identify
    from models.common import RunDir, resolve_device
    from models.loop import Interrupted
    from models.training import build_config, load_dataset, report_interrupted

    args.algorithm = identify.KIND
    args.split_by_player = True
    check_train_flags(args)
    device = resolve_device(args.device)
    run = RunDir(args.out, resume=args.resume, overwrite=args.overwrite)
    try:
        cfg = build_config(args, run, identify.KIND)
        data, described = load_dataset(args, run)
        if not args.resume:
            run.start()
            write_json(run.data_path, described)
        try:
            record = {"device": str(device)}
            done = identify.train(cfg, data, run, device, resume=args.resume, record=record)
        except Interrupted as stop:
            return report_interrupted(stop, run, f"identify train --out {args.out}")
    except (InvadersError, KeyboardInterrupt, OSError):
        run.remove_if_unstarted()
        raise
    report = write_report(run.path, load_identifier(run.path, device), data)
    lo, hi = report["top1_interval"]
    open_set = ""
    if report["open_set"]:
        open_set = (
            f"; open-set top-1 {report['open_top1_accuracy']:.3f}, "
            f"{report['unknown_rate']:.3f} called unknown (threshold "
            f"{report['open_set_threshold']:.3f})"
        )
    print(
        f"done: {plural(done, 'update')}; held-out top-1 {report['top1_accuracy']:.3f} "
        f"[{lo:.3f}, {hi:.3f}] over {plural(report['clips'], 'clip')} of "
        f"{plural(report['players'], 'player')} (chance {report['chance']:.3f}){open_set}; "
        f"{run.path / 'report.md'}"
    )
    return 0


@dataclass
class EpisodeAnswer:
    file: str
    episode: int
    clips: int
    ranked: list[tuple[str, float]]  # every player with its probability, best first
    clip_answers: list[str]  # each clip's open-set answer: a player or "unknown"
    seen: bool | None  # a training episode of the identifier (None: its checkpoint does not say)

    @property
    def player(self) -> str:
        """The episode's answer: ``unknown`` when at least half its clips are, else the player
        of the highest mean probability (a closed-set identifier: always that player)."""
        unknown = self.clip_answers.count(UNKNOWN)
        return UNKNOWN if 2 * unknown >= len(self.clip_answers) else self.ranked[0][0]

    def to_json(self) -> dict:
        best, p = self.ranked[0]
        return {
            "file": self.file,
            "episode": self.episode,
            "clips": self.clips,
            "player": self.player,
            "closest": best,
            "probability": p,
            "unknown_clips": self.clip_answers.count(UNKNOWN),
            "clip_answers": self.clip_answers,
            "seen": self.seen,
            "top3": [{"player": q, "probability": v} for q, v in self.ranked[:3]],
        }


def identify_files(identifier: Identifier, files: list[str]) -> list[EpisodeAnswer]:
    """Who played each episode of ``files``: each clip's open-set answer (a player or
    ``unknown``; see :class:`models.identify.OpenSet`), and the mean of its clips'
    probabilities (an episode shorter than one clip is one clip of its length; one shorter
    than 16 steps is skipped); ``seen`` for an episode the identifier was trained on. A file
    of another environment than the identifier's is refused."""
    answers = []
    for f in files:
        # the agent views go to the shared cache, as training's do: a second look is instant
        data = RecordingDataset(f, val_fraction=0.0)
        if data.env_config != identifier.env_config:
            raise InvadersError(
                f"{f} was recorded in another environment than the identifier "
                f"{identifier.path} was trained in; it can only name players of its own"
            )
        sha_of = {str(d["path"]): str(d["sha256"]) for d in data.files}
        for ep in data.all.episodes:
            probs, named = identifier.episode_answers(ep)
            if not len(probs):
                continue
            mean = probs.mean(axis=0)
            order = np.argsort(-mean, kind="stable")
            ranked = [(identifier.players[k], float(mean[k])) for k in order]
            clip_answers = [UNKNOWN if k < 0 else identifier.players[k] for k in named]
            seen = identifier.was_trained_on((sha_of[str(ep.path)], ep.index))
            answers.append(
                EpisodeAnswer(str(ep.path), ep.index, len(probs), ranked, clip_answers, seen)
            )
    return answers


def closed_set_note(identifier: Identifier) -> str | None:
    """What ``predict`` says of an identifier trained before the open set (issue 31)."""
    if identifier.open_set is not None:
        return None
    return (
        f"note: {identifier.path} is a closed-set identifier (trained before 'unknown' "
        "existed, or without held-out clips): it names one of its players for every clip; "
        "train it again for 'unknown'"
    )


def cmd_identify_predict(args: argparse.Namespace) -> int:
    from models.common import resolve_device

    identifier = load_identifier(args.run, resolve_device(args.device))
    answers = identify_files(identifier, args.files)
    if not answers:
        raise InvadersError("these files hold no episode long enough to identify (16 steps)")
    note = closed_set_note(identifier)
    if note:
        print(note, file=sys.stderr)
    if args.json:
        print(json.dumps([a.to_json() for a in answers], indent=1))
        return 0
    for a in answers:
        seen = "\tseen" if a.seen else ""
        if getattr(args, "clips", False):
            for k, answer in enumerate(a.clip_answers):
                print(f"{a.file}\tepisode {a.episode}\tclip {k}\t{answer}{seen}")
            continue
        p, top = a.ranked[0][1], a.ranked[:3]
        shown = ", ".join(f"{q} {v:.2f}" for q, v in top)
        unknown = a.clip_answers.count(UNKNOWN)
        clips = f"{plural(a.clips, 'clip')}, {unknown} unknown"
        print(
            f"{a.file}\tepisode {a.episode}\t{a.player}\t{p:.3f}\ttop 3: {shown}\t({clips}){seen}"
        )
    return 0
