"""The README and docs/ stay true: every ``invaders`` command in them parses with today's CLI,
every example block is run by a test here (the README's tour as written; the long reference
examples with small budgets; the few that need a person, a cluster or hours say why not), CI runs
the test command, and every picture and link exists."""

from __future__ import annotations

import os
import re
import shlex
import time
from pathlib import Path

import pytest

from invaders.cli import build_parser

from .conftest import run_cli

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()
#: the pages whose examples must stay true: the README and the reference under docs/
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SAMPLE = "recordings/sample/scripted_shield_shoot_eps0.05.h5"


def page_name(path: Path) -> str:
    return str(path.relative_to(ROOT))


def shell_blocks(text: str = README) -> list[str]:
    return re.findall(r"```sh\n(.*?)```", text, flags=re.S)


def block_lines(block: str) -> list[str]:
    """The block's command lines, with backslash continuations joined."""
    return [line.strip() for line in block.replace("\\\n", " ").splitlines() if line.strip()]


def examples() -> dict[tuple[str, int], list[str]]:
    """(page, block index) -> the block's command lines, for every page."""
    return {
        (page_name(page), i): block_lines(block)
        for page in PAGES
        for i, block in enumerate(shell_blocks(page.read_text()))
    }


def invaders_commands() -> list[tuple[str, list[str]]]:
    """(page, argv) for every ``invaders ...`` in a shell block of any page, and every inline one
    that is a whole command (four or more words, and not a synopsis with ``[options]``, ``a|b``,
    ``...`` or ``COMMAND``)."""
    commands = []
    for page in PAGES:
        text = page.read_text()
        lines = [line for block in shell_blocks(text) for line in block_lines(block)]
        inline = re.findall(r"`(invaders [^`]+)`", re.sub(r"```.*?```", "", text, flags=re.S))
        whole = [c for c in inline if len(c.split()) >= 4]  # a command with arguments
        lines += [c for c in whole if not re.search(r"[\[\]|]|\.\.\.|COMMAND", c)]
        for line in lines:
            for part in line.split("&&"):
                words = shlex.split(part)
                if words and words[0] == "invaders" and len(words) > 1:
                    commands.append((page_name(page), words[1:]))
    return commands


#: How each example block is run. "ci": .ci/run runs it verbatim; "tour", "judging",
#: "verbatim" and "small budget" name the tests below; any other text is why it is not run.
HOW = {
    ("README.md", 0): "not run: it installs, then opens a play window for a person "
    "(tests/test_play.py drives the real play loop)",
    ("README.md", 1): "ci",
    ("README.md", 2): "tour",
    ("README.md", 3): "tour",  # How human is it?: run after the tour, on its BC run
    ("docs/environment.md", 0): "verbatim",
    ("docs/judging.md", 0): "judging",
    ("docs/evaluation.md", 0): "small budget",
    ("docs/datasets.md", 0): "small budget",
    ("docs/datasets.md", 1): "small budget",
    ("docs/datasets.md", 2): "not run: it needs the CrowdPlay release (15 GB, not on this "
    "machine); tests/test_import_crowdplay.py imports datasets in its exact layout",
    ("docs/datasets.md", 3): "not run: the same; a slow test in tests/test_import_crowdplay.py "
    "runs identify train and evaluate --holdout-players on an imported folder",
    ("docs/cluster.md", 0): "small budget",
    ("docs/cluster.md", 1): "not run: it installs Ray and starts a cluster over several machines "
    "(`ray start`); tests/test_cluster.py runs evaluate and sweep on a local Ray node",
    ("docs/reproduction.md", 0): "small budget",
    ("docs/identify.md", 0): "small budget",
}
#: Lines of a "small budget" block that it does not run, and why.
NOT_RUN_LINES = {
    "python benchmarks/reproduce_thesis.py --out runs/thesis --scale smoke": "tests/"
    "test_reproduce_thesis.py runs the smoke preset end to end (slow)",
    "python benchmarks/reproduce_thesis.py --out runs/thesis-mid --scale mid --jobs 2 --data "
    "recordings/cohort": "it takes about two hours on 2 cores",
    "python benchmarks/reproduce_thesis.py --out runs/thesis-full --jobs 2 --data "
    "recordings/cohort": "it takes about 67 hours on 2 cores",
}
#: "small budget": each run's length flag (and the rollouts per row, the lambdas, the envs) set
#: small, so that the example's commands run as written otherwise.
SMALL = {
    "--steps": "8",  # rounded up to one whole update
    "--updates": "8",
    "--iterations": "2",
    "--episodes": "2",
    "--lambdas": "0,1",
    "--num-envs": "2",
}
#: "small budget": flags added to a command, by its name (and a train command without a length
#: gets the small one)
ADDED = {"cohort": ["--no-frames", "--max-frames", "120"]}


