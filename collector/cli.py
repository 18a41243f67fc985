"""The recording side's commands (play, judge, replay, scripted, cohort, inspect, recover,
import, export): each one's ``add_*`` (its arguments) and ``cmd_*`` (what it does), listed in
the application's command table, :data:`invaders.cli.COMMANDS`, which lives above the three
packages so that ``collector`` names no command of ``models`` or ``analysis``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

from collector.env_config import add_env_options, env_config_from
from collector.errors import InvadersError
from collector.text import plural

ACTION_ABBREV = ("NO", "FI", "RI", "LE", "RF", "LF")


# -- scripted -----------------------------------------------------------------------------------
def cmd_scripted(args: argparse.Namespace) -> int:
    from collector.scripted import print_episode, record_scripted

    results = record_scripted(
        args.policy,
        args.out,
        episodes=args.episodes,
        epsilon=args.epsilon,
        seed=args.seed,
        config=env_config_from(args),
        store_frames=not args.no_frames,
        overwrite=args.overwrite,
        fps=args.fps,
        on_episode=print_episode,
    )
    frames = sum(r.frames for r in results)
    print(f"wrote {args.out}: {plural(len(results), 'episode')}, {plural(frames, 'frame')}")
    return 0


# -- cohort -------------------------------------------------------------------------------------
def cmd_cohort(args: argparse.Namespace) -> int:
    import time

    from collector.cohort import (
        COHORT_EPISODES,
        CohortProgress,
        check_sessions,
        describe_cohort,
        record_cohort,
    )
    from collector.scripted import print_episode

    sessions = check_sessions(args.sessions)
    print(describe_cohort(sessions), file=sys.stderr)
    progress = CohortProgress(time.perf_counter, sessions)

    def on_participant(participant, path, what) -> None:
        if what == "kept":
            progress.kept(participant)
        print(f"{participant.player}: {what} {path}", file=sys.stderr, flush=True)

    def on_episode(result) -> None:
        print_episode(result)
        print(f"  {progress.episode()}", file=sys.stderr, flush=True)

    paths = record_cohort(
        args.out,
        seed=args.seed,
        config=env_config_from(args),
        store_frames=not args.no_frames,
        overwrite=args.overwrite,
        resume=args.resume,
        sessions=sessions,
        on_participant=on_participant,
        on_episode=on_episode,
    )
    files = f" in {len(paths)} session files" if sessions > 1 else ""
    print(
        f"wrote the SYNTHETIC cohort to {args.out}: {len(paths) // sessions} participants, "
        f"{COHORT_EPISODES * sessions} episodes{files} (source scripted:cohort)"
    )
    return 0


# -- play ---------------------------------------------------------------------------------------
def cmd_play(args: argparse.Namespace) -> int:
    from collector.play import PlaySession, print_summary

    session = PlaySession(
        player=args.player,
        out_dir=args.out,
        seed=args.seed,
        scale=args.scale,
        episodes=args.episodes,
        store_frames=not args.no_frames,
        config=env_config_from(args),
        allow_slow=args.allow_slow,
        announce=True,
    )
    print_summary(session.run())
    return 0


# -- judge --------------------------------------------------------------------------------------
def cmd_judge(args: argparse.Namespace) -> int:
    from collector.judge import JudgeWindow

    if args.matched:
        if args.clip_seconds is not None:
            raise InvadersError(
                "--clip-seconds does not go with --matched: a matched clip is the start's "
                "screen and the continuations' K steps"
            )
    elif not args.human or not args.agent:
        raise InvadersError("give the clips' recordings with --human FILES and --agent FILES")
    elif args.paired:
        raise InvadersError("--paired is a design of matched studies: give it with --matched")
    session = JudgeWindow(
        human=args.human or [],
        agent=args.agent or [],
        out=args.out,
        judge=args.judge,
        clips=args.clips,
        clip_seconds=15.0 if args.clip_seconds is None else args.clip_seconds,
        seed=args.seed,
        matched=args.matched,
        design="paired" if args.paired else "unpaired",
        scale=args.scale,
    )
    try:
        summary = session.run()
    except KeyboardInterrupt:
        print(
            f"\ninterrupted: every answer given is saved in {args.out}; run the same command "
            "to resume",
            file=sys.stderr,
        )
        return 130
    for line in summary.lines():
        print(line)
    return 0


# -- replay -------------------------------------------------------------------------------------
def cmd_replay(args: argparse.Namespace) -> int:
    from collector.recording import Recording
    from collector.replay import replay_episode, version_warnings, write_frames

    with Recording(args.file) as rec:
        rec.check_rom()
        if args.show:
            from collector.playback import Playback

            if not len(rec):
                raise InvadersError(f"{rec.path} has no episodes to show")
            first = args.episode if args.episode is not None else rec.episodes[0].index
            Playback(rec, episode=first, scale=args.scale).run()
            return 0
        for warning in version_warnings(rec):
            print(f"warning: {warning}", file=sys.stderr)
        if args.write_frames:
            results = write_frames(rec, args.write_frames, overwrite=args.overwrite)
            for r in results:
                print(f"episode {r.episode.name}  {r.frames} frames  ok")
            print(f"wrote {args.write_frames} with frames")
            return 0
        episodes = [rec.episode(args.episode)] if args.episode is not None else rec.episodes
        failed = 0
        from collector.env import FrameStepper

        stepper = FrameStepper(rec.env_config)
        try:
            for ep in episodes:
                if ep.frames_only_reason():  # imported, not re-simulatable: say so, not a failure
                    print(ep.frames_only_reason())
                    continue
                r = replay_episode(ep, stepper, check_frames=args.verify)
                what = (
                    f"ok (reward, lives, RAM on every frame; {r.checkpoints} screen checkpoints"
                    f"{'; every stored frame' if args.verify and ep.has_frames else ''})"
                    if r.ok
                    else r.describe()
                )
                fps = r.frames / r.seconds if r.seconds else 0.0
                print(
                    f"episode {ep.name}  seed {ep.seed}  score {ep.score}  {ep.length} frames  "
                    f"{what}  [{fps:,.0f} frames/s]"
                )
                failed += not r.ok
        finally:
            stepper.close()
        if failed:
            print(
                f"{failed} of {plural(len(episodes), 'episode')} diverged from {rec.path} "
                "or hold unreadable frames",
                file=sys.stderr,
            )
            return 1
        return 0


# -- inspect ------------------------------------------------------------------------------------
def cmd_inspect(args: argparse.Namespace) -> int:
    import json

    from collector.env_config import ACTION_NAMES
    from collector.recording import Recording, find_recordings, inspect_row

    files, journals, seen = [], [], set()
    for path in args.path:  # one table; a folder with nothing yet is fine beside others
        try:
            found, unfinished = find_recordings(path)
        except InvadersError:
            if len(args.path) == 1 or not Path(path).is_dir():
                raise
            continue
        for f in [*found, *unfinished]:
            if f.resolve() not in seen:  # each file once
                seen.add(f.resolve())
                (journals if f in unfinished else files).append(f)
    if not files and not journals:
        raise InvadersError(f"{', '.join(args.path)} hold no recordings (*.h5)")
    rows = []
    for path in files:
        with Recording(path) as rec:
            rows.extend(
                {**inspect_row(ep), "achieved_fps": ep.attrs.get("achieved_fps")} for ep in rec
            )
    if args.json:
        print(json.dumps({"episodes": rows, "unfinished": [str(j) for j in journals]}, indent=2))
        return 0
    header = [
        "file",
        "ep",
        "source",
        "player",
        "seed",
        "score",
        "shaped",
        "frames",
        "steps",
        "status",
        "fps",
        " ".join(f"{a}%" for a in ACTION_ABBREV),
    ]
    table = []
    for r in rows:
        steps = max(int(r["agent_steps"]), 1)
        hist = " ".join(f"{100 * c / steps:3.0f}" for c in r["actions"].values())
        table.append(
            [
                _short(str(r["file"])),
                r["episode"],
                r["source"],
                r["player"],
                r["seed"],
                r["score"],
                f"{r['shaped_score']:g}",
                r["length"],
                r["agent_steps"],
                r["status"],
                _fps_text(r["achieved_fps"]),
                hist,
            ]
        )
    _print_table(header, table)
    if rows:
        scores = [int(r["score"]) for r in rows]
        print(
            f"{plural(len(rows), 'episode')} in {plural(len(files), 'file')}; "
            f"mean score {sum(scores) / len(rows):.1f}"
        )
        legend = ", ".join(f"{a}={n}" for a, n in zip(ACTION_ABBREV, ACTION_NAMES, strict=True))
        print(f"actions: % of agent steps; {legend}")
        print("fps: the frame rate a live game achieved (60 is real time; - where not recorded)")
    for j in journals:
        print(f"unfinished session: {j} (run 'invaders recover {j}')")
    return 0


# -- import / export (public human datasets, Minari) ----------------------------------------------
def cmd_import(args: argparse.Namespace) -> int:
    """``invaders import agc|atari-head|crowdplay PATH --out DIR``: one recording per source
    trial (CrowdPlay: per episode and kind of control)."""
    crowdplay_only = [flag for flag, given in (
        ("--game", args.game), ("--task", args.task), ("--source", args.source),
        ("--agent", args.agent), ("--humans-only", args.humans_only)) if given]  # fmt: skip
    if crowdplay_only and args.dataset != "crowdplay":
        raise InvadersError(f"{crowdplay_only[0]} is for crowdplay, not {args.dataset}")
    if args.dataset == "crowdplay":
        return _import_crowdplay(args)
    from collector.importers import agc, atari_head
    from collector.importers.common import run_import

    module, source = {"agc": (agc, "human:agc"), "atari-head": (atari_head, "human:atari-head")}[
        args.dataset
    ]
    if args.keep_palette and args.dataset != "agc":
        raise InvadersError("--keep-palette is for agc: Atari-HEAD was recorded in ALE's colours")
    trials = module.trials(args.path, **({"keep_palette": True} if args.keep_palette else {}))
    if args.limit is not None:
        trials = trials[: args.limit]
    run_import(trials, args.out, source, overwrite=args.overwrite)
    return 0


def _import_crowdplay(args: argparse.Namespace) -> int:
    from collector.importers import crowdplay

    if args.keep_palette:
        raise InvadersError("--keep-palette is for agc: CrowdPlay was recorded in ALE's colours")
    opts = crowdplay.Options(
        games=tuple(args.game or ["space_invaders"]),
        tasks=tuple(args.task or ()),
        sources=tuple(args.source or ()),
        agent=args.agent or crowdplay.DEFAULT_AGENT,
        humans_only=args.humans_only,
        limit=args.limit,
        overwrite=args.overwrite,
    )
    crowdplay.import_dataset(args.path, args.out, opts)
    return 0


def add_import(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Turn a downloaded dataset into recordings, one file per source trial (DIR/<trial>.h5). "
        "Each episode is re-simulated in ale-py: where every screen and reward matches it "
        "becomes a verified recording with RAM, else a frames-only episode (replayable = "
        "False). Restartable: trials already imported are skipped."
    )
    p.add_argument("dataset", choices=["agc", "atari-head", "crowdplay"], help="which dataset")
    p.add_argument(
        "path",
        help="the unpacked dataset folder (Atari-HEAD: also the game's .zip; CrowdPlay: the "
        "folder holding dataset.sqlite and the trajectories)",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the recordings")
    p.add_argument(
        "--limit", type=int, default=None, metavar="N", help="only the first N trials (episodes)"
    )
    p.add_argument("--overwrite", action="store_true", help="re-import trials already in DIR")
    p.add_argument(
        "--keep-palette",
        action="store_true",
        help="agc: keep javatari.js's colours instead of mapping each to ALE's colour of the "
        "same TIA register (kept, no AGC screen can match the emulator's, and a discriminator "
        "can tell the data from an agent by its colours alone)",
    )
    cp = p.add_argument_group("crowdplay")
    cp.add_argument("--game", action="append", metavar="GAME",
                    help="CrowdPlay game: space_invaders (the default), space_invaders_2p, "
                    "space_invaders_ai (repeat for several)")  # fmt: skip
    cp.add_argument(
        "--task",
        nargs="+",
        metavar="T",
        help="only these tasks (plain, insideout, outsidein, rowbyrow, left, ...)",
    )
    cp.add_argument(
        "--source",
        nargs="+",
        metavar="S",
        help="only players recruited so (mturk, email, socialmedia)",
    )
    cp.add_argument(
        "--agent",
        metavar="AGENT",
        help="whose actions to import in a two-player game (default game_0>player_0)",
    )
    cp.add_argument("--humans-only", action="store_true",
                    help="drop the steps an AI played instead of splitting them off into "
                    "their own recordings (source agent:crowdplay-ai)")  # fmt: skip
    p.set_defaults(func=cmd_import)


def cmd_export(args: argparse.Namespace) -> int:
    """``invaders export minari RECORDINGS --dataset-id NS/NAME-vN``."""
    from collector.export_minari import export_minari

    path = export_minari(
        args.recordings,
        args.dataset_id,
        observations=args.observations,
        reward=args.reward,
        root=args.root,
        progress=lambda line: print(line, flush=True),
    )
    print(f"wrote Minari dataset {args.dataset_id} at {path}")
    return 0


def add_export(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Write recordings as a Minari dataset (lossless, jpeg_encoding false) that "
        "minari.load_dataset opens; recover_environment() gives the project's env."
    )
    p.add_argument("format", choices=["minari"], help="the dataset format")
    p.add_argument("recordings", help="a recording file or a folder of them")
    p.add_argument("--dataset-id", required=True, metavar="NS/NAME-vN", help="Minari dataset id")
    p.add_argument(
        "--observations",
        choices=["agent", "rgb"],
        default="agent",
        help="agent: 4x84x84 agent steps; rgb: 210x160x3 emulator frames (default agent)",
    )
    p.add_argument(
        "--reward",
        choices=["shaped", "raw"],
        default="shaped",
        help="thesis B.1 shaped reward or the game's raw reward (default shaped)",
    )
    p.add_argument(
        "--root",
        default=None,
        metavar="DIR",
        help="Minari's datasets folder (default $MINARI_DATASETS_PATH or ~/.minari/datasets)",
    )
    p.set_defaults(func=cmd_export)


def _fps_text(value: object) -> str:
    """An episode's stored ``achieved_fps`` for the table; anything but a finite number is -."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return "-"
    return f"{value:.1f}"


