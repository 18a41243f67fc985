"""``invaders train a2c|bc|gail|discriminator``.

Each algorithm's flags are built from its config dataclass in :mod:`models.configs` (the
defaults are the thesis's); nothing here imports torch until a run starts, so ``--help`` is
quick. The run itself is :func:`models.loop.fit` on the algorithm's object.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib
import sys
import types
import typing
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from collector.cli import ENV_FLAGS, env_config_from
from collector.errors import InvadersError
from collector.outputs import write_json
from collector.text import plural
from models.configs import CONFIGS, Config, flag_name

if TYPE_CHECKING:  # imported where used: the CLI's startup stays light
    from models.common import RunDir
    from models.loop import Interrupted

HELPS = {
    "a2c": "advantage actor-critic on the shaped reward (thesis 2.2.2, B.3)",
    "bc": "behavioural cloning from recordings (2.3.1)",
    "gail": "GAIL with an A2C or TRPO generator (2.3.2, 3.1, B.2; --beta for 5.3)",
    "discriminator": "the hybrid agent's discriminator: a trained agent vs data (5.4.1, B.4)",
}
#: the field that says how long to train (the one setting --resume may change)
LENGTH = {
    "a2c": "steps",
    "bc": "updates",
    "gail": "steps",
    "discriminator": "iterations",
    "identify": "updates",
}
#: settings that change how a run computes, not what: --resume may change them too
HOW_NOT_WHAT = {"disc_overlap"}


class _Renamed(argparse.Action):
    """A flag that was renamed: refused in one sentence that names the new one."""

    def __init__(self, option_strings, dest, new_flag: str = "", **kw):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kw)
        self.new_flag = new_flag

    def __call__(self, parser, namespace, values, option_string=None):
        raise InvadersError(f"{option_string} is now {self.new_flag}; give that instead")


def add_config_flags(
    p: argparse.ArgumentParser, config_cls: type, title: str = "hyperparameters"
) -> None:
    """One flag per field of a config dataclass: its type, help and default; ``--x/--no-x``
    for booleans, the choices of a ``Literal``, several values for a list, and whatever the
    field's ``cli`` metadata says (see :func:`models.configs.option`). Unset flags stay out of
    the namespace, so ``--resume`` can tell what was given."""
    g = p.add_argument_group(title)
    hints = typing.get_type_hints(config_cls)
    for f in dataclasses.fields(config_cls):
        kind = hints[f.name]
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        shown = f"{default:,}" if type(default) is int else str(default)
        hidden = default is None or default == [] or default is False
        kw: dict[str, Any] = {
            "dest": f.name,
            "default": argparse.SUPPRESS,
            "help": f.metadata["help"] + ("" if hidden else f" (default {shown})"),
        }
        optional = typing.get_origin(kind) in (typing.Union, types.UnionType)
        base = next(a for a in typing.get_args(kind) if a is not type(None)) if optional else kind
        if kind is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(kind) is Literal:
            kw["choices"] = typing.get_args(kind)
        elif typing.get_origin(base) is list:
            (item,) = typing.get_args(base)
            kw.update(type=item, nargs="+")
        else:
            kw["type"] = base
            kw["metavar"] = "N" if base is int else "X"
        kw.update({k: v for k, v in f.metadata.get("cli", {}).items() if k != "flag"})
        if kw.get("action") in ("append", "store_true"):
            kw.pop("nargs", None)
        if kw.get("action") == "store_true":
            kw.pop("type", None)
            kw.pop("metavar", None)
        g.add_argument(flag_name(f), **kw)
        if "formerly" in f.metadata:
            old = "--" + f.metadata["formerly"].replace("_", "-")
            g.add_argument(old, action=_Renamed, new_flag=flag_name(f), help=argparse.SUPPRESS)


def add_train(p: argparse.ArgumentParser) -> None:
    from collector.cli import add_env_options

    p.description = (
        "Train headless. A run folder holds config.json, metrics.csv (one row per update), "
        "checkpoint.pt and data.json. Ctrl-C saves a checkpoint after the update in progress; "
        "--resume continues exactly."
    )
    algos = p.add_subparsers(dest="algorithm", metavar="ALGORITHM", required=True)
    for name, config_cls in CONFIGS.items():
        usage = None
        if name != "a2c":  # --data is required, except that --resume reads data.json's
            agent = " --agent POLICY_RUN" if name == "discriminator" else ""
            usage = (
                f"%(prog)s --out RUN_DIR --data PATH [PATH ...]{agent} [options]\n"
                f"       %(prog)s --out RUN_DIR --resume{agent} [--data PATH ...] [options]"
            )
        a = algos.add_parser(name, help=HELPS[name], description=HELPS[name], usage=usage)
        a.add_argument("--out", required=True, metavar="RUN_DIR", help="run folder")
        if name == "a2c":
            add_env_options(a, suppress=True)
        else:
            add_data_flags(a)
        if name == "discriminator":
            a.add_argument(
                "--agent",
                required=True,
                metavar="POLICY_RUN",
                help="the trained agent whose play the discriminator learns to tell from the "
                "data: an a2c run as in the thesis (5.4.1), or a bc or gail run (or its "
                "checkpoint); config.json records it",
            )
        a.add_argument("--device", default="auto", help="auto, cpu or cuda (default auto)")
        a.add_argument("--resume", action="store_true", help="continue the run in --out")
        a.add_argument("--overwrite", action="store_true", help="start --out afresh")
        add_config_flags(a, config_cls, "hyperparameters (defaults: the thesis's)")
        a.set_defaults(func=cmd_train)


#: --val-fraction when not given (a run's data.json records the one it used)
VAL_FRACTION = 0.1


def add_data_flags(a: argparse.ArgumentParser, by_player: bool = False) -> None:
    """The recordings a run learns from: ``--data``, ``--player``, ``--exclude-player``,
    ``--source`` and the validation split."""
    a.add_argument(
        "--data",
        nargs="+",
        default=None,
        metavar="PATH",
        help="recordings to learn from: files and/or folders (required; on --resume "
        "the run's data.json gives them, and --data given must be the same)",
    )
    a.add_argument(
        "--player",
        nargs="+",
        default=None,
        help="only these players, e.g. --player P03 for an imitator of one person",
    )
    a.add_argument(
        "--exclude-player",
        nargs="+",
        default=None,
        metavar="PLAYER",
        help="leave these players out, e.g. to evaluate on players the run never saw "
        "(data.json records them; on --resume the run's own)",
    )
    a.add_argument(
        "--source",
        nargs="+",
        default=None,
        help="only these sources, e.g. human or scripted",
    )
    add_split_flags(a, by_player)


def add_split_flags(a: argparse.ArgumentParser, by_player: bool = False) -> None:
    """``--val-fraction`` and (unless the split is always by player) ``--val-per-player``."""
    a.add_argument(
        "--val-fraction",
        type=float,
        default=None,
        metavar="X",
        help=f"share of episodes held out for validation (default {VAL_FRACTION})",
    )
    if not by_player:
        a.add_argument(
            "--val-per-player",
            action="store_true",
            help="hold out that share of EACH player's episodes (at least one of each player "
            "with two or more), the same ones whichever players a run keeps: train a pooled "
            "run and per-player runs (--player) with it to compare them on the same held-out "
            "episodes (evaluate --per-player)",
        )


def _split_of(args: argparse.Namespace, run) -> tuple[float, bool]:
    """The validation split: from the flags, or on ``--resume`` the run's own (data.json)."""
    fraction = args.val_fraction
    by_player = getattr(args, "val_per_player", False) or getattr(args, "split_by_player", False)
    saved = run.read_data() if args.resume and run.data_path.exists() else {}
    if "val_fraction" in saved:  # (a run from before data.json recorded it: the flags')
        saved_fraction = saved["val_fraction"]
        saved_by = saved.get("split_by", "episode")
        if type(saved_fraction) not in (int, float) or saved_by not in ("episode", "player"):
            raise InvadersError(f"{run.data_path} is damaged: its validation split is unreadable")
        if fraction is not None and fraction != saved_fraction:
            raise InvadersError(
                f"{run.path} holds out --val-fraction {saved_fraction:g}; resume with that "
                "(or without --val-fraction)"
            )
        if getattr(args, "val_per_player", False) and saved_by != "player":
            raise InvadersError(f"{run.path} was not split by player; drop --val-per-player")
        return float(saved_fraction), saved_by == "player"
    return (VAL_FRACTION if fraction is None else fraction), by_player


