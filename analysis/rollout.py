"""Rollouts: run any policy for N episodes and save them as recordings (``source = agent:<name>``)
so that every rollout can be inspected, replayed, verified and viewed like a person's session.

Each of ``num_envs`` agent environments (the project's one agent view) records its episodes
frame by frame through :class:`collector.recorder.FrameRecording` into its own file
``<out>/<name>-envNN.h5`` (a chunk of episodes ``k..``: ``<name>-epKKKKK-envNN.h5``). The policy
acts on the batch of all running envs at once.

Episode ``k`` is a function of the policy, ``seed`` and ``k`` alone: it uses game seed
``seed + k`` and draws its actions from its own stream ``np.random.default_rng([seed, k])``
(``seed`` is stored as ``rollout_seed``; ``k`` is the episode's game seed minus it). So the same
seed gives the same episodes whatever the number of envs, where they step (a
:class:`collector.env_pool.EnvWorkers` pool), which env plays which episode, and how the
episodes are split into chunks; readers order a rollout's episodes by ``k``
(:func:`rollout_episode_order`). (Until this scheme, one stream served every env in env order,
so a rollout also depended on ``--envs``.) One caveat, measured on this CPU torch: a network's
float32 probabilities for one observation can differ in the last bits (~3e-8) between batch
sizes, so an action could differ only where its uniform draw lies that close to a boundary of
the cumulative distribution (about 1e-7 per step).

:func:`rollout_rows` plays several rows at once, e.g. the hybrids of a lambda sweep: their envs
step together and one batched call (:func:`models.policy.batched_probabilities`) gives every
row's distribution; each row still writes its own files, exactly as it would alone.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from collector.env import EnvConfig
from collector.env_pool import EnvWorkers, RecordedEnvs
from collector.errors import InvadersError
from collector.objects import kind_of_features
from collector.schema import make_header
from collector.scripted import make_policy
from collector.settings import MISSING, Settings, option
from models.common import Progress
from models.policy import BUILDERS, Policy, batched_probabilities, sample_actions


class RolloutInterrupted(KeyboardInterrupt):
    """Ctrl-C in a rollout that keeps its finished episodes: ``paths`` holds them."""

    def __init__(self, paths: list[Path], episodes: int):
        super().__init__()
        self.paths, self.episodes = paths, episodes


class ScriptedAgent:
    """A scripted player (thesis 3.2, 3.3) behind the rollout loop: one automaton per env,
    acting on that env's RAM once per agent step, as ``invaders scripted`` does.

    ``make`` builds the automaton (default: :func:`collector.scripted.make_policy` of
    ``policy_name`` and ``epsilon``); ``name`` names the rollout; ``env_config`` is the game it
    plays (None: the default one, thesis B.1)."""

    def __init__(
        self,
        policy_name: str,
        epsilon: float = 0.0,
        *,
        make=None,
        name: str | None = None,
        env_config: EnvConfig | None = None,
    ):
        self._make = make or (lambda: make_policy(policy_name, epsilon))
        self._make()  # an unknown name or epsilon fails here, clearly
        self.name = name or f"scripted_{policy_name}"
        self.env_config = env_config
        self._players: dict[int, object] = {}

    def begin(self, env_index: int) -> None:
        player = self._make()
        player.reset()
        self._players[env_index] = player

    def act(self, env_index: int, ram: np.ndarray, lives: int, rng: np.random.Generator) -> int:
        return self._players[env_index].act(ram, lives, rng)


@dataclass(frozen=True)
class ScriptedSpec:
    """A scripted player (``move_to_shield``, ``shield_shoot`` or ``random``) with its epsilon,
    as a policy spec (:func:`models.policy.build`). ``label``: the row's name (default
    ``scripted_<policy>``); ``env``: the game it plays (None: the default one)."""

    policy: str
    epsilon: float = 0.0
    label: str | None = None
    env: EnvConfig | None = None
    checkpoints = ()

    def __post_init__(self) -> None:
        make_policy(self.policy, self.epsilon)  # an unknown name or epsilon fails here, clearly

    @property
    def name(self) -> str:
        return self.label or f"scripted_{self.policy}"


@dataclass(frozen=True)
class CohortSpec:
    """A participant of the synthetic cohort (:data:`collector.cohort.COHORT`) playing its own
    scripted style (its :class:`collector.scripted.StyledPlayer` with its slips, as
    ``invaders cohort`` records it): the generating policy of that player's recordings, as a
    policy spec. ``env``: the game it plays (None: the default one)."""

    player: str
    env: EnvConfig | None = None
    checkpoints = ()

    def __post_init__(self) -> None:
        cohort_participant(self.player)  # an unknown participant fails here, clearly

    @property
    def name(self) -> str:
        return f"cohort:{self.player}"


def cohort_participant(player: str):
    """The cohort's participant ``player`` (``P01`` .. ``P12``), or one clear sentence."""
    from collector.cohort import COHORT

    found = next((p for p in COHORT if p.player == player), None)
    if found is None:
        raise InvadersError(
            f"cohort:{player}: the synthetic cohort has no participant {player!r}; choose one "
            f"of {', '.join(p.player for p in COHORT)}"
        )
    return found


