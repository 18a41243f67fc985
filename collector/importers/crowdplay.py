"""Import the CrowdPlay Atari dataset (Gerstgrasser et al., ICLR 2022) into recordings.

Published layout (Farama-Foundation/CrowdPlay, ``dataset/crowdplay_datasets/dataset.py``; the
release unpacks flat into one folder)::

    DIR/dataset.sqlite                 tables episodes(episode_id, environment_id),
                                       environments(environment_id, task_id),
                                       episodekeyworddata(episode_id, agent_id, key, value),
                                       environmentkeyworddata(environment_id, agent_id, key, value),
                                       users(user_id, permanent_user_id, task_id, environment_id,
                                       agent_id); ``value`` is a pickle (SQLAlchemy PickleType)
    DIR/<episode_id>.pickle[.gz|.bz2]  a pickled list of steps, each a dict keyed by agent
                                       (``game_0>player_0``): prev_obs[a]["image"] (the screen
                                       before the step), action[a]["game"], reward[a], done[a],
                                       info[a]["RAM"] (after the step), user_type[a] (1 human,
                                       2 AI), ...

How the data was made (``backend/crowdplay_backend``: ``environments.py``, ``env_factory.py``,
``multiagent_atari.py``, ``gym_wrappers.py``, ``EnvRunner.py``): every Space Invaders task runs
``MultiAgentAtariGame`` (multi-agent-ale-py) with ``repeat_action_probability=0`` (no sticky
actions), ``random_seed=1``, mode ``getAvailableModes(players)[0]``, one ``ale.act`` per step
(frame skip 1) at 60 steps a second, and ALE's *minimal* action set, so an action is an index
0-5 of NOOP, FIRE, RIGHT, LEFT, RIGHTFIRE, LEFTFIRE: the lab's own set. ``info[a]["RAM"]`` is
``ale.getRAM().tolist()`` after each step.

The modules beside this one read the format: :mod:`collector.importers.crowdplay_database`
(``dataset.sqlite``), :mod:`collector.importers.crowdplay_trajectory` (a trajectory file) and
:mod:`collector.importers.crowdplay_pickle` (the restricted unpickler both read through: nothing
in the release is unpickled with :mod:`pickle`'s own resolver). This one turns an episode into
recordings and runs the import.
"""

from __future__ import annotations

import collections
import contextlib
import datetime as dt
import hashlib
import itertools
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from collector.errors import InvadersError
from collector.importers.common import (
    ImportedEpisode,
    SourceEpisode,
    Trial,
    _already_imported,
    write_trial,
)
from collector.importers.crowdplay_database import Database, Episode, read_database
from collector.importers.crowdplay_pickle import safe_loads
from collector.importers.crowdplay_trajectory import (
    AGENT_NAME,
    NoSuchAgent,
    Trajectory,
    find_trajectory,
    read_trajectory,
)
from collector.outputs import writable_folder
from collector.settings import check_number
from collector.text import is_player_name, plural
from collector.writer import remove_orphan_tmp

DATASET = "CrowdPlay Atari"
DEFAULT_AGENT = "game_0>player_0"
SOURCE = "human:crowdplay"
#: The recordings of steps an AI policy played (split off unless ``--humans-only``).
AI_SOURCE, AI_PLAYER = "agent:crowdplay-ai", "crowdplay-ai"
FRAME_RATE = 60.0
#: CrowdPlay's ``user_type`` values.
HUMAN, AI = 1, 2
#: CrowdPlay's Space Invaders games (``dump_db.py``'s task definitions): one player, two
#: players, one player beside an AI.
GAMES = ("space_invaders", "space_invaders_2p", "space_invaders_ai")
#: Keyword values kept as attributes: strings up to this long.
MAX_ATTR_TEXT = 1000


# --------------------------------------------------------------------------------------------
# Control: runs of human and AI steps
# --------------------------------------------------------------------------------------------
def control_runs(types: np.ndarray) -> list[tuple[int, int, int]]:
    """``(kind, start, stop)`` for each maximal run of one ``user_type`` (1 human, 2 AI, other:
    nobody), in order."""
    kinds = np.where(np.isin(types, (HUMAN, AI)), types, 0)
    cuts = [0, *(np.flatnonzero(kinds[1:] != kinds[:-1]) + 1).tolist(), len(kinds)]
    return [(int(kinds[a]), a, b) for a, b in itertools.pairwise(cuts)]


def describe_control(types: np.ndarray) -> str:
    kinds = set(np.unique(types).tolist())
    if kinds == {HUMAN}:
        return "human"
    if kinds == {AI}:
        return "AI"
    if kinds <= {0} or not kinds & {HUMAN, AI}:
        return "none"
    return "mixed"


