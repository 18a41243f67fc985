"""Rollouts: run any policy for N episodes and save them as recordings (``source = agent:<name>``)
so that every rollout can be inspected, replayed, verified and viewed like a person's session.

Each of ``num_envs`` agent environments (the project's one agent view) records its episodes
frame by frame through :class:`collector.recorder.FrameRecording` into its own file
``<out>/<name>-envNN.h5``. The policy acts on the batch of all running envs at once. Episode
``k`` uses game seed ``seed + k``; action sampling uses ``default_rng(seed)``, stored as
``rollout_seed``, so the same policy, settings and seed reproduce the rollout.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from collector.env import EnvConfig, make_agent_env
from collector.errors import InvadersError
from collector.recorder import FrameRecording
from collector.recording import RecordingWriter
from collector.schema import make_header
from collector.scripted import make_policy
from models.common import Progress
from models.policy import Policy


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

    def act(self, env_index: int, env, rng: np.random.Generator) -> int:
        ale = env.unwrapped.ale
        return self._players[env_index].act(ale.getRAM(), ale.lives(), rng)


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
) -> list[Path]:
    """Play ``episodes`` episodes with ``policy``; returns the recording files written."""
    if episodes < 1:
        raise InvadersError(f"--episodes must be at least 1, not {episodes}")
    config = config or EnvConfig()
    name = safe_name(name or policy.name)
    out = Path(out_dir)
    num_envs = max(1, min(num_envs, episodes))
    header = make_header(config, f"agent:{name}", name)
    header["rollout_seed"] = int(seed)
    paths = [out / f"{name}-env{i:02d}.h5" for i in range(num_envs)]
    writers: list[RecordingWriter] = []
    try:
        for p in paths:
            writers.append(
                RecordingWriter(p, header, store_frames=store_frames, overwrite=overwrite)
            )
        envs = [
            make_agent_env(config, frame_wrapper=lambda e, w=w: FrameRecording(e, w))
            for w in writers
        ]
        rng = np.random.default_rng(seed)
        obs: list[np.ndarray | None] = [None] * num_envs
        started = 0
        scripted = isinstance(policy, ScriptedAgent)
        for i, env in enumerate(envs):
            obs[i], _ = env.reset(seed=seed + started)
            started += 1
            if scripted:
                policy.begin(i)
        finished = 0
        bar = Progress(episodes, unit="episodes") if progress else None
        while finished < episodes:
            live = [i for i in range(num_envs) if obs[i] is not None]
            if scripted:
                actions = [policy.act(i, envs[i], rng) for i in live]
            else:
                actions = policy.sample(np.stack([obs[i] for i in live]), rng)
            for i, a in zip(live, actions, strict=True):
                o, _r, terminated, truncated, _ = envs[i].step(int(a))
                obs[i] = o
                if terminated or truncated:
                    finished += 1
                    if started < episodes:
                        obs[i], _ = envs[i].reset(seed=seed + started)
                        started += 1
                        if scripted:
                            policy.begin(i)
                    else:
                        obs[i] = None
            if bar:
                bar.update(finished)
        if bar:
            bar.close()
        for env in envs:
            env.close()
        for w in writers:
            w.close()
    except BaseException:
        for w in writers:
            w.discard()
        raise
    return paths
