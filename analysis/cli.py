"""``invaders rollout``, ``evaluate`` and ``view`` (listed in ``invaders.cli.COMMANDS``)."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from pathlib import Path

from analysis.cluster import add_cluster_flag, add_episodes_per_task_flag
from analysis.plan import DEFAULT_LAMBDA_BATCH
from collector.errors import InvadersError
from collector.text import plural


def _add_workers_flag(p) -> None:
    p.add_argument(
        "--workers",
        default="auto",
        help="processes that step the envs at once: a number, or auto (one per CPU core, at "
        "most one per env; 1 steps them in this process). The rollouts are the same either way",
    )


def _add_hybrid_flag(p, help: str) -> None:
    p.add_argument(
        "--hybrid",
        nargs=2,
        metavar=("POLICY_RUN", "DISC_RUN"),
        default=None,
        help=f"{help}. POLICY_RUN is an a2c run as in the thesis (5.4), or any bc or gail run; "
        "DISC_RUN is a discriminator run, or a gail run (its own discriminator)",
    )


def _add_lam_flag(p) -> None:
    p.add_argument("--lam", type=float, default=1.0, help="the hybrid's lambda (default 1)")


def _workers(value: str, envs: int) -> int:
    from collector.errors import InvadersError

    if value == "auto":
        return max(1, min(os.cpu_count() or 1, envs))
    try:
        n = int(value)
    except ValueError:
        n = 0
    if n < 1:
        raise InvadersError(f"--workers must be auto or a number of at least 1, not {value!r}")
    return n


def add_rollout(p) -> None:
    p.description = (
        "Run a policy for N episodes through the project's environment (an agent's own: the one "
        "it was trained in) and save them as recordings (source agent:<name>), one file per "
        "env: OUT/<name>-envNN.h5. Episode k uses game seed S+k and its own action stream "
        "(seeded by S and k), so it does not depend on --envs or --workers."
    )
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--agent", metavar="RUN", help="an a2c, bc or gail run (or checkpoint)")
    who.add_argument(
        "--scripted",
        metavar="POLICY",
        default=None,
        help="a scripted player: move_to_shield, shield_shoot or random (with --epsilon)",
    )
    _add_hybrid_flag(who, "the hybrid of eq. 5.1 from a policy run and a discriminator run")
    p.add_argument("--epsilon", type=float, default=0.0, help="--scripted noise (default 0)")
    _add_lam_flag(p)
    p.add_argument(
        "--hybrid-temperature",
        type=float,
        default=1.0,
        metavar="T",
        help="NOT from the thesis: the hybrid's r = -ln(1 - sigmoid(logit / T)) (default 1, the "
        "thesis's r)",
    )
    p.add_argument("--episodes", type=int, default=10, help="episodes (default 10)")
    p.add_argument("--envs", type=int, default=8, help="envs played at once (default 8)")
    p.add_argument("--seed", type=int, default=0, help="seed of episode 0 (default 0)")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the recordings")
    p.add_argument("--name", default=None, help="name for the source and files")
    p.add_argument("--frames", action="store_true", help="store RGB frames too")
    p.add_argument("--overwrite", action="store_true", help="replace existing files")
    _add_workers_flag(p)
    p.add_argument("--device", default="auto", help="auto, cpu or cuda (default auto)")
    add_cluster_flag(p)
    add_episodes_per_task_flag(p, takeover=True)
    _add_takeover_flags(p)
    p.set_defaults(func=cmd_rollout)


def _add_takeover_flags(p) -> None:
    """``--from-human``: continuations of people's games (issue 37, docs/takeover.md)."""
    p.add_argument(
        "--from-human",
        metavar="DATA",
        default=None,
        help="continue people's games instead of playing whole ones: --steps agent steps from "
        "each of --starts moments drawn (with --seed) from the recordings at DATA, into "
        "OUT/<name>-takeover.h5 (docs/takeover.md)",
    )
    p.add_argument("--starts", type=int, default=None, metavar="N", help="--from-human starts")
    p.add_argument(
        "--steps", type=int, default=None, metavar="K", help="--from-human agent steps per start"
    )
    p.add_argument(
        "--sampling",
        choices=("uniform", "phase"),
        default="uniform",
        help="--from-human starts: uniform over agent steps, or even over the game phases "
        "(aliens left) (default uniform)",
    )


