"""Starting a training run from the command line's settings, for every command that trains
(``invaders train``, ``identify train``, ``sweep train``): the recordings it learns from and their
split, the run's config from its flags or on ``--resume`` from its ``config.json``, the
arguments of one algorithm, and the lines that end a run. No torch until a run loads its data.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from collector.env_config import EnvConfig, add_env_options, env_config_from
from collector.errors import InvadersError
from collector.settings import add_flags, differences, flag_name
from collector.text import plural
from models.configs import algorithm

if TYPE_CHECKING:  # imported where used: the CLI's startup stays light
    from models.common import RunDir
    from models.loop import Interrupted

#: settings that change how a run computes, not what: --resume may change them too
HOW_NOT_WHAT = {"disc_overlap"}
#: config fields that name another run: made absolute, so that the run names it from any folder
RUN_PATHS = ("init_from", "kl_to")
#: --val-fraction when not given (a run's data.json records the one it used)
VAL_FRACTION = 0.1
#: the train flags that are neither settings nor the sweep's own: name -> flag
RUN_FLAGS = {"device": "--device", "agent": "--agent"}


def add_algorithm_arguments(a: argparse.ArgumentParser, name: str) -> None:
    """The arguments of ``invaders train NAME`` (its parser ``a``): the run folder, the data
    (or, for a2c, the environment), the discriminator's agent, and the config's flags."""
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
    add_flags(a, algorithm(name).config, "hyperparameters (defaults: the thesis's)")


def train_flags(name: str) -> dict[str, str]:
    """Every flag of ``invaders train NAME`` but the sweep's own (``--out``, ``--resume``,
    ``--overwrite``), by its name (``batch_size``: ``--batch-size``): the config's settings
    (a nested group's kinds' too), the environment's (a2c) or the data's, the device and agent."""
    flags = dict(_settings_flags(algorithm(name).config))
    if name == "a2c":
        flags.update(_settings_flags(EnvConfig))
    else:
        flags.update((f.removeprefix("--").replace("-", "_"), f) for f in DATA_FLAGS)
    flags["device"] = RUN_FLAGS["device"]
    if name == "discriminator":
        flags["agent"] = RUN_FLAGS["agent"]
    return flags


def _settings_flags(cls: type) -> list[tuple[str, str]]:
    import dataclasses

    out = []
    for f in dataclasses.fields(cls):
        flag = flag_name(f)
        if flag is None:
            continue
        if "kinds" in f.metadata:
            hidden = f.metadata["shared"] + f.metadata["hide"]
            for kind in f.metadata["kinds"].values():
                out += [(k, v) for k, v in _settings_flags(type(kind)) if k not in hidden]
        out.append((flag.removeprefix("--").replace("-", "_"), flag))
    return out


def config_flags(name: str) -> set[str]:
    """The flags of NAME's config (its hyperparameters), which ``train --resume`` takes from
    the run's own config.json."""
    return {flag for _, flag in _settings_flags(algorithm(name).config)}


# -- the recordings a run learns from ------------------------------------------------------------
#: the flags of :func:`add_data_flags`
DATA_FLAGS = ("--data", "--player", "--exclude-player", "--source", "--val-fraction")
DATA_FLAGS += ("--val-per-player",)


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


def load_dataset(args: argparse.Namespace, run, observation: str = "pixels"):
    """The recordings of ``--data`` (or on ``--resume`` the run's data.json), selected and split
    as the flags (or the run) say, seen as ``observation`` (the run's ``--observation``):
    ``(RecordingDataset, its description for data.json)``."""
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
        observation=observation,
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


# -- the run's config ----------------------------------------------------------------------------
def build_config(args: argparse.Namespace, run, kind: str | None = None) -> Any:
    """The run's config (of ``kind``, default ``args.algorithm``): from the flags, or on
    ``--resume`` from its ``config.json``, where only the training length may change (other
    flags may be repeated with the run's own values)."""
    from models.checkpoint import config_from_saved

    kind = kind or args.algorithm
    entry = algorithm(kind)
    args = argparse.Namespace(**vars(args))
    for name in RUN_PATHS:
        if getattr(args, name, None):
            setattr(args, name, str(Path(getattr(args, name)).resolve()))
    if not args.resume:
        return entry.config.from_flags(args)
    saved = run.read_config()
    if saved.get("kind") != kind:
        raise InvadersError(f"{run.path} is a {saved.get('kind')} run, not {kind}")
    cfg = config_from_saved(entry.config, saved["config"], run.config_path)
    free = {entry.length} | HOW_NOT_WHAT
    asked = entry.config.from_flags(args, cfg)
    changed = differences(cfg, asked, skip=free)
    if kind == "a2c":
        env = a2c_env(args, run)
        changed += differences(env, env_config_from(args, env))
    if changed:
        raise InvadersError(
            f"--resume continues with the run's own config.json; drop {', '.join(changed)}"
        )
    return cfg.replace(**{k: getattr(asked, k) for k in free if hasattr(asked, k)})


def a2c_env(args: argparse.Namespace, run) -> EnvConfig:
    """An a2c run's environment: from the flags, or on ``--resume`` its config.json's."""
    if args.resume:
        saved = run.read_config().get("env_config")
        if not isinstance(saved, dict):
            raise InvadersError(f"{run.config_path} does not record the run's env_config")
        return EnvConfig.from_saved(saved, f"{run.config_path}: env_config")
    return env_config_from(args)


# -- the end of a run ----------------------------------------------------------------------------
def report_interrupted(stop: Interrupted, run: RunDir, command: str) -> int:
    """Say what a Ctrl-C kept and how to continue (``invaders COMMAND --resume``); the exit
    status 130."""
    saved = f"saved {run.checkpoint}" if stop.saved else "kept the last checkpoint"
    print(f"\ninterrupted; {saved}. Continue with: invaders {command} --resume", file=sys.stderr)
    return 130


def report_finished(done: int, unit: str, checkpoint: Path) -> None:
    """A finished run's last line on stdout: the count, the weights its checkpoint keeps (a
    :class:`models.loop.Trained` says which) and where; before it, on stderr, each warning
    of the run in one sentence."""
    for warning in getattr(done, "warnings", ()):
        print(f"warning: {warning}", file=sys.stderr, flush=True)
    kept = getattr(done, "kept", "the last weights")
    print(f"done: {plural(done, unit)}; kept {kept}; checkpoint {checkpoint}")