def _cohort_agent(spec: CohortSpec) -> ScriptedAgent:
    from collector.scripted import EpsilonNoise, StyledPlayer

    style = cohort_participant(spec.player).style
    return ScriptedAgent(
        "styled",
        make=lambda: EpsilonNoise(StyledPlayer(style), style.epsilon),
        name=spec.name,
        env_config=spec.env,
    )


BUILDERS[ScriptedSpec] = lambda spec, device, cache: ScriptedAgent(
    spec.policy, spec.epsilon, name=spec.name, env_config=spec.env
)
BUILDERS[CohortSpec] = lambda spec, device, cache: _cohort_agent(spec)


@dataclass(frozen=True)
class RolloutOptions(Settings):
    """How a rollout is played and saved (the keyword arguments of :func:`rollout`), checked
    once here for every way of playing it (this process, env workers, Ray tasks).

    ``config``: the environment (None: the one the policy was trained in; a scripted player's
    is the default one, thesis B.1). ``name``: of the source and files (None: the policy's).
    ``first_episode``: play the chunk of episodes ``first_episode ..`` of the rollout."""

    episodes: int = option(MISSING, "episodes to play", minimum=1)
    num_envs: int = option(8, "envs played at once", minimum=1, flag="--envs")
    seed: int = option(0, "seed of episode 0", minimum=0)
    config: EnvConfig | None = option(None, "the environment", flag=False)
    name: str | None = option(None, "the source's and files' name", flag=False)
    store_frames: bool = option(False, "store RGB frames", flag=False)
    overwrite: bool = option(False, "replace existing files", flag=False)
    progress: bool = option(True, "show progress", flag=False)
    first_episode: int | None = option(
        None, "the chunk's first episode", minimum=0, flag=False, named="the first episode"
    )
    #: the options hybrid rows played together must share
    SHARED = ("num_envs", "seed", "config", "store_frames", "overwrite", "progress")

    def shared(self) -> tuple:
        return tuple(getattr(self, k) for k in self.SHARED)


def safe_name(name: str) -> str:
    """``name`` as a player name (:data:`collector.text.PLAYER_NAME`): ASCII letters, digits,
    ``_ . -``, at most 40 characters; a longer one keeps its start and a digest of the rest, so
    two long names stay apart."""
    name = re.sub(r"[^A-Za-z0-9_.\-]+", "_", name).strip("_.-") or "agent"
    if len(name) > 40:
        digest = hashlib.sha1(name.encode()).hexdigest()[:8]
        name = f"{name[:31]}-{digest}"
    return name


def rollout_file(out: Path, name: str, env: int, first_episode: int | None = None) -> Path:
    """The file of env ``env`` of a rollout (``first_episode``: that of a chunk of episodes)."""
    chunk = "" if first_episode is None else f"-ep{first_episode:05d}"
    return out / f"{name}{chunk}-env{env:02d}.h5"


def episode_rng(seed: int, k: int) -> np.random.Generator:
    """The action stream of episode ``k`` of a rollout with ``seed``."""
    return np.random.default_rng([int(seed), int(k)])


