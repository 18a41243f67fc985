"""Per-player imitators on the cohort (issue 32): every recipe trained per player on object
state and scored with ``invaders evaluate --per-player`` and the open-set attribution test, in
one resumable command.

    python benchmarks/per_player_imitators.py --out runs/pp [--data DIR] [--players P01 ...]
        [--recipes bc kl gail] [--observation objects] [--episodes 10] [--print-plan]
        [--scoring-sessions N [--val-fraction X]] [--rollout-seed S] [--bc-seed S [S ...]]

**Train / selection / scoring** (``--scoring-sessions N``, for a cohort recorded with
``invaders cohort --sessions K``, K > N): every player's last N sessions are its **scoring**
episodes, which no run and not the identifier sees; the runs and the identifier learn from the
other sessions, split by ``--val-per-player`` (``--val-fraction``, the same for all, so the
same episodes) into **train** and **selection** episodes (BC keeps its weights of best
likelihood there, the identifier sets its open-set threshold there). ``evaluate --per-player``
then scores the likelihood and the player's own clips on the scoring episodes (its unseen
episodes; ``per_player.csv``'s ``held_out_kind`` says ``unseen``). ``OUT/split.json`` lists
each player's three sets, checked disjoint and the same for every run. Without it (0, the
default) every run sees every session, and the held-out episodes are the selection episodes,
as before (the likelihood there mildly optimistic).

Stages (each the project's own command, skipped when ``OUT/stages.json`` says it finished
with the same parameters, resumed when it was interrupted):

1. ``pooled-bc``: BC on object state (``--observation``, default ``objects``, every run's
   kind) on every player with ``--val-per-player``, so that each player's held-out episodes
   (the same ones in every run) are outside the pooled run's training;
2. ``identify``: the player identifier, on the same per-player split (same fraction, seed 0);
3. ``bc-P``: per-player BC fine-tuned from the pooled run (``train bc --player P --init-from``);
   with several ``--bc-seed``, one run a seed, the one of best selection likelihood kept;
4. ``pooled-kl`` and ``kl-P``: KL-regularised A2C from the pooled BC and from each player's BC
   (``train a2c --init-from BC --kl-to BC``);
5. ``gail-P``: BC-anchored GAIL per player from the player's BC (``--player P --bc-coef``);
6. ``eval-<recipe>``: ``evaluate --per-player`` of each recipe's 12 runs against the pooled
   rows (pooled BC; for KL-A2C also the pooled KL-A2C) and the uniform policy, with the
   identifier's attribution test.

The per-player criterion (issue 32): a player passes when its imitator's held-out likelihood
is above the pooled row's of the same recipe (the pooled BC for BC and GAIL, the pooled KL-A2C
for KL-A2C) and its clips pass the attribution test; ``OUT/summary.md`` counts the players that
pass for each recipe.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import sys
from pathlib import Path

from analysis.pipeline.stages import Pipeline, env_flags, stage_train
from collector.errors import InvadersError
from collector.objects import OBJECT_KINDS
from collector.outputs import write_json, write_text

COHORT = Path("/tmp/I/small/cohort")
PLAYERS = [f"P{k:02d}" for k in range(1, 13)]
RECIPES = ("bc", "kl", "gail")
#: how a player's run is kept among several --bc-seed candidates
CHOICE_RULES = ("selection-loglik", "attribution")
#: A2C's B.3 batch shape, as the human-likeness preset's objects rows
A2C_SHAPE = ["--num-envs", "4", "--num-steps", "20", "--gamma", "0.99", "--ent-coef", "0.01"]


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, type=Path, help="folder for every run and result")
    ap.add_argument("--data", type=Path, default=COHORT, help=f"recordings (default {COHORT})")
    ap.add_argument("--players", nargs="+", default=PLAYERS, help="the imitated players")
    ap.add_argument("--recipes", nargs="+", choices=RECIPES, default=list(RECIPES))
    ap.add_argument(
        "--observation", choices=OBJECT_KINDS, default="objects",
        help="the object-state kind every run trains on (default objects)",
    )  # fmt: skip
    ap.add_argument("--pooled-updates", type=int, default=1500, help="pooled objects BC updates")
    ap.add_argument("--bc-updates", type=int, default=300, help="per-player BC updates")
    ap.add_argument("--bc-learning-rate", default="1e-4", help="per-player BC learning rate")
    ap.add_argument(
        "--bc-seed", type=int, nargs="+", default=[0], metavar="S",
        help="per-player BC's --seed (its batches; 0: train's default, folders bc-P; else "
        "bc-P-seedS, and the recipes' evaluations eval-RECIPE-seedS); several: one run a "
        "seed, and each player's run of best likelihood on its selection episodes is the "
        "one evaluated and started from (evaluations eval-RECIPE-seedsS1-S2-...; the choice "
        "in OUT/bc-choice-seedsS1-S2-....json)",
    )  # fmt: skip
    ap.add_argument(
        "--choose-by", choices=CHOICE_RULES, default="selection-loglik",
        help="with several --bc-seed, how each player's run is kept: selection-loglik (the "
        "default: best likelihood on its selection episodes) or attribution (the most of its "
        "own rollouts' clips, on --choice-seed, that the identifier names as the player; "
        "ties by selection likelihood)",
    )  # fmt: skip
    ap.add_argument(
        "--choice-seed", type=int, default=2000, metavar="S",
        help="--choose-by attribution: seed of the first of the selection rollouts (default "
        "2000; they must not overlap the scored rollouts of --rollout-seed)",
    )  # fmt: skip
    ap.add_argument(
        "--choice-episodes", type=int, default=None, metavar="N",
        help="--choose-by attribution: selection rollouts a candidate (default --episodes)",
    )  # fmt: skip
    ap.add_argument("--kl-steps", type=int, default=20000, help="KL-A2C agent steps per run")
    ap.add_argument("--kl-coef", default="1", help="KL-A2C's BETA")
    ap.add_argument(
        "--kl-val-every", type=int, default=0, metavar="N",
        help="KL-A2C's --val-every: its likelihood on its --kl-to run's selection episodes "
        "every N updates, in metrics.csv (0, the default: none)",
    )  # fmt: skip
    ap.add_argument("--gail-steps", type=int, default=10000, help="GAIL agent steps per run")
    ap.add_argument("--bc-coef", default="0.5", help="GAIL's BC anchor C")
    ap.add_argument("--episodes", type=int, default=10, help="rollouts per evaluated row")
    ap.add_argument("--envs", type=int, default=5, help="envs per evaluated row")
    ap.add_argument(
        "--rollout-seed", type=int, default=0,
        help="seed of the first rollout episode (0, evaluate's default: folders eval-RECIPE; "
        "else eval-RECIPE-rolloutsS)",
    )  # fmt: skip
    ap.add_argument(
        "--scoring-sessions", type=int, default=0, metavar="N",
        help="score on each player's last N sessions, which no run sees (0: score on the "
        "selection episodes, as before)",
    )  # fmt: skip
    ap.add_argument(
        "--val-fraction", type=float, default=None, metavar="X",
        help="share of each player's (non-scoring) episodes that select the weights: train's "
        "and identify train's --val-fraction (default theirs)",
    )  # fmt: skip
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=None, help="CPU cores for the children")
    ap.add_argument("--print-plan", action="store_true", help="print the commands, run nothing")
    return ap.parse_args(argv)


def session_files(data: Path, scoring_sessions: int) -> tuple[list[Path], list[Path]]:
    """``(learning, scoring)``: the recordings of ``data`` the runs learn from and those of
    every player's last ``scoring_sessions`` sessions (the root attribute ``session``, 1 where
    absent: ``invaders cohort --sessions K``), which no run sees. Refused where a player has
    no session left to learn from."""
    from collector.recording import Recording, find_recordings

    sessions: dict[str, dict[int, list[Path]]] = {}
    for path in find_recordings(data)[0]:
        with Recording(path) as rec:
            session = rec.metadata.get("session", 1)
            sessions.setdefault(rec.player, {}).setdefault(int(session), []).append(path)
    learning, scoring = [], []
    for player, by_session in sorted(sessions.items()):
        order = sorted(by_session)
        if len(order) <= scoring_sessions:
            raise InvadersError(
                f"{player} has {len(order)} session(s) in {data}, so --scoring-sessions "
                f"{scoring_sessions} leaves none to learn from; record the cohort with "
                f"invaders cohort --sessions {scoring_sessions + 1} or more"
            )
        cut = len(order) - scoring_sessions
        learning += [f for s in order[:cut] for f in by_session[s]]
        scoring += [f for s in order[cut:] for f in by_session[s]]
    return learning, scoring


def episode_split(runs: dict[str, dict], scoring: dict[str, list[dict]]) -> dict[str, dict]:
    """Each player's train, selection and scoring episodes (``{"path", "episode"}``) from the
    runs' ``data.json`` (``runs``: run name -> its data.json; the first is the pooled run) and
    the scoring episodes (player -> episodes). Refused unless the three are disjoint and every
    run's split of a player's episodes is the pooled run's (same episodes learnt from, same
    ones selecting the weights), and no run saw a scoring episode."""

    def by_player(saved: dict) -> dict[str, dict[str, set]]:
        player_of = {f["path"]: f["player"] for f in saved["files"]}
        out: dict[str, dict[str, set]] = {}
        for part, name in (("train", "train"), ("val", "selection")):
            for e in saved["split"][part]:
                sets = out.setdefault(player_of[e["path"]], {"train": set(), "selection": set()})
                sets[name].add((e["path"], e["episode"]))
        return out

    names = list(runs)
    pooled = by_player(runs[names[0]])
    table = {}
    for player in sorted(set(pooled) | set(scoring)):
        sets = pooled.get(player, {"train": set(), "selection": set()})
        scored = {(e["path"], e["episode"]) for e in scoring.get(player, [])}
        if sets["train"] & sets["selection"] or (sets["train"] | sets["selection"]) & scored:
            raise InvadersError(f"{player}'s train, selection and scoring episodes overlap")
        for name in names[1:]:
            theirs = by_player(runs[name]).get(player)
            if theirs is not None and theirs != sets:
                raise InvadersError(
                    f"{name} split {player}'s episodes otherwise than {names[0]}: give every "
                    "run the same --val-fraction and --val-per-player"
                )
        table[player] = {
            k: [{"path": p, "episode": i} for p, i in sorted(v)]
            for k, v in (("train", sets["train"]), ("selection", sets["selection"]))
        }
        table[player]["scoring"] = [{"path": p, "episode": i} for p, i in sorted(scored)]
    return table


def write_split(out: Path, runs: list[Path], scoring_files: list[Path]) -> dict[str, dict]:
    """``OUT/split.json``: :func:`episode_split` of the trained runs and the scoring files."""
    from collector.recording import Recording
    from models.checkpoint import read_data_json

    scoring: dict[str, list[dict]] = {}
    for path in scoring_files:
        with Recording(path) as rec:
            eps = [{"path": str(path), "episode": ep.index} for ep in rec if ep.agent_steps > 0]
            scoring.setdefault(rec.player, []).extend(eps)
    saved = {r.name: read_data_json(r / "data.json") for r in runs}
    table = episode_split(saved, scoring)
    counts = {p: {k: len(v) for k, v in t.items()} for p, t in table.items()}
    write_json(
        out / "split.json", {"runs": [str(r) for r in runs], "counts": counts, "players": table}
    )
    return table


def selection_loglik(run: Path) -> float:
    """A BC run's best likelihood on its selection episodes (``val_loglik`` in its
    metrics.csv), which is that of the weights it keeps."""
    path = run / "metrics.csv"
    try:
        with path.open() as f:
            vals = [float(r["val_loglik"]) for r in csv.DictReader(f) if r.get("val_loglik")]
    except (OSError, ValueError, KeyError) as exc:
        raise InvadersError(f"{path} is not a BC run's metrics ({exc})") from None
    if not vals:
        raise InvadersError(f"{path} logs no selection likelihood (val_loglik)")
    return max(vals)


def choose_by_attribution(named: dict[str, tuple[int, int]], logliks: dict[str, float]) -> str:
    """The candidate kept by ``--choose-by attribution``: ``named`` maps each candidate run to
    ``(clips named as its player, clips)`` of its selection rollouts; the highest share wins
    (a candidate with no clip counts as a share below 0), ties by the higher selection
    likelihood (``logliks``), then the first given."""
    if not named:
        raise InvadersError("no candidate run to choose from")

    def share(run: str) -> float:
        hits, clips = named[run]
        return hits / clips if clips else -1.0

    return max(named, key=lambda run: (share(run), logliks[run]))


def choice_rollouts(p: Pipeline, args, candidates: list[Path]) -> dict[str, Path]:
    """Each candidate's selection rollouts (``invaders rollout``, ``--choice-episodes`` from
    game seed ``--choice-seed``) in ``OUT/choice-rolloutsS/<run>``: run name -> folder."""
    seed, episodes = args.choice_seed, args.choice_episodes
    folders = {}
    for run in candidates:
        name = f"choice-rollouts{seed}/{run.name}"
        folder = p.out / name
        params = {"run": str(run), "episodes": episodes, "seed": seed, "envs": args.envs}
        folders[run.name] = folder
        if p.done(name, params):
            p.skip(name)
            continue
        argv = ["rollout", "--agent", str(run), "--episodes", str(episodes), "--seed", str(seed)]
        argv += ["--envs", str(args.envs), "--out", str(folder), "--name", run.name]
        argv += ["--device", args.device] + (["--overwrite"] if folder.exists() else [])
        p.invaders(name, params, argv)
    return folders


def attribute_rollouts(ident: Path, folders: dict[str, tuple[Path, str]], device: str):
    """``(clips named as the player, clips)`` of each folder's rollouts (run name -> (folder,
    player)), by the identifier as ``evaluate --per-player`` names an imitator's clips."""
    import tempfile
    import time

    import torch

    from analysis.per_player import attributed_share
    from models.data import RecordingDataset
    from models.identify import load_identifier

    identifier = load_identifier(ident, torch.device(device))
    out = {}
    start, cpu = time.monotonic(), time.process_time()
    with tempfile.TemporaryDirectory(prefix="invaders-choice-") as cache:
        for name, (folder, player) in folders.items():
            played = RecordingDataset(folder, val_fraction=0.0, cache_dir=Path(cache)).all
            share, clips = attributed_share(identifier, played.episodes, player)
            out[name] = (round((share or 0.0) * clips), clips)
            took = f"{time.monotonic() - start:.0f} s, CPU {time.process_time() - cpu:.0f} s"
            print(
                f"[choice] {name}: {out[name][0]} of {clips} clips named {player} ({took})",
                flush=True,
            )
            start, cpu = time.monotonic(), time.process_time()
    return out


