"""``invaders evaluate --per-player``: an imitator of each person, against that person (NOT from
the thesis; issue 21).

Each ``--per-player`` run is a bc or gail run trained on one player's episodes (``train
--player P --val-per-player``), pixels or objects, or an a2c run trained with ``--kl-to`` such
a bc run (KL-regularised A2C reads no recordings: its player and its split are its ``--kl-to``
run's, which its ``config.json`` names by path and sha256; :func:`data_run`). For each, the
player's **held-out episodes** are its **unseen** episodes where it has any: its episodes in
``--data`` that no run of the evaluation (the imitator, the ``--agent`` runs, any run they
started from or learned toward, the identifier) trained on or chose its weights on (none of
their ``data.json`` train or validation splits holds them; the runs were trained on part of
the recordings, e.g. ``benchmarks/per_player_imitators.py --scoring-sessions``), so scoring,
selection and training episodes are apart. Else (every run trained on all of ``--data``) they
are the imitator run's validation episodes that no ``--agent`` run (the pooled imitators)
trained on, nor any run that it or they started from or learned toward (``--init-from``,
``--kl-to``; :func:`trained_on`); with ``--val-per-player`` on all of them, they are the same
episodes (:func:`models.data.held_out_by_player`). A run chose its best weights on its
validation episodes (BC's early stopping), so the likelihood there is mildly optimistic for
every row alike; ``held_out_kind`` in ``per_player.csv`` says which. Each player gets a table
(``players/<P>/table.md``: the thesis's statistics of the imitator's and each pooled run's
rollouts against the player's held-out episodes), and ``per_player.md`` / ``per_player.csv``
put the players side by side.

Every row but the player's own gets the classifier two-sample test of
:func:`analysis.rows.row_c2st` (each side grouped by episode: a player's held-out episodes
are one player's; a test that cannot run, e.g. one held-out episode, is left empty and says
why) and, with ``--bootstrap N``, the permutation p-values of every evaluate row.

**The attribution test** (``--identifier``): an ``identify train`` run names the player of
every non-overlapping 15-second clip, or calls it ``unknown`` (its open set; an unknown clip is
no player's). For each player: the share of its own held-out clips attributed to it (how well
the identifier knows the person; only clips of episodes the identifier did not train on), the
share of its imitator's rollout clips attributed to it, the share of each pooled run's clips
attributed to it, and the share of the uniform policy's clips (the **floor**: what play with
no style at all gets; the uniform rollouts are played for it when ``--agent uniform`` is not
given). An imitator **passes** (:func:`attribution_passes`) when its share is above 0, at
least half the player's own and at least twice the floor; undecided where the player's own
clips are none of them named as the player.
"""

from __future__ import annotations

import contextlib
import math
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from analysis import statistics as st
from analysis.evaluate import check_results_folder, open_results
from analysis.plan import EvaluationPlan
from analysis.rollout import safe_name
from analysis.rows import RowRunner, Sample, make_row, seen_by
from analysis.table import Row, write_table
from collector.env_pool import EnvWorkers
from collector.errors import InvadersError
from collector.outputs import write_csv, write_text
from collector.recording import Recording
from models.checkpoint import checkpoint_file, read_data_json, read_run_config
from models.common import file_sha256
from models.data import RecordingDataset, Split
from models.identify import Identifier, load_identifier
from models.policy import (
    AgentSpec,
    CheckpointRef,
    UniformSpec,
    agent_spec,
    build,
    require_env,
    trained_episodes,
)

Key = tuple[str, int]  # (file sha256, episode index)


def _folder(run: str | Path) -> Path:
    folder = Path(run)
    return folder.parent if folder.name == "checkpoint.pt" else folder


def _data_json(run: str | Path) -> tuple[dict, Path]:
    """A run's ``data.json``, checked, and its path."""
    folder = _folder(run)
    path = folder / "data.json"
    if not path.is_file():
        raise InvadersError(f"{folder} has no data.json: it is not a run trained on recordings")
    return read_data_json(path), path


def _config(run: str | Path) -> tuple[dict, dict]:
    """A run's checked ``config.json`` and its settings (``{}`` for either where it has none)."""
    path = _folder(run) / "config.json"
    saved = read_run_config(path) if path.is_file() else {}
    settings = saved.get("config")
    return saved, settings if isinstance(settings, dict) else {}