@dataclass
class RolloutRow:
    """One row of :func:`rollout_rows`: ``policy`` plays episodes ``first_episode ..
    first_episode + episodes - 1`` into ``out`` under ``name`` (``chunk``: name its files as a
    chunk, see :func:`rollout_file`)."""

    policy: Policy | ScriptedAgent
    out: Path
    name: str
    episodes: int
    first_episode: int = 0
    chunk: bool = False
    #: what to take of each episode while it is played (an evaluation's row), or None
    measures: RowMeasures | None = None


# -- what an evaluated row takes while it is played -----------------------------------------------
@dataclass(frozen=True)
class MeasureSpec:
    """What an evaluation needs of a row's episodes, asked of the rollout that plays them (so
    nothing is re-simulated afterwards): eq. 4.4's ``r(s, a)`` of the ``discriminator``
    checkpoint at every step (None: not asked), and the clip features of clips of each length
    in ``clip_steps`` (the c2st's; empty: none). Sent to Ray tasks as it is."""

    discriminator: Any = None  # models.policy.CheckpointRef
    clip_steps: tuple[int, ...] = ()

    @property
    def checkpoints(self) -> tuple:
        return (self.discriminator,) if self.discriminator is not None else ()


@dataclass
class PlayedEpisode:
    """What a row's evaluation takes of one episode while it is played: its index ``k`` in the
    rollout, its recording file's name and its index there (readers of the folder meet the
    episodes by file, then index), eq. 4.4's ``r(s, a)`` of each step (float64 ``(T,)``) and its
    clips' inputs (:class:`models.clips.PlayedClips`); each None where not asked for, or where
    the row's observations are not what it needs (an objects policy's: no frames)."""

    k: int
    file: str
    index: int
    rewards: np.ndarray | None
    clips: Any = None  # models.clips.PlayedClips


class RowMeasures:
    """Takes a row's :class:`PlayedEpisode` s while :func:`rollout_rows` plays it:
    ``discriminator`` (a loaded :class:`models.networks.Discriminator`, or None) scores each
    step, and clips of ``clip_steps`` are cut as in :func:`models.clips.clip_features`. The
    discriminator a hybrid row plays with gives its ``r(s, .)`` for free: the same network
    object (one build cache) at temperature 1 is not run again."""

    def __init__(self, discriminator=None, clip_steps: tuple[int, ...] = ()):
        self.discriminator = discriminator
        self.clip_steps = tuple(clip_steps)
        self.episodes: list[PlayedEpisode] = []
        self._open: dict[int, tuple[PlayedEpisode, list, Any]] = {}  # env -> taking

    def begin(self, env: int, k: int, file: str, index: int) -> None:
        from models.clips import ClipRecorder

        recorder = ClipRecorder(self.clip_steps) if self.clip_steps else None
        self._open[env] = (PlayedEpisode(k, file, index, None), [], recorder)

    def take(self, env: int, obs: np.ndarray, action: int, reward: float | None) -> None:
        """One step of ``env``: the observation the action was chosen on, and its ``r(s, a)``
        (None: not scored)."""
        _, rewards, recorder = self._open[env]
        rewards.append(reward)
        if recorder is not None and obs.ndim == 3:  # pixels; an objects view has no frame
            recorder.step(obs[-1], action)

    def end(self, env: int) -> None:
        episode, rewards, recorder = self._open.pop(env)
        if self.discriminator is not None and None not in rewards:
            episode.rewards = np.array(rewards, dtype=np.float64)
        if recorder is not None and len(recorder.actions) == len(rewards):
            episode.clips = recorder.finish()
        self.episodes.append(episode)

    def reuses(self, policy) -> bool:
        """Whether ``policy``'s own pass gives this row's ``r(s, .)`` (see the class)."""
        return (
            self.discriminator is not None
            and getattr(policy, "discriminator", None) is self.discriminator
            and getattr(policy, "temperature", None) == 1.0
        )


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
    first_episode: int | None = None,
    measures: RowMeasures | None = None,
) -> list[Path]:
    """Play ``episodes`` episodes with ``policy``; returns the recording files written.

    ``config`` defaults to the environment the policy was trained in (a scripted player's: the
    default one). ``first_episode`` plays the chunk of episodes ``first_episode ..`` of the
    rollout with ``seed`` (the same episodes as in the whole rollout), named as a chunk.

    ``workers`` steps the envs in those processes (one batched policy call per step either
    way). Failed, it leaves no files behind; so does Ctrl-C, unless
    ``keep_finished_on_interrupt``: then the finished episodes are kept and
    :class:`RolloutInterrupted` says where. ``measures`` takes what an evaluation needs of
    each episode while it is played (:class:`RowMeasures`).
    """
    config = config or getattr(policy, "env_config", None) or EnvConfig()
    row = RolloutRow(
        policy,
        Path(out_dir),
        name or policy.name,
        episodes,
        first_episode or 0,
        first_episode is not None,
        measures,
    )
    options = dict(store_frames=store_frames, overwrite=overwrite, progress=progress)
    options.update(workers=workers, keep_finished_on_interrupt=keep_finished_on_interrupt)
    return rollout_rows([row], num_envs=num_envs, seed=seed, config=config, **options)[0]


