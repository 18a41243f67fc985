"""What a finished command says (issue 35): training names the weights it kept and warns when a
run never beat chance or its start; evaluate prints a short summary (``--verbose``: the whole
table); ``invaders cache`` shows and clears the agent-view cache; views build on one line."""

import os
import time
from pathlib import Path

import pytest
import torch

from analysis.table import COLUMNS
from collector.errors import InvadersError
from models import cache
from models.bc import BCConfig
from models.bc import train as train_bc
from models.cli import report_finished
from models.common import RunDir
from models.data import RecordingDataset
from models.loop import UNIFORM_LOGLIK, Kept, Trained, run_warnings

from .conftest import run_cli

SAMPLE = "recordings/sample"


@pytest.fixture(scope="module")
def xdg(tmp_path_factory):
    """A cache root of the module's own (the CLI processes it starts read the same variable)."""
    path = tmp_path_factory.mktemp("xdg")
    before = os.environ.get("XDG_CACHE_HOME")
    os.environ["XDG_CACHE_HOME"] = str(path)
    yield path
    if before is None:
        os.environ.pop("XDG_CACHE_HOME", None)
    else:
        os.environ["XDG_CACHE_HOME"] = before


@pytest.fixture(scope="module")
def sample_data(xdg):
    return RecordingDataset(SAMPLE, val_fraction=0.5)


# -- training's last line --------------------------------------------------------------------
def test_uniform_loglik_is_minus_ln_6():
    assert pytest.approx(-1.791759, abs=1e-6) == UNIFORM_LOGLIK


def _rows(column: str, values, steps=None) -> list[dict[str, str]]:
    steps = steps or range(1, len(values) + 1)
    return [
        {"steps": str(s), column: "" if v is None else str(v)}
        for s, v in zip(steps, values, strict=True)
    ]


def test_the_never_beat_uniform_warning_on_worked_metrics():
    # the tester's per-player BC: -1.86 to -2.01 at every check, below -ln 6 = -1.792
    rows = _rows("val_loglik", [None, -1.86, None, -2.01, -1.93])
    (warning,) = run_warnings("bc", rows)
    assert "never beat the uniform policy's (-1.792 = -ln 6; at best -1.860)" in warning
    assert warning.count(". ") == 0 and "\n" not in warning  # one sentence
    assert run_warnings("bc", _rows("val_loglik", [-1.86, -1.79])) == []  # -1.79 > -1.7918
    # a fine-tuned run whose starting weights (validated before any row) beat uniform
    assert run_warnings("bc", rows, Kept("the starting weights", -1.75)) == []
    assert run_warnings("bc", rows, Kept("the starting weights", -1.80))  # did not either
    assert run_warnings("bc", _rows("val_loglik", [None, None])) == []  # never measured
    # an identifier's val_loglik is over players, not actions: no such warning
    assert run_warnings("identify", rows) == []


def test_the_score_never_beat_its_first_measurement_warning():
    flat = _rows("score", [None, 12.0, 11.0, 12.0, 9.5], steps=[80, 160, 240, 320, 400])
    for kind in ("a2c", "gail"):
        (warning,) = run_warnings(kind, flat)
        assert "never beat its first measurement (12.0 at step 160; at best 12.0" in warning
    assert run_warnings("a2c", _rows("score", [12.0, 12.5])) == []  # it improved
    assert run_warnings("a2c", _rows("score", [None, 12.0])) == []  # one measurement only
    assert run_warnings("bc", flat) == []  # BC plays no games


def test_a_discriminator_that_never_beat_chance_is_warned():
    (warning,) = run_warnings("discriminator", _rows("val_acc", [0.5, 0.42]))
    assert "never beat chance (0.5; at best 0.500)" in warning
    assert run_warnings("discriminator", _rows("val_acc", [0.5, 0.61])) == []