def _source_episode(
    traj: Trajectory, start: int, stop: int, kind: int, two_player: bool, index: int
) -> SourceEpisode | None:
    """Steps ``start .. stop - 1`` as one source episode (``None`` if they make no frame).

    The screen after the run's last step is the next step's ``prev_obs``, so a run followed by
    another keeps all its actions; the trajectory's last step has no screen after it and its
    action is dropped, as the other importers drop their last row's."""
    rows = np.arange(start, min(stop + 1, len(traj.actions)))
    if len(rows) < 2:
        return None
    if two_player:
        reason = "a two-player game: the lab's emulator runs one player"
    elif start > 0:
        reason = f"it starts at step {start}, mid-game, where no emulator state was saved"
    else:
        reason = ""
    attrs: dict[str, object] = {
        "source_first_step": int(start),
        "control": "human" if kind == HUMAN else "AI",
    }
    if reason:
        attrs["unverified_reason"] = reason
    columns = {} if traj.lives is None else {"source_lives": traj.lives[rows]}
    return SourceEpisode(
        name=f"{traj.path.name}#{index}",
        full_actions=traj.actions[rows],
        rewards=traj.rewards[rows],
        frame_ids=rows.astype(np.int64),
        times=(rows - start) / FRAME_RATE,
        terminated=bool(traj.done[rows[-1]]),
        screen=lambda r, rows=rows: traj.screens[rows[r]],
        where=lambda r, rows=rows: f"{traj.path} step {rows[r]}",
        attrs=attrs,
        columns=columns,
        minimal_actions=True,
        ram=traj.ram[rows],
        simulate=not reason,
    )


# --------------------------------------------------------------------------------------------
# Selecting episodes and naming their recordings
# --------------------------------------------------------------------------------------------
def player_name(permanent_id: str) -> str:
    """The lab's player name for a CrowdPlay ``permanent_user_id`` (a 40-hex-digit hash in the
    release): ``cp-`` and its first 37 characters, or of its SHA-256 where it is not a name."""
    if is_player_name(f"cp-{permanent_id}"):
        return f"cp-{permanent_id}"
    if re.fullmatch(r"[0-9a-f]+", permanent_id):
        return f"cp-{permanent_id[:37]}"
    return f"cp-{hashlib.sha256(permanent_id.encode('utf-8', 'surrogatepass')).hexdigest()[:37]}"


def _attr_value(value: object) -> object | None:
    """A keyword value as an HDF5 attribute, or ``None`` for what is not kept."""
    if isinstance(value, bool):
        return value
    if isinstance(value, int):
        return value if -(2**63) <= value < 2**63 else None
    if isinstance(value, float):
        return value
    if isinstance(value, dt.timedelta):
        return value.total_seconds()
    if isinstance(value, dt.date | dt.time):
        return value.isoformat()
    if isinstance(value, str):
        return value[:MAX_ATTR_TEXT]
    return None


def _attr_key(key: str) -> str:
    return "crowdplay_" + re.sub(r"[^a-z0-9]+", "_", key.lower()).strip("_")[:60]


@dataclass
class Options:
    games: tuple[str, ...] = ("space_invaders",)
    tasks: tuple[str, ...] = ()
    sources: tuple[str, ...] = ()
    agent: str = DEFAULT_AGENT
    humans_only: bool = False
    limit: int | None = None
    overwrite: bool = False


def check_options(opts: Options) -> None:
    bad = [g for g in opts.games if g not in GAMES]
    if bad:
        raise InvadersError(
            f"--game {bad[0]!r} is not one of CrowdPlay's Space Invaders games "
            f"({', '.join(GAMES)}); this lab models Space Invaders only"
        )
    if not AGENT_NAME.fullmatch(opts.agent):
        raise InvadersError(
            f"--agent {opts.agent[:40]!r} is not a CrowdPlay agent such as {DEFAULT_AGENT}"
        )
    if opts.limit is not None:
        check_number(opts.limit, "--limit", minimum=1)


def select(db: Database, opts: Options) -> tuple[list[Episode], collections.Counter]:
    """The episodes the options ask for, in episode-id order, and how many each filter left out."""
    left_out: collections.Counter = collections.Counter()
    chosen = []
    for ep in db.episodes:
        env = ep.environment
        if env.game not in opts.games:
            left_out["another game"] += 1
        elif opts.tasks and env.task not in opts.tasks:
            left_out["another task"] += 1
        elif opts.sources and env.recruitment not in opts.sources:
            left_out["another recruitment source"] += 1
        else:
            chosen.append(ep)
    if opts.limit is not None:
        left_out["past --limit"] += max(0, len(chosen) - opts.limit)
        chosen = chosen[: opts.limit]
    return chosen, left_out