def data_run(run: str | Path) -> Path:
    """The run folder whose ``data.json`` says which recordings a per-player run learned
    from: its own, or for an A2C run (which reads no recordings) its ``--kl-to`` bc run's, the
    one its ``config.json`` names by path and sha256 (checked: a changed or missing one is
    refused, since the player it imitates would then be unknown)."""
    folder = _folder(run)
    if (folder / "data.json").is_file():
        return folder
    saved, settings = _config(folder)
    kl_to = settings.get("kl_to") if saved.get("kind") == "a2c" else None
    if not isinstance(kl_to, str):
        raise InvadersError(
            f"{folder} has no data.json and no --kl-to run, so it imitates no one player: a "
            "--per-player run is a bc or gail run trained with --player P, or an a2c run "
            "trained with --kl-to a per-player bc run"
        )
    recorded = saved.get("kl_to_sha256")
    reference = _folder(kl_to)
    try:
        CheckpointRef(str(checkpoint_file(reference).resolve()), str(recorded)).checked()
    except InvadersError:
        raise InvadersError(
            f"{folder}'s --kl-to run {reference} is missing or has changed since {folder.name} "
            "was trained (its checkpoint's sha256 differs from config.json's), so the player "
            "it imitates is unknown"
        ) from None
    if not (reference / "data.json").is_file():
        raise InvadersError(f"{folder}'s --kl-to run {reference} has no data.json")
    return reference


def split_episodes(run: str | Path, part: str) -> set[Key]:
    """The ``part`` (``train`` or ``val``) episodes of a run's ``data.json`` split."""
    saved, path = _data_json(run)
    sha = {f["path"]: f["sha256"] for f in saved["files"]}
    split = saved.get("split")
    entries = split.get(part) if isinstance(split, dict) else None
    if not isinstance(entries, list):
        raise InvadersError(f"{path} is damaged: it has no '{part}' split")
    out = set()
    for e in entries:
        if not (
            isinstance(e, dict)
            and e.get("path") in sha
            and type(e.get("episode")) is int
            and e["episode"] >= 0
        ):
            raise InvadersError(f"{path} is damaged: an entry of its '{part}' split is unreadable")
        out.add((sha[e["path"]], e["episode"]))
    return out


def player_of_run(run: str | Path) -> str:
    """The one player a per-player run was trained on: its data.json's files, or for an A2C
    run those of its ``--kl-to`` bc run (:func:`data_run`)."""
    source = data_run(run)
    saved, path = _data_json(source)
    players = sorted({str(f.get("player")) for f in saved["files"]})
    if len(players) != 1:
        through = "" if source == _folder(run) else f" (the --kl-to run of {_folder(run)})"
        raise InvadersError(
            f"{path.parent}{through} was trained on {len(players)} players "
            f"({', '.join(players)}); a --per-player run is trained on one (train --player P)"
        )
    return players[0]


def trained_on(run: str | Path, parts: tuple[str, ...] = ("train",)) -> set[Key]:
    """The training episodes of a run and of every run it started from or learned toward
    (``--init-from``, ``--kl-to``, and theirs in turn): none of them is held out. ``parts``
    ``("train", "val")``: also the episodes each chose its weights on (every episode it saw)."""
    out: set[Key] = set()
    todo, visited = [_folder(run)], set()
    while todo:
        folder = todo.pop()
        if folder.resolve() in visited:
            continue
        if not folder.is_dir():
            raise InvadersError(
                f"{_folder(run)} started from or learned toward {folder}, which is gone: the "
                "episodes it trained on, which cannot be held out, are unknown"
            )
        visited.add(folder.resolve())
        if (folder / "data.json").is_file():
            for part in parts:
                out |= split_episodes(folder, part)
        _, settings = _config(folder)
        todo += [
            _folder(settings[k]) for k in ("init_from", "kl_to") if isinstance(settings.get(k), str)
        ]
    return out


def held_out_keys(mine: list[Key], seen: set[Key], validation: set[Key]) -> tuple[set[Key], str]:
    """A player's held-out episodes among its episodes ``mine``, and which kind they are:
    ``"unseen"``, those outside ``seen`` (every episode a run of the evaluation or the
    identifier trained or chose its weights on), where there are any; else ``"validation"``,
    those in ``validation`` (the imitator's validation episodes that no run trained on)."""
    unseen = {k for k in mine if k not in seen}
    if unseen:
        return unseen, "unseen"
    return {k for k in mine if k in validation}, "validation"


