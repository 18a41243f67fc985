"""Agent-step samples from recordings, for behavioural cloning, GAIL and the discriminator.

A recording is turned into the agent's view by re-simulating it through the project's agent
environment (:meth:`collector.recording.Episode.agent_observations`), or, for imported and
frames-only episodes, by running its stored frames through that environment's own wrappers
(:mod:`collector.frames_view`); never by a second copy of the preprocessing. Each episode's
observations are kept as their newest 84x84 frame only (a 4-frame stack repeats each frame 4
times) in a ``.npy`` cache that is memory-mapped, so a dataset streams from disk instead of
holding every frame in memory. Stacks are rebuilt on access exactly as
``FrameStackObservation(padding_type="zero")`` builds them; a test checks byte equality with
the environment's own observations.
"""

from __future__ import annotations

import copy
import hashlib
import sys
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from collector.env import EnvConfig, check_observation, observation_shape
from collector.errors import InvadersError
from collector.objects import HISTORY as OBJECT_HISTORY
from collector.objects import episode_step_features, is_objects, require_ram
from collector.outputs import atomic_write
from collector.recording import Recording, find_recordings
from collector.text import plural
from models import cache
from models.common import Progress, file_sha256

CACHE_VERSION = 1


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/invaders-lab/agent-steps`` (``invaders cache`` shows and clears it)."""
    return cache.kind_folder(cache.AGENT_STEPS)


@dataclass
class EpisodeSteps:
    """One episode at the agent's timescale (``T`` steps)."""

    path: Path
    index: int
    seed: int
    #: uint8 (T, 84, 84): the newest frame of each observation (memory-mapped); objects:
    #: float32 (T, F), each step's own object vector (collector.objects)
    newest: np.ndarray
    actions: np.ndarray  # int64 (T,)
    rewards: np.ndarray  # float32 (T,): shaped reward of each step
    dones: np.ndarray  # bool (T,): True on the last step of a game that ended (game over)
    stack: int

    def __len__(self) -> int:
        return len(self.actions)

    def observations(self, steps: np.ndarray) -> np.ndarray:
        """Stacked observations before the given steps: uint8 ``(len(steps), stack, 84, 84)``."""
        steps = np.asarray(steps, dtype=np.int64)
        out = np.zeros((len(steps), self.stack, *self.newest.shape[1:]), dtype=self.newest.dtype)
        for j, k in enumerate(steps):
            lo = max(0, k - self.stack + 1)
            out[j, self.stack - (k - lo + 1) :] = self.newest[lo : k + 1]
        return out


