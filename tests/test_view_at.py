"""`invaders view --at SECONDS --steps K` (issue 37): the person's next K steps and the agent's,
both from the emulator state at one recorded moment, read back from the .rrd."""

import shutil
from collections import defaultdict

import cv2
import h5py
import numpy as np
import pytest
import torch
from rerun.chunk import RrdReader

from collector.env import ACTION_NAMES, FRAME_RATE, EnvConfig
from collector.recording import Recording
from collector.schema import stamp_metadata
from collector.takeover import WARMUP_STEPS
from invaders.cli import main
from models.checkpoint import save_networks
from models.networks import ActorCritic, ObjectsActorCritic, ObjectsDiscriminator

from .conftest import marked_env, processes_left, run_cli
from .test_view import HAS_VULKAN, SAMPLE

EPISODE, AT, STEPS = 1, 12.0, 8
K = 4  # the sample's frame skip
START = round(AT * FRAME_RATE / K)  # the agent step nearest 12 s: 180


def _logged(rrd) -> dict[str, dict[int, object]]:
    """entity -> agent_step -> its logged value (an image as an array, else the first value)."""
    out: dict[str, dict[int, object]] = defaultdict(dict)
    for chunk in RrdReader(rrd).stream():
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        steps = batch.column("agent_step").to_pylist()
        if "Image:buffer" in names:
            fmt = batch.column("Image:format").to_pylist()
            for s, buf, f in zip(steps, batch.column("Image:buffer").to_pylist(), fmt, strict=True):
                shape = (f[0]["height"], f[0]["width"], 3)
                out[chunk.entity_path][s] = np.array(buf[0], dtype=np.uint8).reshape(shape)
        for col in ("BarChart:values", "Scalars:scalars"):
            if col in names:
                for s, v in zip(steps, batch.column(col).to_pylist(), strict=True):
                    out[chunk.entity_path][s] = v[0]["buffer"][0] if col[0] == "B" else v[0]
    return out


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("view_at") / "a2c.pt"
    save_networks(path, "a2c", {"policy": ActorCritic()}, EnvConfig())
    return path


@pytest.fixture(scope="module")
def takeover_rrd(tmp_path_factory, checkpoint):
    out = tmp_path_factory.mktemp("view_at") / "at.rrd"
    args = ["--episode", str(EPISODE), "--at", str(AT), "--steps", str(STEPS)]
    assert main(["view", SAMPLE, *args, "--agent", str(checkpoint), "--save", str(out)]) == 0
    return _logged(out)


def test_the_persons_side_is_the_recording_from_the_start(takeover_rrd):
    with Recording(SAMPLE) as rec:
        ep = rec.episode(EPISODE)
        # step t: the screen after START + t agent steps, the person's action taken on it
        screens = ep.frames[START * K - 1 : (START + STEPS) * K : K]
        actions = ep.agent_view().actions[START : START + STEPS]
        score = np.cumsum(ep.rewards)[START * K - 1 :: K][: STEPS + 1]
    shown = takeover_rrd["/human/frame"]
    assert sorted(shown) == list(range(STEPS + 1))
    assert all(np.array_equal(shown[t], screens[t]) for t in range(STEPS + 1))
    assert [takeover_rrd["/plots/action/human"][t] for t in range(STEPS)] == actions.tolist()
    assert [takeover_rrd["/plots/score/human"][t] for t in range(STEPS + 1)] == score.tolist()


def test_the_agent_starts_from_the_identical_screen_and_plays_its_own_game(takeover_rrd):
    person, agent = takeover_rrd["/human/frame"], takeover_rrd["/agent/frame"]
    assert sorted(agent) == list(range(STEPS + 1))
    assert np.array_equal(agent[0], person[0])  # the same moment
    assert any(not np.array_equal(agent[t], person[t]) for t in range(1, STEPS + 1))
    assert takeover_rrd["/plots/score/agent"][0] == takeover_rrd["/plots/score/human"][0]
    assert takeover_rrd["/plots/lives/agent"][0] == takeover_rrd["/plots/lives/human"][0]


def test_the_agents_probabilities_along_its_continuation_sum_to_one(takeover_rrd):
    bars = [takeover_rrd[f"/pi/{a}_{name}"] for a, name in enumerate(ACTION_NAMES)]
    assert all(sorted(b) == list(range(STEPS)) for b in bars)  # one per decision it made
    totals = [sum(b[t] for b in bars) for t in range(STEPS)]
    assert np.allclose(totals, 1.0, atol=1e-6)
    assert all(min(b[t] for b in bars) > 0 for t in range(STEPS))
    # ln pi of each of the person's actions under the agent, one per step
    assert sorted(takeover_rrd["/plots/policy/human_loglik"]) == list(range(STEPS))


