"""The ``objects-action-danger`` observation (issue 32, round 6): ``objects-action``'s 62
numbers of each step and the danger map, which 8-pixel bins beside the cannon hold an alien shot
in the screen's lower half (docs/objects.md, "The danger map"). The recording-vs-live-vs-vector
env bit-for-bit check is ``tests/test_objects.py``'s, run on every object kind."""

import numpy as np
import pytest

from collector import objects as O
from collector.env import EnvConfig, make_agent_env
from collector.errors import InvadersError
from collector.recording import Recording
from collector.schema import make_header
from collector.scripted import Style, StyledPlayer, record_policy
from models.networks import (
    ObjectsActionPolicyNet,
    ObjectsDangerDiscriminator,
    ObjectsDangerPolicyNet,
    PolicyNet,
    network_for,
)
from models.policy import HybridPolicy, NetworkPolicy

KIND = "objects-action-danger"
SHORT = EnvConfig(max_episode_frames=400)


def one_line(exc: pytest.ExceptionInfo) -> str:
    text = str(exc.value)
    assert "\n" not in text and "Traceback" not in text
    return text


def ram_with(ship: int, shots: list[tuple[int, int]]) -> np.ndarray:
    """A RAM with the ship's x byte and the alien shots' (height, x) bytes (246: no shot)."""
    ram = np.zeros(128, np.uint8)
    ram[O.RAM_SHIP_X] = ship
    for (ya, xa), (height, x) in zip(O.RAM_SHOTS[:2], [*shots, (246, 0), (246, 0)], strict=False):
        ram[ya], ram[xa] = height, x
    return ram


def test_the_danger_map_worked_example():
    """The cannon's column is ship byte + 2, a shot's column its x byte - 2 (collector.scripted's
    and shotN_x's), so a shot x byte of ship + 4 + d is offset d: bin (d + 32) // 8, none
    outside [-32, 32); only heights 45-95 (the lower half, on the screen) count."""
    ship = 60

    def bins(*shots):
        return np.flatnonzero(O.danger_map(ram_with(ship, list(shots)))).tolist()

    at = lambda d: ship + 4 + d  # noqa: E731 - the x byte of a shot at offset d
    assert bins((60, at(-9))) == [2]  # [-16, -8)
    assert bins((60, at(-32))) == [0] and bins((60, at(31))) == [7]
    assert bins((60, at(-33))) == [] and bins((60, at(32))) == []
    assert bins((60, at(0))) == [4] and bins((60, at(-1))) == [3]
    assert bins((45, at(0))) == [4] and bins((95, at(0))) == [4]
    assert bins((44, at(0))) == [] and bins((96, at(0))) == [] and bins((246, at(0))) == []
    assert bins((50, at(10)), (80, at(-20))) == [1, 5]
    both = O.danger_map(ram_with(ship, [(50, at(1)), (70, at(2))]))
    assert both.tolist() == [0, 0, 0, 0, 1, 0, 0, 0]  # two shots in one bin: 1, not 2
    # the player's own shot (bytes 85, 87) never counts
    ram = ram_with(ship, [])
    ram[85], ram[87] = 60, at(0)
    assert not O.danger_map(ram).any()
    assert O.DANGER_FEATURE_NAMES[2] == "danger_-16_-8" and len(O.DANGER_FEATURE_NAMES) == 8
    with pytest.raises(InvadersError, match="not"):
        O.danger_map(np.zeros(127, np.uint8))


@pytest.fixture(scope="module")
def dodger_path(tmp_path_factory):
    """500 agent steps of a cohort-style player who dodges (no frames stored)."""
    path = tmp_path_factory.mktemp("rec") / "dodger.h5"
    config = EnvConfig(max_episode_frames=2000)
    header = make_header(config, "scripted:styled", player="dodger")
    record_policy(
        StyledPlayer(Style(dodge=0.9, dodge_width=18)),
        str(path),
        header,
        episodes=1,
        seed=3,
        store_frames=False,
    )
    return path


def test_the_map_is_the_cohorts_threat_offset_binned_and_agrees_with_the_shot_features(
    dodger_path,
):
    """On a recorded game: (1) every shot the cohort's players dodge (StyledPlayer._threat, a
    width of 31 px) is in its offset's bin; (2) the map equals a recomputation from the
    screen-checked features ship_x, shotN_on/x/y (the ship's leftmost column + 3; the shot's
    column; its top at row 93 or below); (3) the recording's vectors carry it after the
    previous action, so the first 62 numbers are objects-action's."""
    with Recording(dodger_path) as rec:
        ep = rec.episode(0)
        rams = O.step_rams(ep.reset_ram, ep.ram, rec.env_config.frame_skip)
        steps = O.episode_step_features(ep, KIND)
        assert np.array_equal(steps[:, :62], O.episode_step_features(ep, "objects-action"))
    maps = steps[:, 62:]
    assert np.array_equal(maps, O.danger_map(rams))
    seen = StyledPlayer(Style(dodge=1.0, dodge_width=31))
    threats = 0
    for ram, row in zip(rams, maps, strict=True):
        offset = seen._threat(ram)
        if offset is not None:
            threats += 1
            assert row[(offset + 32) // 8] == 1
    f = O.object_features(rams)
    cannon = np.rint(f[:, O.INDEX["ship_x"]] * 160) + 3
    again = np.zeros_like(maps)
    for shot in ("shot1", "shot2"):
        column = np.rint(f[:, O.INDEX[f"{shot}_x"]] * 160)
        top = np.rint(f[:, O.INDEX[f"{shot}_y"]] * 210)
        b = (column - cannon + 32) // 8
        near = (f[:, O.INDEX[f"{shot}_on"]] == 1) & (top >= 93) & (b >= 0) & (b < 8)
        again[np.flatnonzero(near), b[near].astype(int)] = 1
    assert np.array_equal(again, maps)
    assert threats > 20 and maps.any(axis=1).mean() > 0.1  # the game had shots to dodge


def test_networks_twin_with_the_wider_input_and_mixing_kinds_is_refused():
    assert network_for(PolicyNet, KIND) is ObjectsDangerPolicyNet
    net = ObjectsDangerPolicyNet()
    assert net.observation == KIND and net.trunk.fc[0].in_features == 280
    assert O.kind_shape(KIND) == (4, 70) and O.kind_of_features(70) == KIND
    policy = NetworkPolicy(net, "bc-danger")
    env = make_agent_env(SHORT, observation=KIND)
    obs = env.reset(seed=0)[0][None]
    env.close()
    assert obs.shape == (1, 4, 70) and policy.sample(obs, np.random.default_rng(0)).shape == (1,)
    with pytest.raises(InvadersError) as refused:
        NetworkPolicy(ObjectsActionPolicyNet(), "bc-oa").log_likelihood(obs, [0])
    assert "not object state with the previous action and the danger map" in one_line(refused)
    hybrid = HybridPolicy(policy, ObjectsDangerDiscriminator(), 1.0)
    assert np.allclose(hybrid.probabilities(obs).sum(axis=1), 1.0)
