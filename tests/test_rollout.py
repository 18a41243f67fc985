"""Agent rollouts are recordings in the project's own format, exact to the frame."""

import numpy as np
import pytest
import torch

from analysis.rollout import rollout
from collector.env import EnvConfig
from collector.recording import Recording
from models.networks import ActorCritic
from models.policy import NetworkPolicy

from .conftest import marked_env, processes_left, run_cli


class Watching(NetworkPolicy):
    """Remembers every observation batch it was asked about."""

    def __init__(self):
        torch.manual_seed(0)
        super().__init__(ActorCritic(), "untrained")
        self.seen: list[np.ndarray] = []

    def probabilities(self, obs):
        self.seen.append(np.array(obs))
        return super().probabilities(obs)


def test_rollout_records_exact_agent_episodes(tmp_path):
    config = EnvConfig(max_episode_frames=300)
    policy = Watching()
    paths = rollout(
        policy, tmp_path / "a", episodes=3, num_envs=2, seed=10, config=config, progress=False
    )
    assert [p.name for p in paths] == ["untrained-env00.h5", "untrained-env01.h5"]
    episodes = {}
    for p in paths:
        with Recording(p) as rec:
            assert rec.source == "agent:untrained" and rec.metadata["rollout_seed"] == 10
            for ep in rec:
                episodes[ep.seed] = (list(ep.agent_observations()), ep.agent_steps)
        assert run_cli("replay", str(p)).returncode == 0
    assert sorted(episodes) == [10, 11, 12]
    # the first batch held the reset observations of episodes 10 and 11
    np.testing.assert_array_equal(policy.seen[0][0], episodes[10][0][0])
    np.testing.assert_array_equal(policy.seen[0][1], episodes[11][0][0])
    # later observations of episode 10 (env 0, first in every batch while it runs)
    for k in (1, 40, 74):
        np.testing.assert_array_equal(policy.seen[k][0], episodes[10][0][k])

    again = rollout(
        Watching(), tmp_path / "b", episodes=3, num_envs=2, seed=10, config=config, progress=False
    )
    for p, q in zip(paths, again, strict=True):
        with Recording(p) as a, Recording(q) as b:
            for ea, eb in zip(a, b, strict=True):
                np.testing.assert_array_equal(ea.actions, eb.actions)  # reproducible


def test_scripted_players_roll_out_exactly_as_invaders_scripted(tmp_path, short_config):
    from analysis.rollout import ScriptedAgent
    from collector.scripted import record_scripted

    paths = rollout(
        ScriptedAgent("shield_shoot"),
        tmp_path / "r",
        episodes=2,
        num_envs=2,
        seed=3,
        config=short_config,
        progress=False,
    )
    record_scripted(
        "shield_shoot",
        str(tmp_path / "s.h5"),
        episodes=2,
        seed=3,
        config=short_config,
        store_frames=False,
    )
    with Recording(tmp_path / "s.h5") as scripted:
        for i, p in enumerate(paths):
            with Recording(p) as rec:
                assert rec.source == "agent:scripted_shield_shoot"
                np.testing.assert_array_equal(rec[0].actions, scripted[i].actions)
                np.testing.assert_array_equal(rec[0].ram, scripted[i].ram)


class Failing(Watching):
    def probabilities(self, obs):
        if len(self.seen) == 30:
            raise RuntimeError("policy failed")
        return super().probabilities(obs)


def test_worker_processes_give_the_same_rollout_and_clean_up_on_failure(tmp_path):
    from collector.env_pool import EnvWorkers

    config = EnvConfig(max_episode_frames=300)
    kwargs = dict(episodes=5, num_envs=3, seed=4, config=config, progress=False)
    here = rollout(Watching(), tmp_path / "here", **kwargs)
    with EnvWorkers(2) as pool:
        there = rollout(Watching(), tmp_path / "there", workers=pool, **kwargs)
        for p, q in zip(here, there, strict=True):
            assert p.name == q.name
            with Recording(p) as a, Recording(q) as b:
                assert [e.seed for e in a] == [e.seed for e in b] and len(a) > 0
                for ea, eb in zip(a, b, strict=True):
                    np.testing.assert_array_equal(ea.actions, eb.actions)
                    np.testing.assert_array_equal(ea.ram, eb.ram)
                    np.testing.assert_array_equal(ea.rewards, eb.rewards)
        try:
            rollout(Failing(), tmp_path / "failed", workers=pool, **kwargs)
        except RuntimeError as exc:
            assert "policy failed" in str(exc)
        else:
            raise AssertionError("the failing policy did not fail")
        failed = tmp_path / "failed"
        assert not failed.exists()  # no files, no journals, nor the folder made for them
        # the pool is still good for the next row of a sweep
        scripted = rollout(shield_shoot_agent(), tmp_path / "s", workers=pool, **kwargs)
        alone = rollout(shield_shoot_agent(), tmp_path / "s1", **kwargs)
        for p, q in zip(scripted, alone, strict=True):
            with Recording(p) as a, Recording(q) as b:
                for ea, eb in zip(a, b, strict=True):
                    np.testing.assert_array_equal(ea.actions, eb.actions)


def shield_shoot_agent():
    from analysis.rollout import ScriptedAgent

    return ScriptedAgent("shield_shoot", 0.1)