def report_interrupted(stop: Interrupted, run: RunDir, command: str) -> int:
    """Say what a Ctrl-C kept and how to continue (``invaders COMMAND --resume``); the exit
    status 130."""
    saved = f"saved {run.checkpoint}" if stop.saved else "kept the last checkpoint"
    print(f"\ninterrupted; {saved}. Continue with: invaders {command} --resume", file=sys.stderr)
    return 130


def build_config(args: argparse.Namespace, run, config_cls: type | None = None) -> Config:
    """The run's config (``config_cls``, default the algorithm's): from the flags, or on
    ``--resume`` from its ``config.json``, where only the training length may change (other
    flags may be repeated with the run's own values)."""
    from models.checkpoint import config_from_saved

    config_cls = config_cls or CONFIGS[args.algorithm]
    names = {f.name for f in dataclasses.fields(config_cls)}
    given = {k: getattr(args, k) for k in names if hasattr(args, k)}
    if given.get("init_from"):  # so that the run names it from any folder
        given["init_from"] = str(Path(given["init_from"]).resolve())
    if not args.resume:
        return config_cls(**given)
    saved = run.read_config()
    if saved.get("kind") != args.algorithm:
        raise InvadersError(f"{run.path} is a {saved.get('kind')} run, not {args.algorithm}")
    cfg = config_from_saved(config_cls, saved["config"], run.config_path)
    length = LENGTH[args.algorithm]
    free = {length} | HOW_NOT_WHAT
    changed = sorted(k for k in set(given) - free if given[k] != getattr(cfg, k))
    if args.algorithm == "a2c":
        env = _a2c_env(args, run)
        asked = env_config_from(args, env)
        changed += [k for k, v in ENV_FLAGS.items() if getattr(asked, v) != getattr(env, v)]
    if changed:
        flags = ", ".join(f"--{k.replace('_', '-')}" for k in changed)
        raise InvadersError(f"--resume continues with the run's own config.json; drop {flags}")
    return cfg.replace(**{k: given[k] for k in free & set(given)})