def _stem(ep: Episode, agent: str, ai: bool) -> str:
    stem = f"crowdplay_{ep.episode_id}"
    if agent != DEFAULT_AGENT:
        stem += "_" + agent.replace(">", "_")
    return stem + ("_ai" if ai else "")


# --------------------------------------------------------------------------------------------
# The import
# --------------------------------------------------------------------------------------------
@dataclass
class Tally:
    episodes: int = 0  # CrowdPlay episodes read
    already: int = 0  # skipped: already imported
    files: int = 0
    recorded: int = 0  # recording episodes written
    verified: int = 0
    frames: int = 0
    unverified: collections.Counter = field(default_factory=collections.Counter)
    skipped: collections.Counter = field(default_factory=collections.Counter)
    dropped_steps: collections.Counter = field(default_factory=collections.Counter)


def _unverified_reason(attrs: dict[str, object], result: ImportedEpisode) -> str:
    if attrs.get("unverified_reason"):
        return str(attrs["unverified_reason"]).split(":")[0].split(",")[0]
    what = {
        "reset screen": "the reset screen differs",
        "screen": "a screen differs",
        "reward": "a reward differs",
        "ram": "the RAM differs",
        "ended early": "the game ended early",
    }.get(result.mismatch or "", "differs")
    return f"{what} from the emulator's"


def _episode_attrs(ep: Episode, agent: str) -> dict[str, object]:
    out: dict[str, object] = {}
    for agent_id, key, blob in ep.keyword_rows:
        if agent_id not in (agent, "all"):
            continue
        where = f"episodekeyworddata ({ep.episode_id}, {agent_id[:40]}, {key[:40]})"
        value = _attr_value(safe_loads(blob, where))
        if value is not None:
            out[_attr_key(key) if agent_id == agent else _attr_key(f"all {key}")] = value
    return out


def _trials(
    ep: Episode, traj: Trajectory, opts: Options, tally: Tally, root: Path
) -> list[tuple[Trial, str]]:
    """The recordings one CrowdPlay episode makes: ``[(trial, source)]``, AI's first."""
    env, agent = ep.environment, opts.agent
    two_player = len(traj.agents) > 1 or env.game != "space_invaders"
    others = [a for a in traj.agents if a != agent]
    base: dict[str, object] = {
        "dataset": DATASET,
        "dataset_version": root.resolve().name,
        "source_path": str(traj.path),
        "source_episode_id": ep.episode_id,
        "source_environment_id": env.environment_id,
        "source_task_id": env.task_id,
        "game": env.game,
        "task": env.task,
        "recruitment_source": env.recruitment,
        "agent": agent,
        "agents_in_game": len(traj.agents),
        "control_of_agent": describe_control(traj.control[agent]),
        **_episode_attrs(ep, agent),
    }
    if others:
        base["other_agent"] = ";".join(others)
        base["other_agent_control"] = ";".join(describe_control(traj.control[a]) for a in others)
        other_ids = [p for a in others for p in ep.users.get(a, [])]
        if other_ids:
            base["other_player"] = ";".join(player_name(p) for p in other_ids)
    runs = {HUMAN: [], AI: []}
    for kind, a, b in control_runs(traj.control[agent]):
        if kind == 0 or (kind == AI and opts.humans_only):
            tally.dropped_steps["nobody in control" if kind == 0 else "AI control"] += b - a
            continue
        src = _source_episode(traj, a, b, kind, two_player, len(runs[kind]))
        if src is None:
            tally.dropped_steps["runs too short for a frame"] += b - a
        else:
            runs[kind].append(src)
    out = []
    if runs[AI]:
        attrs = dict(base, control="AI")
        trial = Trial(_stem(ep, agent, True), AI_PLAYER, attrs, lambda s=runs[AI]: iter(s))
        out.append((trial, AI_SOURCE))
    if runs[HUMAN]:
        ids = ep.users.get(agent, [])
        if len(ids) != 1:
            why = "no user" if not ids else f"{len(ids)} different users"
            tally.skipped[f"human steps but {why} recorded for the agent"] += 1
        else:
            attrs = dict(base, control="human", player_permanent_id=ids[0])
            trial = Trial(_stem(ep, agent, False), player_name(ids[0]), attrs,
                          lambda s=runs[HUMAN]: iter(s))  # fmt: skip
            out.append((trial, SOURCE))
    if not runs[HUMAN] and not runs[AI]:
        tally.skipped["never under human control"] += 1
    return out