@pytest.mark.parametrize("workers", [pytest.param("1", marks=pytest.mark.slow), "2"])
def test_ctrl_c_keeps_a_rollouts_finished_episodes(tmp_path, workers):
    """`invaders rollout` interrupted: finished episodes stay (each replays exactly), the ones
    in progress go, and no journal is left."""
    import contextlib
    import os
    import signal
    import subprocess
    import sys
    import time

    from collector.errors import InvadersError
    from collector.journal import read_journal

    out = tmp_path / "r"
    cmd = [sys.executable, "-m", "invaders", "rollout", "--scripted", "random"]
    cmd += ["--episodes", "40", "--envs", "2", "--workers", workers, "--seed", "7"]
    cmd += ["--out", str(out)]
    # stderr to a file: a pipe nobody reads could fill with progress lines and stall the child.
    log = tmp_path / "stderr.txt"
    mark = marked_env()
    with log.open("w") as stderr:
        proc = subprocess.Popen(
            cmd,
            stdout=subprocess.DEVNULL,
            stderr=stderr,
            text=True,
            start_new_session=True,
            env={**os.environ, **mark},
        )
    try:
        deadline = time.monotonic() + 300
        ended = 0
        while ended < 1:  # the condition: an episode has ended in a journal
            assert time.monotonic() < deadline and proc.poll() is None, log.read_text()
            time.sleep(0.2)
            ended = 0
            for journal in out.glob("*.journal"):
                with contextlib.suppress(InvadersError):  # not yet past its header
                    ended += sum(ep.end is not None for ep in read_journal(journal).episodes)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=300) == 130
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert processes_left(mark) == []  # env workers end with it
    err = log.read_text()
    assert "finished episodes are kept" in err and "Traceback" not in err
    assert not list(out.glob("*.journal"))
    kept = sorted(out.glob("*.h5"))
    assert kept
    seeds = []
    for path in kept:
        with Recording(path) as rec:
            assert all(ep.complete for ep in rec)
            seeds += [ep.seed for ep in rec]
        assert run_cli("replay", str(path)).returncode == 0
    assert 1 <= len(seeds) < 40 and set(seeds) <= set(range(7, 47))
    assert f"the {len(seeds)} finished episodes" in err


def _actions_by_episode(paths) -> dict[int, np.ndarray]:
    """Episode index k (game seed - rollout_seed) -> its actions."""
    out = {}
    for p in paths:
        with Recording(p) as rec:
            for ep in rec:
                out[ep.seed - rec.metadata["rollout_seed"]] = np.array(ep.actions)
    return out


@pytest.mark.slow  # CI time: 37 s; test_rollout_records_exact_agent_episodes stays
def test_each_episode_is_the_same_whatever_the_envs_and_the_chunks(tmp_path):
    """Episode k draws its actions from its own stream, so 1 env, 3 envs and a chunk of
    episodes 2..3 play the same episodes."""
    config = EnvConfig(max_episode_frames=300)
    kw = dict(seed=5, config=config, progress=False)
    one = _actions_by_episode(rollout(Watching(), tmp_path / "1", episodes=4, num_envs=1, **kw))
    three = _actions_by_episode(rollout(Watching(), tmp_path / "3", episodes=4, num_envs=3, **kw))
    chunk_paths = rollout(Watching(), tmp_path / "c", episodes=2, num_envs=2, first_episode=2, **kw)
    assert [p.name for p in chunk_paths] == [f"untrained-ep00002-env0{i}.h5" for i in (0, 1)]
    chunk = _actions_by_episode(chunk_paths)
    assert sorted(one) == sorted(three) == [0, 1, 2, 3] and sorted(chunk) == [2, 3]
    for k in range(4):
        np.testing.assert_array_equal(one[k], three[k])
    for k in (2, 3):
        np.testing.assert_array_equal(one[k], chunk[k])
    assert not np.array_equal(one[0][:50], one[1][:50])  # each episode has its own stream


@pytest.mark.slow  # CI time: 92 s; batched = unbatched stays at table level (test_evaluate)
def test_hybrid_rows_played_together_equal_each_played_alone(tmp_path):
    """One forward pass of the A2C and of the discriminator for several lambdas gives each
    row the episodes it plays alone, in its own files."""
    from analysis.rollout import RolloutRow, rollout_rows
    from models.networks import Discriminator
    from models.policy import HybridPolicy

    config = EnvConfig(max_episode_frames=300)
    a2c = Watching()
    disc = Discriminator().eval()
    lams = [0.0, 0.5, 4.0]
    rows = [
        RolloutRow(HybridPolicy(a2c, disc, lam), tmp_path / "together" / str(lam), f"h{lam}", 3)
        for lam in lams
    ]
    together = rollout_rows(rows, num_envs=2, seed=1, config=config, progress=False)
    assert len(a2c.seen) == 0  # the batched call goes to the networks, not row by row
    for lam, paths in zip(lams, together, strict=True):
        assert [p.name for p in paths] == [f"h{lam}-env00.h5", f"h{lam}-env01.h5"]
        alone = rollout(
            HybridPolicy(a2c, disc, lam), tmp_path / "alone" / str(lam), episodes=3, num_envs=2,
            seed=1, config=config, name=f"h{lam}", progress=False,
        )  # fmt: skip
        a, b = _actions_by_episode(paths), _actions_by_episode(alone)
        assert sorted(a) == sorted(b) == [0, 1, 2]
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