@dataclass
class PlayerResult:
    """One player's comparison: its imitator and the pooled rows on its held-out episodes."""

    player: str
    imitator: str
    held_out: int  # episodes
    rows: list[Row]  # the player's held-out episodes (reference), the imitator, the pooled runs
    attributed: dict[str, float | None] = field(default_factory=dict)  # row name -> share
    attributed_clips: dict[str, int] = field(default_factory=dict)
    own_attributed: float | None = None  # the player's own held-out clips
    own_clips: int = 0
    floor: float | None = None  # the uniform policy's clips attributed to the player
    #: "unseen": episodes no run nor the identifier trained or chose weights on; "validation":
    #: the imitator's validation episodes (no pooled run trained on them)
    held_out_kind: str = "validation"

    @property
    def passes(self) -> bool | None:
        """The attribution test of the imitator (None: no identifier, or no clips to judge)."""
        if not self.attributed:
            return None
        return attribution_passes(self.attributed[self.imitator], self.own_attributed, self.floor)


def attribution_passes(
    imitator: float | None, own: float | None, floor: float | None
) -> bool | None:
    """Whether an imitator's clips are attributed to its player often enough: a share above 0,
    at least half the player's own held-out clips' share (``own``) and at least twice the
    uniform policy's (``floor``). None where a share is missing (no clips), or where none of
    the player's own clips is attributed to them (``own`` 0: an identifier that does not know
    the person from their own play cannot say an imitator plays like them; "half of 0" would
    pass any imitator with one clip named)."""
    if imitator is None or own is None or floor is None or own == 0:
        return None
    return imitator > 0 and imitator >= own / 2 and imitator >= 2 * floor


def attributed_share(identifier: Identifier, episodes, player: str) -> tuple[float | None, int]:
    """Share of the episodes' clips that the identifier names ``player`` (an ``unknown`` clip
    is no player's), and the clip count."""
    k = identifier.players.index(player)
    named = np.concatenate(
        [np.zeros(0, np.int64), *(identifier.episode_answers(e)[1] for e in episodes)]
    )
    if not len(named):
        return None, 0
    return float(np.mean(named == k)), len(named)


def _held_out_view(data: RecordingDataset, reader, positions: list[int]) -> Split:
    """A player's held-out episodes (``positions`` in ``data.all``) as ``reader`` reads them:
    the pixels view, or the objects view for a run trained on objects."""
    episodes = seen_by(data, reader).episodes
    return Split([episodes[k] for k in positions])


def _summaries(episodes) -> list[st.EpisodeSummary]:
    out = []
    for e in episodes:
        with Recording(e.path) as rec:
            out.append(st.summarise(rec.episode(e.index)))
    return out