def test_the_readme_opens_with_the_install_and_test_commands():
    first, second = shell_blocks()[:2]
    assert first.strip().endswith("invaders play")
    assert second.strip().endswith("pytest")
    ci = (ROOT / ".ci" / "run").read_text()
    assert second.strip() in ci.replace("pip install -q ", "pip install ")


@pytest.mark.parametrize(
    "argv", [argv for _, argv in invaders_commands()], ids=[p for p, _ in invaders_commands()]
)
def test_every_documented_command_parses(argv):
    parser = build_parser()
    args = parser.parse_args(argv)  # argparse exits (a test failure) on a flag that is gone
    assert callable(args.func)


def test_the_documented_sequence_is_all_there():
    names = [argv[0] for _, argv in invaders_commands()]
    for command in ("play", "train", "evaluate", "view", "judge", "sweep", "import", "export"):
        assert command in names
    tour = [argv[0] for argv in (shlex.split(c)[1:] for c in examples()[("README.md", 2)])]
    assert tour[:2] == ["inspect", "replay"] and {"train", "evaluate", "view"} <= set(tour)


def test_every_example_block_is_run_or_says_why():
    """A new example block must say how a test runs it (or why none can)."""
    assert set(examples()) == set(HOW)
    for key, lines in examples().items():
        if HOW[key] == "small budget":
            for line in lines:
                assert line.startswith("invaders ") or line in NOT_RUN_LINES, (key, line)


def test_every_picture_and_link_exists():
    pictures = []
    for page in PAGES:
        text = page.read_text()
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"https?://", target):
                continue
            path, _, anchor = target.partition("#")
            file = (page.parent / path).resolve() if path else page
            assert file.is_file(), f"{page_name(page)} links to {target}"
            if anchor and file.suffix == ".md":
                headings = re.findall(r"^#+ (.+)$", file.read_text(), flags=re.M)
                slugs = {
                    re.sub(r"[^\w\- ]", "", h).strip().lower().replace(" ", "-") for h in headings
                }
                assert anchor in slugs, f"{page_name(page)} links to {target}"
        pictures += [
            (page.parent / p).resolve() for p in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
        ]
    assert ROOT / "docs" / "view.png" in pictures and ROOT / "docs" / "sweep.png" in pictures
    # every picture in docs/ is shown (as a picture, or named in the text)
    named = " ".join(page.read_text() for page in PAGES)
    for png in (ROOT / "docs").glob("*.png"):
        assert png in pictures or f"docs/{png.name}" in named, png.name


# -- running the examples ---------------------------------------------------------------------
@pytest.fixture
def workdir(tmp_path):
    """A fresh folder with the repository's recordings/sample, as a clone has it."""
    (tmp_path / "recordings").mkdir()
    (tmp_path / "recordings" / "sample").symlink_to(ROOT / "recordings" / "sample")
    return tmp_path


def _env() -> dict[str, str]:
    pythonpath = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
    return {"PYTHONPATH": pythonpath, "SDL_VIDEODRIVER": "dummy", "SDL_AUDIODRIVER": "dummy"}


def run_line(line: str, cwd: Path, env: dict | None = None, timeout: float = 1200):
    words = shlex.split(line)
    assert words[0] == "invaders", line
    r = run_cli(*words[1:], cwd=cwd, timeout=timeout, env={**_env(), **(env or {})})
    assert r.returncode == 0, f"{line}\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
    return r