def _short(path: str) -> str:
    cwd = os.getcwd() + os.sep
    return path[len(cwd) :] if path.startswith(cwd) else path


def _print_table(header: list[str], rows: list[list[object]]) -> None:
    cells = [[str(c) for c in row] for row in [header, *rows]]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    for row in cells:
        print("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())


# -- recover ------------------------------------------------------------------------------------
def cmd_recover(args: argparse.Namespace) -> int:
    from collector.recording import recover

    contents = recover(args.file, overwrite=args.overwrite)
    out = Path(args.file)
    if out.name.endswith(".journal"):
        out = out.with_name(out.name.removesuffix(".journal"))
    partial = sum(ep.end is None for ep in contents.episodes)
    print(
        f"recovered {out}: {plural(len(contents.episodes), 'episode')}"
        f" ({partial} interrupted mid-episode, kept up to its last saved block)"
        + (
            f"; dropped {contents.damaged_bytes} bytes of a torn last write"
            if contents.damaged_bytes
            else ""
        )
        + ("" if not contents.closed else "; the session had closed cleanly")
    )
    for skip in contents.skipped:
        print(f"skipped {skip}")
    if contents.kept_as is not None:
        print(
            f"the journal was kept as {contents.kept_as}: {len(contents.skipped)} damaged or "
            "unusable stretches of it are not in the recording"
        )
    return 0


# -- arguments of each command (see COMMANDS) ----------------------------------------------------
def add_scripted(p: argparse.ArgumentParser) -> None:
    from collector.scripted import POLICIES

    p.description = (
        "Record episodes of a scripted player (thesis 3.2-3.3) in the same format as human "
        "sessions."
    )
    p.add_argument("policy", choices=sorted(POLICIES), help="which scripted player")
    p.add_argument("--episodes", type=int, default=1, help="episodes to play (default 1)")
    p.add_argument(
        "--epsilon",
        type=float,
        default=0.0,
        help="probability of a random action at each agent step (default 0)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of episode 0; episode i uses seed+i")
    p.add_argument("--out", required=True, help="recording file to create (.h5)")
    p.add_argument("--no-frames", action="store_true", help="do not store RGB frames")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.add_argument(
        "--fps",
        type=float,
        default=None,
        help="pace the game at this many frames/s (default: as fast as possible)",
    )
    add_env_options(p)
    p.set_defaults(func=cmd_scripted)


def add_cohort(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Record a SYNTHETIC cohort standing in for the thesis's participants (5.5.1: 39 "
        "episodes from 12 people): 12 scripted players P01..P12 with different styles, one "
        "session file each, DIR/<player>/synthetic-<player>.h5, with source scripted:cohort. "
        "Not human data."
    )
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the 12 session files")
    p.add_argument(
        "--seed", type=int, default=0, help="base seed (participant k, episode i: S+100k+i)"
    )
    p.add_argument(
        "--sessions",
        type=int,
        default=1,
        metavar="K",
        help="NOT from the thesis: each participant plays K sessions of its episodes (K times "
        "the 39; new seeds; session s >= 2 in DIR/<player>/synthetic-<player>-session<s>.h5; "
        "default 1, the thesis's cohort)",
    )
    p.add_argument("--no-frames", action="store_true", help="do not store RGB frames")
    p.add_argument("--overwrite", action="store_true", help="replace the sessions in --out")
    p.add_argument(
        "--resume",
        action="store_true",
        help="keep participants whose complete session is already in --out",
    )
    add_env_options(p)
    p.set_defaults(func=cmd_cohort)


def add_play(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Open a window, play Space Invaders with the keyboard at 60 frames/s, and record every "
        "episode to DIR/<player>/<UTC time>.h5. Arrows or A/D move, Space fires, P pauses, R "
        "restarts the game, Esc ends the session."
    )
    p.add_argument(
        "--player", default=None, help="participant id (asked in the window if not given)"
    )
    p.add_argument(
        "--out",
        default="recordings",
        metavar="DIR",
        help="folder for session files (default %(default)s)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help="seed of episode 0; episode i uses seed+i (default: random)",
    )
    p.add_argument("--scale", type=int, default=4, help="integer window zoom (default 4)")
    p.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="end the session after N episodes (default: until Esc)",
    )
    p.add_argument("--no-frames", action="store_true", help="do not store RGB frames")
    p.add_argument(
        "--allow-slow",
        action="store_true",
        help="record even if the speed test before the session finds that this machine cannot "
        "hold 60 frames/s (the game would run in slow motion; each episode stores its rate); "
        "it also turns off the pause that a game running slow otherwise makes once",
    )
    add_env_options(p)
    p.set_defaults(func=cmd_play)


