"""The README stays true: its commands parse with today's CLI, CI runs its test command, and
the pictures it shows exist."""

import re
import shlex
from pathlib import Path

import pytest

from invaders.cli import build_parser

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()


def shell_blocks() -> list[str]:
    return re.findall(r"```sh\n(.*?)```", README, flags=re.S)


def invaders_commands() -> list[list[str]]:
    """Every ``invaders ...`` in a shell block, and every inline one that is a whole command
    (two or more arguments, and not a synopsis with ``[options]``, ``a|b`` or ``...``)."""
    lines = []
    for block in shell_blocks():
        lines += block.replace("\\\n", " ").splitlines()
    inline = re.findall(r"`(invaders [^`]+)`", re.sub(r"```.*?```", "", README, flags=re.S))
    whole = [c for c in inline if len(c.split()) >= 4]  # a command with arguments, not a name
    lines += [c for c in whole if not re.search(r"[\[\]|]|\.\.\.|COMMAND", c)]
    commands = []
    for line in lines:
        for part in line.split("&&"):
            words = shlex.split(part)
            if words and words[0] == "invaders" and len(words) > 1:
                commands.append(words[1:])
    return commands


def test_the_readme_opens_with_the_install_and_test_commands():
    first, second = shell_blocks()[:2]
    assert first.strip().endswith("invaders play")
    assert second.strip().endswith("pytest")
    ci = (ROOT / ".ci" / "run").read_text()
    assert second.strip() in ci.replace("pip install -q ", "pip install ")


@pytest.mark.parametrize("argv", invaders_commands(), ids=lambda a: " ".join(a[:2]))
def test_every_readme_command_parses(argv):
    parser = build_parser()
    args = parser.parse_args(argv)  # argparse exits (a test failure) on a flag that is gone
    assert callable(args.func)


def test_the_readme_sequence_is_all_there():
    names = [argv[0] for argv in invaders_commands()]
    for command in ("play", "train", "evaluate", "view"):
        assert command in names


def test_every_picture_in_the_readme_exists():
    pictures = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", README)
    assert "docs/view.png" in pictures and "docs/sweep.png" in pictures
    for path in pictures:
        assert (ROOT / path).is_file(), path