def small(line: str) -> str:
    """``line`` with the budgets of :data:`SMALL` and the flags of :data:`ADDED`."""
    words = shlex.split(line)
    for i, word in enumerate(words[:-1]):
        if word in SMALL:
            words[i + 1] = SMALL[word]
    words += ADDED.get(words[1], [])
    if words[1] == "train" and not {"--steps", "--updates", "--iterations"} & set(words):
        length = {"discriminator": "--iterations", "bc": "--updates"}.get(words[2], "--steps")
        words += [length, SMALL[length]]  # the default length is the thesis's
    return shlex.join(words)


@pytest.mark.slow  # minutes (the README says how long it took)
def test_the_readme_tour_runs_as_written(workdir):
    start = time.monotonic()
    for line in examples()[("README.md", 2)]:
        run_line(line, workdir)
    took = time.monotonic() - start
    table = (workdir / "results" / "tour" / "table.md").read_text()
    assert "| scripted:shield_shoot |" in table and "| tour-bc |" in table
    assert (workdir / "results" / "tour" / "view.rrd").is_file()
    print(f"the README tour took {took:.0f} s")
    for line in examples()[("README.md", 3)]:  # the reference rows, on the tour's BC run
        run_line(line, workdir)
    reference = (workdir / "results" / "reference" / "table.md").read_text()
    assert "| uniform |" in reference and "| tour-bc |" in reference and "-1.792" in reference


@pytest.mark.slow
def test_the_environment_example_runs_as_written(workdir):
    lines = examples()[("docs/environment.md", 0)]
    run_line(lines[0], workdir)
    verified = run_line(lines[1], workdir)
    assert verified.stdout.count(" ok (") == 3


JUDGE_CHILD = """
import sys
import pygame
import collector.judge
from invaders.cli import main
from tests.play_driver import Driver, key

class Driven(collector.judge.JudgeWindow):
    # The example's session, unthrottled, with a judge that answers every clip.
    def __init__(self, **kwargs):
        steps = [(lambda s: s.state == "name", [key(pygame.K_j), key(pygame.K_1),
                                                key(pygame.K_RETURN)])]
        for i in range(1, kwargs["clips"] + 1):
            at = lambda state, i=i: (lambda s: s.index == i and s.state == state)
            steps += [(at("ready"), [key(pygame.K_RETURN)]), (at("answer"), [key(pygame.K_h)]),
                      (at("answer"), [key(pygame.K_2)])]
        steps += [(lambda s: s.state == "summary", [key(pygame.K_RETURN)])]  # any key closes it
        super().__init__(**kwargs, fps=None, ready_min_s=0.0, on_tick=Driver(*steps))

collector.judge.JudgeWindow = Driven
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.slow
def test_the_judging_example_runs_on_the_sample(workdir):
    """The judging study as written, on the shipped sample, with a judge driven by key presses
    (the window under SDL's dummy driver)."""
    import subprocess
    import sys

    lines = examples()[("docs/judging.md", 0)]
    for line in lines:
        words = shlex.split(line)
        if words[1] != "judge":
            run_line(line, workdir)
            continue
        env = {**os.environ, **_env()}
        r = subprocess.run(
            [sys.executable, "-c", JUDGE_CHILD, *words[1:]],
            cwd=workdir, env=env, capture_output=True, text=True, timeout=1200,
        )  # fmt: skip
        assert r.returncode == 0, r.stderr[-3000:]
    answers = (workdir / "study.jsonl").read_text().splitlines()
    assert sum('"answer"' in a for a in answers) == 6
    assert (workdir / "judged" / "judgements.md").is_file()


@pytest.mark.slow
@pytest.mark.parametrize(
    "key", [k for k, how in HOW.items() if how == "small budget"], ids=lambda k: f"{k[0]}:{k[1]}"
)
def test_the_reference_examples_run_with_small_budgets(workdir, key):
    if key[0] == "docs/datasets.md":
        from tests.human_fixtures import write_agc, write_atari_head_zip

        write_agc(workdir / "atari_v1", {"1": 181, "2": 150, "3": 160})
        write_atari_head_zip(workdir / "spaceinvaders.zip", {"101_S1_1_x": [97, 60]})
        if key[1] == 1:
            pytest.importorskip("minari")
            run_line("invaders import agc atari_v1 --out recordings/agc", workdir)
    env = {"MINARI_DATASETS_PATH": str(workdir / "minari")}
    for line in examples()[key]:
        if line in NOT_RUN_LINES:
            continue
        run_line(small(line), workdir, env=env)
