"""Names and flags checked first, oversized inputs refused from their headers (issue 35).

A recording's player is checked where the file is read (one rule, as ``invaders play``'s);
``identify train`` checks every flag before it reads a recording; a tar member, a pax or GNU
long-name header that declares more than a screen's PNG is refused before tarfile reads or
skips its bytes; a study file is refused from its size and its nesting depth, and its messages
name the study's keys, not flags.
"""

import shutil
import tarfile
import warnings
from pathlib import Path

import h5py
import pytest

from collector.errors import InvadersError
from collector.importers import atari_head
from collector.recording import Recording
from collector.schema import METADATA_DIGEST, make_header, metadata_digest
from collector.text import check_player_name
from collector.web import study as study_module
from collector.web.study import MAX_NESTING, load_study
from invaders.cli import main
from tests.conftest import run_cli

BAD_NAMES = ["", "P\nX", "P X", "x" * 41, "-lead", "naïve"]


def with_player(src: Path, dst: Path, player: str) -> Path:
    """A copy of the recording ``src`` whose ``player`` attribute is ``player``, its metadata
    checksum made to match (as a file another tool wrote would)."""
    shutil.copyfile(src, dst)
    with h5py.File(dst, "r+") as f:
        f.attrs["player"] = player
        f.attrs[METADATA_DIGEST] = metadata_digest(f.attrs)
    return dst


# -- player names ------------------------------------------------------------------------------
def test_a_recordings_player_is_checked_where_it_is_read(tmp_path, recording_path):
    for k, bad in enumerate(BAD_NAMES):
        path = with_player(recording_path, tmp_path / f"bad{k}.h5", bad)
        with pytest.raises(InvadersError, match="is not a player name") as caught:
            Recording(path)
        message = str(caught.value)
        assert str(path) in message and "\n" not in message, message
    good = with_player(recording_path, tmp_path / "good.h5", "P-01.b_2")
    with Recording(good) as rec:
        assert rec.player == "P-01.b_2"
    # the rule is play's: what it refuses as a typed name, the reader refuses in a file
    for bad in BAD_NAMES:
        with pytest.raises(InvadersError, match="must be 1-40 letters"):
            check_player_name(bad)
        with pytest.raises(InvadersError, match="must be 1-40 letters"):
            make_header_for(bad)
    r = run_cli("inspect", str(tmp_path / "bad1.h5"))
    assert r.returncode == 2 and "is not a player name" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def make_header_for(player: str):
    from collector.env import EnvConfig

    return make_header(EnvConfig(), "scripted:test", player)


def test_identify_train_refuses_a_bad_player_before_it_trains(
    tmp_path, recording_path, noframes_path, capsys
):
    """An empty player trained for 16 s and left a checkpoint predict refused."""
    data = tmp_path / "data"
    data.mkdir()
    shutil.copyfile(recording_path, data / "a.h5")
    with_player(noframes_path, data / "b.h5", "")
    run = tmp_path / "run"
    code = main(["identify", "train", "--data", str(data), "--out", str(run), "--device", "cpu"])
    err = capsys.readouterr().err
    assert code == 2 and f"{data / 'b.h5'} has the player ''" in err, err
    assert not run.exists()


def test_an_atari_head_subject_that_is_no_player_name_is_refused_at_listing(tmp_path):
    root = tmp_path / "head"
    root.mkdir()
    (root / "101_S1_x.txt").write_text("frame_id,episode_id\n")
    (root / "101_S1_x.tar.bz2").write_bytes(b"")
    (root / "meta_data.csv").write_text(
        "GameName,trial_id,subject_id\nspaceinvaders,101,P X\n", encoding="utf-8"
    )
    with pytest.raises(InvadersError, match=r"101_S1_x.txt: its subject 'P X' is not a player"):
        atari_head.trials(root)


