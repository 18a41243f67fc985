"""The command line: one lazy command table, flags built from the typed configs, and the clear
refusals a user meets before any training starts."""

import json
import subprocess
import sys

import pytest

from invaders.cli import COMMANDS, build_parser

from .conftest import run_cli

SAMPLE = "recordings/sample"
SAMPLE_FILE = "recordings/sample/scripted_shield_shoot_eps0.05.h5"
HEAVY = ("torch", "rerun", "matplotlib")

# Runs the CLI in this process, then prints which heavy modules it imported.
PROBE = """
import sys
from invaders.cli import main
try:
    code = main(sys.argv[1:])
except SystemExit as exc:
    code = exc.code
{extra}
heavy = sorted(m for m in sys.modules if m.split(".")[0] in {heavy!r})
print("HEAVY", heavy, "CODE", code)
"""


def probe(*argv: str, extra: str = "", cwd=None) -> tuple[list[str], object, str]:
    r = subprocess.run(
        [sys.executable, "-c", PROBE.format(extra=extra, heavy=HEAVY), *argv],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=cwd,
    )
    line = [x for x in r.stdout.splitlines() if x.startswith("HEAVY")]
    assert line, r.stdout + r.stderr
    _, heavy, _, code = line[-1].split(" ", 3)
    return eval(heavy), code, r.stdout + r.stderr  # a list literal and an int/None we printed


@pytest.mark.parametrize(
    "argv,extra",
    [
        (["--help"], ""),
        (["play", "--help"], "import collector.play, collector.display"),
        (["replay", SAMPLE_FILE, "--episode", "1"], ""),
        (["inspect", SAMPLE], ""),
        (["recover", "no-such-session.h5.journal"], ""),
    ],
    ids=lambda v: v[0] if isinstance(v, list) else "",
)
def test_recording_commands_never_import_torch_rerun_or_matplotlib(argv, extra):
    heavy, code, out = probe(*argv, extra=extra)
    assert heavy == [], out
    if argv[0] in ("replay", "inspect"):
        assert code == "0", out


HELP_HEAVY = ("torch", "ale_py", "gymnasium", "rerun", "matplotlib", "pygame", "ray")

# In one process: every command's and subcommand's --help (found by walking the parser), each
# checked for what it imported, so a help that loads the emulator is named.
HELP_WALK = """
import argparse, contextlib, io, sys
from invaders.cli import COMMANDS, build_parser, main

def paths(parser, prefix):
    yield prefix
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from paths(sub, [*prefix, name])

def heavy():
    return sorted({m.split(".")[0] for m in sys.modules} & set(HEAVY))

HEAVY = %r
walked = 0
for command in COMMANDS:
    parser = build_parser([command.name])
    top = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for path in paths(top.choices[command.name], [command.name]):
        with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):
            main([*path, "--help"])
        walked += 1
        if heavy():
            print("HEAVY", " ".join(path), heavy())
            sys.exit(1)
print("WALKED", walked)
"""