def load_dataset(args: argparse.Namespace, run):
    """The recordings of ``--data`` (or on ``--resume`` the run's data.json), selected and split
    as the flags (or the run) say: ``(RecordingDataset, its description for data.json)``."""
    from models.data import RecordingDataset

    paths = args.data
    if paths is None:
        if not (args.resume and run.data_path.exists()):
            raise InvadersError("--data is required: the recordings to learn from")
        saved = run.read_data()
        paths = [f["path"] for f in saved["files"]]
    excluded = args.exclude_player
    if args.resume and run.data_path.exists():
        saved_excluded = run.read_data().get("exclude_players", [])
        if not isinstance(saved_excluded, list) or not all(
            isinstance(p, str) for p in saved_excluded
        ):
            raise InvadersError(f"{run.data_path} is damaged: 'exclude_players' is not a list")
        if excluded is not None and sorted(set(excluded)) != sorted(saved_excluded):
            raise InvadersError(
                f"{run.path} was trained with --exclude-player "
                f"{' '.join(saved_excluded) or '(none)'}; resume with the same players left out"
            )
        excluded = saved_excluded
    fraction, by_player = _split_of(args, run)
    data = RecordingDataset(
        paths,
        players=args.player,
        # data.json's files already leave the excluded players out: only --data holds them
        exclude_players=excluded if args.data is not None else None,
        sources=args.source,
        val_fraction=fraction,
        split_by_player=by_player,
        progress=True,
    )
    data.exclude_players = sorted(set(excluded or ()))  # what the run left out, for data.json
    described = data.describe()
    if args.resume and run.data_path.exists():
        saved = run.read_data()
        if saved["env_config"] != described["env_config"]:
            raise InvadersError(
                f"these recordings were made with another environment config "
                f"than the run {run.path}"
            )
        if sorted(f["sha256"] for f in saved["files"]) != sorted(
            f["sha256"] for f in described["files"]
        ):
            raise InvadersError(
                f"these recordings differ from the ones {run.path} was trained on "
                "(data.json); resume with the same --data"
            )
    return data, described


def _a2c_env(args: argparse.Namespace, run):
    from collector.env import EnvConfig

    if args.resume:
        saved = run.read_config().get("env_config")
        if not isinstance(saved, dict):
            raise InvadersError(f"{run.config_path} does not record the run's env_config")
        try:
            return EnvConfig(**saved)
        except TypeError:
            raise InvadersError(f"{run.config_path} has an unreadable env_config") from None
    return env_config_from(args)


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

        env = _a2c_env(args, run)
        train = functools.partial(a2c.train, cfg, run, device, env_config=env)
    else:
        data, described = load_dataset(args, run)
        if args.algorithm == "discriminator":
            from models import discriminator
            from models.policy import AgentSpec, CheckpointRef, build, require_env

            agent = build(AgentSpec(CheckpointRef.of(args.agent)), device)
            require_env(f"the agent {args.agent}", agent.env_config, data.env_config)
            record["agent"] = str(Path(args.agent).resolve())
            trained_against = run.read_config().get("agent") if args.resume else None
            if trained_against not in (None, record["agent"]):
                raise InvadersError(
                    f"{run.path} was trained against the agent {trained_against}; resume with "
                    "that --agent"
                )
            train = functools.partial(discriminator.train, cfg, data, agent, run, device)
        else:
            module = importlib.import_module(f"models.{args.algorithm}")
            train = functools.partial(module.train, cfg, data, run, device)
        if not args.resume:
            run.start()
            write_json(run.data_path, described)
    try:
        done = train(resume=args.resume, record=record)
    except Interrupted as stop:
        more = "" if args.algorithm == "a2c" else " --data ..."
        return report_interrupted(stop, run, f"train {args.algorithm} --out {args.out}{more}")
    unit = {"discriminator": "iteration", "bc": "update"}.get(args.algorithm, "step")
    report_finished(done, unit, run.checkpoint)
    return 0


def report_finished(done: int, unit: str, checkpoint: Path) -> None:
    """A finished run's last line on stdout: the count, the weights its checkpoint keeps (a
    :class:`models.loop.Trained` says which) and where; before it, on stderr, each warning
    of the run in one sentence."""
    for warning in getattr(done, "warnings", ()):
        print(f"warning: {warning}", file=sys.stderr, flush=True)
    kept = getattr(done, "kept", "the last weights")
    print(f"done: {plural(done, unit)}; kept {kept}; checkpoint {checkpoint}")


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