def rollout_rows(
    rows: list[RolloutRow],
    *,
    num_envs: int = 8,
    seed: int = 0,
    config: EnvConfig,
    store_frames: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    workers: EnvWorkers | None = None,
    keep_finished_on_interrupt: bool = False,
) -> list[list[Path]]:
    """Play every row's episodes at once, each row with its own ``num_envs`` envs (at most its
    episodes) in ``config``; returns each row's files. Every env steps in lockstep and ONE
    :func:`models.policy.batched_probabilities` call per step acts for all rows, so hybrids
    that share their networks (a lambda sweep) pay one forward pass of each network.

    The files of each row are those :func:`rollout` would write for it alone, episode for
    episode (see the module docstring). Failure and Ctrl-C: as :func:`rollout`, for all rows.
    """
    names = [safe_name(row.name) for row in rows]
    paths, headers, row_of = [], [], []
    for r, (row, name) in enumerate(zip(rows, names, strict=True)):
        header = make_header(config, f"agent:{name}", name)
        header["rollout_seed"] = int(seed)
        first = row.first_episode if row.chunk else None
        for i in range(max(1, min(num_envs, row.episodes))):
            paths.append(rollout_file(row.out, name, i, first))
            headers.append(header)
            row_of.append(r)
    # each row's envs show its policy what it reads (issue 32: pixels or objects; a scripted
    # player reads the RAM): a pixels checkpoint never plays an objects env, nor the reverse
    seen = [getattr(rows[r].policy, "observation", "pixels") for r in row_of]
    options = {"store_frames": store_frames, "overwrite": overwrite, "observation": seen}
    if workers is not None and workers.size > 1:
        envs = workers.open(config, paths, headers, **options)
    else:
        envs = RecordedEnvs(config, paths, headers, **options)
    total = sum(row.episodes for row in rows)
    finished = 0
    try:
        next_k = [row.first_episode for row in rows]  # the next episode each row starts
        rngs: dict[int, np.random.Generator] = {}  # env -> the action stream of its episode
        in_file = [0] * len(paths)  # episodes each env's file holds so far

        def start(g: int, seeds: dict[int, int]) -> None:
            r = row_of[g]
            k = next_k[r]
            next_k[r] += 1
            rngs[g] = episode_rng(seed, k)
            seeds[g] = seed + k
            if isinstance(rows[r].policy, ScriptedAgent):
                rows[r].policy.begin(g)
            if rows[r].measures is not None:
                rows[r].measures.begin(g, k, paths[g].name, in_file[g])
            in_file[g] += 1

        seeds: dict[int, int] = {}
        for g in range(len(paths)):
            start(g, seeds)
        state = envs.reset(seeds)
        bar = Progress(total, unit="episodes") if progress else None
        steps = 0  # agent steps played, so the line moves while the first episodes run
        while finished < total:
            actions, hybrid_rewards = _act(rows, row_of, state, rngs)
            _take_measures(rows, row_of, state, actions, hybrid_rewards)
            state = envs.step(actions)
            steps += len(actions)
            seeds = {}
            for g in sorted(actions):
                if state[g].done:
                    finished += 1
                    del state[g]
                    r = row_of[g]
                    if rows[r].measures is not None:
                        rows[r].measures.end(g)
                    if next_k[r] < rows[r].first_episode + rows[r].episodes:
                        start(g, seeds)
            if seeds:
                state.update(envs.reset(seeds))
            if bar:
                bar.update(finished, **{"agent steps": steps})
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
    return [[p for p, r in zip(paths, row_of, strict=True) if r == i] for i in range(len(rows))]


