"""Scripted baseline players (thesis 3.2) and their epsilon noise (3.3)."""

import numpy as np
import pytest

from collector.env import ACTION_NAMES, FIRE, EnvConfig, FrameStepper
from collector.errors import InvadersError
from collector.recording import Recording
from collector.scripted import (
    MIDDLE_SHIELD_X,
    RAM_PLAYER_X,
    EpsilonNoise,
    RandomPolicy,
    ScriptedPolicy,
    make_policy,
    record_scripted,
)


def play(policy_name, agent_steps, seed=0, epsilon=0.0):
    """Run a policy on the agent timescale; returns (actions, ship x after each step)."""
    return play_policy(make_policy(policy_name, epsilon), agent_steps, seed)


def play_policy(policy, agent_steps, seed=0):
    stepper = FrameStepper(EnvConfig())
    stepper.reset(seed)
    policy.reset()
    rng = np.random.default_rng(seed)
    actions, xs = [], []
    for _ in range(agent_steps):
        a = policy.act(stepper.ram, stepper.lives, rng)
        for _ in range(4):
            stepper.step(a)
        actions.append(a)
        xs.append(int(stepper.ram[RAM_PLAYER_X]))
    stepper.close()
    return np.array(actions), np.array(xs)


def test_move_to_shield_parks_under_the_middle_shield_without_firing():
    actions, xs = play("move_to_shield", 120)
    assert MIDDLE_SHIELD_X <= xs[-1] <= MIDDLE_SHIELD_X + 1
    assert np.all(np.abs(xs[-20:] - xs[-1]) <= 1)  # it stays
    assert FIRE not in actions


def test_shield_shoot_steps_out_fires_and_returns():
    actions, xs = play("shield_shoot", 250)
    fires = np.flatnonzero(actions == FIRE)
    assert len(fires) >= 4
    for f in fires[1:]:  # each shot is taken left of the shield, then it goes back under it
        assert xs[f] < MIDDLE_SHIELD_X - 8
        assert xs[f:].max() >= MIDDLE_SHIELD_X


def test_epsilon_noise_rate():
    class Always(ScriptedPolicy):
        def act(self, ram, lives, rng):
            return FIRE

    noisy = EpsilonNoise(Always(), 0.2)
    rng = np.random.default_rng(0)
    acts = np.array([noisy.act(None, 3, rng) for _ in range(20000)])
    # a random action equals FIRE 1/6 of the time: deviations = 0.2 * 5/6
    assert (acts != FIRE).mean() == pytest.approx(0.2 * 5 / 6, abs=0.01)
    counts = np.bincount(acts[acts != FIRE], minlength=6)
    assert counts[FIRE] == 0 and all(c > 500 for i, c in enumerate(counts) if i != FIRE)
    with pytest.raises(InvadersError):
        EpsilonNoise(RandomPolicy(), 1.5)


def test_scripted_sessions_are_reproducible_and_labelled(tmp_path, short_config):
    paths = [tmp_path / "a.h5", tmp_path / "b.h5"]
    for p in paths:
        record_scripted(
            "random",
            str(p),
            episodes=2,
            epsilon=0.0,
            seed=4,
            config=short_config,
            store_frames=False,
        )
    with Recording(paths[0]) as a, Recording(paths[1]) as b:
        assert a.source == "scripted:random" and a.player == "random"
        assert [e.seed for e in a] == [4, 5]
        for ea, eb in zip(a, b, strict=True):
            np.testing.assert_array_equal(ea.actions, eb.actions)
        assert not np.array_equal(a[0].actions, a[1].actions)
        assert set(np.unique(a[0].actions)) == set(range(len(ACTION_NAMES)))
        assert (a[0].keys == 0).all()


def test_unknown_policy_is_a_clear_error():
    with pytest.raises(InvadersError, match="choose one of"):
        make_policy("aimbot")


def test_record_scripted_still_reproduces_the_shipped_sample(tmp_path):
    """The refactor into record_policy must not change what existing policies record."""
    from pathlib import Path

    sample = Path(__file__).parent.parent / "recordings/sample/scripted_shield_shoot_eps0.05.h5"
    out = tmp_path / "again.h5"
    with Recording(sample) as rec:
        record_scripted(
            "shield_shoot",
            str(out),
            episodes=1,
            epsilon=rec.metadata["epsilon"],
            seed=rec.metadata["base_seed"],
            config=rec.env_config,
            store_frames=False,
        )
        with Recording(out) as again:
            np.testing.assert_array_equal(again[0].actions, rec[0].actions)
            np.testing.assert_array_equal(again[0].ram, rec[0].ram)
            assert again[0].score == rec[0].score


