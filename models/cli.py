"""``invaders train a2c|bc|gail|discriminator``: plugged into the ``invaders`` CLI through the
``invaders.commands`` entry point. Each algorithm's hyperparameters become flags whose defaults
are its config dataclass's (the thesis's values)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import typing
from pathlib import Path

from collector.errors import InvadersError

ALGORITHMS = ("a2c", "bc", "gail", "discriminator")
# Fields that are not flags: set from elsewhere (the data, the env).
_NOT_FLAGS = {"env"}


def _configs():
    from models.a2c import A2CConfig
    from models.bc import BCConfig
    from models.discriminator import DiscriminatorConfig
    from models.gail import GAILConfig

    return {
        "a2c": A2CConfig,
        "bc": BCConfig,
        "gail": GAILConfig,
        "discriminator": DiscriminatorConfig,
    }


def _add_config_flags(p: argparse.ArgumentParser, config_cls) -> None:
    g = p.add_argument_group("hyperparameters (defaults: the thesis's)")
    hints = typing.get_type_hints(config_cls)
    for f in dataclasses.fields(config_cls):
        if f.name in _NOT_FLAGS:
            continue
        default = f.default
        kind = hints[f.name]
        if kind == float | None:
            kind = float
        choices = ("a2c", "trpo") if f.name == "generator" else None
        g.add_argument(
            f"--{f.name.replace('_', '-')}",
            dest=f.name,
            type=kind,
            choices=choices,
            default=argparse.SUPPRESS,
            help=f"default {default if default is not None else 'by generator'}",
        )


def register(sub) -> None:
    configs = _configs()
    p = sub.add_parser(
        "train",
        help="train an agent headless (a2c, bc, gail, discriminator)",
        description="Train headless. A run folder holds config.json, "
        "metrics.csv (one row per update), checkpoint.pt and data.json. Ctrl-C "
        "saves a checkpoint; --resume continues exactly.",
    )
    algos = p.add_subparsers(dest="algorithm", metavar="ALGORITHM", required=True)
    helps = {
        "a2c": "advantage actor-critic on the shaped reward (thesis 2.2.2, B.3)",
        "bc": "behavioural cloning from recordings (2.3.1)",
        "gail": "GAIL with an A2C or TRPO generator (2.3.2, 3.1, B.2; --beta for 5.3)",
        "discriminator": "the hybrid agent's discriminator: A2C agent vs data (5.4.1, B.4)",
    }
    for name in ALGORITHMS:
        a = algos.add_parser(name, help=helps[name], description=helps[name])
        a.add_argument("--out", required=True, metavar="RUN_DIR", help="run folder")
        if name != "a2c":
            a.add_argument(
                "--data",
                nargs="+",
                default=None,
                metavar="PATH",
                help="recordings: files and/or folders (from data.json on --resume)",
            )
            a.add_argument("--player", nargs="+", default=None, help="only these players")
            a.add_argument(
                "--source",
                nargs="+",
                default=None,
                help="only these sources, e.g. human or scripted",
            )
            a.add_argument(
                "--val-fraction",
                type=float,
                default=0.1,
                help="share of episodes held out for validation (default 0.1)",
            )
        if name == "discriminator":
            a.add_argument(
                "--agent",
                required=True,
                metavar="A2C_RUN",
                help="the trained A2C run (or its checkpoint)",
            )
        a.add_argument("--device", default="auto", help="auto, cpu or cuda (default auto)")
        a.add_argument("--resume", action="store_true", help="continue the run in --out")
        a.add_argument("--overwrite", action="store_true", help="start --out afresh")
        _add_config_flags(a, configs[name])
        a.set_defaults(func=cmd_train)


def _build_config(args: argparse.Namespace, run, config_cls):
    from models.checkpoint import check_config, config_from_saved

    names = {f.name for f in dataclasses.fields(config_cls)} - _NOT_FLAGS
    given = {k: getattr(args, k) for k in names if hasattr(args, k)}
    if args.resume:
        saved = run.read_config()
        if saved.get("kind") != args.algorithm:
            raise InvadersError(f"{run.path} is a {saved.get('kind')} run, not {args.algorithm}")
        length = "iterations" if "iterations" in names else "steps"
        other = sorted(set(given) - {length})
        if other:
            flags = ", ".join(f"--{k.replace('_', '-')}" for k in other)
            raise InvadersError(f"--resume continues with the run's own config.json; drop {flags}")
        cfg = config_from_saved(config_cls, saved["config"], run.config_path)
        if length in given:
            setattr(cfg, length, given[length])
        return cfg
    return check_config(config_cls(**given), "the options")


def _dataset(args: argparse.Namespace, run):
    from models.data import RecordingDataset

    paths = args.data
    if paths is None:
        if not (args.resume and run.data_path.exists()):
            raise InvadersError("--data is required: the recordings to learn from")
        saved = run.read_data()
        paths = [f["path"] for f in saved["files"]]
    data = RecordingDataset(
        paths,
        players=args.player,
        sources=args.source,
        val_fraction=args.val_fraction,
        progress=True,
    )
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
    else:
        run.data_path.write_text(json.dumps(described, indent=2) + "\n")
    return data


def cmd_train(args: argparse.Namespace) -> int:
    import torch  # noqa: F401  (after models/__init__ set the OpenMP policy)

    from models.common import RunDir, resolve_device

    device = resolve_device(args.device)
    config_cls = _configs()[args.algorithm]
    run = RunDir(args.out, resume=args.resume, overwrite=args.overwrite)
    try:
        return _train(args, run, config_cls, device)
    except InvadersError:
        run.remove_if_empty()  # a refused run leaves no empty folder behind
        raise


def _train(args: argparse.Namespace, run, config_cls, device) -> int:
    from models import a2c, bc, discriminator, gail

    cfg = _build_config(args, run, config_cls)
    try:
        if args.algorithm == "a2c":
            done = a2c.train(cfg, run, device, resume=args.resume)
        else:
            data = _dataset(args, run)
            if hasattr(cfg, "env"):  # the run's env is the recordings' env
                cfg.env = dataclasses.asdict(data.env_config)
            if not args.resume:
                run.write_config(args.algorithm, cfg, {"device": str(device)})
            if args.algorithm == "bc":
                done = bc.train(cfg, data, run, device, resume=args.resume)
            elif args.algorithm == "gail":
                done = gail.train(cfg, data, run, device, resume=args.resume)
            else:
                done = discriminator.train(cfg, data, args.agent, run, device, resume=args.resume)
    except KeyboardInterrupt:
        print(
            f"interrupted; saved {run.checkpoint}. Continue with: invaders train "
            f"{args.algorithm} --out {args.out} --resume",
            file=sys.stderr,
        )
        return 130
    print(
        f"done: {done:,} {'iterations' if args.algorithm == 'discriminator' else 'steps'}; "
        f"checkpoint {Path(run.checkpoint)}"
    )
    return 0