def add_evaluate(p) -> None:
    from analysis.plan import EvaluationPlan
    from collector.settings import add_flags

    p.description = (
        "Record rollouts of each agent (and of a hybrid at each lambda), compute the chapter 4 "
        "statistics against the human data, and write table.csv, table.md, plots/*.png and "
        "rollouts/ under --out. Each agent plays in the environment it was trained in."
    )
    p.add_argument("--out", required=True, metavar="RESULTS_DIR")
    add_flags(p, EvaluationPlan, "what to evaluate (evaluate.json records it)")
    g = p.add_argument_group("how to run it (the tables are the same; --resume may change these)")
    g.add_argument("--overwrite", action="store_true", help="replace existing results")
    g.add_argument(
        "--resume",
        action="store_true",
        help="finish an interrupted evaluation in --out with its own arguments (a flag above "
        "may be repeated only with its recorded value); complete rows are read back",
    )
    _add_workers_flag(g)
    g.add_argument(
        "--lambda-batch",
        type=int,
        default=DEFAULT_LAMBDA_BATCH,
        metavar="N",
        help=f"hybrid rows played together, one forward pass of the policy and one of the "
        f"discriminator per step for all of them (each row has --envs emulators; default "
        f"{DEFAULT_LAMBDA_BATCH})",
    )
    g.add_argument("--device", default="auto", help="auto, cpu or cuda (default auto)")
    g.add_argument(
        "--verbose",
        action="store_true",
        help="print the whole table.md (every column, the intervals and the notes), not the "
        "summary of its headline columns",
    )
    add_cluster_flag(g)
    add_episodes_per_task_flag(g)
    p.set_defaults(func=cmd_evaluate)


def cmd_evaluate(args: argparse.Namespace) -> int:
    import dataclasses

    from analysis.cluster import cluster_rollouts, import_ray
    from analysis.evaluate import MANIFEST, load_manifest, run_evaluation
    from analysis.plan import EvaluationPlan, resumed_plan
    from models.common import resolve_device

    device = resolve_device(args.device)
    names = [f.name for f in dataclasses.fields(EvaluationPlan)]
    given = {k: getattr(args, k) for k in names if hasattr(args, k)}
    if args.resume:
        if args.overwrite:
            raise InvadersError("--resume finishes the results in --out; drop --overwrite")
        saved = load_manifest(args.out)["args"]
        plan = resumed_plan(saved, given, Path(args.out) / MANIFEST)
    else:
        plan = EvaluationPlan.make(**given)
    if plan.per_player:
        return _evaluate_per_player(args, plan, device)
    if args.cluster is not None:
        import_ray()  # without Ray: refused before anything is written
    try:
        with cluster_rollouts(args.cluster, device, args.episodes_per_task) as executor:
            rows = run_evaluation(
                plan,
                args.out,
                device=device,
                overwrite=args.overwrite,
                resume=args.resume,
                workers=_workers(args.workers, plan.num_envs),
                executor=executor,
                lambda_batch=args.lambda_batch,
            )
    except KeyboardInterrupt:
        return _interrupted_evaluation(args.out, "rows")
    print_results(args, rows, plan.bootstrap)
    return 0


def print_results(args: argparse.Namespace, rows, bootstrap: int) -> None:
    """The summary of the table (its headline columns, where the rest is), or with
    ``--verbose`` the whole of ``table.md``."""
    from analysis.table import summary, table_notes

    out = Path(args.out)
    if getattr(args, "verbose", False):
        print((out / "table.md").read_text())
        print(f"{plural(len(rows), 'row')} written to {out}/table.csv and table.md")
        return
    print(summary(rows, out, bootstrap=bootstrap, notes=table_notes(out)), end="")


def _interrupted_evaluation(out: str, kept: str) -> int:
    print(
        f"\ninterrupted: finished {kept} are kept; resume with: invaders evaluate --out "
        f"{out} --resume",
        file=sys.stderr,
    )
    return 130