# -- identify: flags before data -----------------------------------------------------------------
@pytest.mark.parametrize(
    ("flags", "sentence"),
    [
        (["--clip-seconds", "1e9"], "--clip-seconds must be at most 1800"),
        (["--stride-seconds", "1e9"], "--stride-seconds must be at most 1800"),
        (["--val-fraction", "0"], "needs a --val-fraction above 0"),
        (["--player", "P01"], "--player must name at least two, not only P01"),
        (["--player", "P01", "P 02"], "--player 'P 02' is not a player name"),
        (["--exclude-player", "a\nb"], "--exclude-player 'a\\nb' is not a player name"),
    ],
)
def test_identify_train_checks_every_flag_before_it_reads_a_recording(
    tmp_path, capsys, flags, sentence
):
    # --data names nothing: a flag checked after the data would fail on that instead
    missing = tmp_path / "no-such-recordings"
    run = tmp_path / "run"
    argv = ["identify", "train", "--data", str(missing), "--out", str(run), "--device", "cpu"]
    assert main([*argv, *flags]) == 2
    err = capsys.readouterr().err
    assert sentence in err and "no such file" not in err, err
    assert not run.exists()


@pytest.fixture(scope="module")
def small_identifier(tmp_path_factory, recording_path) -> tuple[Path, Path, list[str]]:
    """An identifier trained in this process on two players of two short episodes each:
    ``(run, data, the warnings training gave)``."""
    data = tmp_path_factory.mktemp("id-data")
    shutil.copyfile(recording_path, data / "a.h5")
    with_player(recording_path, data / "b.h5", "other")
    run = tmp_path_factory.mktemp("id") / "run"
    argv = ["identify", "train", "--data", str(data), "--out", str(run), "--device", "cpu"]
    argv += ["--clip-seconds", "10", "--updates", "3", "--val-every", "1", "--save-every", "3"]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main(argv) == 0
    return run, data, [str(w.message) for w in caught]


def test_identify_train_warns_of_no_tensor_converted_with_its_gradient(small_identifier):
    _run, _data, caught = small_identifier
    assert not [w for w in caught if "requires_grad" in w], caught


def test_identify_predict_counts_one_clip_in_the_singular(small_identifier, capsys):
    run, data, _warnings = small_identifier
    capsys.readouterr()
    assert main(["identify", "predict", str(run), str(data / "a.h5"), "--device", "cpu"]) == 0
    out = capsys.readouterr().out
    # episodes of at most 175 agent steps, clips of 150: one clip each
    assert out.count("(1 clip,") == 2 and "clips," not in out, out


# -- Atari-HEAD: members refused from their tar headers ------------------------------------------
class CountingReader:
    """A binary stream that counts the bytes read from it."""

    def __init__(self, inner, counts: list[int]):
        self.inner, self.counts, self.name = inner, counts, getattr(inner, "name", None)

    def read(self, n=-1):
        data = self.inner.read(n)
        self.counts[0] += len(data)
        return data

    def close(self):
        self.inner.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


HUGE = 1 << 30


def huge_header(kind: bytes) -> bytes:
    """A 512-byte tar header declaring a 1 GiB body: a member of a type tarfile does not know
    (it skips such a body by reading through it), or a pax / GNU long-name header (whose body
    tarfile reads whole)."""
    name = {b"L": "././@LongLink", b"x": "././@PaxHeader"}.get(kind, "101_S1_x/odd.bin")
    info = tarfile.TarInfo(name)
    info.type, info.size = kind, HUGE
    return info.tobuf(format=tarfile.USTAR_FORMAT)


@pytest.mark.parametrize("kind", [b"Z", b"L", b"x", tarfile.REGTYPE])
def test_a_member_declaring_1_gib_is_refused_from_its_tar_header(tmp_path, monkeypatch, kind):
    root = tmp_path / "head"
    root.mkdir()
    (root / "101_S1_x.txt").write_text(
        "frame_id,episode_id,score,duration(ms),unclipped_reward,action,gaze_positions\n"
        "XY_1_1,0,0,50,0,1,null\n"
    )
    tar = root / "101_S1_x.tar.bz2"  # a plain tar: the importer takes any tarfile reads
    with open(tar, "wb") as fh:
        fh.write(huge_header(kind))
        fh.truncate(512 + HUGE + 1024)  # sparse: the declared gibibyte is there, unwritten
    counts = [0]
    real_open = atari_head.open_regular_file
    counted = lambda p, limit: CountingReader(real_open(p, limit), counts)  # noqa: E731
    monkeypatch.setattr(atari_head, "open_regular_file", counted)
    (trial,) = atari_head.trials(root)
    with pytest.raises(InvadersError, match="holds 1,073,741,824 bytes, more than a screen's"):
        list(trial.episodes())
    assert 0 < counts[0] < 1 << 20, counts  # the header's block, not the body