def test_bc_names_the_kept_weights_and_warns_when_it_never_beat_uniform(tmp_path, sample_data):
    cpu = torch.device("cpu")
    quick = {"val_every": 1, "batch_size": 8, "val_max_steps": 64}
    start = tmp_path / "start"
    good = train_bc(BCConfig(updates=1, **quick), sample_data, RunDir(start, resume=False), cpu)
    assert isinstance(good, Trained) and good == 1 and good.warnings == ()
    assert good.kept.startswith("the weights of update ") and "(best validation" in good.kept
    # one Adam step of size 1 makes the logits huge: far worse than uniform on held-out steps
    worse = {**quick, "updates": 1, "learning_rate": 1.0}
    bad = train_bc(BCConfig(**worse), sample_data, RunDir(tmp_path / "bad", resume=False), cpu)
    assert bad.kept.startswith("the weights of update 1, the last (best validation")
    (warning,) = bad.warnings
    assert "never beat the uniform policy's (-1.792 = -ln 6" in warning
    # fine-tuned the same way from the good run: no update beat its starting weights
    tuned = train_bc(
        BCConfig(**worse, init_from=str(start)),
        sample_data,
        RunDir(tmp_path / "tuned", resume=False),
        cpu,
    )
    assert tuned.kept.startswith("the starting weights of --init-from (validation")
    assert "no update beat them" in tuned.kept and tuned.warnings == ()  # they beat uniform


def test_the_last_line_names_the_weights_and_the_warning_comes_before_it(capsys):
    done = Trained(300, "the weights of update 200 (best validation log-likelihood -1.790)", ["x"])
    report_finished(done, "update", Path("runs/x/checkpoint.pt"))
    out, err = capsys.readouterr()
    assert out == (
        "done: 300 updates; kept the weights of update 200 (best validation log-likelihood "
        "-1.790); checkpoint runs/x/checkpoint.pt\n"
    )
    assert err == "warning: x\n"
    report_finished(80, "step", Path("c.pt"))  # a plain count: the last weights
    assert capsys.readouterr().out == "done: 80 steps; kept the last weights; checkpoint c.pt\n"


# -- building views: one progress line, then the cache's size ----------------------------------
def test_building_views_is_one_progress_line_and_says_the_cache_size(tmp_path, capsys):
    folder = tmp_path / "views"
    RecordingDataset(SAMPLE, val_fraction=0.0, cache_dir=folder, progress=True)
    out, err = capsys.readouterr()
    assert out == ""
    lines = err.splitlines()
    assert lines[0].startswith("building the agent view of 2 episodes (once; cached in ")
    bars = [line for line in lines if line.startswith("[")]
    assert bars and bars[-1].startswith("[####################] 2/2 episodes")
    assert lines[-1].startswith("the agent-view cache holds 6.") and str(folder) in lines[-1]
    RecordingDataset(SAMPLE, val_fraction=0.0, cache_dir=folder, progress=True)
    assert capsys.readouterr() == ("", "")  # nothing to build: nothing said


# -- invaders cache -------------------------------------------------------------------------
def _fill(root: Path) -> dict[str, Path]:
    """A cache with two agent-step files (one a month old), a writer's temporary file, a file
    of another name, a link out of the cache and another kind."""
    steps = root / "agent-steps"
    steps.mkdir(parents=True)
    cache.mark_root(root)
    new = steps / ("a" * 32 + ".frames.npy")
    new.write_bytes(b"x" * 3000)
    old = steps / ("b" * 32 + ".steps.npz")
    old.write_bytes(b"y" * 500)
    month = time.time() - 30 * 86400
    os.utime(old, (month, month))
    live = steps / ("c" * 32 + f".frames.npy.tmp{os.getpid()}.npy")  # this process: alive
    live.write_bytes(b"z" * 10)
    mine = steps / "notes.txt"
    mine.write_text("mine")
    outside = root.parent / "precious.npy"
    outside.write_bytes(b"p" * 100)
    (steps / ("d" * 32 + ".frames.npy")).symlink_to(outside)
    (root / "other-kind").mkdir()
    (root / "other-kind" / "f.bin").write_bytes(b"o" * 2000)
    return {"new": new, "old": old, "live": live, "mine": mine, "outside": outside}