def choose_runs(p: Pipeline, args, by_player: dict[str, list[Path]], ident: Path, path: Path):
    """Each player's run among its candidates (``by_player``), by ``--choose-by``, written
    with its figures to ``path``: player -> the kept run. Only the candidates' selection
    likelihoods, and for ``attribution`` their selection rollouts and the identifier (which
    learnt from the train and selection episodes), decide: nothing of the scoring episodes
    or of the scored rollouts."""
    if p.plan:  # the rollouts' commands are shown; nothing is chosen
        if args.choose_by == "attribution":
            choice_rollouts(p, args, [r for runs in by_player.values() for r in runs])
        return {}
    loglik = {r.name: selection_loglik(r) for runs in by_player.values() for r in runs}
    if args.choose_by == "selection-loglik":
        choice, kept = {}, {}
        for player, runs in by_player.items():
            best = max(runs, key=lambda run: loglik[run.name])
            scores = {r.name: loglik[r.name] for r in runs}
            choice[player] = {"chosen": best.name, "selection_loglik": scores}
            print(f"[{player}] chose {best.name} by selection loglik {scores}", flush=True)
            kept[player] = best
        write_json(path, choice)
        return kept
    candidates = [r for runs in by_player.values() for r in runs]
    folders = choice_rollouts(p, args, candidates)
    rollouts = {"seed": args.choice_seed, "episodes": args.choice_episodes, "envs": args.envs}
    rollouts |= {"identifier": str(ident), "candidates": [r.name for r in candidates]}
    named = None
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
        saved = json.loads(path.read_text())  # counted before with these same rollouts
        if saved["rollouts"] == rollouts:
            named = {
                r: tuple(c["named"]) for t in saved["players"].values()
                for r, c in t["candidates"].items()
            }  # fmt: skip
    if named is None or set(named) != set(rollouts["candidates"]):
        where = {r.name: (folders[r.name], pl) for pl, runs in by_player.items() for r in runs}
        named = attribute_rollouts(ident, where, args.device)
    players, kept = {}, {}
    for player, runs in by_player.items():
        best_name = choose_by_attribution(
            {r.name: named[r.name] for r in runs}, {r.name: loglik[r.name] for r in runs}
        )
        kept[player] = next(r for r in runs if r.name == best_name)
        figures = {}
        for r in runs:
            hits, clips = named[r.name]
            share = round(hits / clips, 4) if clips else None
            figures[r.name] = {"named": [hits, clips], "share": share}
            figures[r.name]["selection_loglik"] = loglik[r.name]
        players[player] = {"chosen": best_name, "candidates": figures}
        shares = {r: f["share"] for r, f in figures.items()}
        print(f"[{player}] chose {best_name} by selection-rollout attribution {shares}", flush=True)
    write_json(path, {"rule": "attribution", "rollouts": rollouts, "players": players})
    return kept


