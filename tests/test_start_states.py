"""Start states made off a worker's tick loop, and reused emulators (issue 33): a game restored
from a state made in another process, into an emulator that played another game before, is
the blocking ``reset(seed)``'s bit for bit; a bad state is refused in one sentence; spares are
reused and bounded."""

from __future__ import annotations

import time
import zlib

import numpy as np
import pytest

from collector.env import EnvConfig, FrameStepper, noop_start_frames
from collector.errors import InvadersError
from collector.start_states import (
    STATE_MAX_BYTES,
    SpareSteppers,
    StartStates,
    load_start_state,
    make_start_state,
)

STICKY_NOOPS = EnvConfig(repeat_action_probability=0.25, noop_max=30)
PLAIN = EnvConfig()
SEEDS = (0, 7, 123_456)
FRAMES = 300
DEADLINE_S = 120.0


@pytest.fixture(scope="module")
def made_elsewhere() -> dict[tuple[EnvConfig, int], object]:
    """Each config's and seed's start state, made by one maker process and checked as a
    worker takes it."""
    states = StartStates()
    states.start(PLAIN)
    wanted = [(config, seed) for config in (STICKY_NOOPS, PLAIN) for seed in SEEDS]
    try:
        for config, seed in wanted:
            states.want(config, seed)
        deadline = time.monotonic() + DEADLINE_S
        while any(states.waiting(config, seed, DEADLINE_S) for config, seed in wanted):
            assert time.monotonic() < deadline, "the maker made no state"
            states.receive()
            time.sleep(0.01)  # a polling interval, not a wait for an outcome
        got = {(config, seed): states.take(config, seed) for config, seed in wanted}
        assert states.counts["refused"] == 0 and None not in got.values()
        return got
    finally:
        process = states.process
        states.close()
        assert process.poll() is not None  # the maker ended with its socket


def play(stepper: FrameStepper, actions) -> list[tuple]:
    """What a recording keeps of each frame: reward, ends, action, lives, frame number, RAM and
    screen (the start's first, as ``EpisodeRecorder.begin`` stores it)."""
    seen = [(stepper.lives, stepper.frame_number, stepper.ram.tobytes(),
             stepper.screen().tobytes())]  # fmt: skip
    for action in actions:
        out = stepper.step(int(action))
        seen.append((out, stepper.action, stepper.lives, stepper.frame_number,
                     stepper.ram.tobytes(), stepper.screen().tobytes()))  # fmt: skip
    return seen


@pytest.mark.parametrize("config", [STICKY_NOOPS, PLAIN], ids=["sticky-noops", "plain"])
def test_a_restored_start_is_the_reset_bit_for_bit(config, made_elsewhere):
    states = {seed: made_elsewhere[config, seed] for seed in SEEDS}
    fresh, used = FrameStepper(config), FrameStepper(config)
    rng = np.random.default_rng(5)
    try:
        used.reset(99)  # another game, played on: the state restored over it must not care
        for action in rng.integers(0, 6, 500):
            used.step(int(action))
        for seed in SEEDS:
            actions = rng.integers(0, 6, FRAMES)
            fresh.reset(seed)
            used.start_states = lambda s, seed=seed: states[seed] if s == seed else None
            used.reset(seed)
            assert (used.t, used.action) == (0, 0)
            assert play(used, actions) == play(fresh, actions), f"seed {seed} differs"
    finally:
        fresh.close()
        used.close()


def test_a_bad_start_state_is_refused_in_one_sentence():
    config = EnvConfig(noop_max=30)
    stepper = FrameStepper(config)
    try:
        good = make_start_state(stepper, 3)
        other = make_start_state(stepper, 4)
    finally:
        stepper.close()
    state, indices, rgb = good
    assert load_start_state(good, 3, config).emulator.getEpisodeFrameNumber() > 0
    assert noop_start_frames(3, 30) != noop_start_frames(4, 30)  # so seed 4's is caught
    bomb = zlib.compress(bytes(50_000_000), 9)  # inflates far past a screen
    bad = [
        ("not a state", "is str, not \\(state, screens\\)"),
        (("x", indices, rgb), "is str, not bytes"),
        ((b"x" * 10, indices, rgb), "has 10 bytes, outside"),
        ((b"x" * (STATE_MAX_BYTES + 1), indices, rgb), "outside the 1,000-64,000"),
        ((b"\0" * len(state), indices, rgb), "is not one of this game's emulator"),
        ((state[: len(state) // 2], indices, rgb), "is not an emulator state"),
        (other, "frames into its game, not at its start"),
        ((state, None, rgb), "has no indexed screen"),
        ((state, b"not zlib", rgb), "indexed screen of seed 3.s start state is broken"),
        (
            (state, indices, zlib.compress(b"short")),
            "RGB screen .* is not 100,800 bytes",
        ),
        ((state, bomb, rgb), "no indexed screen|is not 33,600 bytes"),
    ]
    for data, words in bad:
        with pytest.raises(InvadersError, match=words) as err:
            load_start_state(data, 3, config)
        assert "\n" not in str(err.value) and "seed 3" in str(err.value)


def test_spares_are_reused_and_their_number_bounded(monkeypatch):
    from collector import start_states

    monkeypatch.setattr(start_states, "SPARES_MAX", 1)
    spares = SpareSteppers()
    first = spares.take(PLAIN)
    assert spares.counts == {"spare": 0, "made_in_play": 1, "made_idle": 0}
    first.close()  # back to the pool, its emulator open
    first.close()  # closed twice (a failure path): still one spare
    assert spares.spares == [first] and spares.take(PLAIN) is first
    assert spares.counts["spare"] == 1
    second = spares.take(PLAIN)  # none spare: made now, counted
    first.close()
    second.close()  # the pool is full: this one is closed for good
    assert spares.spares == [first] and second.keeper is None
    assert spares.counts["made_in_play"] == 2
    spares.close()
    assert spares.spares == []
