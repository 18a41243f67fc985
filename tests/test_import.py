"""Importing the public human datasets (fixtures in their published layouts, made from real
ale-py screens), frames-derived observations, and training on imported folders."""

from __future__ import annotations

import csv
import json
import tarfile
import zipfile

import ale_py
import cv2
import h5py
import numpy as np
import pytest
from ale_py import roms

from collector.env import EnvConfig, FrameStepper
from collector.frames_view import frames_agent_observations, palette_luminance
from collector.importers.common import FULL_ACTION_NAMES, FULL_TO_MINIMAL, decode_png
from collector.importers.palette import ALE_RGB, PaletteMap, javatari_rgb
from collector.recording import Recording
from tests.conftest import run_cli
from tests.human_fixtures import as_javatari, emulate, write_agc, write_atari_head_zip


@pytest.fixture(scope="module")
def agc_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("agc") / "atari_v1"
    # trajectory 2's screen on row 50 is altered: frame 49 (whose result row 50 shows) differs
    write_agc(root, {"1": 181, "2": 150}, tamper={"2": 50})
    return root


@pytest.fixture(scope="module")
def agc_out(agc_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("agc_out")
    r = run_cli("import", "agc", str(agc_dir), "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "2 episodes, 1 replayable, 1 frames-only" in r.stdout
    return out


@pytest.fixture(scope="module")
def head_zip(tmp_path_factory):
    path = tmp_path_factory.mktemp("head") / "spaceinvaders.zip"
    write_atari_head_zip(path, {"101_S1_1_x": [97, 60], "102_S2_2_x": [70]}, {"102_S2_2_x"})
    return path


@pytest.fixture(scope="module")
def head_out(head_zip, tmp_path_factory):
    out = tmp_path_factory.mktemp("head_out")
    r = run_cli("import", "atari-head", str(head_zip), "--out", str(out))
    assert r.returncode == 0, r.stderr
    return out


# -- facts the importers rely on --------------------------------------------------------------
def test_reset_does_not_depend_on_the_seed_without_sticky_actions():
    stepper = FrameStepper(EnvConfig())
    try:
        seen = []
        for seed in (0, 1, 12345, 2**31 - 1):
            stepper.reset(seed)
            seen.append((stepper.ram.copy(), stepper.screen().copy()))
            for _ in range(300):  # playing before the next reset must not matter either
                stepper.step(1)
        for ram, screen in seen[1:]:
            assert np.array_equal(ram, seen[0][0]) and np.array_equal(screen, seen[0][1])
    finally:
        stepper.close()


def test_the_18_to_6_action_mapping_drives_the_emulator_identically():
    assert [FULL_TO_MINIMAL[FULL_ACTION_NAMES.index(n)] for n in ("UPRIGHTFIRE", "DOWN")] == [4, 0]
    ales = []
    for _ in range(2):
        ale = ale_py.ALEInterface()
        ale.setLoggerMode(ale_py.LoggerMode.Error)
        ale.setFloat("repeat_action_probability", 0.0)
        ale.loadROM(roms.get_rom_path("space_invaders"))
        ales.append(ale)
    minimal = ales[1].getMinimalActionSet()
    rng = np.random.default_rng(3)
    # The game copies the raw joystick byte into RAM, so only screens, rewards and lives are
    # compared: what the mapped action changes in the game is nothing.
    for a in np.repeat(rng.integers(0, 18, 400), 4):
        rewards = ales[0].act(ale_py.Action(int(a))), ales[1].act(minimal[FULL_TO_MINIMAL[a]])
        assert rewards[0] == rewards[1] and ales[0].lives() == ales[1].lives()
        assert np.array_equal(ales[0].getScreenRGB(), ales[1].getScreenRGB())


def test_palette_luminance_is_ales_grayscale():
    _actions, screens, _rewards = emulate(400, seed=5)
    ale_gray = []
    stepper = FrameStepper(EnvConfig(decision_interval=1))
    try:
        stepper.reset(0)
        buf = np.empty((210, 160), np.uint8)
        for a in _actions[:399]:
            stepper.step(int(FULL_TO_MINIMAL[a]))
            stepper.ale.getScreenGrayscale(buf)
            ale_gray.append(buf.copy())
    finally:
        stepper.close()
    for rgb, gray in zip(screens[1:], ale_gray, strict=True):
        assert np.array_equal(palette_luminance(rgb), gray)


def test_frames_derived_observations_are_byte_identical_to_the_emulators(recording_path):
    with Recording(recording_path) as rec:
        for ep in rec:
            emulated = list(ep.agent_observations(final=True))
            derived = list(
                frames_agent_observations(ep.reset_frame(), ep.frames, rec.env_config, final=True)
            )
            assert len(derived) == len(emulated) == ep.agent_steps + 1
            assert all(np.array_equal(a, b) for a, b in zip(emulated, derived, strict=True))


# -- Atari Grand Challenge -------------------------------------------------------------------
def test_agc_import_verifies_what_ale_reproduces(agc_dir, agc_out):
    with Recording(agc_out / "agc_spaceinvaders_1.h5") as rec:
        assert rec.source == "human:agc" and rec.player == "agc-1"
        assert rec.metadata["dataset"] == "Atari Grand Challenge"
        assert rec.metadata["dataset_version"] == "atari_v1"
        assert rec.metadata["source_trajectory"] == "1"
        assert rec.metadata["import_command"].startswith("invaders import agc")
        assert rec.schema_minor == 2
        ep = rec[0]
        assert ep.replayable and ep.first_mismatch is None and ep.length == 180
        assert ep.ram.shape == (180, 128)
        # lossless frames in ALE's colours: row r + 1's PNG (javatari's colours) is the screen
        # after frame r
        png = decode_png((agc_dir / "screens/spaceinvaders/1/11.png").read_bytes(), "x")
        assert not np.array_equal(ep.frames[9], png)
        assert np.array_equal(as_javatari(ep.frames[9]), png)
        assert ep.attrs["palette"] == "javatari.js NTSC mapped to ALE NTSC"
        assert 0 < ep.attrs["palette_mapped_share"] < 0.5
        assert ep.attrs["palette_unknown_pixels"] == 0
        lines = (agc_dir / "trajectories/spaceinvaders/1.txt").read_text().splitlines()[2:]
        full = np.array([int(x.split(",")[4]) for x in lines[:180]])
        with h5py.File(rec.path, "r", locking=False) as f:
            assert np.array_equal(f["episodes/000/source_actions"][()], full)
        assert np.array_equal(ep.actions, FULL_TO_MINIMAL[full])
    r = run_cli("replay", str(agc_out / "agc_spaceinvaders_1.h5"), "--verify")
    assert r.returncode == 0 and " ok " in r.stdout, r.stdout + r.stderr


def test_space_invaders_draws_only_the_mapped_registers_in_these_ale_colours():
    ale = ale_py.ALEInterface()
    ale.setLoggerMode(ale_py.LoggerMode.Error)
    ale.setFloat("repeat_action_probability", 0.0)
    ale.loadROM(roms.get_rom_path("space_invaders"))
    rng = np.random.default_rng(0)
    pairs: set[int] = set()  # (palette index << 24 | r << 16 | g << 8 | b), every pixel seen
    for _ in range(2):
        ale.reset_game()
        while not ale.game_over():  # random play: shots, explosions, lost lives, game over
            ale.act(ale_py.Action(int(rng.integers(0, 18))))
            index = ale.getScreen().ravel().astype(np.uint32)
            rgb = ale.getScreenRGB().reshape(-1, 3).astype(np.uint32)
            keys = np.unique(index << 24 | rgb[:, 0] << 16 | rgb[:, 1] << 8 | rgb[:, 2])
            pairs.update(int(k) for k in keys)
    seen: dict[int, tuple[int, int, int]] = {}
    for key in pairs:
        register, colour = key >> 24, ((key >> 16) & 255, (key >> 8) & 255, key & 255)
        assert seen.setdefault(register, colour) == colour, f"register {register:#x}: 2 colours"
    assert seen == ALE_RGB
    # every javatari colour differs from every ALE colour but black, so the map is one to one
    javatari = {javatari_rgb(r) for r in ALE_RGB}
    assert len(javatari) == len(ALE_RGB) and javatari & set(ALE_RGB.values()) == {(0, 0, 0)}


def test_palette_map_maps_javatari_keeps_ale_and_counts_the_unknown():
    screen = np.zeros((210, 160, 3), np.uint8)
    screen[:10] = ALE_RGB[0x34]  # shields' colour in ALE's palette
    screen[10:20] = javatari_rgb(0x34)  # ... and in javatari's
    screen[20:21, :5] = (200, 72, 72)  # neither
    pal = PaletteMap()
    out = pal(screen)
    assert (out[:20] == ALE_RGB[0x34]).all() and (out[20, :5] == (200, 72, 72)).all()
    assert (out[21:] == 0).all() and (screen[10] == javatari_rgb(0x34)).all()  # a copy
    assert (pal.pixels, pal.mapped, pal.unknown) == (210 * 160, 10 * 160, 5)
    # the shields' grayscale differs by 3 levels unmapped: enough for a network to see
    assert palette_luminance(screen)[0, 0] - palette_luminance(screen)[10, 0] == 3


def test_agc_keep_palette_keeps_javatari_colours_and_cannot_verify(tmp_path, agc_dir):
    r = run_cli("import", "agc", str(agc_dir), "--out", str(tmp_path), "--keep-palette")
    assert r.returncode == 0, r.stderr
    assert "2 episodes, 0 replayable, 2 frames-only" in r.stdout
    with Recording(tmp_path / "agc_spaceinvaders_1.h5") as rec:
        ep = rec[0]
        assert ep.first_mismatch == -1 and ep.attrs["palette"] == "javatari.js NTSC, kept"
        png = decode_png((agc_dir / "screens/spaceinvaders/1/11.png").read_bytes(), "x")
        assert np.array_equal(ep.frames[9], png)
    r = run_cli(
        "import", "atari-head", str(agc_dir), "--out", str(tmp_path / "h"), "--keep-palette"
    )
    assert r.returncode == 2 and "--keep-palette is for agc" in r.stderr


def test_agc_mismatch_is_kept_frames_only_and_replay_says_why(agc_out):
    with Recording(agc_out / "agc_spaceinvaders_2.h5") as rec:
        ep = rec[0]
        assert not ep.replayable and ep.first_mismatch == 49
        assert ep.attrs["palette_unknown_pixels"] == 16  # the altered 4 x 4 pixels
        assert ep.lives is None and ep.has_frames and ep.length == 149
    r = run_cli("replay", str(agc_out / "agc_spaceinvaders_2.h5"))
    assert r.returncode == 0
    assert r.stdout.strip().splitlines() == [
        "episode 000 is frames-only (imported from human:agc): the emulator's screens differ "
        "from the stored ones from frame 49, so it is kept as frames without RAM and cannot "
        "be replayed"
    ]
    r = run_cli("inspect", str(agc_out))
    assert "frames-only" in r.stdout and r.returncode == 0


def test_agc_import_restarts_per_trial(agc_dir, agc_out):
    before = (agc_out / "agc_spaceinvaders_1.h5").stat().st_mtime_ns
    r = run_cli("import", "agc", str(agc_dir), "--out", str(agc_out))
    assert r.returncode == 0 and r.stdout.count("already imported, skipped") == 2
    assert (agc_out / "agc_spaceinvaders_1.h5").stat().st_mtime_ns == before


def test_agent_steps_of_60hz_rows(agc_out):
    """Agent step j is frames 4j..4j+3; its observation is the agent env's max of the last two
    frames before it, resized; its action is the one on its first frame."""
    with Recording(agc_out / "agc_spaceinvaders_2.h5") as rec:
        ep = rec[0]
        obs = list(ep.agent_observations())
        assert len(obs) == ep.agent_steps == -(-ep.length // 4)
        assert np.array_equal(ep.agent_view().actions, ep.actions[::4])
        frames = ep.frames[:]
        j = 10
        pooled = np.maximum(
            palette_luminance(frames[4 * j - 2]), palette_luminance(frames[4 * j - 1])
        )
        newest = cv2.resize(pooled, (84, 84), interpolation=cv2.INTER_AREA)
        assert np.array_equal(obs[j][-1], newest)
        assert np.array_equal(obs[j][:-1], obs[j - 1][1:])


def test_agc_rows_after_the_last_screen_are_cut(tmp_path, agc_dir):
    import shutil

    cut = tmp_path / "cut"
    shutil.copytree(agc_dir, cut)
    for n in (179, 180, 181):
        (cut / f"screens/spaceinvaders/1/{n}.png").unlink()
    r = run_cli("import", "agc", str(cut), "--out", str(tmp_path / "o"), "--limit", "1")
    assert r.returncode == 0, r.stderr
    with Recording(tmp_path / "o" / "agc_spaceinvaders_1.h5") as rec:
        ep = rec[0]
        assert ep.length == 177 and ep.attrs["source_rows_without_screen"] == 3
        assert ep.replayable


def test_agc_bad_input_is_one_sentence(tmp_path, agc_dir):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(agc_dir, bad)
    txt = bad / "trajectories/spaceinvaders/1.txt"
    lines = txt.read_text().splitlines()
    lines[7] = "5, 0, zero, 0, 1"
    txt.write_text("\n".join(lines) + "\n")
    r = run_cli("import", "agc", str(bad), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and f"{txt} line 8" in r.stderr and "Traceback" not in r.stderr
    lines[7] = "5, 0, 0, 0, 1"
    txt.write_text("\n".join(lines) + "\n")
    (bad / "screens/spaceinvaders/2/40.png").unlink()
    r = run_cli("import", "agc", str(bad), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "40.png is missing" in r.stderr and "line 42" in r.stderr
    assert not list((tmp_path / "o").glob(".*tmp*"))  # nothing half-written is left
    r = run_cli("import", "agc", str(tmp_path), "--out", str(tmp_path / "o2"))
    assert r.returncode == 2 and "not an Atari Grand Challenge folder" in r.stderr


# -- Atari-HEAD --------------------------------------------------------------------------------
def test_atari_head_import_keeps_gaze_durations_and_subjects(head_zip, head_out):
    with zipfile.ZipFile(head_zip) as zf:
        text = zf.read("spaceinvaders/101_S1_1_x.txt").decode().splitlines()[1:]
    rows = [line.split(",") for line in text]
    with Recording(head_out / "atari-head_101_S1_1_x.h5") as rec:
        assert rec.source == "human:atari-head" and rec.player == "S101"
        assert rec.metadata["source_trial_id"] == 101
        assert [ep.length for ep in rec] == [96, 59]  # each episode's last row has no result
        assert all(ep.replayable for ep in rec)
        # a new episode id follows a game over; a verified episode ends as the emulator says
        assert rec[0].attrs["source_terminal"] and not rec[1].attrs["source_terminal"]
        assert not rec[0].terminated  # the fixture's game is not over after 96 frames
        with h5py.File(rec.path, "r", locking=False) as f:
            g = f["episodes/000"]
            durations = g["duration_ms"][()]
            assert np.isnan(durations[3])  # "null" in the source
            want = [float(r[3]) if r[3] != "null" else np.nan for r in rows[:96]]
            np.testing.assert_array_equal(durations, np.array(want, np.float32))
            np.testing.assert_allclose(
                g["time"][()], np.cumsum(np.nan_to_num(want)) / 1000, rtol=1e-6
            )
            offsets, xy = g["gaze_xy_offsets"][()], g["gaze_xy"][()]
            for r in (0, 5, 40):
                want_gaze = [] if rows[r][6] == "null" else [float(v) for v in rows[r][6:]]
                got = xy[offsets[r] : offsets[r + 1]].reshape(-1)
                np.testing.assert_allclose(got, want_gaze, rtol=1e-6)
            assert g.attrs["source_episode_id"] == 0
        # 20 Hz semi-frame-by-frame rows are still emulator frames: agent step j = rows 4j..4j+3
        ep = rec[0]
        obs = list(ep.agent_observations())
        assert len(obs) == ep.agent_steps == 24
        assert np.array_equal(ep.agent_view().actions, ep.actions[::4])
        with zipfile.ZipFile(head_zip) as zf, h5py.File(rec.path, "r", locking=False) as f:
            frame_ids = f["episodes/000/source_frame_ids"][()]
            assert np.array_equal(frame_ids, [int(r[0].rsplit("_", 1)[1]) for r in rows[:96]])
            # stored frame i is the PNG of row i + 1
            member = zf.open("spaceinvaders/101_S1_1_x.tar.bz2")
            with tarfile.open(fileobj=member, mode="r|*") as tar:
                pngs = {m.name: tar.extractfile(m).read() for m in tar if m.isfile()}
        png = pngs[f"101_S1_1_x/{rows[8][0]}.png"]
        assert np.array_equal(ep.frames[7], decode_png(png, "x"))
    with Recording(head_out / "atari-head_102_S2_2_x.h5") as rec:
        # a saved-state start: the reset screen already differs
        assert not rec[0].replayable and rec[0].first_mismatch == -1
        assert rec.metadata["source_load_trial"] == "1"


def test_atari_head_from_an_unpacked_folder_with_meta_data_beside_it(tmp_path, head_zip):
    with zipfile.ZipFile(head_zip) as zf:
        zf.extractall(tmp_path / "unpacked")
    r = run_cli("import", "atari-head", str(tmp_path / "unpacked"), "--out", str(tmp_path / "o"))
    assert r.returncode == 0, r.stderr
    assert "3 episodes, 2 replayable, 1 frames-only" in r.stdout
    with Recording(tmp_path / "o" / "atari-head_102_S2_2_x.h5") as rec:
        assert rec.player == "S102" and rec.metadata["dataset_version"] == "unpacked"
    r = run_cli("inspect", str(tmp_path / "o"), "--json")
    rows = json.loads(r.stdout)["episodes"]
    assert [e["replayable"] for e in rows] == [True, True, False]


def test_atari_head_malformed_row_names_file_and_line(tmp_path, head_zip):
    bad = tmp_path / "bad.zip"
    with zipfile.ZipFile(head_zip) as src, zipfile.ZipFile(bad, "w") as dst:
        for name in src.namelist():
            data = src.read(name)
            if name.endswith("101_S1_1_x.txt"):
                lines = data.decode().splitlines()
                lines[4] = lines[4].replace(",", ";", 2)
                data = ("\n".join(lines) + "\n").encode()
            dst.writestr(name, data)
    r = run_cli("import", "atari-head", str(bad), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "101_S1_1_x.txt line 5" in r.stderr, r.stderr


# -- training and evaluation on imported folders ---------------------------------------------------
@pytest.mark.slow  # CI time: 24 s; the importers' own round trips stay in this file
def test_train_and_evaluate_on_imported_folders(tmp_path, agc_out, head_out):
    cache = {"XDG_CACHE_HOME": str(tmp_path / "cache")}
    for data in (agc_out, head_out):
        r = run_cli(
            "train", "bc", "--data", str(data), "--out", str(tmp_path / f"bc{data.name}"),
            "--updates", "20", "--val-every", "10", env=cache,
        )  # fmt: skip
        assert r.returncode == 0, r.stderr
    r = run_cli(
        "train", "gail", "--data", str(agc_out), "--out", str(tmp_path / "gail"),
        "--steps", "40", "--g-steps", "1", "--val-every", "1", env=cache,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    r = run_cli(
        "evaluate", "--data", str(agc_out), "--agent", str(tmp_path / f"bc{agc_out.name}"),
        "--episodes", "1", "--envs", "1", "--out", str(tmp_path / "eval"), env=cache,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    with open(tmp_path / "eval" / "table.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert table[0]["name"].startswith("human")  # the human data, then the agent
    assert len(table) == 2