def test_cache_shows_its_size_by_kind(tmp_path):
    root = tmp_path / "xdg" / "invaders-lab"
    env = {"XDG_CACHE_HOME": str(tmp_path / "xdg")}
    r = run_cli("cache", env=env)
    assert r.returncode == 0 and r.stdout == f"the cache in {root} is empty\n", r.stderr
    _fill(root)
    r = run_cli("cache", env=env)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == [
        f"the cache in {root}:",
        "  agent-steps  3.5 kB in 4 files",  # 3000 + 500 + 10 + 4 bytes; the link not followed
        "  other-kind   2.0 kB in 1 file",
        "  total        5.5 kB; `invaders cache clear` empties it",
    ]


def test_cache_clear_older_than_then_all_removes_only_what_the_cache_wrote(tmp_path):
    root = tmp_path / "xdg" / "invaders-lab"
    files = _fill(root)
    env = {"XDG_CACHE_HOME": str(tmp_path / "xdg")}
    r = run_cli("cache", "clear", "--older-than", "7", env=env)
    assert r.returncode == 0, r.stderr
    assert r.stdout == (
        f"removed 1 file (500 B) from {root}; kept 2 entries used in the last 7 days, "
        "3 entries not written by the cache\n"
    )
    assert not files["old"].exists() and files["new"].exists()
    done = cache.clear(root)  # in this process: its own temporary file is a live writer's
    assert (done.removed, done.removed_bytes) == (1, 3000)
    assert done.kept == {"newer": 0, "in use": 1, "not ours": 3}  # notes, the link, other-kind
    assert files["live"].exists() and files["mine"].read_text() == "mine"
    assert files["outside"].read_bytes() == b"p" * 100  # the link was not followed
    assert (root / "other-kind" / "f.bin").exists() and (root / cache.TAG_NAME).exists()


def test_cache_clear_refuses_a_root_that_is_not_ours_in_one_sentence(tmp_path):
    xdg = tmp_path / "xdg"
    xdg.mkdir()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / ("a" * 32 + ".frames.npy")).write_bytes(b"keep")
    (xdg / "invaders-lab").symlink_to(elsewhere)
    for argv in (("cache",), ("cache", "clear")):
        r = run_cli(*argv, env={"XDG_CACHE_HOME": str(xdg)})
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
        assert "is a symbolic link" in r.stderr
    (xdg / "invaders-lab").unlink()
    (xdg / "invaders-lab").write_text("a file")
    with pytest.raises(InvadersError, match="is not a folder"):
        cache.clear(xdg / "invaders-lab")
    (xdg / "invaders-lab").unlink()
    (xdg / "invaders-lab" / "photos").mkdir(parents=True)
    with pytest.raises(InvadersError, match="does not look like the invaders-lab cache"):
        cache.clear(xdg / "invaders-lab")
    r = run_cli("cache", "clear", "--older-than", "-1", env={"XDG_CACHE_HOME": str(tmp_path)})
    assert r.returncode == 2 and "--older-than must be a number of days >= 0, not -1" in r.stderr
    assert (elsewhere / ("a" * 32 + ".frames.npy")).read_bytes() == b"keep"


def test_format_bytes():
    assert [cache.format_bytes(n) for n in (0, 999, 1000, 753_200_000, 1_300_000_000)] == [
        "0 B",
        "999 B",
        "1.0 kB",
        "753.2 MB",
        "1.3 GB",
    ]


