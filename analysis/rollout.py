"""Rollouts: run any policy for N episodes and save them as recordings (``source = agent:<name>``)
so that every rollout can be inspected, replayed, verified and viewed like a person's session.

Each of ``num_envs`` agent environments (the project's one agent view) records its episodes
frame by frame through :class:`collector.recorder.FrameRecording` into its own file
``<out>/<name>-envNN.h5``. The policy acts on the batch of all running envs at once. Episode
``k`` uses game seed ``seed + k``; action sampling uses ``default_rng(seed)``, stored as
``rollout_seed``, so the same policy, settings and seed reproduce the rollout. With a
:class:`collector.env_pool.EnvWorkers` pool the envs step in worker processes at the same time;
the rollout is the same either way (a test checks it file for file).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from collector.env import EnvConfig
from collector.env_pool import EnvWorkers, RecordedEnvs
from collector.errors import InvadersError
from collector.schema import make_header
from collector.scripted import make_policy
from models.common import Progress
from models.policy import Policy


class RolloutInterrupted(KeyboardInterrupt):
    """Ctrl-C in a rollout that keeps its finished episodes: ``paths`` holds them."""

    def __init__(self, paths: list[Path], episodes: int):
        super().__init__()
        self.paths, self.episodes = paths, episodes


class ScriptedAgent:
    """A scripted player (thesis 3.2, 3.3) behind the rollout loop: one automaton per env,
    acting on that env's RAM once per agent step, as ``invaders scripted`` does."""

    def __init__(self, policy_name: str, epsilon: float = 0.0):
        make_policy(policy_name, epsilon)  # an unknown name or epsilon fails here, clearly
        self.name = f"scripted_{policy_name}"
        self._make = lambda: make_policy(policy_name, epsilon)
        self._players: dict[int, object] = {}

    def begin(self, env_index: int) -> None:
        player = self._make()
        player.reset()
        self._players[env_index] = player

    def act(self, env_index: int, ram: np.ndarray, lives: int, rng: np.random.Generator) -> int:
        return self._players[env_index].act(ram, lives, rng)


def safe_name(name: str) -> str:
    return re.sub(r"[^\w.\-]+", "_", name).strip("_") or "agent"


def rollout(
    policy: Policy | ScriptedAgent,
    out_dir: str | Path,
    *,
    episodes: int,
    num_envs: int = 8,
    seed: int = 0,
    config: EnvConfig | None = None,
    name: str | None = None,
    store_frames: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    workers: EnvWorkers | None = None,
    keep_finished_on_interrupt: bool = False,
) -> list[Path]:
    """Play ``episodes`` episodes with ``policy``; returns the recording files written.

    ``config`` defaults to the environment the policy was trained in (a scripted player's: the
    default one).

    ``workers`` steps the envs in those processes (one batched policy call per step either
    way). Failed, it leaves no files behind; so does Ctrl-C, unless
    ``keep_finished_on_interrupt``: then the finished episodes are kept and
    :class:`RolloutInterrupted` says where.
    """
    if episodes < 1:
        raise InvadersError(f"--episodes must be at least 1, not {episodes}")
    config = config or getattr(policy, "env_config", None) or EnvConfig()
    name = safe_name(name or policy.name)
    out = Path(out_dir)
    num_envs = max(1, min(num_envs, episodes))
    header = make_header(config, f"agent:{name}", name)
    header["rollout_seed"] = int(seed)
    paths = [out / f"{name}-env{i:02d}.h5" for i in range(num_envs)]
    options = {"store_frames": store_frames, "overwrite": overwrite}
    if workers is not None and workers.size > 1:
        envs = workers.open(config, paths, header, **options)
    else:
        envs = RecordedEnvs(config, paths, header, **options)
    finished = 0
    try:
        rng = np.random.default_rng(seed)
        scripted = isinstance(policy, ScriptedAgent)
        state = envs.reset({i: seed + i for i in range(num_envs)})
        started = num_envs
        if scripted:
            for i in state:
                policy.begin(i)
        bar = Progress(episodes, unit="episodes") if progress else None
        while finished < episodes:
            live = sorted(state)
            if scripted:
                actions = [policy.act(i, state[i].ram, state[i].lives, rng) for i in live]
            else:
                actions = policy.sample(np.stack([state[i].obs for i in live]), rng)
            state = envs.step({i: int(a) for i, a in zip(live, actions, strict=True)})
            seeds = {}
            for i in live:  # in env order, so the seeds do not depend on where envs run
                if state[i].done:
                    finished += 1
                    del state[i]
                    if started < episodes:
                        seeds[i] = seed + started
                        started += 1
            if seeds:
                state.update(envs.reset(seeds))
                if scripted:
                    for i in seeds:
                        policy.begin(i)
            if bar:
                bar.update(finished)
        if bar:
            bar.close()
        envs.close()
    except KeyboardInterrupt:
        if not keep_finished_on_interrupt:
            envs.discard()
            raise
        kept = envs.keep_finished()
        raise RolloutInterrupted(kept, finished) from None
    except BaseException:
        envs.discard()
        raise
    return paths
