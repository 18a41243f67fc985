"""`invaders view`: the .rrd holds both streams, frame for frame, and a blueprint; --screenshot
renders it in a headless viewer."""

import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from rerun.chunk import RrdReader

from collector.env import ACTION_NAMES, EnvConfig
from collector.recording import Recording
from models.checkpoint import save_networks
from models.networks import ActorCritic, Discriminator

from .conftest import marked_env, processes_left, run_cli

SAMPLE = "recordings/sample/scripted_shield_shoot_eps0.05.h5"
# Mesa's software Vulkan (or a GPU's driver) registers itself here; without one there is no
# adapter for the headless viewer.
HAS_VULKAN = any(
    any(Path(d).glob("*.json")) for d in ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d")
)


@pytest.fixture
def agent_checkpoint(tmp_path) -> Path:
    torch.manual_seed(0)
    path = tmp_path / "a2c.pt"
    save_networks(path, "a2c", {"policy": ActorCritic()}, EnvConfig())
    return path


def test_view_saves_human_and_agent_side_by_side(tmp_path, agent_checkpoint):
    out = tmp_path / "view.rrd"
    r = run_cli(
        "view", SAMPLE, "--episode", "1", "--agent", str(agent_checkpoint), "--save", str(out)
    )
    assert r.returncode == 0, r.stderr
    rows: Counter = Counter()
    static: set[str] = set()
    reader = RrdReader(out)
    for chunk in reader.stream():
        if chunk.is_static:  # styles (series colours and names)
            static.add(chunk.entity_path)
        else:
            rows[chunk.entity_path] += chunk.num_rows
    with Recording(SAMPLE) as rec:
        human_steps = rec.episode(1).agent_steps
    assert rows["/human/frame"] == human_steps
    assert rows["/agent/frame"] > 0  # the agent's own game from the same seed
    assert rows["/plots/policy/human_loglik"] == human_steps
    # Per agent step one bar per action, each its own entity so that the legend names it; none
    # static: static data would hide every step's bars.
    bars = [f"/pi/{a}_{name}" for a, name in enumerate(ACTION_NAMES)]
    assert [rows[b] for b in bars] == [rows["/agent/frame"]] * 6
    assert not static & set(bars) and "/human/frame" not in static
    assert "/pi_key" in static  # the bars' colour key, beneath them
    assert any(e.kind == "blueprint" for e in reader.blueprints())
    # rerun's own check that every archetype and component is well formed
    verify = subprocess.run(
        [shutil.which("rerun") or "rerun", "rrd", "verify", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert verify.returncode == 0, verify.stderr
    again = run_cli("view", SAMPLE, "--agent", str(agent_checkpoint), "--save", str(out))
    assert again.returncode == 2 and "already exists" in again.stderr


def test_no_legend_lies_over_the_ln_pi_line_or_the_bars():
    """ln pi(human action) has a plot to itself, legend hidden; the bars' legend is hidden too
    (inside the plot it covers low bars) and a text panel beneath names their colours."""
    from analysis.view import BAR_KEY, BAR_KEY_ENTITY, DISC_ENTITIES, blueprint

    def views(node):
        if hasattr(node, "origin"):
            yield node
        else:  # a container
            for child in node.contents:
                yield from views(child)

    bp = blueprint(True, has_discriminator=True)
    found = {str(v.origin): v for v in views(bp.root_container)}
    loglik = found["plots/policy/human_loglik"]
    assert loglik.properties["PlotLegend"].visible.as_arrow_array().to_pylist() == [False]
    disc = found["plots/policy"]
    assert disc.contents == [f"+ /{e}" for e in DISC_ENTITIES]  # not the ln pi line
    assert disc.properties["PlotLegend"].visible.as_arrow_array().to_pylist() == [False]
    bars = found["pi"].properties["PlotLegend"]
    assert bars.visible.as_arrow_array().to_pylist() == [False]
    assert found[BAR_KEY_ENTITY].class_identifier == "TextDocument"
    assert BAR_KEY == (
        "Bars, left to right: **NOOP** grey, **FIRE** red, **RIGHT** blue, **LEFT** yellow, "
        "**RIGHTFIRE** purple, **LEFTFIRE** green"
    )
    assert BAR_KEY_ENTITY not in {str(v.origin) for v in views(blueprint(False).root_container)}
    assert "plots/policy" not in {str(v.origin) for v in views(blueprint(True).root_container)}


def test_view_hybrid_brings_its_discriminator(tmp_path, agent_checkpoint):
    disc = tmp_path / "disc.pt"
    save_networks(disc, "discriminator", {"discriminator": Discriminator()}, EnvConfig())
    out = tmp_path / "hybrid.rrd"
    r = run_cli(
        "view", SAMPLE, "--hybrid", str(agent_checkpoint), str(disc), "--lam", "0.5",
        "--max-steps", "25", "--save", str(out),
        "--rollout", SAMPLE,  # the sample as the agent's side: no whole episode to play first
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    rows: Counter = Counter()
    for chunk in RrdReader(out).stream():
        if not chunk.is_static:
            rows[chunk.entity_path] += chunk.num_rows
    # The eq. 5.1 reward r = -ln(1 - D) of the hybrid's own discriminator, for both sides.
    assert rows["/plots/policy/disc_reward_agent"] == rows["/agent/frame"] == 25
    assert rows["/plots/policy/disc_reward_human"] == rows["/human/frame"] == 25
    both = run_cli("view", SAMPLE, "--agent", str(agent_checkpoint), "--hybrid", "a", "b")
    assert both.returncode == 2 and "not allowed with" in both.stderr


@pytest.mark.slow  # about 20 s: a rollout and a software-rendered viewer
@pytest.mark.skipif(not HAS_VULKAN, reason="no Vulkan driver for the headless rerun viewer")
def test_view_screenshot_shows_both_games(tmp_path, agent_checkpoint):
    png = tmp_path / "view.png"
    rrd = tmp_path / "view.rrd"
    mark = marked_env()
    r = run_cli(
        "view", SAMPLE, "--agent", str(agent_checkpoint), "--max-steps", "40",
        "--screenshot-step", "30", "--screenshot", str(png), "--save", str(rrd), env=mark,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert processes_left(mark) == []  # the viewer the rerun wrapper started is gone too
    assert rrd.exists()  # --save keeps the .rrd beside the picture
    image = cv2.imread(str(png))
    assert image.shape == (1080, 1920, 3)
    # The Atari ground colour, from the recorded frame itself, fills the bottom of both game
    # views (the left and middle thirds); an empty view is only the viewer's dark grey.
    with Recording(SAMPLE) as rec:
        frame = rec.episodes[0].frames[0]
    ground = frame[200, 80][::-1].astype(int)  # RGB -> BGR, as OpenCV reads
    near = np.abs(image.astype(int) - ground).sum(axis=2) < 12
    third = image.shape[1] // 3
    assert near[:, :third].sum() > 2000 and near[:, third : 2 * third].sum() > 2000
    again = run_cli("view", SAMPLE, "--agent", str(agent_checkpoint), "--screenshot", str(png))
    assert again.returncode == 2 and "already exists" in again.stderr


@pytest.mark.skipif(shutil.which("rerun") is None, reason="no rerun viewer executable")
def test_a_screenshot_that_times_out_says_so(tmp_path):
    png = tmp_path / "view.png"
    mark = marked_env()
    r = run_cli(  # the sample against itself: no agent to play, only the viewer to wait for
        "view", SAMPLE, "--rollout", SAMPLE, "--max-steps", "5",
        "--screenshot", str(png), "--timeout", "0.01", env=mark,
    )  # fmt: skip
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "timed out after 0.01 s" in r.stderr and "--timeout" in r.stderr
    assert "Vulkan" not in r.stderr and not png.exists()
    assert processes_left(mark) == []
    bad = run_cli("view", SAMPLE, "--agent", "x", "--screenshot", str(png), "--timeout", "nan")
    assert bad.returncode == 2 and "--timeout must be a positive number" in bad.stderr


def test_view_screenshot_without_a_graphics_adapter_is_one_sentence(tmp_path):
    png = tmp_path / "view.png"
    r = run_cli(
        "view", SAMPLE, "--rollout", SAMPLE, "--max-steps", "5",
        "--screenshot", str(png),
        env={"VK_ICD_FILENAMES": str(tmp_path / "none.json"), "WGPU_BACKEND": "vulkan"},
    )  # fmt: skip
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "could not render a screenshot" in r.stderr
    assert "Traceback" not in r.stderr and not png.exists()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the display check is Linux's")
def test_live_view_without_a_display_says_what_to_use(agent_checkpoint):
    r = run_cli(
        "view", SAMPLE, "--agent", str(agent_checkpoint), "--max-steps", "5",
        env={"DISPLAY": "", "WAYLAND_DISPLAY": ""},
    )  # fmt: skip
    assert r.returncode == 2 and r.stderr.count("\n") == 1
    assert "no display" in r.stderr and "--save" in r.stderr


def test_serve_keeps_serving_until_ctrl_c(agent_checkpoint):
    """--serve hosts the web viewer and the data until Ctrl-C; a viewer elsewhere gets every
    step (checked with a headless viewer where there is a Vulkan driver)."""
    import os
    import signal
    import time
    import urllib.request

    from analysis.view import _free_port, stop_process_group

    web, grpc = _free_port(), _free_port()
    mark = marked_env()
    env = {**os.environ, **mark}
    cmd = [sys.executable, "-m", "invaders", "view", SAMPLE, "--agent", str(agent_checkpoint)]
    cmd += ["--max-steps", "20", "--serve", "--web-port", str(web), "--grpc-port", str(grpc)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    viewer = None
    try:
        line = proc.stdout.readline()
        assert line.startswith("serving 20 agent steps") and "Ctrl-C stops" in line, line
        assert "/?url=rerun%2Bhttp://" in line  # "+" escaped in the browser address
        page = urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=60).read()
        assert b"web viewer" in page.lower()
        if HAS_VULKAN:
            from rerun.experimental import ViewerClient

            port = _free_port()
            viewer = subprocess.Popen(
                ["rerun", "--headless", "--port", str(port), "--hide-welcome-screen"],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                env={**env, "RUST_LOG": "warn"},
                start_new_session=True,  # the wrapper's child, the viewer, is stopped with it
            )
            deadline = time.monotonic() + 120
            client = None
            while client is None:
                try:
                    client = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
                    client.get_state()
                except Exception:
                    client = None
                    assert time.monotonic() < deadline, "the headless viewer did not start"
                    time.sleep(0.2)
            client.open(f"rerun+http://127.0.0.1:{grpc}/proxy")
            end = None
            while end != 19 and time.monotonic() < deadline:
                time.sleep(0.3)
                ends = [
                    t.end
                    for r in client.get_state().recordings
                    for t in r.timelines
                    if t.name == "agent_step"
                ]
                end = ends[0] if ends else None
            assert end == 19  # steps 0-19 reached the viewer
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 0
        assert "streamed 20 agent steps" in proc.stdout.read()
    finally:
        if viewer is not None:
            stop_process_group(viewer)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert processes_left(mark) == []


def test_a_screenshot_is_written_whole_and_never_through_a_link(tmp_path, monkeypatch):
    """The PNG goes through collector.outputs (atomic, never over what is not a regular file),
    whatever the viewer: here a stand-in that exits at once and a render that returns bytes."""
    import analysis.view as view
    from collector.errors import InvadersError

    image = b"\x89PNG\r\n\x1a\n" + bytes(range(256))
    true = shutil.which("true")
    monkeypatch.setattr(view.shutil, "which", lambda name: true)
    monkeypatch.setattr(view, "_render", lambda *args: image)
    png = tmp_path / "new" / "view.png"
    view.save_screenshot(tmp_path / "view.rrd", png)
    assert png.read_bytes() == image and [p.name for p in png.parent.iterdir()] == ["view.png"]
    elsewhere = tmp_path / "elsewhere.png"
    link = tmp_path / "link.png"
    link.symlink_to(elsewhere)  # a dangling link: it does not "exist", but is no regular file
    with pytest.raises(InvadersError, match=r"link\.png exists and is not a regular file"):
        view.save_screenshot(tmp_path / "view.rrd", link)
    assert not elsewhere.exists() and link.is_symlink()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.png", "new"]  # no temporary file