def _same_evaluation(results: Path, runs: list[Path], agents: list[Path | str], args) -> bool:
    """Whether ``results`` holds an evaluation begun with these runs, rows and rollouts."""
    try:
        saved = json.loads((results / "evaluate.json").read_text())["args"]
        return (
            saved["per_player"] == [str(r) for r in runs]
            and saved["agents"] == [str(a) for a in agents]
            and (saved["episodes"], saved["seed"]) == (args.episodes, args.rollout_seed)
        )
    except (OSError, ValueError, KeyError, TypeError):
        return False


def evaluate(p: Pipeline, name: str, args, runs: list[Path], agents: list[Path | str], ident):
    """``evaluate --per-player`` of ``runs`` against ``agents`` into ``OUT/name`` (with a
    ``--rollout-seed``, ``OUT/name-rolloutsS``)."""
    params = {"runs": [str(r) for r in runs], "agents": [str(a) for a in agents]}
    params |= {"episodes": args.episodes, "identifier": str(ident)}
    seed = ["--seed", str(args.rollout_seed)] if args.rollout_seed else []
    if args.rollout_seed:  # (absent at 0, so that evaluations begun before it resume)
        params["seed"] = args.rollout_seed
        name = f"{name}-rollouts{args.rollout_seed}"
    results = p.out / name
    if p.done(name, params):
        p.skip(name)
        return results
    # resumed only where this same evaluation was interrupted: one of other runs (say, of one
    # player before all twelve) is played again from the start
    if _same_evaluation(results, runs, agents, args):
        argv = ["evaluate", "--out", str(results), "--resume", "--device", args.device]
    else:
        argv = ["evaluate", "--data", str(args.data), "--per-player", *map(str, runs)]
        for a in agents:
            argv += ["--agent", str(a)]
        argv += ["--identifier", str(ident), "--episodes", str(args.episodes), *seed]
        argv += ["--envs", str(args.envs), "--out", str(results), "--device", args.device]
        argv += ["--overwrite"] if results.exists() else []
    p.invaders(name, params, argv)
    return results