def _evaluate_per_player(args: argparse.Namespace, plan, device) -> int:
    from analysis.per_player import run_per_player

    if args.cluster is not None:
        raise InvadersError("--per-player plays its rows here; drop --cluster")
    try:
        results = run_per_player(
            plan,
            args.out,
            device=device,
            overwrite=args.overwrite,
            resume=args.resume,
            workers=_workers(args.workers, plan.num_envs),
        )
    except KeyboardInterrupt:
        return _interrupted_evaluation(args.out, "rollouts")
    text = (Path(args.out) / "per_player.md").read_text()
    if not getattr(args, "verbose", False):  # the table and the overall lines, not the note
        from analysis.per_player import NOTE

        text = text.replace(f"\n{NOTE}\n", "\n")
    print(text)
    print(
        f"{plural(len(results), 'player')} written to {args.out}/per_player.md (with the notes "
        "on how to read it) and players/"
    )
    return 0


def add_judgements(p) -> None:
    p.description = (
        "Read the answers files of `invaders judge` and print the report: per source the share "
        "of its clips judged human (Wilson 95% interval, number of answers), per judge the "
        "accuracy and d'. With --out, also write judgements.md and judgements.csv there. "
        "(`invaders evaluate ... --judgements FILES` adds the same shares to the table.)"
    )
    p.add_argument(
        "files",
        nargs="+",
        metavar="FILES",
        help="answers files of invaders judge, or folders (every judgements.jsonl below: the "
        "--out folders of several study servers)",
    )
    p.add_argument("--out", default=None, metavar="DIR", help="write judgements.md/.csv here")
    p.add_argument("--overwrite", action="store_true", help="replace a report already in --out")
    p.set_defaults(func=cmd_judgements)


def cmd_judgements(args: argparse.Namespace) -> int:
    from analysis.judgements import read_judgements

    report = read_judgements(args.files)
    if args.out is not None:
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            raise InvadersError(f"--out {out} exists and is not a folder")
        for name in ("judgements.md", "judgements.csv"):
            target = out / name
            if target.exists() and (not args.overwrite or not target.is_file()):
                raise InvadersError(
                    f"{target} already exists; pass --overwrite to replace it"
                    if target.is_file()
                    else f"{target} exists and is not a regular file"
                )
        written = report.write(out)
        print(f"wrote {', '.join(map(str, written))}", file=sys.stderr)
    print(report.markdown(), end="")
    return 0


def add_view(p) -> None:
    p.description = (
        "Stream a human episode and an agent's episode (from the same seed) into rerun on one "
        "timeline: both screens, score, lives, actions, the agent's action probabilities, and "
        "with a discriminator -ln(1 - D) and ln pi(human action). With --at SECONDS, the "
        "person's next --steps agent steps and the agent's, both from that recorded moment."
    )
    p.add_argument("human_file", help="the human recording")
    p.add_argument("--episode", type=int, default=None, help="which episode (default: first)")
    who = p.add_mutually_exclusive_group()
    who.add_argument(
        "--agent",
        metavar="RUN",
        default=None,
        help="an a2c, bc or gail run: plays the human episode's seed",
    )
    _add_hybrid_flag(who, "the hybrid of eq. 5.1 (at --lam) in place of --agent")
    _add_lam_flag(p)
    p.add_argument(
        "--rollout",
        metavar="FILE",
        default=None,
        help="a rollout recording to show instead of playing the agent",
    )
    p.add_argument(
        "--discriminator",
        metavar="DISC_RUN",
        default=None,
        help="discriminator for -ln(1 - D) (a GAIL --agent brings its own)",
    )
    p.add_argument(
        "--max-steps", type=int, default=None, help="stream only the first N agent steps"
    )
    out = p.add_mutually_exclusive_group()
    out.add_argument("--save", metavar="OUT.rrd", default=None, help="write an .rrd file")
    out.add_argument(
        "--serve",
        action="store_true",
        help="serve a web viewer (and the data over gRPC) until Ctrl-C, for a browser elsewhere",
    )
    p.add_argument("--web-port", type=int, default=9090, help="--serve's web port (9090)")
    p.add_argument("--grpc-port", type=int, default=9876, help="--serve's data port (9876)")
    p.add_argument(
        "--screenshot",
        metavar="OUT.png",
        default=None,
        help="render the view in a headless viewer and save it as a PNG (needs a Vulkan driver; "
        "with --save the .rrd is kept too)",
    )
    p.add_argument(
        "--screenshot-step",
        metavar="STEP",
        type=int,
        default=None,
        help="agent step the --screenshot shows (default: the end)",
    )
    p.add_argument(
        "--at",
        metavar="SECONDS",
        type=float,
        default=None,
        help="a takeover: the person's next --steps agent steps and the agent's, both from the "
        "emulator state at the recorded moment nearest SECONDS of the episode (needs --agent "
        "or --hybrid)",
    )
    p.add_argument(
        "--steps",
        metavar="K",
        type=int,
        default=None,
        help="agent steps each side plays from --at (default 128)",
    )
    p.add_argument(
        "--timeout",
        metavar="SECONDS",
        type=float,
        default=90.0,
        help="how long --screenshot waits for the headless viewer (default %(default)g)",
    )
    p.add_argument("--device", default="auto", help="auto, cpu or cuda (default auto)")
    p.set_defaults(func=cmd_view)


