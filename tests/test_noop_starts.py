"""No-op starts (``--noop-max N``): with sticky actions off Space Invaders' reset ignores the seed,
so without them every seed plays the same game; with them each episode begins with a number of
NOOP frames drawn from its seed, and replay still reproduces every frame."""

import numpy as np

from collector.env import EnvConfig, FrameStepper, make_agent_env, noop_start_frames
from collector.recording import Recording
from invaders.cli import main

# Short episodes keep the test quick; the scripted player is deterministic with epsilon 0.
SHORT = ["--episodes", "3", "--epsilon", "0", "--seed", "0", "--max-frames", "400"]


def _record(tmp_path, name: str, *flags: str):
    out = tmp_path / f"{name}.h5"
    assert main(["scripted", "shield_shoot", *SHORT, "--out", str(out), *flags]) == 0
    return out


def test_the_count_is_drawn_from_the_seed_alone():
    counts = [noop_start_frames(seed, 30) for seed in range(200)]
    assert counts == [noop_start_frames(seed, 30) for seed in range(200)]  # the same each time
    assert min(counts) == 1 and max(counts) == 30  # 1..noop_max, as gymnasium's
    assert len(set(counts[:10])) > 3  # seeds differ
    assert noop_start_frames(5, 0) == 0
    assert noop_start_frames(5, 1) == 1


def test_seeds_give_the_same_game_without_noop_starts_and_different_games_with_them(tmp_path):
    plain = _record(tmp_path, "plain")
    with Recording(plain) as rec:
        assert rec.env_config.noop_max == 0
        first = rec[0]
        for k in (1, 2):  # seeds 0, 1, 2: three identical games
            assert np.array_equal(rec[k].ram, first.ram)
            assert np.array_equal(rec[k].actions, first.actions)
    noops = _record(tmp_path, "noops", "--noop-max", "30")
    with Recording(noops) as rec:
        assert rec.env_config.noop_max == 30  # recorded in the env config
        starts = [int(rec[k].frame_number[0]) - 1 for k in range(3)]
        assert starts == [noop_start_frames(seed, 30) for seed in (0, 1, 2)]
        rams = [rec[k].ram for k in range(3)]
        assert not np.array_equal(rams[0], rams[1]) and not np.array_equal(rams[1], rams[2])
        assert not np.array_equal(rec[0].reset_ram, rec[1].reset_ram)


def test_a_recording_with_noop_starts_replays_exactly(tmp_path, capsys):
    path = _record(tmp_path, "frames", "--noop-max", "30")  # with frames: --verify checks them
    capsys.readouterr()
    assert main(["replay", str(path), "--verify"]) == 0
    out = capsys.readouterr().out
    assert out.count(" ok (reward, lives, RAM on every frame;") == 3, out
    assert out.count("every stored frame") == 3, out


def test_every_view_starts_from_the_same_frame():
    """The person's view (FrameStepper) and the agent's (make_agent_env) begin after the same
    no-op frames, so a recording's agent observations are what an agent saw."""
    config = EnvConfig(noop_max=30)
    stepper = FrameStepper(config)
    env = make_agent_env(config)
    try:
        for seed in (0, 7):
            stepper.reset(seed)
            _, info = env.reset(seed=seed)
            assert stepper.frame_number == noop_start_frames(seed, 30) > 0
            assert info["episode_frame_number"] == stepper.frame_number
            assert np.array_equal(env.unwrapped.ale.getRAM(), stepper.ram)
    finally:
        stepper.close()
        env.close()