# -- study files -------------------------------------------------------------------------------
def study(tmp_path: Path, text: str, name: str = "study.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_a_large_study_file_is_refused_from_its_size_unread(tmp_path, monkeypatch):
    path = tmp_path / "big.toml"
    with open(path, "wb") as fh:
        fh.truncate(50_000_000)
    read = []
    monkeypatch.setattr(study_module, "read_regular_file", lambda *a: read.append(a))
    with pytest.raises(InvadersError, match=r"holds 50,000,000 bytes, more than a study file"):
        load_study(path)
    assert read == []


@pytest.mark.parametrize("opening", ["[", "{a = "])
def test_a_study_file_nested_5000_deep_is_one_sentence(tmp_path, opening):
    closing = "]" if opening == "[" else "}"
    path = study(tmp_path, "title = " + opening * 5000 + "1" + closing * 5000 + "\n")
    with pytest.raises(InvadersError, match=f"more than {MAX_NESTING} deep"):
        load_study(path)


def test_brackets_inside_strings_and_comments_are_no_nesting(tmp_path):
    deep = "[" * (MAX_NESTING + 5)
    text = (
        f'title = "{deep} \\" {deep}"\n'
        f'instructions = """{{{{{{{{{{{{{{{{{{{{{{{{{{{{ \n {deep} """ # {deep}\n'
        f"consent = '{deep}'\n"
        "[play]\ngames = 1\n"
    )
    s = load_study(study(tmp_path, text))
    assert s.title.startswith(deep) and s.consent == deep and s.games == 1


def test_study_file_messages_name_its_keys_not_flags(tmp_path):
    bad = {
        '[judging]\nhuman = "h"\nagent = "a"\nclips = 3': "judging.clips must be an even number",
        '[judging]\nhuman = "h"\nagent = "a"\nclips = 1': "judging.clips must be at least 2, not 1",
        '[judging]\nhuman = "h"\nagent = "a"\nclip_seconds = 0': (
            "judging.clip_seconds must be at least 0.1, not 0"
        ),
        '[judging]\nhuman = "h"\nagent = "a"\nseed = -1': "judging.seed must be at least 0, not -1",
        '[judging]\nhuman = "h"\nagent = "h"': "judging.human and judging.agent both name",
        "[judging]\nagent = 'a'": "judging.human must be a recording or folder",
        "[play]\ngames = 1001": "play.games must be at most 1000, not 1001",
        "[play]\nsticky = 1.5": "play.sticky must be below 1, not 1.5",
        "[play]\nstore_frames = 1": "play.store_frames must be true or false",
        "[play]\nmax_episode_frames = 0": "play.max_episode_frames must be at least 1, not 0",
        "[play]\ndecision_interval = 3": "play.decision_interval: a decision interval of 3",
        "[play]\nspeed = 2": "[play] has keys this version does not know: speed",
        "colour = 1": "has keys this version does not know: colour",
        "title = 3": "title must be text",
        "play = 3": "play must be a table",
    }
    for text, sentence in bad.items():
        path = study(tmp_path, text + "\n")
        with pytest.raises(InvadersError) as caught:
            load_study(path)
        message = str(caught.value)
        assert message.startswith(f"study file {path}") and sentence in message, (text, message)
        assert "--" not in message, message
    # as serve says it: one sentence, no flag it does not have
    path = study(tmp_path, '[judging]\nhuman = "h"\nagent = "a"\nclips = 3\n')
    r = run_cli("serve", "--out", str(tmp_path / "out"), "--study", str(path), "--port", "0")
    assert r.returncode == 2 and "judging.clips must be an even number" in r.stderr, r.stderr
    assert "--clips" not in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "out").exists()