def run_per_player(
    plan: EvaluationPlan,
    out: str | Path,
    *,
    device: torch.device | None = None,
    overwrite: bool = False,
    resume: bool = False,
    workers: int = 1,
) -> list[PlayerResult]:
    """Write ``per_player.md``, ``per_player.csv``, ``players/<P>/table.*`` and ``rollouts/``
    under ``out`` (see the module docstring). ``resume`` reads back complete rollouts."""
    device = device or torch.device("cpu")
    out = Path(out)
    check_results_folder(out, resume=resume, overwrite=overwrite)
    data = RecordingDataset(plan.data, val_fraction=0.0, sources=plan.sources, progress=True)
    config = data.env_config
    sha_of = {str(f["path"]): str(f["sha256"]) for f in data.files}
    player_of = dict(zip(map(id, data.all.episodes), data.episode_players, strict=True))

    position = {id(e): k for k, e in enumerate(data.all.episodes)}

    def key(e) -> Key:
        return (sha_of[str(e.path)], e.index)

    cache: dict = {}
    pooled = [agent_spec(a, config) for a in plan.agents]
    pooled_policies = [build(s, device, cache) for s in pooled]
    pooled_runs = [s.policy.path for s in pooled if isinstance(s, AgentSpec)]
    pooled_train = set().union(*(trained_on(r) for r in pooled_runs))
    # every episode a pooled row or the identifier trained on or chose its weights (or its
    # open-set threshold) on: a player's episodes outside these and its imitator's are unseen
    pooled_seen = set().union(*(trained_on(r, ("train", "val")) for r in pooled_runs))
    if plan.identifier and (_folder(plan.identifier) / "data.json").is_file():
        pooled_seen |= split_episodes(plan.identifier, "train") | split_episodes(
            plan.identifier, "val"
        )
    imitators = []
    for run in plan.per_player:
        spec = AgentSpec(CheckpointRef.of(run))
        player = player_of_run(spec.policy.path)
        if any(p == player for p, *_ in imitators):
            raise InvadersError(f"two --per-player runs are imitators of {player}; give one")
        mine = [e for e in data.all.episodes if player_of[id(e)] == player]
        if not mine:
            raise InvadersError(f"{run} imitates {player}, who has no episode in --data")
        seen = pooled_seen | trained_on(spec.policy.path, ("train", "val"))
        validation = split_episodes(data_run(spec.policy.path), "val")
        validation -= pooled_train | trained_on(spec.policy.path)
        chosen, kind = held_out_keys([key(e) for e in mine], seen, validation)
        held_out = [e for e in mine if key(e) in chosen]
        if not held_out:
            raise InvadersError(
                f"{player} has no held-out episode: none of {run}'s validation episodes is "
                "outside every --agent run's training split; train them all with "
                "--val-per-player"
            )
        imitators.append((player, spec, held_out, kind))
    for spec in [*(s for _, s, *_ in imitators), *pooled]:
        require_env(spec.name, build(spec, device, cache).env_config, config)
    names = [s.name for _, s, *_ in imitators] + [s.name for s in pooled]
    repeated = next((n for i, n in enumerate(names) if n in names[:i]), None)
    if repeated:
        raise InvadersError(f"two runs are both called {repeated}; give them folders of own names")
    identifier = None
    if plan.identifier:
        identifier = load_identifier(plan.identifier, device)
        if identifier.env_config != config:
            raise InvadersError(
                f"the identifier {plan.identifier} was trained in another environment than "
                "the recordings'"
            )
        unknown = sorted({p for p, *_ in imitators} - set(identifier.players))
        if unknown:
            raise InvadersError(
                f"the identifier {plan.identifier} does not know {', '.join(unknown)}; train it "
                "on recordings of every imitated player"
            )
    hashes = {
        **{str(Path(f["path"]).resolve()): f["sha256"] for f in data.files},
        **{s.policy.path: s.policy.sha256 for _, s, *_ in imitators},
        **{r.path: r.sha256 for s in pooled for r in s.checkpoints},
    }
    if plan.identifier:
        ident_ckpt = Path(identifier.path)
        hashes[str(ident_ckpt.resolve())] = file_sha256(ident_ckpt)
    open_results(out, plan, hashes, resume=resume)

    # every row's rollouts, played once (a pooled row serves every player); the uniform
    # policy's also for the attribution floor, played for it alone where no row is uniform
    specs = [s for _, s, *_ in imitators] + pooled
    floor_spec = next((s for s in pooled if isinstance(s, UniformSpec)), None)
    if identifier is not None and floor_spec is None:
        floor_spec = UniformSpec(config)
        specs.append(floor_spec)
    episodes_of: dict[str, Split] = {}
    with contextlib.ExitStack() as stack:
        # the rollouts' agent views, for the attribution test: built once, removed at the end
        steps_cache = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="invaders-pp-")))
        pool = stack.enter_context(EnvWorkers(workers)) if workers > 1 else None
        # evaluate's row runner: each row played once, taking its c2st clips as it plays
        runner = RowRunner(
            plan, None, out, resume=resume, overwrite=overwrite, pool=pool, device=device,
            cache=cache,
        )  # fmt: skip
        rollout_of = {}  # row name -> its Played rollout
        for k, spec in enumerate(specs):
            runner.submit(spec)
            if spec.name in runner.jobs:  # else complete on disk, read back
                print(f"[{k + 1}/{len(specs)}] playing {spec.name}", file=sys.stderr, flush=True)
            rollout_of[spec.name] = runner.play(spec.name)
            if identifier is not None:  # the identifier reads frames: the rollout's agent view
                folder = rollout_of[spec.name].folder
                rows_data = RecordingDataset(folder, val_fraction=0.0, cache_dir=steps_cache)
                episodes_of[spec.name] = rows_data.all

        identifier_train: set[Key] = set()
        if identifier is not None:
            # an identifier trained before issue 31 does not say: its run's data.json does
            identifier_train = set(identifier.trained or split_episodes(plan.identifier, "train"))
        results = []
        for player, spec, held_out, kind in imitators:
            human = _summaries(held_out)
            positions = [position[id(e)] for e in held_out]
            sample = Sample(
                human, lambda reader, at=positions: _held_out_view(data, reader, at),
                [player] * len(held_out), f"{player}'s held-out episodes",
            )  # fmt: skip
            rows = [make_row(f"{player} held-out", None, human, human, None, None, source=player)]
            for number, (row_spec, policy) in enumerate(
                [(spec, build(spec, device, cache)), *zip(pooled, pooled_policies, strict=True)], 1
            ):
                # as evaluate's column: validation episodes count (a run chose its weights there)
                seen = trained_episodes(row_spec)
                in_sample = None if seen is None else any(key(e) in seen for e in held_out)
                row = runner.candidate(
                    rollout_of[row_spec.name], policy, None, None, in_sample, sample=sample,
                    number=number, label=f"{player}/{row_spec.name}",
                )  # fmt: skip
                rows.append(row)
            result = PlayerResult(player, spec.name, len(held_out), rows, held_out_kind=kind)
            if identifier is not None:
                own = [e for e in held_out if key(e) not in identifier_train]
                result.own_attributed, result.own_clips = attributed_share(identifier, own, player)
                for row_spec in [spec, *pooled]:
                    played = episodes_of[row_spec.name].episodes
                    share, clips = attributed_share(identifier, played, player)
                    result.attributed[row_spec.name] = share
                    result.attributed_clips[row_spec.name] = clips
                uniform = episodes_of[floor_spec.name].episodes
                result.floor = attributed_share(identifier, uniform, player)[0]
            write_table(rows, out / "players" / safe_name(player), bootstrap=plan.bootstrap)
            results.append(result)
            print(_line(result, [s.name for s in pooled]), file=sys.stderr, flush=True)
        known = len(identifier.players) if identifier is not None else 0
        write_summary(out, results, [s.name for s in pooled], known)
        del episodes_of  # their memory maps, before the cache goes
    return results