# -- invaders evaluate: a summary, or --verbose the whole table ---------------------------------
def _row(number, name, lam=None, **values):
    from analysis.table import Row

    base = dict.fromkeys(
        ("reward_score", "episode_score", "length_score", "action_pair_kl", "action_kl"), 0.5
    )
    base.update(episode_score_std=1.0, raw_reward_score=0.1, raw_score_mean=120.0)
    base.update(raw_score_std=30.0, length_mean=600.0, length_std=50.0, episodes=4)
    base.update(policy_likelihood=None, discriminator_reward=None)
    return Row(row=number, name=name, source="agent", lam=lam, **{**base, **values})


@pytest.fixture
def fake_evaluation(monkeypatch):
    """``run_evaluation`` replaced by one that writes a table of made-up rows (as the real one
    writes it) and returns them: the command's printing, without playing a game."""
    import analysis.evaluate
    from analysis.table import write_table

    rows = [
        _row(None, "scripted:shield_shoot", episode_score=-6.5),
        _row(1, "uniform", policy_likelihood=-1.791759, c2st_accuracy=0.93),
        _row(2, "bc-P03", policy_likelihood=-1.7582, c2st_accuracy=0.71),
    ]
    rows[1].intervals["policy_likelihood"] = (-1.8, -1.78)

    def run_evaluation(plan, out, **how):
        write_table(rows, Path(out), bootstrap=plan.bootstrap, notes=["bc-P03 was elsewhere"])
        return rows

    monkeypatch.setattr(analysis.evaluate, "run_evaluation", run_evaluation)
    return rows


def test_evaluate_prints_a_summary_and_verbose_the_whole_table(tmp_path, capsys, fake_evaluation):
    from invaders.cli import main

    argv = ["evaluate", "--data", SAMPLE, "--agent", "uniform", "--device", "cpu"]
    assert main([*argv, "--out", str(tmp_path / "short")]) == 0
    lines = capsys.readouterr().out.splitlines()
    header = "| row | name | loglik | score | reward_z | length_z | pair_kl | c2st | episodes |"
    assert lines[0].split() == header.split()
    uniform = "| 1 | uniform | -1.792 | 0.5 | 0.5 | 0.5 | 0.5 | 0.93 | 4 |"
    assert lines[3].split() == uniform.split()
    assert len(lines) == 8 and max(len(line) for line in lines[:5]) < 100  # within a terminal
    assert lines[5].startswith("loglik: policy_likelihood (eq. 4.5")
    table = tmp_path / "short" / "table.md"
    assert lines[6] == (
        f"3 rows ({len(COLUMNS)} columns, with 95% intervals and p-values) and the notes on how "
        f"to read "
        f"them: {table} and {tmp_path / 'short' / 'table.csv'}"
    )
    assert lines[7].startswith("table.md notes 1 agent played in another environment")
    shown = "\n".join(lines)  # no intervals, no notes
    assert "[-1.8, -1.78]" not in shown and "Episode score and reward" not in shown

    assert main([*argv, "--out", str(tmp_path / "long"), "--verbose"]) == 0
    out = capsys.readouterr().out
    assert out == (tmp_path / "long" / "table.md").read_text() + (
        f"\n3 rows written to {tmp_path / 'long'}/table.csv and table.md\n"
    )  # today's full output: every column, the intervals and the notes
    assert "| 1 | uniform | agent |  | -1.792 [-1.8, -1.78] |" in out


def test_a_long_hybrid_sweep_shows_ten_of_its_rows(tmp_path):
    from analysis.table import summary

    rows = [_row(None, "human"), _row(1, "a2c")]
    rows += [_row(2 + k, f"hybrid {k / 25:g}", lam=k / 25) for k in range(51)]
    lines = summary(rows, tmp_path).splitlines()
    shown = [line.split("|")[3].strip() for line in lines[2:] if line.startswith("| ")]
    assert shown[:2] == ["", ""] and shown[2] == "0" and shown[-1] == "2" and len(shown) == 12
    assert "(41 of the 51 hybrid rows not shown)" in lines