def styled_play(style, agent_steps, seed=0):
    from collector.scripted import StyledPlayer

    return play_policy(StyledPlayer(style), agent_steps, seed)


def test_styled_player_keeps_to_its_part_of_the_track():
    from collector.scripted import Style

    _, xs = styled_play(Style(x_range=(35, 70), dwell=5, fire_period=50), 600)
    moving = xs[30:]  # the ship cannot move for the first ~60 frames
    assert moving.max() <= 70 + 4  # deadband plus one step of momentum
    assert len(np.unique(moving)) > 10  # it does move about
    _, xs = styled_play(Style(x_range=(80, 117), dwell=5, fire_period=50), 600)
    # after each life lost the ship waits at x 35 to respawn, then walks back to its side
    away = xs[xs != 35]
    assert len(away) > 200 and (away >= 80 - 4).mean() > 0.8


def test_styled_player_fire_rhythm_follows_its_period():
    from collector.env import LEFTFIRE, RIGHTFIRE
    from collector.scripted import Style

    fires = {}
    for period in (3.0, 12.0):
        actions, _ = styled_play(Style(fire_period=period, fire_regularity=1.0), 480)
        shots = np.isin(actions, (FIRE, RIGHTFIRE, LEFTFIRE))
        fires[period] = shots.sum()
        gaps = np.diff(np.flatnonzero(shots))
        assert np.all(gaps == round(period))  # a metronome: every shot period steps apart
    assert fires[3.0] > 3 * fires[12.0]


def test_styled_player_lapses_and_holds():
    from collector.env import NOOP
    from collector.scripted import Style

    base, _ = styled_play(Style(fire_period=4), 900, seed=3)
    lapsing, _ = styled_play(Style(fire_period=4, lapse=0.05, lapse_steps=20), 900, seed=3)
    assert (lapsing == NOOP).mean() > (base == NOOP).mean() + 0.3
    holding, _ = styled_play(Style(fire_period=4, hold=0.8), 900, seed=3)

    def changes(a):
        return (a[1:] != a[:-1]).mean()

    assert changes(holding) < 0.6 * changes(base)


def test_style_rejects_out_of_range_values():
    from collector.scripted import Style

    with pytest.raises(InvadersError, match="x_range"):
        Style(x_range=(10, 200))
    with pytest.raises(InvadersError, match="hold"):
        Style(hold=1.5)
    with pytest.raises(InvadersError, match="fire_period"):
        Style(fire_period=0)


def test_styled_player_steps_away_from_an_alien_shot_above_it():
    from collector.env import LEFT, RIGHT
    from collector.scripted import RAM_SHOT_X, RAM_SHOT_Y, Style, StyledPlayer

    def ram_with_shot(ship_x, shot_column, height=70):
        ram = np.zeros(128, dtype=np.uint8)
        ram[RAM_PLAYER_X] = ship_x
        ram[list(RAM_SHOT_Y)] = 246  # no shots
        ram[RAM_SHOT_Y[0]], ram[RAM_SHOT_X[0]] = height, shot_column + 2
        return ram

    rng = np.random.default_rng(0)
    dodger = StyledPlayer(Style(dodge=1.0, dodge_width=10, fire_period=1000))
    for shot, expected in ((65, LEFT), (58, RIGHT)):  # the cannon is at column 62
        dodger.reset()
        assert dodger.act(ram_with_shot(60, shot), 3, rng) == expected
    dodger.reset()  # at the left end of the track it steps right even with the shot to its left
    assert dodger.act(ram_with_shot(36, 36), 3, rng) == RIGHT
    # a shot still high up, or far to the side, is no threat: the player walks to its target
    calm = Style(dodge=1.0, dodge_width=10, fire_period=1000, x_range=(100, 117))
    for ram in (ram_with_shot(60, 63, height=20), ram_with_shot(60, 90)):
        player = StyledPlayer(calm)
        player.act(ram, 3, rng)  # the first step takes the first shot
        assert player.act(ram, 3, rng) == RIGHT