def test_an_objects_hybrid_continues_from_the_same_screen_with_its_rewards(tmp_path):
    """An objects run's eq. 5.1 hybrid: the same start, and -ln(1 - D) along both sides."""
    torch.manual_seed(0)
    run, disc = tmp_path / "objects.pt", tmp_path / "disc.pt"
    save_networks(run, "a2c", {"policy": ObjectsActorCritic()}, EnvConfig())
    save_networks(disc, "discriminator", {"discriminator": ObjectsDiscriminator()}, EnvConfig())
    out = tmp_path / "objects.rrd"
    args = ["--episode", str(EPISODE), "--at", str(AT), "--steps", "3", "--lam", "0.5"]
    assert main(["view", SAMPLE, *args, "--hybrid", str(run), str(disc), "--save", str(out)]) == 0
    logged = _logged(out)
    assert np.array_equal(logged["/agent/frame"][0], logged["/human/frame"][0])
    bars = [logged[f"/pi/{a}_{name}"] for a, name in enumerate(ACTION_NAMES)]
    assert np.allclose([sum(b[t] for b in bars) for t in range(3)], 1.0, atol=1e-6)
    for side in ("human", "agent"):
        rewards = logged[f"/plots/policy/disc_reward_{side}"]
        assert sorted(rewards) == [0, 1, 2] and all(r > 0 for r in rewards.values())


def test_near_the_end_the_persons_side_shows_the_steps_left(tmp_path, capsys):
    with Recording(SAMPLE) as rec:
        ep = rec.episode(0)
        last = ep.length // K - 1  # the person's last whole step begins here
        screens = [ep.frames[(last - 2 + t) * K - 1] for t in range(4)]
    out = tmp_path / "end.rrd"
    at = (last - 2) * K / FRAME_RATE  # three whole steps before the recording ends
    assert main(["view", SAMPLE, "--at", f"{at}", "--agent", "uniform", "--save", str(out)]) == 0
    assert "the person's side shows those" in capsys.readouterr().err
    shown = _logged(out)["/human/frame"]
    assert sorted(shown) == [0, 1, 2, 3]
    assert all(np.array_equal(shown[t], screens[t]) for t in range(4))


def _error(capsys, *args: str) -> str:
    assert main(["view", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("invaders: error: "), err
    return err[0]


def _copy(tmp_path, change) -> str:
    path = tmp_path / f"{change.__name__}.h5"
    shutil.copy(SAMPLE, path)
    with h5py.File(path, "r+") as f:
        change(f[f"episodes/{EPISODE:03d}"])
    return str(path)


def test_bad_moments_and_arguments_are_refused_in_one_sentence(tmp_path, capsys):
    run = ["--episode", str(EPISODE), "--agent", "uniform", "--save", str(tmp_path / "x.rrd")]
    with Recording(SAMPLE) as rec:
        seconds = rec.episode(EPISODE).length / FRAME_RATE
    assert "is beyond" in _error(capsys, SAMPLE, *run, "--at", f"{seconds + 1}")
    early = (WARMUP_STEPS + 0.4) * K / FRAME_RATE  # nearest step: WARMUP_STEPS, one too early
    assert "too early" in _error(capsys, SAMPLE, *run, "--at", f"{early}")
    assert "--steps must be" in _error(capsys, SAMPLE, *run, "--at", "10", "--steps", "0")
    assert "needs --agent" in _error(capsys, SAMPLE, "--episode", "1", "--at", "10")
    assert "goes with --at" in _error(capsys, SAMPLE, *run, "--steps", "8")
    assert "--at must be" in _error(capsys, SAMPLE, *run, "--at", "nan")

    def frames_only(g):
        g.attrs["replayable"] = False
        stamp_metadata(g.attrs)

    assert "can replay" in _error(capsys, _copy(tmp_path, frames_only), *run, "--at", "10")
    assert not (tmp_path / "x.rrd").exists()


def test_a_recording_that_does_not_verify_is_refused_in_one_sentence(tmp_path, capsys):
    run = ["--episode", str(EPISODE), "--agent", "uniform", "--at", str(AT), "--steps", "8"]

    def before(g):  # RAM the replay up to the start disagrees with
        g["ram"][START * K - 20, 3] ^= 1

    def after(g):  # RAM of the person's next steps
        g["ram"][START * K + 10, 3] ^= 1

    for change, what in ((before, "does not verify up to frame"), (after, "after frame")):
        out = tmp_path / f"{change.__name__}.rrd"
        assert what in _error(capsys, _copy(tmp_path, change), *run, "--save", str(out))
        assert not out.exists()


@pytest.mark.slow  # a software-rendered viewer: about 20 s
@pytest.mark.skipif(not HAS_VULKAN, reason="no Vulkan driver for the headless rerun viewer")
def test_view_at_screenshot_shows_both_sides(tmp_path, checkpoint):
    png = tmp_path / "at.png"
    mark = marked_env()
    r = run_cli(
        "view", SAMPLE, "--episode", "1", "--at", "10", "--steps", "16", "--agent",
        str(checkpoint), "--screenshot-step", "0", "--screenshot", str(png), env=mark,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert processes_left(mark) == []
    image = cv2.imread(str(png))
    assert image.shape == (1080, 1920, 3)
    with Recording(SAMPLE) as rec:
        frame = rec.episodes[EPISODE].frames[START * K - 1]
    ground = frame[200, 80][::-1].astype(int)  # RGB -> BGR, as OpenCV reads
    near = np.abs(image.astype(int) - ground).sum(axis=2) < 12
    third = image.shape[1] // 3
    assert near[:, :third].sum() > 2000 and near[:, third : 2 * third].sum() > 2000