def summary(out: Path, evaluations: dict[str, tuple[Path, str]]) -> str:
    """The per-player criterion from each evaluation's ``per_player.csv``: ``evaluations``
    maps a recipe to its results folder and the pooled row of the same recipe, whose
    likelihood the imitator must beat."""
    lines = ["# Per-player imitators: the issue 32 criterion", ""]
    for recipe, (folder, against) in evaluations.items():
        path = folder / "per_player.csv"
        if not path.is_file():
            continue
        rows = list(csv.DictReader(path.open()))
        pooled = [c[: -len("_loglik")] for c in rows[0] if c.endswith("_loglik")]
        pooled = [c for c in pooled if c != "imitator"]
        cols = ["player", "held-out episodes", "imitator loglik"]
        cols += [f"{n} loglik" for n in pooled]
        cols += ["own clips", "imitator clips", "uniform clips", f"beats {against}"]
        cols += ["attribution", "both"]
        lines += [f"## {recipe} ({path})", "", "| " + " | ".join(cols) + " |"]
        lines.append("|" + "---|" * len(cols))
        passing, strict = [], []
        # KL-A2C's pooled row is the pooled KL-A2C; above every pooled row is the stricter test
        rivals = [n for n in pooled if n != "uniform"]
        for r in rows:
            mine = float(r["imitator_loglik"])
            better = mine > float(r[f"{against}_loglik"])
            attributed = r.get("attribution_pass") == "yes"
            if better and attributed:
                passing.append(r["player"])
            if attributed and all(mine > float(r[f"{n}_loglik"]) for n in rivals):
                strict.append(r["player"])
            kind = r.get("held_out_kind") or "validation"  # (a csv from before it said)
            cells = [r["player"], f"{r['held_out_episodes']} ({kind})", f"{mine:.3f}"]
            cells += [f"{float(r[f'{n}_loglik']):.3f}" for n in pooled]
            # a share, and in brackets the clips it is of
            shares = (("attributed_own", "own_clips"), ("attributed_imitator", "imitator_clips"))
            shares += (("attribution_floor", None),)
            for share, clips in shares:
                cell = f"{float(r[share]):.2f}" if r.get(share) else ""
                cells.append(f"{cell} ({r[clips]})" if cell and r.get(clips) else cell)
            cells.append("yes" if better else "no")
            cells.append(r.get("attribution_pass") or "undecided")
            cells.append("yes" if better and attributed else "no")
            lines.append("| " + " | ".join(cells) + " |")
        lines += [
            "",
            f"Players passing both: {len(passing)} of {len(rows)} ({', '.join(passing)}).",
        ]
        if rivals != [against]:
            lines.append(
                f"Above every pooled row ({', '.join(rivals)}) and attributed: {len(strict)} of "
                f"{len(rows)} ({', '.join(strict)})."
            )
        lines.append("")
    text = "\n".join(lines) + "\n"
    write_text(out / "summary.md", text)
    return text


