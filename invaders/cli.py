"""The ``invaders`` command line: the application's one table of commands, :data:`COMMANDS`.

It lives above the three packages (``analysis -> models -> collector``), so no package names
another's commands. Each command names the module and function that add its arguments; that
module is imported only when the command runs (or its own ``--help`` is asked for), so no
command's ``--help`` imports torch, the emulator (ale_py, gymnasium), rerun, matplotlib, pygame
or ray (tests/test_cli.py walks every command and subcommand). It is the one module that names
the packages' ``cli`` modules: none of collector, models or analysis imports one.

A bad flag ends in one sentence (the usage is one ``--help`` away), like every other refusal.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from dataclasses import dataclass

from collector.errors import InvadersError


@dataclass(frozen=True)
class Command:
    """An ``invaders`` command: its name, its one-line help, and ``module:function``, the
    function that adds its arguments to its parser and sets ``func`` (imported lazily)."""

    name: str
    help: str
    adder: str

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        module, function = self.adder.split(":")
        getattr(importlib.import_module(module), function)(parser)


#: Every command, in the order ``invaders --help`` lists them. Add a command here.
COMMANDS: tuple[Command, ...] = (
    Command("play", "play in a window; every episode is recorded", "collector.cli:add_play"),
    Command(
        "judge",
        "a blind human-or-agent test: judges watch clips and answer H or A",
        "collector.cli:add_judge",
    ),
    Command(
        "serve",
        "serve a study to web browsers: people play and judge in a page, every game recorded",
        "collector.web.command:add_serve",
    ),
    Command("replay", "re-simulate a recording headless and verify it", "collector.cli:add_replay"),
    Command(
        "scripted", "record episodes of a scripted baseline player", "collector.cli:add_scripted"
    ),
    Command(
        "cohort",
        "record the synthetic 12-participant cohort (39 episodes)",
        "collector.cli:add_cohort",
    ),
    Command(
        "judgements",
        "the report of a judging study: share judged human per source, accuracy and d' per judge",
        "analysis.cli:add_judgements",
    ),
    Command("inspect", "list the episodes of recordings", "collector.cli:add_inspect"),
    Command(
        "recover", "finish the recording of an interrupted session", "collector.cli:add_recover"
    ),
    Command(
        "import",
        "import a public human dataset (Atari Grand Challenge, Atari-HEAD)",
        "collector.cli:add_import",
    ),
    Command("export", "export recordings as a Minari dataset", "collector.cli:add_export"),
    Command(
        "train", "train an agent headless (a2c, bc, gail, discriminator)", "models.cli:add_train"
    ),
    Command(
        "rollout",
        "play a trained agent (or a hybrid) and record its episodes",
        "analysis.cli:add_rollout",
    ),
    Command(
        "evaluate",
        "compare agents with human recordings (Table A.1, figures 5.5-5.10)",
        "analysis.cli:add_evaluate",
    ),
    Command(
        "view", "a human episode and an agent's side by side in rerun", "analysis.cli:add_view"
    ),
    Command(
        "identify",
        "who played this? train a player identifier, or name the players of recordings",
        "analysis.cli:add_identify",
    ),
    Command(
        "sweep", "train one run per point of a hyperparameter grid", "analysis.sweep:add_sweep"
    ),
    Command(
        "cache",
        "the size of the agent-view cache that training builds; `cache clear` empties it",
        "models.cli:add_cache",
    ),
)


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one sentence that points to ``--help``, not the usage
    block above the sentence."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The ``invaders`` parser. Given ``argv``, only the command it names gets its arguments
    (and its module imported); without, every command does (for tests and docs)."""
    parser = _Parser(
        prog="invaders",
        description="Record people playing Atari Space Invaders, train agents that play like "
        "them, and compare the two.",
    )
    parser.add_argument("--version", action=_Version)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    chosen = None if argv is None else next((a for a in argv if not a.startswith("-")), "")
    for command in COMMANDS:
        p = sub.add_parser(command.name, help=command.help, description=command.help)
        if chosen is None or chosen == command.name:
            command.add_arguments(p)
    return parser


class _Version(argparse.Action):
    """``--version``, looked up only when asked for (it reads the package metadata)."""

    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(option_strings, dest, nargs=0, help="show the version and exit")

    def __call__(self, parser, namespace, values, option_string=None):
        from collector.schema import invaders_version

        parser.exit(message=f"invaders {invaders_version()}\n")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    from collector.outputs import reason, silence_stdout, stdout_failed

    try:
        # inside: a flag refused by its own check (a renamed flag) is one sentence too
        args = build_parser(argv).parse_args(argv)
        code = args.func(args)
        sys.stdout.flush()
        return code
    except InvadersError as exc:
        print(f"invaders: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("invaders: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `invaders inspect ... | head`: the reader has what it wanted
        silence_stdout()
        return 0
    except OSError as exc:  # the disk or stdout failed under a command: one sentence
        if exc.filename is None and stdout_failed(exc):
            silence_stdout()
            print(f"invaders: error: cannot write standard output: {reason(exc)}", file=sys.stderr)
        else:
            where = f"{exc.filename}: " if exc.filename else ""
            print(f"invaders: error: {where}{reason(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