def _fmt(v: float | None, digits: int = 3) -> str:
    return "" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def _line(r: PlayerResult, pooled: list[str]) -> str:
    imitator = r.rows[1]
    parts = [f"{r.player}: imitator {r.imitator} loglik {_fmt(imitator.policy_likelihood)}"]
    others = zip(pooled, r.rows[2:], strict=True)
    parts += [f"{n} {_fmt(row.policy_likelihood)}" for n, row in others]
    if r.attributed:
        parts.append(
            f"attributed: own {_fmt(r.own_attributed, 2)}, imitator "
            f"{_fmt(r.attributed[r.imitator], 2)}, floor {_fmt(r.floor, 2)}, passes "
            f"{_yes_no(r.passes) or 'undecided'}"
        )
    return "; ".join(parts)


def write_summary(out: Path, results: list[PlayerResult], pooled: list[str], known: int) -> None:
    """``per_player.csv`` and ``per_player.md``: one row per player, and the overall lines;
    ``known``: the players the identifier can name (0: no attribution test)."""
    attribution = known > 0
    header = ["player", "imitator", "held_out_episodes", "held_out_kind"]
    header += ["player_score", "imitator_score"]
    header += ["imitator_loglik", *(f"{n}_loglik" for n in pooled)]
    header += ["imitator_action_pair_kl", *(f"{n}_action_pair_kl" for n in pooled)]
    header += [f"{n}_score" for n in pooled]
    if attribution:
        header += ["attributed_own", "attributed_imitator", *(f"attributed_{n}" for n in pooled)]
        header += ["attribution_floor", "attribution_pass", "own_clips", "imitator_clips"]
    table = [header]
    for r in results:
        ref, imitator, others = r.rows[0], r.rows[1], r.rows[2:]
        cells = [r.player, r.imitator, r.held_out, r.held_out_kind]
        cells += [ref.episode_score, imitator.episode_score]
        cells += [imitator.policy_likelihood, *(o.policy_likelihood for o in others)]
        cells += [imitator.action_pair_kl, *(o.action_pair_kl for o in others)]
        cells += [o.episode_score for o in others]
        if attribution:
            cells += [r.own_attributed, r.attributed[r.imitator]]
            cells += [r.attributed[n] for n in pooled]
            cells += [r.floor, _yes_no(r.passes), r.own_clips, r.attributed_clips[r.imitator]]
        table.append([_cell(c) for c in cells])
    write_csv(out / "per_player.csv", table)
    write_text(out / "per_player.md", _markdown(results, pooled, known))


def _yes_no(v: bool | None) -> str | None:
    return None if v is None else ("yes" if v else "no")


def _cell(c) -> str:
    return "" if c is None else (f"{c:.6g}" if isinstance(c, float) else str(c))