def report(args, evaluations: dict[str, tuple[Path, str]]) -> None:
    if not args.print_plan:
        print(summary(args.out, evaluations), flush=True)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.choice_episodes is None:
        args.choice_episodes = args.episodes
    if args.choose_by == "attribution":
        if len(set(args.bc_seed)) < 2:
            raise SystemExit(
                "--choose-by attribution chooses among several --bc-seed; give two or more"
            )
        if args.choice_episodes < 1:
            raise SystemExit("--choice-episodes must be at least 1")
        scored = range(args.rollout_seed, args.rollout_seed + args.episodes)
        chosen_on = range(args.choice_seed, args.choice_seed + args.choice_episodes)
        if set(scored) & set(chosen_on):
            raise SystemExit(
                f"the selection rollouts (seeds {chosen_on.start}-{chosen_on.stop - 1}) overlap "
                f"the scored ones (seeds {scored.start}-{scored.stop - 1}): give another "
                "--choice-seed"
            )
    args.out = args.out.resolve()
    args.data = args.data.resolve()
    if not args.print_plan:
        args.out.mkdir(parents=True, exist_ok=True)
    p = Pipeline(args.out, None, args, plan=args.print_plan)
    # what the runs and the identifier learn from: every recording, or all but the scoring
    # sessions; split alike into train and selection episodes
    learning, scoring = [args.data], []
    if args.scoring_sessions:
        learning, scoring = session_files(args.data, args.scoring_sessions)
    fraction = [] if args.val_fraction is None else ["--val-fraction", f"{args.val_fraction:g}"]
    seen = ["--data", *map(str, learning), *fraction]
    data = [*seen, "--val-per-player", "--observation", args.observation]
    pooled = stage_train(p, "pooled-bc", "bc", args.pooled_updates, data)
    ident = p.out / "identify"
    params = {"data": str(args.data)}
    if args.scoring_sessions or fraction:  # (absent otherwise, so that old runs resume)
        params = {"data": seen}
    if p.done("identify", params):
        p.skip("identify")
    else:
        argv = ["identify", "train", "--out", str(ident)]
        interrupted = p.state.get("identify", {}).get("params") == params
        if interrupted and (ident / "checkpoint.pt").exists():
            argv.append("--resume")
        else:
            argv += [*seen] + (["--overwrite"] if ident.exists() else [])
        p.invaders("identify", params, argv)
    # another --bc-seed: the per-player runs (and what starts from them) in folders of their own
    seeds = list(dict.fromkeys(args.bc_seed))
    tail = f"-seed{seeds[0]}" if seeds != [0] else ""
    tail = f"-seeds{'-'.join(map(str, seeds))}" if len(seeds) > 1 else tail
    if args.choose_by == "attribution":
        tail += f"-byattribution{args.choice_seed}"
        if args.choice_episodes != args.episodes:
            tail += f"x{args.choice_episodes}"
    every_run, by_player = [], {}
    for player in args.players:
        candidates = []
        for seed in seeds:
            extra = [*data, "--player", player, "--init-from", str(pooled), "--val-every", "25"]
            extra += ["--learning-rate", args.bc_learning_rate]
            extra += ["--seed", str(seed)] if seed else []
            name = f"bc-{player}-seed{seed}" if seed else f"bc-{player}"
            candidates.append(stage_train(p, name, "bc", args.bc_updates, extra))
        every_run += candidates
        by_player[player] = candidates
    chosen = {player: runs[0] for player, runs in by_player.items()}
    if len(seeds) > 1:
        chosen |= choose_runs(p, args, by_player, ident, args.out / f"bc-choice{tail}.json")
    bc_runs = [chosen[player] for player in args.players]
    if not args.print_plan:
        write_split(args.out, [pooled, ident, *every_run], scoring)
    evaluations = {}
    if "bc" in args.recipes:
        results = evaluate(p, f"eval-bc{tail}", args, bc_runs, [pooled, "uniform"], ident)
        evaluations["bc"] = results, pooled.name
        report(args, evaluations)
    if "kl" in args.recipes:
        kl = ["--observation", args.observation, *A2C_SHAPE, *env_flags(args.data)]
        kl += ["--kl-coef", args.kl_coef]
        # (absent at 0, so that runs trained before the flag resume)
        kl += ["--val-every", str(args.kl_val_every)] if args.kl_val_every else []
        pooled_kl = stage_train(
            p, "pooled-kl", "a2c", args.kl_steps,
            [*kl, "--init-from", str(pooled), "--kl-to", str(pooled)],
        )  # fmt: skip
        kl_runs = []
        for player, bc in zip(args.players, bc_runs, strict=True):
            extra = [*kl, "--init-from", str(bc), "--kl-to", str(bc)]
            kl_runs.append(stage_train(p, f"kl-{player}{tail}", "a2c", args.kl_steps, extra))
        agents = [pooled, pooled_kl, "uniform"]
        results = evaluate(p, f"eval-kl{tail}", args, kl_runs, agents, ident)
        evaluations["kl"] = results, pooled_kl.name
        report(args, evaluations)
    if "gail" in args.recipes:
        gail = [*data, "--generator", "a2c", *A2C_SHAPE[:4], "--g-steps", "3", "--d-steps", "1"]
        gail += ["--gamma", "0.99", "--bc-coef", args.bc_coef]
        gail_runs = []
        for player, bc in zip(args.players, bc_runs, strict=True):
            extra = [*gail, "--player", player, "--init-from", str(bc)]
            name = f"gail-{player}{tail}"
            gail_runs.append(stage_train(p, name, "gail", args.gail_steps, extra))
        results = evaluate(p, f"eval-gail{tail}", args, gail_runs, [pooled, "uniform"], ident)
        evaluations["gail"] = results, pooled.name  # no pooled GAIL: the pooled BC it starts from
        report(args, evaluations)
    return 0


if __name__ == "__main__":
    sys.exit(main())
