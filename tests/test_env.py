"""The one-environment claims: recordings are trajectories of the agent's MDP."""

import numpy as np
import pytest

from collector.env import (
    FIRE,
    LEFT,
    RIGHT,
    EnvConfig,
    FrameStepper,
    make_agent_env,
    make_vector_env,
    shaped_rewards,
)
from collector.errors import InvadersError
from collector.recording import Recording, agent_step_rewards


def test_config_json_round_trip_and_strictness():
    cfg = EnvConfig(repeat_action_probability=0.25, decision_interval=2, max_episode_frames=99)
    assert EnvConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(InvadersError, match="does not know: colour"):
        EnvConfig.from_json('{"colour": 1}')
    # a value from code is named by its flag, one read from a file by the file's field
    with pytest.raises(InvadersError, match=r"^--sticky must be below 1, not 1\.5$"):
        EnvConfig(repeat_action_probability=1.5)
    with pytest.raises(InvadersError, match="the env_config: repeat_action_probability must be"):
        EnvConfig.from_json('{"repeat_action_probability": 1.5}')


def test_defaults_follow_thesis_b1():
    cfg = EnvConfig()
    assert (cfg.env_id, cfg.frame_skip, cfg.decision_interval, cfg.screen_size) == (
        "ALE/SpaceInvaders-v5",
        4,
        4,
        84,
    )
    assert cfg.repeat_action_probability == 0.0
    assert cfg.agent_obs_shape == (4, 84, 84)
    assert (cfg.alien_reward, cfg.life_loss_reward) == (1.0, -5.0)


def test_shaped_reward_worked_values():
    cfg = EnvConfig()
    raw = np.array([0, 10, 30, 0, 200, 5])
    lost = np.array([0, 0, 1, 0, 2, -1])  # -1 (lives going up) is no penalty
    np.testing.assert_array_equal(shaped_rewards(raw, lost, cfg), [0, 1, -4, 0, -9, 1])


def test_agent_step_grouping_worked_values():
    cfg = EnvConfig(decision_interval=4)
    rewards = np.array([0, 0, 10, 0, 0, 0, 0, 0, 20, 5])  # 10 frames -> 3 agent steps
    lives = np.array([3, 3, 3, 3, 3, 2, 2, 2, 2, 1])
    raw, shaped = agent_step_rewards(rewards, lives, 3, cfg)
    np.testing.assert_array_equal(raw, [10, 0, 25])
    np.testing.assert_array_equal(shaped, [1, -5, 1 - 5])


def test_stepper_changes_action_only_on_decision_frames():
    stepper = FrameStepper(EnvConfig(decision_interval=4))
    stepper.reset(0)
    requested = [RIGHT, LEFT, FIRE, LEFT, LEFT, RIGHT, RIGHT, FIRE, FIRE]
    applied = []
    for a in requested:
        stepper.step(a)
        applied.append(stepper.action)
    assert applied == [RIGHT] * 4 + [LEFT] * 4 + [FIRE]
    stepper.close()


def test_recording_is_a_trajectory_of_the_agent_mdp(recording_path):
    """Stepping the agent env with a recording's agent actions reproduces the recorded screens
    (frame 4k+3 = the emulator after agent step k), rewards and lives; and the reader's
    agent-step view gives exactly the shaped rewards and observations the agent got."""
    with Recording(recording_path) as rec:
        for ep in rec:
            view = ep.agent_view()
            env = make_agent_env(rec.env_config)
            obs, _ = env.reset(seed=ep.seed)
            replayed_obs = list(ep.agent_observations())
            assert len(replayed_obs) == ep.agent_steps == len(view.actions)
            frames = ep.frames[:]
            shaped, raw = [], []
            for k, a in enumerate(view.actions):
                np.testing.assert_array_equal(replayed_obs[k], obs)
                obs, r, term, trunc, info = env.step(int(a))
                shaped.append(r)
                raw.append(info["raw_reward"])
                last = min(4 * k + 3, ep.length - 1)
                screen = env.unwrapped.ale.getScreenRGB()
                np.testing.assert_array_equal(screen, frames[last])
                assert info["lives"] == ep.lives[last]
            np.testing.assert_array_equal(shaped, view.rewards)
            np.testing.assert_array_equal(raw, view.raw_rewards)
            assert sum(shaped) == pytest.approx(ep.shaped_score)
            assert (term, trunc) == (ep.terminated, ep.truncated)
            assert obs.shape == (4, 84, 84) and obs.dtype == np.uint8
            env.close()


def test_agent_view_is_byte_identical_to_ale_vector_env():
    cfg = EnvConfig()
    n, steps, seed = 2, 400, 11
    vec = make_vector_env(cfg, n)
    vec_obs, vec_info = vec.reset(seed=seed)
    envs = [make_agent_env(cfg) for _ in range(n)]
    single = [e.reset(seed=seed + i) for i, e in enumerate(envs)]
    for i in range(n):
        np.testing.assert_array_equal(vec_obs[i], single[i][0])
    rng = np.random.default_rng(0)
    alive = [True] * n
    compared = 0
    for _ in range(steps):
        actions = rng.integers(0, 6, size=n)
        vec_obs, vec_raw, vec_term, vec_trunc, vec_info = vec.step(actions)
        for i, env in enumerate(envs):
            if not alive[i]:
                continue
            obs, _shaped, term, trunc, info = env.step(int(actions[i]))
            np.testing.assert_array_equal(vec_obs[i], obs)
            assert vec_raw[i] == info["raw_reward"]
            assert vec_info["lives"][i] == info["lives"]
            assert (bool(vec_term[i]), bool(vec_trunc[i])) == (term, trunc)
            compared += 1
            alive[i] = not (term or trunc)
    assert compared >= n * 300
    vec.close()


def test_vector_env_rewards_and_episode_statistics_are_the_agent_envs():
    """The shaped reward (B.1) is one formula behind both envs: the training vector env's
    rewards equal the agent env's step for step, and Gymnasium's episode statistics agree with
    sums over the agent env's episode."""
    from collector.env import make_agent_vector_env

    cfg = EnvConfig(max_episode_frames=600)  # 150 agent steps, so episodes end in the test
    n, seed = 2, 3
    vec = make_agent_vector_env(cfg, n)
    vec.reset(seed=seed)
    envs = [make_agent_env(cfg) for _ in range(n)]
    for i, e in enumerate(envs):
        e.reset(seed=seed + i)
    rng = np.random.default_rng(1)
    shaped_sums, raw_sums = np.zeros(n), np.zeros(n)
    nonzero = 0
    for _ in range(150):
        actions = rng.integers(0, 6, size=n)
        _obs, vec_shaped, _term, _trunc, vec_info = vec.step(actions)
        for i, env in enumerate(envs):
            _o, shaped, _t, _tr, info = env.step(int(actions[i]))
            assert vec_shaped[i] == shaped and vec_info["raw_reward"][i] == info["raw_reward"]
            shaped_sums[i] += shaped
            raw_sums[i] += info["raw_reward"]
            nonzero += shaped != 0
    assert nonzero > 5 and vec.episode_count == n  # both envs' episodes ended at 150 steps
    np.testing.assert_array_equal(sorted(vec.return_queue), sorted(shaped_sums))
    np.testing.assert_array_equal(sorted(vec.game_scores), sorted(raw_sums))
    assert list(vec.length_queue) == [150, 150]
    vec.close()