class Split:
    """A set of episodes with uniform sampling over all their steps."""

    def __init__(self, episodes: list[EpisodeSteps]):
        self.episodes = episodes
        self.lengths = np.array([len(e) for e in episodes], dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def _locate(self, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ep = np.searchsorted(self.offsets, flat, side="right") - 1
        return ep, flat - self.offsets[ep]

    def get(self, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(observations uint8 (B, 4, 84, 84), actions int64 (B,))`` for flat step indices."""
        flat = np.asarray(flat, dtype=np.int64)
        ep, step = self._locate(flat)
        obs = np.empty((len(flat), *self.obs_shape), dtype=self.episodes[0].newest.dtype)
        actions = np.empty(len(flat), dtype=np.int64)
        for e in np.unique(ep):
            sel = np.flatnonzero(ep == e)
            obs[sel] = self.episodes[e].observations(step[sel])
            actions[sel] = self.episodes[e].actions[step[sel]]
        return obs, actions

    def sample(self, batch: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """A uniformly random batch of ``(observation, action)`` pairs."""
        if len(self) == 0:
            raise InvadersError("this split of the data holds no steps")
        return self.get(rng.integers(0, len(self), size=batch))

    def batches(self, batch: int):
        """Every step once, in order (for evaluation)."""
        for start in range(0, len(self), batch):
            yield self.get(np.arange(start, min(start + batch, len(self))))

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        e = self.episodes[0]
        return (e.stack, *e.newest.shape[1:])


class RecordingDataset:
    """Agent-step samples from recordings, split into train and validation by episode.

    Args:
        paths: recording files and/or folders of them.
        players: keep only these players (``None``: all).
        exclude_players: leave these players out (held-out players that the run must never
            see; recorded in :meth:`describe`). A player may not be in both lists, each one
            must be in the recordings, and at least one player must be left.
        sources: keep only sources equal to, or starting with ``<s>:``, one of these
            (e.g. ``["human"]`` or ``["scripted"]``).
        val_fraction: share of episodes held out for validation (at least one when there are
            two or more episodes).
        split_seed: seed of the episode shuffle that makes the split.
        split_by_player: hold out ``val_fraction`` of each player's episodes (at least one of
            each player with two or more), each player's drawn by a shuffle seeded by
            ``split_seed`` and the player's name only: so a run on one player and a run on all
            hold out the same episodes of that player (see :func:`held_out_by_player`).
        exclude_flag: the flag that gave ``exclude_players``, as errors name it.
    """

    def __init__(
        self,
        paths: str | Path | list[str | Path],
        *,
        players: list[str] | None = None,
        exclude_players: list[str] | None = None,
        sources: list[str] | None = None,
        val_fraction: float = 0.1,
        split_seed: int = 0,
        split_by_player: bool = False,
        cache_dir: Path | None = None,
        progress: bool = False,
        exclude_flag: str = "--exclude-player",
        observation: str = "pixels",
    ):
        check_observation(observation)
        #: the view it holds: "pixels" (the agent view), "objects" or "objects-action"
        #: (collector.objects)
        self.observation = observation
        self._views: dict[str, RecordingDataset] = {observation: self}
        if not 0.0 <= val_fraction < 1.0:
            raise InvadersError(f"the validation fraction must be in [0, 1), not {val_fraction}")
        paths = [paths] if isinstance(paths, str | Path) else list(paths)
        if not paths:
            raise InvadersError("no recordings were given (--data)")
        excluded = sorted(set(exclude_players or ()))
        both = sorted(set(players or ()) & set(excluded))
        if both:
            raise InvadersError(
                f"--player and {exclude_flag} both name {', '.join(both)}; a player is either "
                "kept or left out"
            )
        self.exclude_players = excluded
        files: list[Path] = []
        for p in paths:
            found, _journals = find_recordings(p)
            files.extend(found)
        self.cache_dir = Path(cache_dir) if cache_dir else default_cache_dir()
        self.files: list[dict[str, object]] = []
        self.env_config: EnvConfig | None = None
        selected: list[tuple[Path, int, str]] = []
        player_of: list[str] = []
        left_out: set[str] = set()  # excluded players met among the matching recordings
        for f in files:
            with Recording(f) as rec:
                if players and rec.player not in players:
                    continue
                if sources and not any(
                    rec.source == s or rec.source.startswith(f"{s}:") for s in sources
                ):
                    continue
                if rec.player in excluded:
                    left_out.add(rec.player)
                    continue
                if self.env_config is None:
                    self.env_config = rec.env_config
                elif rec.env_config != self.env_config:
                    raise InvadersError(
                        f"{f} was recorded with another environment config than "
                        f"{self.files[0]['path']}; train on recordings of one config"
                    )
                rec.check_rom()
                digest = file_sha256(f)
                eps = [ep.index for ep in rec if ep.agent_steps > 0]
                if is_objects(observation):
                    for i in eps:  # refused before any view is built
                        require_ram(rec.episode(i))
                self.files.append(
                    {
                        "path": str(f),
                        "sha256": digest,
                        "player": rec.player,
                        "source": rec.source,
                        "episodes": eps,
                    }
                )
                selected.extend((f, i, digest) for i in eps)
                player_of.extend(rec.player for _ in eps)
        where = ", ".join(map(str, paths))
        # A misspelt held-out player would otherwise leave the run trained on that player.
        unknown = [p for p in excluded if p not in left_out]
        if unknown:
            raise InvadersError(
                f"{exclude_flag} {' '.join(unknown)}: no matching recording in {where} is of "
                f"{'that player' if len(unknown) == 1 else 'those players'}"
            )
        if not selected and left_out:
            raise InvadersError(
                f"{exclude_flag} leaves out every player of the matching recordings in {where}"
            )
        if not selected:
            raise InvadersError(f"no recorded episodes match in {where}")
        # Episodes the emulator cannot rebuild (imported, frames-only, or actions changing inside
        # an agent step) get their observations from stored frames through the same wrappers;
        # Episode.agent_observations says so in one sentence where neither is possible.
        if split_by_player:
            val_ids = held_out_by_player(player_of, val_fraction, split_seed)
        else:
            order = np.random.default_rng(split_seed).permutation(len(selected))
            val_ids = set(order[: _held_out_count(len(selected), val_fraction)].tolist())
        train_ids = [i for i in range(len(selected)) if i not in val_ids]
        self.split_by_player = split_by_player
        #: each episode's player, in the order of ``self.all.episodes``
        self.episode_players = player_of
        self.val_fraction = val_fraction
        if len(train_ids) == 0:
            raise InvadersError("every episode went to validation; lower the validation fraction")
        self._selected, self._train_ids, self._val_ids = selected, train_ids, sorted(val_ids)
        episodes = self._load_all(selected, progress)
        self.train = Split([episodes[i] for i in sorted(train_ids)])
        self.val = Split([episodes[i] for i in sorted(val_ids)])
        #: every selected episode, in file order (evaluation compares against all of the data)
        self.all = Split(episodes)
        self.split = {
            "train": [_ref(episodes[i]) for i in sorted(train_ids)],
            "val": [_ref(episodes[i]) for i in sorted(val_ids)],
        }

    @property
    def obs_shape(self) -> tuple[int, ...]:
        return observation_shape(self.env_config, self.observation)

    def viewed_as(self, observation: str) -> RecordingDataset:
        """The same files, episodes and split seen as ``observation`` (one of OBSERVATIONS):
        this dataset if it is its own view, else the other view, built (cached) once."""
        check_observation(observation)
        if observation not in self._views:
            other = copy.copy(self)
            other.observation = observation
            if is_objects(observation):
                for path, index, _digest in self._selected:
                    with Recording(path) as rec:
                        require_ram(rec.episode(index))
            episodes = other._load_all(self._selected, progress=False)
            other.train = Split([episodes[i] for i in self._train_ids])
            other.val = Split([episodes[i] for i in self._val_ids])
            other.all = Split(episodes)
            self._views[observation] = other
        return self._views[observation]

    def describe(self) -> dict[str, object]:
        """What the run was trained on: files with hashes, the players left out
        (``exclude_players``: the run never saw them), and the episode split."""
        return {
            "files": self.files,
            "exclude_players": self.exclude_players,
            "val_fraction": self.val_fraction,
            "split_by": "player" if self.split_by_player else "episode",
            "env_config": self.env_config.to_json(),
            "split": self.split,
            "train_steps": len(self.train),
            "val_steps": len(self.val),
        }

    def _cache_paths(self, digest: str, index: int) -> tuple[Path, Path]:
        """The cached newest frames and actions of one episode (see ``models.cache.WRITTEN``)."""
        cfg = self.env_config
        view = "" if self.observation == "pixels" else f"|{self.observation}"  # pixels: as before
        key = hashlib.sha256(f"{CACHE_VERSION}|{digest}|{index}|{cfg.to_json()}{view}".encode())
        stem = self.cache_dir / key.hexdigest()[:32]
        return Path(f"{stem}.frames.npy"), Path(f"{stem}.steps.npz")

    def _load_all(self, selected: list[tuple[Path, int, str]], progress: bool):
        """Every selected episode, building the agent views not yet cached; with ``progress``
        one progress line of those builds (rate, ETA) on stderr, then the cache's size."""
        missing = sum(
            not all(p.exists() for p in self._cache_paths(digest, index))
            for _, index, digest in selected
        )
        bar = None
        if progress and missing:
            print(
                f"building the agent view of {plural(missing, 'episode')} (once; cached in "
                f"{self.cache_dir})",
                file=sys.stderr,
                flush=True,
            )
            bar = Progress(missing, unit="episodes")
        built, episodes = 0, []
        try:
            for path, index, digest in selected:
                episode, made = self._load(path, index, digest)
                episodes.append(episode)
                if made and bar is not None:
                    built += 1
                    bar.update(built)
        finally:
            if bar is not None:
                bar.close()
        if bar is not None:
            size = cache.folder_usage(self.cache_dir).bytes
            print(
                f"the agent-view cache holds {cache.format_bytes(size)} in {self.cache_dir} "
                "(invaders cache clear empties it)",
                file=sys.stderr,
                flush=True,
            )
        return episodes

    def _load(self, path: Path, index: int, digest: str) -> tuple[EpisodeSteps, bool]:
        """One episode's steps, and whether its agent view was built (not read from the
        cache)."""
        cfg = self.env_config
        frames_path, meta_path = self._cache_paths(digest, index)
        with Recording(path) as rec:
            ep = rec.episode(index)
            view = ep.agent_view()
            built = not (frames_path.exists() and meta_path.exists())
            if built:
                if is_objects(self.observation):  # from the stored RAM (and actions)
                    newest = episode_step_features(ep, self.observation)
                else:
                    newest = np.stack([obs[-1] for obs in ep.agent_observations()])
                self.cache_dir.mkdir(parents=True, exist_ok=True)
                if self.cache_dir == default_cache_dir():
                    cache.mark_root()
                # frames first: a cache entry counts only once both files exist
                atomic_write(frames_path, lambda tmp: _save(tmp, np.save, newest))
                atomic_write(meta_path, lambda tmp: _save(tmp, np.savez, actions=view.actions))
            else:
                cache.touch(frames_path, meta_path)  # `invaders cache clear --older-than`
            newest = np.load(frames_path, mmap_mode="r")
            if len(newest) != len(view.actions):
                raise InvadersError(f"the cache {frames_path} does not fit {path}; delete it")
            steps = EpisodeSteps(
                path,
                index,
                ep.seed,
                newest,
                view.actions.astype(np.int64),
                view.rewards,
                view.dones,
                OBJECT_HISTORY if is_objects(self.observation) else cfg.frame_stack,
            )
            return steps, built


def _save(path: Path, save, *args, **arrays) -> None:
    """``np.save`` / ``np.savez`` into exactly ``path`` (given a name, numpy would add its own
    suffix to it)."""
    with open(path, "wb") as fh:
        save(fh, *args, **arrays)


def _held_out_count(n: int, fraction: float) -> int:
    """Episodes of ``n`` held out: ``round(fraction * n)``, at least one of two or more."""
    k = round(fraction * n)
    return max(1, k) if fraction > 0 and n >= 2 else k


def held_out_by_player(players: list[str], fraction: float, seed: int) -> set[int]:
    """Indices (into ``players``, one entry per episode in file order) of the episodes held
    out when the split is by player: of each player's ``n`` episodes, the first
    :func:`_held_out_count` of a shuffle seeded by ``seed`` and the player's name. Which of a
    player's episodes are held out depends on that player's episodes alone."""
    held: set[int] = set()
    for player in sorted(set(players)):
        mine = [i for i, p in enumerate(players) if p == player]
        rng = np.random.default_rng([seed, zlib.crc32(player.encode())])
        order = rng.permutation(len(mine))
        held.update(mine[j] for j in order[: _held_out_count(len(mine), fraction)])
    return held


def _ref(e: EpisodeSteps) -> dict[str, object]:
    return {"path": str(e.path), "episode": e.index, "steps": len(e)}
