"""The object-state observation (collector/objects.py, issue 32): each feature group against the
screen on real emulator frames, and the same vectors from a recording, the live agent env, the
recorded (rollout) env and the training vector env, bit for bit.

The emulator draws a frame from the RAM of the frame before: the screen after frame ``i`` shows
``ram[i - 1]`` (``reset_ram`` for ``i = 0``), so every screen check reads the RAM one frame back.
"""

from collections import Counter
from collections.abc import Iterator

import numpy as np
import pytest

from collector import objects as O
from collector.env import EnvConfig, FrameStepper, make_agent_env, make_agent_vector_env
from collector.errors import InvadersError
from collector.recording import Recording

SHIP, ALIEN, SHIELD = (50, 132, 50), (134, 134, 29), (181, 83, 40)
SAUCER, SHOT = (151, 25, 122), (142, 142, 142)
W, H = O.SCREEN_WIDTH, O.SCREEN_HEIGHT


def _mask(screen: np.ndarray, colour) -> np.ndarray:
    return (screen == np.array(colour, np.uint8)).all(-1)


def _px(value: float, size: int) -> int:
    return round(float(value) * size)


def screen_checks(pairs: Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> dict[str, Counter]:
    """Tallies of how each feature group agrees with the screen, over ``(ram two frames back,
    ram one frame back, screen)`` triples of consecutive frames."""
    c: dict[str, Counter] = {k: Counter() for k in ("ship", "alien", "grid", "shield", "saucer")}
    shots = {name: Counter() for name in ("shot1", "shot2", "player_shot")}
    for i, (older, ram, screen) in enumerate(pairs):
        f, f_older = O.object_features(ram), O.object_features(older)
        g = lambda name, f=f: f[O.INDEX[name]]  # noqa: E731
        ship = np.flatnonzero(_mask(screen[185:195], SHIP).any(0))
        c["ship"]["drawn" if len(ship) else "not drawn"] += 1
        if len(ship):
            c["ship"]["x equal" if ship[0] == _px(g("ship_x"), W) else "x differs"] += 1
        aliens = _mask(screen, ALIEN)
        x0, y0 = _px(g("grid_x"), W), _px(g("grid_y"), H)
        # the 6 x 6 cells (8 x 10 pixels, 16 and 18 apart) cut out of the screen at once
        padded = np.zeros((H + 6 * 18, W + 6 * 16 + 16), bool)
        padded[:H, 16 : 16 + W] = aliens
        grid = padded[y0 : y0 + 6 * 18, 16 + x0 : 16 + x0 + 6 * 16]
        drawn = grid.reshape(O.ROWS, 18, O.COLS, 16)[:, :10, :, :8].any(axis=(1, 3)).ravel()
        first = O.INDEX["alien_0_0"]
        alive = f[first : first + 36] > 0
        was = f_older[first : first + 36] > 0
        c["alien"][(True, True)] += int((alive & drawn).sum())
        c["alien"][(False, False)] += int((~alive & ~drawn).sum())
        for k in np.flatnonzero(alive != drawn):
            c["alien"][(bool(alive[k]), bool(drawn[k]), bool(was[k]))] += 1
        # every alien pixel lies in a cell of the grid (its position this frame or, the frame
        # it moves, the frame before)
        yy, xx = np.nonzero(aliens)
        fits = []
        for fx in (f, f_older):
            gx, gy = _px(fx[O.INDEX["grid_x"]], W), _px(fx[O.INDEX["grid_y"]], H)
            inside = (yy >= gy) & (xx >= gx) & ((yy - gy) % 18 < 10) & ((xx - gx) % 16 < 8)
            fits.append(bool(inside.all()))
        c["grid"]["fits" if fits[0] else "fits the older" if fits[1] else "off"] += 1
        lit = _mask(screen[157:175], SHIELD)
        for s in range(O.SHIELDS):
            bits = _px(g(f"shield_{s}_intact"), O.SHIELD_BYTES * 8)
            pixels = int(lit[:, 42 + 32 * s : 50 + 32 * s].sum()) // 2  # a bit is 2 rows
            c["shield"]["equal" if bits == pixels else "differs"] += 1
        saucer = np.flatnonzero(_mask(screen[:30], SAUCER).any(0))
        on = bool(g("saucer_on"))
        c["saucer"][(on, len(saucer) > 0)] += 1
        if on and len(saucer):
            c["saucer"]["x equal" if saucer[0] == _px(g("saucer_x"), W) else "x differs"] += 1
        shot_pixels = _mask(screen, SHOT)
        for name, tally in shots.items():
            if not g(f"{name}_on"):
                continue
            x, top = _px(g(f"{name}_x"), W), _px(g(f"{name}_y"), H)
            rows = np.flatnonzero(shot_pixels[:, x]) if 0 <= x < W else np.array([])
            # a shot is drawn every other frame: tally by the frame's parity
            tally[(i % 2, "drawn" if len(rows) else "not drawn")] += 1
            if len(rows):
                tally[(i % 2, "top within 8" if abs(rows[0] - top) <= 8 else "top off")] += 1
    for name, tally in shots.items():
        c[name] = tally
    return c


def recorded_triples(
    rec: Recording, frames: int
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``(ram[i - 2], ram[i - 1], frames[i])`` of the first ``frames`` frames of each episode."""
    for ep in rec:
        rams = np.concatenate([ep.reset_ram[None], ep.reset_ram[None], ep.ram])
        for i, screen in enumerate(ep.frames[:frames]):
            yield rams[i], rams[i + 1], screen


def shot_agreement(tally: Counter) -> tuple[float, float]:
    """Of the frames of the parity the shot is drawn on: the share with the shot drawn in its
    column, and of those the share with its top within 8 rows."""
    parity = max((0, 1), key=lambda p: tally[(p, "drawn")])
    drawn, missing = tally[(parity, "drawn")], tally[(parity, "not drawn")]
    return drawn / max(1, drawn + missing), tally[(parity, "top within 8")] / max(1, drawn)


def assert_screen_agrees(c: dict[str, Counter], *, saucer_seen: bool) -> None:
    ship = c["ship"]
    assert ship["x differs"] == 0 and ship["x equal"] > 0.5 * (ship["drawn"] + ship["not drawn"])
    a = c["alien"]
    live, dead = a[(True, True)] + a[(True, False, True)], a[(False, False)]
    assert live > 0 and dead > 0
    # an alive alien is drawn (all but ~0.05%: one-frame gaps)
    assert a[(True, False, True)] + a[(True, False, False)] <= 0.002 * live
    # a dead alien drawn is its explosion: the older RAM had it alive, or it just died
    exploding = sum(v for k, v in a.items() if k[:2] == (False, True))
    assert exploding <= 0.01 * (live + dead)
    grid = c["grid"]
    assert grid["off"] <= 0.05 * sum(grid.values()) and grid["fits"] > 0.9 * sum(grid.values())
    assert c["shield"]["differs"] <= 0.002 * sum(c["shield"].values())
    s = c["saucer"]
    frames = sum(v for k, v in s.items() if isinstance(k, tuple))
    assert s[(True, False)] + s[(False, True)] <= 0.01 * frames
    if saucer_seen:
        assert s[(True, True)] > 0 and s["x differs"] <= 0.01 * s["x equal"]
    for name in ("shot1", "shot2", "player_shot"):
        drawn, top = shot_agreement(c[name])
        assert drawn >= 0.9 and top >= 0.95, (name, drawn, top, c[name])


def test_every_feature_group_agrees_with_the_screen(recording_path):
    """400 recorded frames of shield_shoot (ship, aliens and grid, shots, shields)."""
    with Recording(recording_path) as rec:
        c = screen_checks(recorded_triples(rec, 200))
        for ep in rec:  # lives: the byte ALE's lives() reads, every frame
            lives = O.object_features(ep.ram)[:, O.INDEX["lives"]] * 3
            assert np.array_equal(np.rint(lives).astype(np.uint8), np.minimum(ep.lives, 3))
            # the phase timer counts down a frame at a time, set to 128 (ship hit) or 64 (a
            # ship comes)
            timer = np.rint(O.object_features(ep.ram)[:, O.INDEX["phase_timer"]] * 255)
            step = np.diff(timer) % 256
            assert (step == 255).mean() > 0.98 and set(timer[1:][step != 255]) <= {64, 128}
    assert_screen_agrees(c, saucer_seen=False)


def _played_triples(config: EnvConfig, policy, seed: int, frames: int):
    stepper = FrameStepper(config)
    stepper.reset(seed)
    rng = np.random.default_rng(seed)
    older = ram = stepper.ram.copy()
    action = 0
    try:
        for _ in range(frames):
            if stepper.at_decision:
                action = policy.act(stepper.ram, stepper.lives, rng)
            _, terminated, truncated = stepper.step(action)
            yield older, ram, stepper.screen().copy()
            older, ram = ram, stepper.ram.copy()
            if terminated or truncated:
                return
    finally:
        stepper.close()


@pytest.mark.slow
def test_every_feature_group_agrees_with_the_screen_in_whole_games():
    """Whole games of two cohort players (the grid coming low, shields hidden, saucers)."""
    from collector.cohort import COHORT
    from collector.scripted import EpsilonNoise, StyledPlayer

    config = EnvConfig()
    total: dict[str, Counter] = {}
    for p in (COHORT[0], COHORT[5]):
        policy = EpsilonNoise(StyledPlayer(p.style), p.style.epsilon)
        policy.reset()
        for k, v in screen_checks(_played_triples(config, policy, 3, 30_000)).items():
            total.setdefault(k, Counter()).update(v)
    assert_screen_agrees(total, saucer_seen=True)


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float32).view(np.uint32)


def _live_observations(
    config: EnvConfig, seed: int, actions: np.ndarray, observation="objects", **kwargs
):
    env = make_agent_env(config, observation=observation, **kwargs)
    try:
        obs, _ = env.reset(seed=seed)
        out, rewards = [], []  # the observation before each step, and its reward
        for a in actions:
            out.append(obs)
            obs, r, terminated, truncated, _ = env.step(int(a))
            rewards.append(r)
            if terminated or truncated:
                break
        return np.array(out), np.array(rewards, np.float32), env.observation_space
    finally:
        env.close()


@pytest.mark.parametrize("kind", O.OBJECT_KINDS)
def test_recording_and_live_env_give_the_same_vectors_bit_for_bit(noframes_path, kind):
    """A recorded scripted episode's vectors (from its stored RAM, and for objects-action its
    actions shifted by one step) equal the live objects env's on the same seed and actions, and
    so do its shaped rewards; so do the vector env's."""
    with Recording(noframes_path) as rec:
        config = rec.env_config
        episodes = [
            (ep.seed, ep.agent_view(), O.episode_object_observations(ep, kind)) for ep in rec
        ]
        ends = [(ep.terminated, ep.truncated) for ep in rec]
    shape = O.kind_shape(kind)
    for seed, view, recorded in episodes[:1]:  # the vector env below plays both
        assert recorded.shape == (len(view.actions), *shape)
        assert recorded.dtype == np.float32 and recorded.min() >= 0 and recorded.max() <= 1
        live, rewards, space = _live_observations(config, seed, view.actions, kind)
        assert np.array_equal(_bits(live), _bits(recorded))
        assert np.array_equal(rewards, view.rewards)
        assert space.shape == shape and space.contains(live[-1])
        # the history: step t's rows are steps t-3..t, zeros before the start
        assert not recorded[0, :-1].any() and np.array_equal(recorded[5, 2], recorded[6, 1])
    # the training vector env: env i is seeded seed + i (the two episodes' seeds are 7 and 8)
    seeds = [s for s, _, _ in episodes]
    assert seeds == [seeds[0], seeds[0] + 1]
    envs = make_agent_vector_env(config, 2, observation=kind)
    try:
        obs, _ = envs.reset(seed=seeds[0])
        steps = min(len(v.actions) for _, v, _ in episodes)
        for t in range(steps):
            for i, (_, _view, recorded) in enumerate(episodes):
                assert np.array_equal(_bits(obs[i]), _bits(recorded[t])), (i, t)
            actions = np.array([v.actions[t] for _, v, _ in episodes])
            obs, rewards, terminated, truncated, _ = envs.step(actions)
            assert np.array_equal(rewards, [v.rewards[t] for _, v, _ in episodes])
            for i, (_, view, _recorded) in enumerate(episodes):  # the episodes end as recorded
                last = t == len(view.actions) - 1
                assert (terminated[i], truncated[i]) == (ends[i] if last else (False, False))
        # the next step only resets an ended env: its history starts again from zeros (without
        # no-op starts every reset is the same game state)
        if all(len(v.actions) == steps for _, v, _ in episodes):
            obs, rewards, *_ = envs.step(np.zeros(2, np.int64))
            assert np.array_equal(_bits(obs), _bits(np.stack([r[0] for _, _, r in episodes])))
            assert not rewards.any()
    finally:
        envs.close()


def test_a_recorded_objects_agent_reads_back_as_it_played(tmp_path):
    """The rollout path: an objects env recording every frame (FrameRecording) sees the vectors
    that the recording gives back, bit for bit; with no-op starts, and so does the objects env
    that steps the emulator itself (no wrapper beneath) on the same seed and actions."""
    from collector.recorder import FrameRecording
    from collector.recording import RecordingWriter
    from collector.schema import make_header

    config = EnvConfig(max_episode_frames=400, noop_max=30)
    path = tmp_path / "agent.h5"
    actions = np.random.default_rng(3).integers(0, 6, size=400)
    writer = RecordingWriter(path, make_header(config, "agent:test", player="agent"))
    with writer:
        live, rewards, _ = _live_observations(
            config, 11, actions, frame_wrapper=lambda e: FrameRecording(e, writer)
        )
    direct, direct_rewards, _ = _live_observations(config, 11, actions)
    with Recording(path) as rec:
        recorded = O.episode_object_observations(rec[0])
        assert np.array_equal(rec[0].agent_view().actions, actions[: len(recorded)])
        assert np.array_equal(rec[0].agent_view().rewards, rewards)
    assert np.array_equal(_bits(live), _bits(recorded))
    assert np.array_equal(_bits(direct), _bits(recorded))
    assert np.array_equal(direct_rewards, rewards)


def test_a_recording_without_ram_is_refused_in_one_sentence(tmp_path):
    from collector.importers import agc
    from collector.importers.common import run_import
    from tests.human_fixtures import write_agc

    root = tmp_path / "atari_v1"
    write_agc(root, {"1": 8})
    run_import(agc.trials(root, keep_palette=True), tmp_path / "out", "human:agc")
    with Recording(tmp_path / "out" / "agc_spaceinvaders_1.h5") as rec:
        assert not rec[0].has_ram
        with pytest.raises(InvadersError, match=r"stores no RAM .* train it on pixels$"):
            O.episode_object_observations(rec[0])
    from models.data import RecordingDataset

    with pytest.raises(InvadersError, match=r"episode 000 stores no RAM"):
        RecordingDataset(tmp_path / "out", observation="objects", cache_dir=tmp_path / "c")
    assert not (tmp_path / "c").exists()


def test_bad_ram_and_bad_observation_kinds_are_refused():
    with pytest.raises(InvadersError, match="not \\(\\.\\.\\., 128\\) uint8"):
        O.object_features(np.zeros(127, np.uint8))
    with pytest.raises(InvadersError, match="not one of pixels, objects, objects-action"):
        make_agent_env(EnvConfig(), observation="ram")
    assert len(O.FEATURE_NAMES) == len(set(O.FEATURE_NAMES)) == O.NUM_FEATURES


def test_the_objects_dataset_gives_the_recorded_vectors_and_caches_them(noframes_path, tmp_path):
    from models.data import RecordingDataset

    cache_dir = tmp_path / "cache"
    data = RecordingDataset(noframes_path, observation="objects", cache_dir=cache_dir)
    assert data.observation == "objects" and data.obs_shape == O.OBSERVATION_SHAPE
    with Recording(noframes_path) as rec:
        expected = np.concatenate([O.episode_object_observations(ep) for ep in rec])
        actions = np.concatenate([ep.agent_view().actions for ep in rec])
    obs, got_actions = data.all.get(np.arange(len(data.all)))
    assert obs.dtype == np.float32 and np.array_equal(_bits(obs), _bits(expected))
    assert np.array_equal(got_actions, actions)
    batch, _ = data.train.sample(8, np.random.default_rng(0))
    assert batch.shape == (8, *O.OBSERVATION_SHAPE)
    # cached under their own keys: a second dataset reads them back without building
    cached = sorted(p.name for p in cache_dir.iterdir())
    assert len(cached) == 4
    again = RecordingDataset(noframes_path, observation="objects", cache_dir=cache_dir)
    assert sorted(p.name for p in cache_dir.iterdir()) == cached
    assert np.array_equal(_bits(again.all.get(np.arange(10))[0]), _bits(expected[:10]))
    # the other view of the same episodes and split, built once
    pixels = data.viewed_as("pixels")
    assert pixels is data.viewed_as("pixels") and pixels.viewed_as("objects") is data
    assert pixels.obs_shape == (4, 84, 84) and pixels.split == data.split
    assert pixels.val.get(np.arange(3))[0].dtype == np.uint8
    assert len(list(cache_dir.iterdir())) == 8


@pytest.mark.slow
def test_grids_with_empty_columns_are_drawn_where_the_features_say():
    """No played game empties an outer column of the grid: such grids are made by writing the
    row bytes, and column C stays drawn at grid_x + 16 C (RAM 26 is column 0's edge)."""
    for keep in (0b011111, 0b111110, 0b001111, 0b000100):
        stepper = FrameStepper(EnvConfig())
        stepper.reset(1)
        for _ in range(300):
            stepper.step(0)
        for address in O.RAM_ALIEN_ROWS:
            stepper.ale.setRAM(address, int(stepper.ram[address]) & keep)
        stepper.ale.setRAM(O.RAM_ALIENS_LEFT, bin(keep).count("1") * O.ROWS)
        stepper.ale.getRAM(stepper.ram)
        triples, older, ram = [], stepper.ram.copy(), stepper.ram.copy()
        for _ in range(200):
            stepper.step(0)
            triples.append((older, ram, stepper.screen().copy()))
            older, ram = ram, stepper.ram.copy()
        stepper.close()
        c = screen_checks(iter(triples))
        wrong = sum(v for k, v in c["alien"].items() if len(k) == 3)
        assert c["alien"][(True, True)] > 0 and wrong <= 2, (bin(keep), c["alien"])
        assert c["grid"]["off"] <= 0.1 * len(triples)