def cmd_view(args: argparse.Namespace) -> int:
    from analysis.view import view
    from models.common import resolve_device

    steps = view(
        args.human_file,
        episode=args.episode,
        agent=args.agent,
        hybrid=tuple(args.hybrid) if args.hybrid else None,
        lam=args.lam,
        rollout_file=args.rollout,
        discriminator=args.discriminator,
        save=args.save,
        serve=args.serve,
        web_port=args.web_port,
        grpc_port=args.grpc_port,
        screenshot=args.screenshot,
        at_step=args.screenshot_step,
        screenshot_timeout_s=args.timeout,
        max_steps=args.max_steps,
        at_seconds=args.at,
        steps=args.steps,
        device=resolve_device(args.device),
    )
    what = plural(steps, "agent step") + (f" from {args.at:g} s" if args.at is not None else "")
    print(f"streamed {what}" + (f" to {args.save}" if args.save else ""))
    if args.screenshot:
        print(f"screenshot of the viewer written to {args.screenshot}")
    return 0


def rollout_spec(args: argparse.Namespace):
    """The policy spec of ``invaders rollout``'s --agent / --hybrid / --scripted."""
    from analysis.rollout import ScriptedSpec
    from collector.env import EnvConfig
    from models.policy import CheckpointRef, HybridSpec, agent_spec

    if args.scripted:
        return ScriptedSpec(args.scripted, args.epsilon)
    if args.hybrid:
        policy, disc = (CheckpointRef.of(run) for run in args.hybrid)
        return HybridSpec(policy, disc, args.lam, args.hybrid_temperature)
    return agent_spec(args.agent, EnvConfig())  # uniform plays the default env (B.1)


