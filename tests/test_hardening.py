"""Issue 24: the surfaces added after the recording side was hardened, fixed as classes.

Importers (numbers, PNGs, archive members, FIFOs, short episodes), answers files, ``recover``
validating as the reader does, ``export minari``'s edges, and Ray's local node on loopback.
The full-disk cases are in ``tests/test_full_disk.py``.
"""

from __future__ import annotations

import io
import json
import os
import re
import struct
import subprocess
import sys
import tarfile
import time
import zipfile
import zlib
from pathlib import Path

import pytest

from analysis.cluster import ray_available
from collector.errors import InvadersError
from collector.importers import agc, atari_head
from collector.importers.common import run_import
from collector.journal import _RECORD, BLOCK, END, MAGIC, _records
from collector.recording import Recording, recover
from collector.replay import replay_episode
from tests.conftest import abandoned_session, run_cli
from tests.human_fixtures import write_agc, write_atari_head_zip

SAMPLE = "recordings/sample"


# -- fixtures: small datasets in their published layouts ------------------------------------------
@pytest.fixture(scope="module")
def agc_small(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("agc") / "atari_v1"
    write_agc(root, {"1": 40})
    return root


@pytest.fixture(scope="module")
def head_small(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("head") / "spaceinvaders.zip"
    write_atari_head_zip(path, {"101_S1_1_x": [30, 12]})
    return path


def _copy_agc(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def _edit_agc_row(root: Path, row: int, column: int, value: str) -> Path:
    txt = root / "trajectories/spaceinvaders/1.txt"
    lines = txt.read_text().splitlines()
    fields = lines[row + 2].split(",")
    fields[column] = f" {value}"
    lines[row + 2] = ",".join(fields)
    txt.write_text("\n".join(lines) + "\n")
    return txt


def _rewrite_zip(src: Path, dst: Path, edit) -> Path:
    """A copy of the zip ``src`` whose members pass through ``edit(name, data) -> data``
    (``None`` drops a member); every member is stored uncompressed unless ``edit`` says."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for name in zin.namelist():
            data = edit(name, zin.read(name))
            if data is not None:
                zout.writestr(name, data)
    return dst


def _edit_head_row(src: Path, dst: Path, row: int, column: int, value: str) -> Path:
    def edit(name, data):
        if not name.endswith(".txt"):
            return data
        lines = data.decode().splitlines()
        fields = lines[row + 1].split(",")
        fields[column] = value
        lines[row + 1] = ",".join(fields)
        return ("\n".join(lines) + "\n").encode()

    return _rewrite_zip(src, dst, edit)


def _import(module, path, out: Path) -> dict:
    return run_import(module.trials(path), out, f"human:{module.__name__.rsplit('.', 1)[-1]}")


def _png_header(width: int, height: int) -> bytes:
    """A PNG's signature, IHDR and IEND: all a size check reads (no pixels follow)."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        crc = struct.pack(">I", zlib.crc32(kind + body))
        return struct.pack(">I", len(body)) + kind + body + crc

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b"")


# -- importers: short episodes, numbers ------------------------------------------------------------
def test_episodes_shorter_than_a_chunk_import_and_replay(tmp_path):
    """A valid episode of fewer than 33 rows failed its whole trial ('Chunk shape must not be
    greater than data shape'): the importers now write through the recording writer."""
    root = tmp_path / "agc" / "atari_v1"
    write_agc(root, {"1": 20})
    _import(agc, root, tmp_path / "o")
    with Recording(tmp_path / "o" / "agc_spaceinvaders_1.h5") as rec:
        assert rec[0].length == 19 and rec[0].replayable
        assert rec.metadata["finalised"] == "import"
        assert replay_episode(rec[0], check_frames=True).ok
    head = tmp_path / "head.zip"
    write_atari_head_zip(head, {"101_S1_1_x": [9, 5]})
    _import(atari_head, head, tmp_path / "h")
    with Recording(tmp_path / "h" / "atari-head_101_S1_1_x.h5") as rec:
        assert [ep.length for ep in rec] == [8, 4]


@pytest.mark.parametrize(
    ("column", "value", "words"),
    [
        (1, str(10**30), "reward 1000000000000000000000000000000 is outside -32768 to 32767"),
        (2, str(10**30), "score 1000000000000000000000000000000 is outside"),
        (0, str(10**30), "frame 1000000000000000000000000000000 is outside"),
        (4, str(10**30), "action 1000000000000000000000000000000 is outside 0 to 17"),
    ],
)
def test_agc_numbers_out_of_range_are_one_sentence(tmp_path, agc_small, column, value, words):
    root = _copy_agc(agc_small, tmp_path / "agc")
    txt = _edit_agc_row(root, 5, column, value)
    with pytest.raises(InvadersError) as info:
        _import(agc, root, tmp_path / "o")
    assert f"{txt} line 8: {words}" in str(info.value)
    assert not (tmp_path / "o").exists()  # a refused import leaves no folder behind


@pytest.mark.parametrize(
    ("column", "value", "words"),
    [
        (2, str(2**40), "score 1099511627776 is outside 0 to 2147483647"),
        (4, str(10**30), "unclipped_reward 1000000000000000000000000000000 is outside"),
        (3, str(10**30), "duration 1000000000000000000000000000000 is outside 0 to 3600000"),
        (1, str(10**30), "episode_id 1000000000000000000000000000000 is outside"),
        (0, f"XY_10100_{10**30}", "frame number 1000000000000000000000000000000 is outside"),
        (6, "1e39", "gaze positions must be x,y pairs of finite pixels"),
        (6, "nan", "gaze positions must be x,y pairs of finite pixels"),
    ],
)
def test_atari_head_numbers_out_of_range_are_one_sentence(
    tmp_path, head_small, column, value, words
):
    """10^30 gave OverflowError, 2^40 'out of bounds for int32'; a duration of 10^30 ms was
    stored and verified, a gaze of 1e39 stored as inf."""
    bad = _edit_head_row(head_small, tmp_path / "bad.zip", 5, column, value)
    with pytest.raises(InvadersError) as info:
        _import(atari_head, bad, tmp_path / "o")
    assert "101_S1_1_x.txt line 7: " in str(info.value) and words in str(info.value)


# -- importers: PNGs, members, FIFOs ---------------------------------------------------------------
@pytest.mark.parametrize(
    ("png", "words"),
    [
        (b"", "is not a readable PNG image"),
        (_png_header(40000, 40000), "is 40000x40000, not an Atari screen 160x210"),
        (_png_header(30000, 30000), "is 30000x30000, not an Atari screen 160x210"),
        (_png_header(160, 210) + b"garbage", "is not a readable PNG image"),
        (b"\xff\xd8\xff\xe0 a JPEG", "is not a readable PNG image"),
    ],
)
def test_a_screen_that_is_not_a_160x210_png_is_refused_from_its_header(
    tmp_path, agc_small, png, words
):
    """A 0-byte PNG and a 40000x40000 one gave cv2 errors; a 30000x30000 one took 5.2 GB before
    its error. The size is now read from the header, before anything is decoded."""
    root = _copy_agc(agc_small, tmp_path / "agc")
    target = root / "screens/spaceinvaders/1/5.png"
    target.write_bytes(png)
    with pytest.raises(InvadersError, match=words) as info:
        _import(agc, root, tmp_path / "o")
    assert str(target) in str(info.value)


def test_a_zip_member_with_a_changed_byte_is_one_sentence(tmp_path, head_small):
    """A changed byte gave zipfile.BadZipFile: Bad CRC-32."""
    with zipfile.ZipFile(head_small) as zin, zipfile.ZipFile(tmp_path / "s.zip", "w") as zout:
        for name in zin.namelist():  # stored, so a changed byte is a changed byte of the text
            zout.writestr(name, zin.read(name), compress_type=zipfile.ZIP_STORED)
    data = bytearray((tmp_path / "s.zip").read_bytes())
    at = data.index(b"frame_id,episode_id") + 200
    data[at] ^= 0x01
    (tmp_path / "bad.zip").write_bytes(bytes(data))
    with pytest.raises(InvadersError, match=r"cannot read .*101_S1_1_x\.txt \(Bad CRC-32"):
        _import(atari_head, tmp_path / "bad.zip", tmp_path / "o")


def _tar_bz2(members: list[tuple[tarfile.TarInfo, bytes | None]]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:bz2") as tar:
        for info, data in members:
            tar.addfile(info, io.BytesIO(data) if data is not None else None)
    return buf.getvalue()


def test_archive_members_are_bounded_before_they_are_read(tmp_path, head_small):
    """A tar of 200,000 empty members ran for minutes; a 1 GiB member was accepted at 2.9 GB;
    a 600 MB text in the zip took 1.9 GB. Counts and sizes come from the headers now."""
    many = _tar_bz2([(tarfile.TarInfo(f"101_S1_1_x/{i}.png"), b"") for i in range(3000)])
    bad = _rewrite_zip(
        head_small, tmp_path / "many.zip", lambda n, d: many if n.endswith(".tar.bz2") else d
    )
    t0 = time.monotonic()
    with pytest.raises(InvadersError, match=r"holds more than [\d,]+ members, more than its"):
        _import(atari_head, bad, tmp_path / "o")
    assert time.monotonic() - t0 < 60
    # a member whose header claims 1 GiB: refused from its header, before its bytes are read
    header = tarfile.TarInfo("101_S1_1_x/XY_10100_1.png")
    header.size = 1 << 30
    huge = bz2_of(header.tobuf(format=tarfile.GNU_FORMAT))
    bad = _rewrite_zip(
        head_small, tmp_path / "huge.zip", lambda n, d: huge if n.endswith(".tar.bz2") else d
    )
    with pytest.raises(InvadersError, match="holds 1,073,741,824 bytes, more than a screen's"):
        _import(atari_head, bad, tmp_path / "o")
    # a text member larger than any trial's: refused from the zip's directory
    text_zip = tmp_path / "text.zip"
    with (
        zipfile.ZipFile(text_zip, "w", zipfile.ZIP_DEFLATED) as zf,
        zipfile.ZipFile(head_small) as src,
    ):
        for name in src.namelist():
            data = src.read(name)
            if name.endswith(".txt"):
                data += b"\n" * (65 << 20)  # blank lines: a valid text, only too long
            zf.writestr(name, data)
    with pytest.raises(InvadersError, match=r"holds 68,.* bytes, more than this kind of member"):
        _import(atari_head, text_zip, tmp_path / "o")


def bz2_of(data: bytes) -> bytes:
    import bz2

    return bz2.compress(data)


def test_a_fifo_is_refused_at_once_and_a_killed_imports_temporary_file_goes(tmp_path, agc_small):
    """A PNG or .txt that is a FIFO blocked forever, and left a .tmp that a later import did not
    remove."""
    root = _copy_agc(agc_small, tmp_path / "agc")
    png = root / "screens/spaceinvaders/1/5.png"
    png.unlink()
    os.mkfifo(png)
    r = run_cli("import", "agc", str(root), "--out", str(tmp_path / "o"), timeout=120)
    assert r.returncode == 2 and r.stderr.strip() == (
        f"invaders: error: {png} is not a regular file"
    )
    png.unlink()
    txt = root / "trajectories/spaceinvaders/1.txt"
    txt.unlink()
    os.mkfifo(txt)
    r = run_cli("import", "agc", str(root), "--out", str(tmp_path / "o"), timeout=120)
    assert r.returncode == 2 and f"{txt} is not a regular file" in r.stderr
    # the folder layout of Atari-HEAD: its archive as a FIFO
    folder = tmp_path / "head" / "spaceinvaders"
    folder.mkdir(parents=True)
    (folder / "101_S1_1_x.txt").write_text("x\n")
    os.mkfifo(folder / "101_S1_1_x.tar.bz2")
    folder = folder.parent
    with pytest.raises(InvadersError, match="line 1: expected the header"):
        _import(atari_head, folder, tmp_path / "o2")  # the text is read first ...
    (folder / "spaceinvaders/101_S1_1_x.txt").write_text(
        "frame_id,episode_id,score,duration(ms),unclipped_reward,action,gaze_positions\n"
        "XY_1_1,0,0,50,0,0,null\nXY_1_2,0,0,50,0,0,null\n"
    )
    with pytest.raises(InvadersError, match=r"101_S1_1_x\.tar\.bz2 is not a regular file"):
        _import(atari_head, folder, tmp_path / "o2")  # ... and the FIFO is never waited on
    # what an import killed mid-write leaves (its process is gone) goes with the next import
    out = tmp_path / "o3"
    out.mkdir()
    stale = out / ".agc_spaceinvaders_1.h5.tmp999999999"
    stale.write_bytes(b"half a file")
    fixed = _copy_agc(agc_small, tmp_path / "agc2")
    _import(agc, fixed, out)
    assert sorted(p.name for p in out.iterdir()) == ["agc_spaceinvaders_1.h5"]


# -- answers files ---------------------------------------------------------------------------------
def _answers_file(path: Path, records: list) -> Path:
    study = {"kind": "study", "format": "invaders-judgements", "version": 1, "seed": 0}
    study.update(clips=2, clip_frames=60, human=[], agent=[])
    path.write_text("".join(json.dumps(r) + "\n" for r in [study, *records]))
    return path


def _answer(**changes) -> dict:
    rec = {"kind": "answer", "judge": "j1", "file": "x.h5", "episode": 0, "start": 0}
    rec.update(frames=60, clip=0, truth="human", source="human", answer="agent")
    rec.update(confidence=2, response_s=1.5)
    rec.update(changes)
    return rec


@pytest.mark.parametrize(
    "record",
    [
        _answer(judge=5),  # gave TypeError: '<' not supported between str and int
        _answer(confidence=True),  # was accepted (True == 1)
        _answer(confidence=2.0),
        _answer(response_s=True),
        _answer(episode=2**70),
        _answer(source=["human"]),
        _answer(truth={"a": 1}),
    ],
)
def test_an_answers_record_of_the_wrong_type_is_one_sentence(tmp_path, record):
    from analysis.judgements import read_judgements

    path = _answers_file(tmp_path / "a.jsonl", [_answer(), _answer(judge="j2"), record])
    with pytest.raises(InvadersError, match=r"line 4 is not a valid judgement record"):
        read_judgements([path])
    r = run_cli("judgements", str(path))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize(
    ("key", "value", "words"),
    [("version", True, "answers format version True"), ("seed", "x", "study record (seed)"),
     ("human", [{"file": 3}], "study record (human)")],
)  # fmt: skip
def test_a_study_line_of_the_wrong_type_is_one_sentence(tmp_path, key, value, words):
    from analysis.judgements import read_judgements

    path = _answers_file(tmp_path / "a.jsonl", [_answer()])
    lines = path.read_text().splitlines()
    study = json.loads(lines[0])
    study[key] = value  # version true was read as version 1
    path.write_text("\n".join([json.dumps(study), *lines[1:]]) + "\n")
    with pytest.raises(InvadersError, match=re.escape(words)):
        read_judgements([path])


def test_an_answers_file_nested_deep_or_too_large_is_one_sentence(tmp_path):
    from analysis.judgements import read_judgements
    from collector.answers import MAX_ANSWERS_BYTES

    deep = tmp_path / "deep.jsonl"
    _answers_file(deep, [])
    with open(deep, "a") as fh:
        fh.write("[" * 100_000 + "]" * 100_000 + "\n")  # gave RecursionError
    with pytest.raises(InvadersError, match="line 2 is not a JSON record"):
        read_judgements([deep])
    big = tmp_path / "big.jsonl"
    _answers_file(big, [])
    with open(big, "ab") as fh:
        fh.truncate(MAX_ANSWERS_BYTES + 1)
    with pytest.raises(InvadersError, match="more than a file of its kind can"):
        read_judgements([big])
    fifo = tmp_path / "fifo.jsonl"
    os.mkfifo(fifo)
    with pytest.raises(InvadersError, match="is not a file"):
        read_judgements([fifo])


def test_a_refused_judge_id_leaves_no_answers_file(tmp_path):
    """`invaders judge --judge ../../x` was refused but left a new answers file."""
    out = tmp_path / "answers.jsonl"
    r = run_cli(
        "judge", "--human", SAMPLE, "--agent", SAMPLE, "--judge", "../../x", "--out", str(out),
        "--clips", "2", "--clip-seconds", "1",
        env={"SDL_VIDEODRIVER": "dummy", "SDL_AUDIODRIVER": "dummy"},
    )  # fmt: skip
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not out.exists() and list(tmp_path.iterdir()) == []


# -- recover: validated as the reader validates ----------------------------------------------------


def _blocks(data: bytes) -> list[tuple[int, int, bytes]]:
    return [r for r in _records(data, len(MAGIC)) if isinstance(r, tuple) and r[1] == BLOCK]


def _replace_record(data: bytes, off: int, kind: int, payload: bytes) -> bytes:
    """``data`` with the record at ``off`` replaced by one of ``payload`` with a valid CRC."""
    _kind, length, _crc = _RECORD.unpack_from(data, off)
    new = _RECORD.pack(kind, len(payload), zlib.crc32(payload)) + payload
    return data[:off] + new + data[off + _RECORD.size + length :]


def test_recover_refuses_a_block_the_reader_would_refuse_and_keeps_the_journal(tmp_path):
    """A block that passes its CRC but holds action 200 was written into the .h5 and the
    journal deleted; inspect and replay then refused the file."""
    path = tmp_path / "s.h5"
    journal = abandoned_session(path, frames=100)
    data = journal.read_bytes()
    off, kind, payload = _blocks(data)[1]  # episode 0's second block (frames 32-63)
    body = bytearray(payload)
    body[16 + 5] = 200  # after the block header: actions, one byte per frame; frame 37
    damaged = _replace_record(data, off, kind, bytes(body))
    journal.write_bytes(damaged)
    contents = recover(path)
    assert contents.kept_as is not None and contents.kept_as.read_bytes() == damaged
    assert any("frame 37 holds action 200" in s.why for s in contents.skipped)
    with Recording(path) as rec:
        first = rec[0]
        assert first.length == 32 and not first.complete  # kept up to the cut
        assert rec[1].length == 100 and rec[1].complete
        for ep in rec:
            ep.check_values()
            assert replay_episode(ep, check_frames=True).ok
    r = run_cli("inspect", str(path))
    assert r.returncode == 0, r.stderr


def test_an_episode_whose_last_block_was_lost_replays_up_to_its_cut(tmp_path):
    """An episode cut short by damage was stored as ended and failed replay ('the ending
    differs'); its end record now counts its frames, so it is kept as interrupted."""
    path = tmp_path / "s.h5"
    journal = abandoned_session(path, frames=90)
    data = bytearray(journal.read_bytes())
    off, _kind, _payload = _blocks(bytes(data))[2]  # episode 0's last block (frames 64-89)
    data[off + _RECORD.size + 40] ^= 0xFF  # fails its CRC
    journal.write_bytes(bytes(data))
    contents = recover(path)
    assert contents.kept_as is not None
    with Recording(path) as rec:
        ep = rec[0]
        assert ep.length == 64 and not ep.complete and ep.truncated
        result = replay_episode(ep, check_frames=True)
        assert result.ok and result.frames == 64, result.describe()
        assert rec[1].complete and replay_episode(rec[1]).ok
    # an end record whose count disagrees without any damage (a crafted journal) is not trusted
    journal = abandoned_session(tmp_path / "t.h5", frames=40, episodes=1)
    data = journal.read_bytes()
    end = next(r for r in _records(data, len(MAGIC)) if isinstance(r, tuple) and r[1] == END)
    info = json.loads(end[2])
    info["frames"] = 41
    journal.write_bytes(_replace_record(data, end[0], END, json.dumps(info).encode()))
    contents = recover(tmp_path / "t.h5")
    assert contents.kept_as is not None
    with Recording(tmp_path / "t.h5") as rec:
        assert rec[0].length == 40 and not rec[0].complete


# -- export minari's edges -------------------------------------------------------------------------
def test_export_minari_without_minari_is_one_sentence(tmp_path, recording_path):
    from collector.export_minari import INSTALL_HINT

    shadow = tmp_path / "nominari"
    (shadow / "minari").mkdir(parents=True)
    (shadow / "minari" / "__init__.py").write_text("raise ImportError('no minari here')\n")
    path = os.pathsep.join([str(shadow), os.environ.get("PYTHONPATH", "")])
    root = tmp_path / "root"
    r = run_cli(
        "export", "minari", str(recording_path), "--dataset-id", "invaders/x-v0",
        "--root", str(root), env={"PYTHONPATH": path},
    )  # fmt: skip
    assert r.returncode == 2 and r.stderr.strip() == f"invaders: error: {INSTALL_HINT}"
    assert "pip install" in INSTALL_HINT and not root.exists()


def test_a_dataset_id_with_a_trailing_newline_is_refused_in_one_line(tmp_path, recording_path):
    root = tmp_path / "root"
    r = run_cli(
        "export", "minari", str(recording_path), "--dataset-id", "invaders/x-v0\n",
        "--root", str(root),
    )  # fmt: skip
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "must look like NAMESPACE/NAME-vN" in r.stderr and not root.exists()


# -- Ray: a local node on loopback, gone afterwards ------------------------------------------------
def _descendants(pid: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    out, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            if child not in out:
                out.add(child)
                todo.append(child)
    return out


def _listening(pids: set[int]) -> list[tuple[str, str]]:
    """``(local address, process)`` of every listening TCP socket of ``pids`` (``ss -ltnp``)."""
    out = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True, check=True).stdout
    found = []
    for line in out.splitlines():
        owners = {int(p) for p in _pids_in(line)}
        if owners & pids:
            found.append((line.split()[3], line.split()[-1]))
    return found


def _pids_in(line: str) -> list[str]:
    return re.findall(r"pid=(\d+)", line)


def _loopback(address: str) -> bool:
    host = address.rsplit(":", 1)[0].strip("[]")
    return host in ("127.0.0.1", "::1", "::ffff:127.0.0.1") or host.startswith("127.")


ray_missing = pytest.mark.skipif(not ray_available(), reason="Ray (the cluster extra) is missing")


@ray_missing
def test_a_local_ray_node_listens_on_loopback_only_and_leaves_nothing(tmp_path):
    """GCS, raylets, workers, the driver and the runtime-env agent listened on every interface
    (and the agent on the external address); session folders stayed in /tmp/ray."""
    script = tmp_path / "node.py"
    script.write_text(
        "import json, os, sys\n"
        "from analysis.cluster import connect\n"
        "with connect('local', num_cpus=1) as ray:\n"
        "    f = ray.remote(lambda: os.getpid())\n"
        "    worker = ray.get(f.remote())\n"
        "    node = ray._private.worker._global_node\n"
        "    print(json.dumps({'session': node.get_session_dir_path(), 'worker': worker}))\n"
        "    sys.stdout.flush()\n"
        "    sys.stdin.readline()\n"  # the test looks at the sockets while the node runs
    )
    proc = subprocess.Popen(
        [sys.executable, str(script)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        info = json.loads(proc.stdout.readline())
        pids = {proc.pid, *_descendants(proc.pid)}
        assert info["worker"] in pids
        sockets = _listening(pids)
        names = " ".join(owner for _addr, owner in sockets)
        assert "gcs_server" in names and "raylet" in names, sockets
        assert [s for s in sockets if not _loopback(s[0])] == []
        proc.stdin.write("\n")
        proc.stdin.flush()
        assert proc.wait(timeout=120) == 0
        deadline = time.monotonic() + 60
        while any(Path(f"/proc/{p}").exists() for p in pids) and time.monotonic() < deadline:
            time.sleep(0.2)
        left = [p for p in pids if Path(f"/proc/{p}").exists()]
        assert left == [], f"Ray processes left: {left}"
        assert not Path(info["session"]).exists()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
            proc.wait()


@ray_missing
def test_an_unreachable_ray_address_under_auto_fails_fast_in_one_sentence(tmp_path):
    """With RAY_ADDRESS=127.0.0.1:1, --cluster auto hung 240 s while Ray retried."""
    r = run_cli(
        "rollout", "--scripted", "random", "--episodes", "1", "--out", str(tmp_path / "r"),
        "--cluster", "auto", env={"RAY_ADDRESS": "127.0.0.1:1"}, timeout=90,
    )  # fmt: skip
    assert r.returncode == 2
    assert r.stderr.strip() == (
        "invaders: error: cannot connect to the Ray cluster at 127.0.0.1:1 (RAY_ADDRESS) "
        "(Connection refused)"
    )
    assert not (tmp_path / "r").exists()


# -- the fuzz classes of benchmarks/fuzz.py, one seed each (the benchmark runs many) ------------
@pytest.fixture(scope="module")
def import_bases(tmp_path_factory):
    from tests import fuzzing

    return fuzzing.make_import_bases(tmp_path_factory.mktemp("bases"))


@pytest.mark.parametrize("damage", ["number out of range", "PNG damage", "not a regular file",
                                    "archive damage", "oversized member"])  # fmt: skip
@pytest.mark.parametrize("layout", ["agc folder", "atari-head zip", "atari-head folder"])
def test_a_damaged_dataset_imports_correctly_or_fails_in_one_sentence(
    import_bases, tmp_path, layout, damage
):
    from tests import fuzzing

    path = fuzzing.write_import_variant(import_bases[layout], tmp_path / "in", damage, 0)
    outcome, detail, _peak = fuzzing.in_child(
        fuzzing.classify_import, path, layout, tmp_path / "out", hang_s=120
    )
    assert outcome in ("clean error", "accepted"), f"{outcome}: {detail}"
    assert "\n" not in detail


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("damage", ["field type", "missing key", "deep nesting", "line bytes",
                                    "study edit"])  # fmt: skip
def test_a_damaged_answers_file_reads_correctly_or_fails_in_one_sentence(tmp_path, damage, seed):
    from tests import fuzzing

    path = fuzzing.write_answers_variant(tmp_path / "a.jsonl", damage, seed)
    outcome, detail, _peak = fuzzing.in_child(fuzzing.classify_answers, path, hang_s=120)
    assert outcome in ("clean error", "accepted"), f"{outcome}: {detail}"
    assert "\n" not in detail