def _markdown(results: list[PlayerResult], pooled: list[str], known: int) -> str:
    attribution = known > 0
    cols = ["player", "held-out episodes", "score: player / imitator"]
    cols += ["loglik: imitator", *(f"loglik: {n}" for n in pooled)]
    cols += ["pair KL: imitator", *(f"pair KL: {n}" for n in pooled)]
    if attribution:
        cols += ["attributed: own clips", "attributed: imitator"]
        cols += [f"attributed: {n}" for n in pooled]
        cols += ["floor (uniform)", "passes"]
    lines = ["# Per-player imitators against their players", "", "| " + " | ".join(cols) + " |"]
    lines.append("|" + "---|" * len(cols))
    for r in results:
        ref, imitator, others = r.rows[0], r.rows[1], r.rows[2:]
        score = f"{ref.episode_score:.1f} / {imitator.episode_score:.1f}"
        cells = [r.player, f"{r.held_out} ({r.held_out_kind})", score]
        cells += [_fmt(imitator.policy_likelihood), *(_fmt(o.policy_likelihood) for o in others)]
        cells += [_fmt(imitator.action_pair_kl), *(_fmt(o.action_pair_kl) for o in others)]
        if attribution:
            cells += [_fmt(r.own_attributed, 2), _fmt(r.attributed[r.imitator], 2)]
            cells += [_fmt(r.attributed[n], 2) for n in pooled]
            cells += [_fmt(r.floor, 2), _yes_no(r.passes) or ""]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", *_overall(results, pooled, known), "", NOTE]
    return "\n".join(lines) + "\n"


def _overall(results: list[PlayerResult], pooled: list[str], known: int) -> list[str]:
    n = len(results)
    lines = []
    for k, name in enumerate(pooled):
        better = sum(r.rows[1].policy_likelihood > r.rows[2 + k].policy_likelihood for r in results)
        mean_i = np.mean([r.rows[1].policy_likelihood for r in results])
        mean_p = np.mean([r.rows[2 + k].policy_likelihood for r in results])
        lines.append(
            f"- Likelihood of the player's held-out episodes: the imitator's above {name}'s for "
            f"{better} of {n} players (mean {mean_i:.3f} against {mean_p:.3f} nats/step)."
        )
    if known:
        judged = [r.passes for r in results if r.passes is not None]
        own_all = sum(r.own_attributed * r.own_clips for r in results if r.own_clips)
        own_n = sum(r.own_clips for r in results if r.own_clips)
        imi_all = sum(
            r.attributed[r.imitator] * r.attributed_clips[r.imitator]
            for r in results
            if r.attributed_clips[r.imitator]
        )
        imi_n = sum(r.attributed_clips[r.imitator] for r in results)
        lines.append(
            f"- Attribution: the imitator passes (its clips attributed to its player at least "
            f"half as often as the player's own held-out clips, and at least twice as often as "
            f"the uniform policy's; unknown clips are no player's) for {sum(judged)} of "
            f"{len(judged)} players; over all clips, {imi_all / max(imi_n, 1):.2f} of the "
            f"imitators' clips against {own_all / max(own_n, 1):.2f} of the players' own."
        )
        for name in pooled:
            shares = [r.attributed[name] for r in results if r.attributed[name] is not None]
            lines.append(
                f"- {name}'s clips attributed to each of these players: mean "
                f"{np.mean(shares):.2f} (a row spread evenly over the identifier's {known} "
                f"players: {1 / known:.2f})."
            )
    return lines


NOTE = (
    "Held-out episodes (unseen): the player's episodes that no run nor the identifier trained "
    "or chose its weights on; (validation): where there are none, the imitator run's "
    "validation episodes that no pooled run trained on (the runs chose their best weights on "
    "their validation episodes, so every row's likelihood there is mildly optimistic alike). "
    "loglik: mean ln pi(player's action | state) per step "
    "over those episodes. score: mean shaped episode score (the player's held-out episodes, "
    "the imitator's rollouts). pair KL: D_KL(player || row) of action pairs. attributed: the "
    "identifier's open-set answer on non-overlapping 15-s clips (unknown: no player's); own clips "
    "only from episodes the identifier did not train on; floor: the uniform policy's share; "
    "passes: above 0, at least half the own share and at least twice the floor. c2st (in each "
    "player's table): rollouts against the player's held-out episodes, by episode. Each "
    "player's full table: players/<P>/table.md (its in_sample is yes "
    "for a trained row whose run chose its weights on these episodes)."
)