def cmd_rollout(args: argparse.Namespace) -> int:
    from analysis.cluster import LocalRollouts, RolloutJob, cluster_rollouts
    from analysis.rollout import RolloutInterrupted, RolloutOptions
    from collector.env_pool import EnvWorkers
    from collector.recording import Recording
    from models.common import resolve_device
    from models.policy import build

    device = resolve_device(args.device)
    spec = rollout_spec(args)
    if args.from_human is not None:
        from analysis.takeover import cmd_takeover

        if not args.cluster:
            return cmd_takeover(args, spec, device)
        import functools

        from analysis.cluster_takeover import TakeoverInterrupted, takeover_on_cluster

        play = functools.partial(  # the same file, played as Ray tasks (docs/cluster.md)
            takeover_on_cluster,
            address=args.cluster,
            spec=spec,
            per_task=args.episodes_per_task,
            device=str(device),
        )
        try:
            return cmd_takeover(args, spec, device, play=play)
        except TakeoverInterrupted as stop:
            print(
                f"\ninterrupted: {stop.kept} of {stop.total} continuations came back and are "
                f"kept in {stop.parts}; the same command plays the rest",
                file=sys.stderr,
            )
            return 130
    if args.starts is not None or args.steps is not None:
        raise InvadersError("--starts and --steps go with --from-human DATA")
    options = RolloutOptions(
        episodes=args.episodes,
        num_envs=args.envs,
        seed=args.seed,
        name=args.name,
        store_frames=args.frames,
        overwrite=args.overwrite,
    )
    job = RolloutJob(spec, Path(args.out), options)
    build(spec, device)  # a bad checkpoint fails here, before a cluster or a file is touched
    workers = _workers(args.workers, min(args.envs, args.episodes))
    try:
        if args.cluster or args.episodes_per_task is not None:
            with cluster_rollouts(args.cluster, device, args.episodes_per_task) as executor:
                paths = executor.result(executor.submit(job))
        else:
            with EnvWorkers(workers) if workers > 1 else contextlib.nullcontext() as pool:
                local = LocalRollouts(pool, device=device, keep_finished_on_interrupt=True)
                paths = local.result(job)
    except RolloutInterrupted as stop:
        where = ", ".join(p.name for p in stop.paths) or "no file"
        print(
            f"\ninterrupted: the {stop.episodes} finished episodes are kept in {where} under "
            f"{args.out}; the episodes in progress were dropped",
            file=sys.stderr,
        )
        return 130
    scores = []
    for path in paths:
        with Recording(path) as rec:
            scores += [e.score for e in rec]
    print(
        f"recorded {plural(len(scores), 'episode')} of {job.name} in {args.out}: mean score "
        f"{sum(scores) / len(scores):.1f} (files {paths[0].name} ... {paths[-1].name})"
    )
    return 0


# -- invaders identify ---------------------------------------------------------------------------
def add_identify(p) -> None:
    from collector.settings import add_flags
    from models.configs import IdentifyConfig
    from models.training import add_data_flags

    p.description = (
        "NOT from the thesis: who played this? `identify train` learns to name the player of "
        "a clip of play (the recordings' player attribute) from the agent view and actions, on "
        "a split by episode within each player, and writes RUN/report.json and report.md "
        "(held-out top-1 and top-3 accuracy with 95%% intervals, a confusion matrix). "
        "`identify predict` names the player of each episode of recordings."
    )
    sub = p.add_subparsers(dest="identify_command", metavar="STEP", required=True)
    t = sub.add_parser(
        "train",
        help="train a player identifier on recordings",
        description="Train a player identifier (models.identify): a logistic regression on "
        "features of 15-s clips (actions, rhythm, the ship's track, the screen). Ctrl-C "
        "saves; --resume continues.",
        usage="%(prog)s --out RUN --data PATH [PATH ...] [options]\n"
        "       %(prog)s --out RUN --resume [options]",
    )
    t.add_argument("--out", required=True, metavar="RUN", help="run folder")
    add_data_flags(t, by_player=True)
    t.add_argument("--device", default="auto", help="auto, cpu or cuda (default auto)")
    t.add_argument("--resume", action="store_true", help="continue the run in --out")
    t.add_argument("--overwrite", action="store_true", help="start --out afresh")
    add_flags(t, IdentifyConfig, "settings")
    t.set_defaults(func=_identify("cmd_identify_train"))
    q = sub.add_parser(
        "predict",
        help="name the player of each episode of recordings",
        description="One line per episode: file, episode, the predicted player (or "
        "'unknown' when at least half its 15-s clips are none of the identifier's players), "
        "the top probability (the mean over the clips), the top 3, and 'seen' for an episode "
        "the identifier was trained on.",
    )
    q.add_argument("run", metavar="RUN", help="an identify train run folder (or its checkpoint)")
    q.add_argument("files", nargs="+", metavar="FILES", help="recordings (files or folders)")
    q.add_argument("--json", action="store_true", help="print the answers as JSON")
    q.add_argument("--clips", action="store_true", help="one line per clip: its answer")
    q.add_argument("--device", default="auto", help="auto, cpu or cuda (default auto)")
    q.set_defaults(func=_identify("cmd_identify_predict"))


def _identify(name: str):
    def run(args):
        from analysis import identify

        return getattr(identify, name)(args)

    return run
