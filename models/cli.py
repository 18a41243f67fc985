"""``invaders train a2c|bc|gail|discriminator``.

Each algorithm (:data:`models.configs.ALGORITHMS`) gets its flags from its config's settings
(:func:`models.training.add_algorithm_arguments`; the defaults are the thesis's); nothing here
imports torch until a run starts, so ``--help`` is quick. The run itself is
:func:`models.loop.fit` on the algorithm's object.
"""

from __future__ import annotations

import argparse
import functools
import importlib
from pathlib import Path
from typing import Any

from collector.errors import InvadersError
from collector.outputs import write_json
from collector.text import plural
from models.configs import ALGORITHMS
from models.training import (
    a2c_env,
    add_algorithm_arguments,
    build_config,
    load_dataset,
    report_finished,
    report_interrupted,
)


def add_train(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Train headless. A run folder holds config.json, metrics.csv (one row per update), "
        "checkpoint.pt and data.json. Ctrl-C saves a checkpoint after the update in progress; "
        "--resume continues exactly."
    )
    algos = p.add_subparsers(dest="algorithm", metavar="ALGORITHM", required=True)
    for name, entry in ALGORITHMS.items():
        usage = None
        if name != "a2c":  # --data is required, except that --resume reads data.json's
            agent = " --agent POLICY_RUN" if name == "discriminator" else ""
            usage = (
                f"%(prog)s --out RUN_DIR --data PATH [PATH ...]{agent} [options]\n"
                f"       %(prog)s --out RUN_DIR --resume{agent} [--data PATH ...] [options]"
            )
        a = algos.add_parser(name, help=entry.help, description=entry.help, usage=usage)
        add_algorithm_arguments(a, name)
        a.set_defaults(func=cmd_train)


def cmd_train(args: argparse.Namespace) -> int:
    import torch  # noqa: F401  (after models/__init__ set the OpenMP policy)

    from models.common import RunDir, resolve_device

    # Everything is checked and loaded before the run starts: a train that fails on its flags,
    # data or agent leaves no folder behind (and, with --overwrite, the old run in place).
    device = resolve_device(args.device)
    run = RunDir(args.out, resume=args.resume, overwrite=args.overwrite)
    try:
        return _train(args, run, device)
    except (InvadersError, KeyboardInterrupt, OSError):
        run.remove_if_unstarted()  # a refused or failed run leaves no folder without a checkpoint
        raise


def _train(args: argparse.Namespace, run, device) -> int:
    from models.loop import Interrupted

    cfg = build_config(args, run)
    record: dict[str, Any] = {"device": str(device)}
    if args.algorithm == "a2c":
        from models import a2c

        env = a2c_env(args, run)
        train = functools.partial(a2c.train, cfg, run, device, env_config=env)
    else:
        data, described = load_dataset(args, run, cfg.observation)
        if args.algorithm == "discriminator":
            from models import discriminator
            from models.policy import (
                AgentSpec,
                CheckpointRef,
                build,
                require_env,
                require_observation,
            )

            agent = build(AgentSpec(CheckpointRef.of(args.agent)), device)
            require_env(f"the agent {args.agent}", agent.env_config, data.env_config)
            # the agent plays in the discriminator's envs: they show it what D reads
            require_observation(f"the agent {args.agent}", agent.observation, cfg.observation)
            record["agent"] = str(Path(args.agent).resolve())
            trained_against = run.read_config().get("agent") if args.resume else None
            if trained_against not in (None, record["agent"]):
                raise InvadersError(
                    f"{run.path} was trained against the agent {trained_against}; resume with "
                    "that --agent"
                )
            train = functools.partial(discriminator.train, cfg, data, agent, run, device)
        else:
            module = importlib.import_module(ALGORITHMS[args.algorithm].module)
            train = functools.partial(module.train, cfg, data, run, device)
        if not args.resume:
            run.start()
            write_json(run.data_path, described)
    try:
        done = train(resume=args.resume, record=record)
    except Interrupted as stop:
        more = "" if args.algorithm == "a2c" else " --data ..."
        return report_interrupted(stop, run, f"train {args.algorithm} --out {args.out}{more}")
    report_finished(done, ALGORITHMS[args.algorithm].unit, run.checkpoint)
    return 0


# -- invaders cache --------------------------------------------------------------------------
def add_cache(p: argparse.ArgumentParser) -> None:
    from models.cache import AGENT_STEPS

    p.description = (
        "Show the size of the cache that training builds (the agent's view of recorded "
        f"episodes, {AGENT_STEPS}/, under $XDG_CACHE_HOME/invaders-lab or "
        "~/.cache/invaders-lab), by kind; `invaders cache clear` empties it. A cleared "
        "episode's view is built again when a run next needs it."
    )
    p.set_defaults(func=cmd_cache)
    actions = p.add_subparsers(dest="action", metavar="ACTION")
    c = actions.add_parser(
        "clear",
        help="remove the cached files (only those the cache wrote)",
        description="Remove the files the cache wrote; other files, and anything behind a "
        "symbolic link, are left as they are.",
    )
    c.add_argument(
        "--older-than",
        type=float,
        default=None,
        metavar="DAYS",
        help="only files last used more than DAYS days ago",
    )
    c.set_defaults(func=cmd_cache_clear)


def cmd_cache(args: argparse.Namespace) -> int:
    from models.cache import cache_root, format_bytes, usage

    root = cache_root()
    kinds = usage(root)
    if not kinds:
        print(f"the cache in {root} is empty")
        return 0
    width = max(len(k.kind) for k in kinds)
    print(f"the cache in {root}:")
    for k in kinds:
        size = "a symbolic link, not followed" if k.link else format_bytes(k.bytes)
        count = "" if k.link else f" in {plural(k.files, 'file')}"
        print(f"  {k.kind:<{width}}  {size}{count}")
    total = sum(k.bytes for k in kinds)
    print(f"  {'total':<{width}}  {format_bytes(total)}; `invaders cache clear` empties it")
    return 0


def cmd_cache_clear(args: argparse.Namespace) -> int:
    from models.cache import cache_root, clear, format_bytes

    root = cache_root()
    done = clear(root, args.older_than)
    why = {
        "newer": f"used in the last {args.older_than:g} day{'' if args.older_than == 1 else 's'}",
        "in use": "being written by a running command",
        "not ours": "not written by the cache",
    }
    kept = [f"{plural(n, 'entry', 'entries')} {why[k]}" for k, n in (done.kept or {}).items() if n]
    print(
        f"removed {plural(done.removed, 'file')} ({format_bytes(done.removed_bytes)}) from "
        f"{root}" + (f"; kept {', '.join(kept)}" if kept else "")
    )
    return 0