def add_judge(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Show a judge blind clips from random points of human and agent recordings (half each, "
        "shuffled by --seed) at the game's speed; for each the judge presses H (human) or A "
        "(agent), then 1-3 for how sure. R replays a clip once, P pauses, Esc stops. Every "
        "answer is appended to --out as it is given; run the same command again to resume. "
        "'invaders evaluate --judgements FILE' reports the answers."
    )
    p.add_argument("--human", nargs="+", metavar="RECORDINGS", help="human recordings")
    p.add_argument(
        "--agent", nargs="+", metavar="RECORDINGS", help="agent (or scripted) recordings"
    )
    p.add_argument("--out", required=True, metavar="FILE", help="answers file (JSON lines)")
    p.add_argument("--judge", default=None, help="judge id (asked in the window if not given)")
    p.add_argument("--seed", type=int, default=0, help="draws the clips (default 0)")
    p.add_argument(
        "--clips", type=int, default=20, help="clips in the study, half human (default 20)"
    )
    p.add_argument(
        "--clip-seconds", type=float, default=None, help="seconds of game per clip (default 15)"
    )
    p.add_argument(
        "--matched",
        nargs="+",
        metavar="TAKEOVER_FILES",
        help="a matched study (docs/takeover.md): continuations of 'invaders rollout "
        "--from-human', each judge seeing either the person's own clip or an agent's from each "
        "start (instead of --human and --agent)",
    )
    p.add_argument(
        "--paired",
        action="store_true",
        help="with --matched: show each judge both clips of a start, in a random order",
    )
    p.add_argument("--scale", type=int, default=4, help="integer window zoom (default 4)")
    p.set_defaults(func=cmd_judge)


def add_replay(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Re-simulate every episode from its seed and actions and compare reward, lives and RAM "
        "on every frame and the screen at each checkpoint. Exits 1 if any episode diverges."
    )
    p.add_argument("file", help="recording file (.h5)")
    p.add_argument(
        "--verify",
        action="store_true",
        help="also compare every stored RGB frame with the re-simulated screen",
    )
    p.add_argument("--episode", type=int, default=None, help="only this episode")
    p.add_argument(
        "--write-frames",
        metavar="OUT",
        default=None,
        help="write a copy of FILE with re-simulated RGB frames (for --no-frames files)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    p.add_argument(
        "--show",
        action="store_true",
        help="watch it in a window instead (Space pause, Right step, 1-4 speed "
        "x0.5/x1/x2/x8, N/B next/previous episode, Esc quit)",
    )
    p.add_argument("--scale", type=int, default=4, help="window zoom for --show (default 4)")
    p.set_defaults(func=cmd_replay)


def add_inspect(p: argparse.ArgumentParser) -> None:
    p.description = (
        "A table of episodes: source, player, seed, score, shaped score, length and the "
        "agent-step action histogram."
    )
    p.add_argument(
        "path",
        nargs="+",
        help="recording files or folders of them (several: one table, e.g. the --out folders "
        "of several study servers)",
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=cmd_inspect)


def add_recover(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Build FILE from FILE.journal, keeping every finished episode and all but the last "
        "fraction of a second of the last one."
    )
    p.add_argument("file", help="the recording (x.h5) or its journal (x.h5.journal)")
    p.add_argument("--overwrite", action="store_true", help="replace FILE if it exists")
    p.set_defaults(func=cmd_recover)