def _done(path: Path, overwrite: bool) -> bool:
    """Whether ``path`` is already an import to keep (refusing what is not a recording)."""
    remove_orphan_tmp(path)
    if not path.exists():
        return False
    if not path.is_file():
        raise InvadersError(f"{path} exists and is not a regular file")
    if overwrite:
        return False
    if not _already_imported(path):
        raise InvadersError(f"{path} exists and is not an import; pass --overwrite")
    return True


def import_dataset(root: str | os.PathLike, out_dir: str | os.PathLike, opts: Options) -> Tally:
    """Import the episodes ``opts`` selects from the CrowdPlay folder ``root`` into
    ``out_dir/<name>.h5``, one recording per episode and kind of control; returns the tally.

    Restartable per episode; the database and the selection are read in full before anything
    is written, and a refused episode leaves no file (nor an empty folder it made) behind."""
    root, out = Path(root), Path(out_dir)
    check_options(opts)
    if not root.is_dir():
        raise InvadersError(f"{root}: no such folder (expected the unpacked CrowdPlay dataset)")
    db = read_database(root)
    chosen, left_out = select(db, opts)
    if not chosen:
        raise InvadersError(
            f"{db.path} holds no episodes of {', '.join(opts.games)} that the options select"
        )
    paths = {ep.episode_id: find_trajectory(root, ep.episode_id) for ep in chosen}
    if out.exists() and not out.is_dir():
        raise InvadersError(f"--out {out} exists and is not a folder")
    created = not out.exists()
    writable_folder(out)
    try:
        return _import_all(chosen, paths, out, root, opts, left_out)
    except BaseException:
        if created:
            with contextlib.suppress(OSError):
                out.rmdir()
        raise


def _import_all(chosen, paths, out: Path, root: Path, opts: Options, left_out) -> Tally:
    tally = Tally()
    t0 = time.perf_counter()
    for k, ep in enumerate(chosen, 1):
        head = f"[{k}/{len(chosen)}] {ep.episode_id}"
        human = out / f"{_stem(ep, opts.agent, False)}.h5"
        if _done(human, opts.overwrite):
            tally.already += 1
            print(f"{head}: already imported, skipped", flush=True)
            continue
        try:
            traj = read_trajectory(paths[ep.episode_id], opts.agent)
        except NoSuchAgent as exc:
            tally.skipped[f"no agent {opts.agent} in the game"] += 1
            print(f"{head}: no agent {opts.agent} (it has {exc}), skipped", flush=True)
            continue
        tally.episodes += 1
        trials = _trials(ep, traj, opts, tally, root)
        if not trials:
            print(f"{head}: nothing to import for {opts.agent}, skipped", flush=True)
        for trial, source in trials:
            path = out / f"{trial.name}.h5"
            if _done(path, opts.overwrite):
                continue
            results = write_trial(trial, path, source)
            tally.files += 1
            tally.recorded += len(results)
            tally.frames += sum(r.frames for r in results)
            kinds = []
            for src, r in zip(trial.episodes(), results, strict=True):
                if r.replayable:
                    tally.verified += 1
                    kinds.append("verified")
                else:
                    why = _unverified_reason(src.attrs, r)
                    tally.unverified[why] += 1
                    kinds.append(f"unverified ({why})")
            rate = tally.frames / max(time.perf_counter() - t0, 1e-9)
            print(f"{head} -> {path.name}: {sum(r.frames for r in results)} frames, "
                  f"{', '.join(kinds)}  [{rate:,.0f} frames/s]", flush=True)  # fmt: skip
        del traj
    _report(tally, left_out, out)
    return tally


def _report(tally: Tally, left_out: collections.Counter, out: Path) -> None:
    def reasons(counter: collections.Counter) -> str:
        return "; ".join(f"{n} {why}" for why, n in counter.most_common() if n)

    unverified = sum(tally.unverified.values())
    line = (
        f"imported {plural(tally.episodes, 'CrowdPlay episode')} ({tally.already} already "
        f"there) into {plural(tally.files, 'file')}: {plural(tally.recorded, 'episode')}, "
        f"{tally.verified} verified, {unverified} unverified"
    )
    if unverified:
        line += f" ({reasons(tally.unverified)})"
    print(f"{line}, {plural(tally.frames, 'frame')} -> {out}")
    if sum(tally.skipped.values()):
        print(f"skipped: {reasons(tally.skipped)}")
    if sum(tally.dropped_steps.values()):
        print(f"steps not imported: {reasons(tally.dropped_steps)}")
    if sum(left_out.values()):
        print(f"not selected: {reasons(left_out)}")