def _act(rows: list[RolloutRow], row_of: list[int], state: dict, rngs: dict) -> tuple[dict, dict]:
    """Every live env's next action, each drawn from its episode's own stream; and, for the
    hybrid rows that take eq. 4.4 from their own pass (:meth:`RowMeasures.reuses`), row ->
    ``r(s, .)`` of its live envs in env order."""
    live = {}  # row -> its live envs, in env order
    for g in sorted(state):
        live.setdefault(row_of[g], []).append(g)
    actions = {}
    networked = []
    for r, envs in live.items():
        policy = rows[r].policy
        if isinstance(policy, ScriptedAgent):
            for g in envs:
                actions[g] = int(policy.act(g, state[g].ram, state[g].lives, rngs[g]))
        else:
            networked.append(r)
    reused = {}
    if networked:
        obs = [np.stack([state[g].obs for g in live[r]]) for r in networked]
        rewards: list = [None] * len(networked)
        probs = batched_probabilities([rows[r].policy for r in networked], obs, rewards)
        for r, p, reward in zip(networked, probs, rewards, strict=True):
            u = np.array([rngs[g].random() for g in live[r]])
            for g, a in zip(live[r], sample_actions(p, u), strict=True):
                actions[g] = int(a)
            measures = rows[r].measures
            if reward is not None and measures is not None and measures.reuses(rows[r].policy):
                reused[r] = reward
    return actions, reused


def _take_measures(rows, row_of, state: dict, actions: dict, reused: dict) -> None:
    """Each measured row's step: eq. 4.4's ``r(s, a)`` (from the hybrid's own pass where it
    played with the row's discriminator, else one pass of that discriminator over the live envs
    of every row that scores with it) and the clip inputs, on the observations just acted on."""
    live: dict[int, list[int]] = {}
    for g in sorted(actions):
        if rows[row_of[g]].measures is not None:
            live.setdefault(row_of[g], []).append(g)
    if not live:
        return
    reward: dict[int, float | None] = {}
    scored: dict[int, list[int]] = {}  # id(discriminator) -> envs it scores this step
    networks = {}
    for r, envs in live.items():
        measures = rows[r].measures
        if r in reused:
            a = [actions[g] for g in envs]
            reward.update(zip(envs, reused[r][np.arange(len(envs)), a].tolist(), strict=True))
        elif measures.discriminator is not None:
            disc = measures.discriminator
            wanted = getattr(disc, "observation", "pixels")
            for g in envs:
                if _observation_kind(state[g].obs) == wanted:
                    scored.setdefault(id(disc), []).append(g)
                    networks[id(disc)] = disc
    for key, envs in scored.items():
        values = _discriminator_rewards(
            networks[key], np.stack([state[g].obs for g in envs]), [actions[g] for g in envs]
        )
        reward.update(zip(envs, values.tolist(), strict=True))
    for r, envs in live.items():
        for g in envs:
            rows[r].measures.take(g, state[g].obs, actions[g], reward.get(g))


def _observation_kind(obs: np.ndarray) -> str:
    return "pixels" if obs.ndim == 3 else kind_of_features(obs.shape[-1])


def _discriminator_rewards(disc, obs: np.ndarray, actions: list[int]) -> np.ndarray:
    """Eq. 4.4's ``r(s, a) = -ln(1 - D(s, a))`` of a batch, float64, as the evaluation of a
    recording computes it (:func:`analysis.evaluate.disc_reward_fn`)."""
    import torch

    from models.networks import discriminator_reward

    device = next(disc.parameters()).device
    with torch.inference_mode():
        t = torch.from_numpy(obs).to(device)
        a = torch.as_tensor(actions, dtype=torch.int64, device=device)
        return discriminator_reward(disc(t, a)).double().cpu().numpy()


def rollout_episode_order(seeds: list[int], what: str = "the rollout") -> list[int]:
    """The positions of a rollout's episodes sorted by episode index ``k`` (game seed
    ``rollout_seed + k``, so: by game seed); two episodes with one seed are refused."""
    if len(set(seeds)) != len(seeds):
        raise InvadersError(f"{what} holds two episodes with one game seed; it is not one rollout")
    return sorted(range(len(seeds)), key=lambda i: seeds[i])