def test_no_help_of_any_command_or_subcommand_imports_a_heavy_library():
    r = subprocess.run(
        [sys.executable, "-c", HELP_WALK % (HELP_HEAVY,)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0 and "WALKED" in r.stdout, r.stdout[-2000:] + r.stderr[-2000:]
    walked = int(r.stdout.split("WALKED")[1])
    assert walked >= len(COMMANDS) + 10  # the subcommands too (train a2c, import, cache clear)


def test_reading_the_recording_format_does_not_import_the_emulator():
    code = (
        "import sys\n"
        "from collector.recording import Recording\n"
        f"with Recording({SAMPLE_FILE!r}) as rec:\n"
        "    rec.episodes[0].shaped_score, rec.episodes[1].actions.sum()\n"
        "print(sorted(m for m in ('ale_py', 'gymnasium', 'torch', 'pygame') if m in sys.modules))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr


def test_the_judging_report_does_not_import_pygame(tmp_path):
    _, code, out = probe("judgements", str(tmp_path / "none.jsonl"))
    assert code == "2", out  # no such answers file: one sentence
    r = subprocess.run(
        [sys.executable, "-c", "import sys, analysis.judgements; print('pygame' in sys.modules)"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.stdout.strip() == "False", r.stdout + r.stderr


def test_a_usage_error_is_one_sentence_that_points_to_help():
    r = run_cli("train", "a2c")  # --out missing
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "--out" in lines[0] and "see invaders train a2c --help" in lines[0]


def test_scripted_records_without_torch_and_says_one_episode(tmp_path):
    heavy, code, out = probe(
        "scripted", "random", "--out", str(tmp_path / "r.h5"), "--max-frames", "100"
    )
    assert heavy == [] and code == "0", out
    assert "1 episode, 100 frames" in out


def test_the_command_table_is_the_help_and_the_parser():
    listed = run_cli("--help").stdout
    for command in COMMANDS:
        assert f"    {command.name}" in listed and command.help.split()[0] in listed
    parser = build_parser()  # every command, as the README test parses them
    for command in COMMANDS:
        with pytest.raises(SystemExit):
            parser.parse_args([command.name, "--help"])


def test_boolean_hyperparameters_are_switches_and_literals_are_choices(capsys):
    def parse(*argv):
        return build_parser(list(argv)).parse_args(list(argv))

    from models.configs import A2CConfig, GAILConfig

    def generator(*argv):  # GAIL's a2c generator, a nested config: its flags are its own
        return GAILConfig.from_flags(parse(*argv)).generator

    base = ["train", "gail", "--data", SAMPLE, "--out", "x"]
    assert generator(*base, "--no-normalize-advantages").normalize_advantages is False
    assert generator(*base, "--normalize-advantages").normalize_advantages is True
    assert not hasattr(parse(*base), "generator.normalize_advantages")  # no flag: the default
    assert generator(*base) == GAILConfig().generator != A2CConfig()  # GAIL's a2c defaults
    with pytest.raises(SystemExit):
        parse(*base, "--normalize-advantages", "False")  # a bool() parser read "False" as True
    with pytest.raises(SystemExit):
        parse(*base, "--generator", "ppo")
    assert "invalid choice: 'ppo'" in capsys.readouterr().err
    assert parse(*base, "--generator", "trpo").generator == "trpo"


def test_bc_usage_shows_data_as_required():
    new_run, resumed = run_cli("train", "bc", "--help").stdout.split("\n\n")[0].splitlines()[:2]
    assert "--data PATH" in new_run and "[--data" not in new_run
    assert "--resume" in resumed


@pytest.mark.parametrize(
    "argv,want",
    [
        (
            ["train", "bc", "--data", SAMPLE, "--updates", "-5"],
            "--updates must be at least 1, not -5",
        ),
        (["train", "bc", "--data", SAMPLE, "--steps", "5"], "--steps is now --updates"),
        (["train", "a2c", "--gamma", "1.5"], "--gamma must be at most 1, not 1.5"),
        (["train", "gail", "--data", SAMPLE, "--gamma", "0"], "--gamma must be above 0, not 0"),
        (["train", "a2c", "--gamma", "nan"], "--gamma must be a finite number"),
        (["train", "gail", "--data", SAMPLE, "--g-steps", "0"], "--g-steps must be at least 1"),
        (["train", "bc"], "--data is required"),
        (["train", "bc", "--data", "no/such/folder"], "no/such/folder"),
        (["train", "discriminator", "--data", SAMPLE, "--agent", "nope"], "no such checkpoint"),
    ],
    ids=[
        "negative-updates",
        "bc-steps-renamed",
        "gamma-above-1",
        "gail-gamma-0",
        "nan",
        "zero-g-steps",
        "no-data",
        "missing-data",
        "missing-agent",
    ],
)
def test_a_train_refused_on_its_arguments_leaves_no_run_folder(tmp_path, argv, want):
    out = tmp_path / "run"
    r = run_cli(*argv, "--out", str(out))
    assert r.returncode == 2, r.stdout + r.stderr
    assert want in r.stderr.strip().splitlines()[-1] and "Traceback" not in r.stderr
    assert not out.exists()


def test_resume_reads_the_typed_config_back_and_refuses_a_damaged_one(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes(b"")
    (run / "config.json").write_text(json.dumps({"kind": "bc", "config": {"steps": "many"}}))
    r = run_cli("train", "bc", "--data", SAMPLE, "--out", str(run), "--resume")
    # saved before --steps became --updates: read as updates, and checked as its flag is
    assert r.returncode == 2 and "updates must be a whole number, not 'many'" in r.stderr
    (run / "config.json").write_text(json.dumps({"kind": "bc", "config": {"colour": 1}}))
    r = run_cli("train", "bc", "--data", SAMPLE, "--out", str(run), "--resume")
    assert r.returncode == 2 and "does not know: colour" in r.stderr
