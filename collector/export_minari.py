"""Export recordings as a Minari dataset (Minari 0.5 on-disk format, raw lossless observations).

``<root>/<namespace>/<name>-vN/data/{metadata.json, main_data.hdf5}``, one ``episode_<i>`` per
recorded episode, written through ``minari.create_dataset_from_buffers`` with
``jpeg_encoding=False`` (Minari JPEG-encodes uint8 images otherwise, which blurs pixel art).

Two views (``observations``):

* ``agent``: the agent's MDP, uint8 ``(4, 84, 84)`` observations (``T + 1`` of them for ``T``
  agent steps, from :meth:`collector.recording.Episode.agent_observations`), 6 actions,
  the thesis B.1 shaped reward or the game's raw reward summed over each step.
* ``rgb``: one step per emulator frame, uint8 ``(210, 160, 3)`` screens (the reset screen, then
  the screen after each frame), the action applied on each frame, its reward.

An episode ends ``terminated`` if the game was over, ``truncated`` otherwise. ``seed`` is the
recording's seed. ``recover_environment()`` builds the matching project env through
:func:`make_minari_env`, registered as ``invaders/SpaceInvadersAgent-v0`` and
``invaders/SpaceInvadersFrames-v0``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import re
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from collector.env import EnvConfig, ShapedReward, make_agent_env, make_env, shaped_rewards
from collector.errors import InvadersError
from collector.recording import Episode, Recording, find_recordings
from collector.writer import missing_folders, pid_alive

ENV_IDS = {"agent": "invaders/SpaceInvadersAgent-v0", "rgb": "invaders/SpaceInvadersFrames-v0"}
_DATASET_ID = re.compile(r"[A-Za-z0-9_.\-]+/[A-Za-z0-9_.\-]+-v\d+")  # matched in full
INSTALL_HINT = (
    "export minari needs the minari package, which the default install leaves out: install "
    "the minari extra with pip install -e \".[minari]\" (or pip install 'minari>=0.5.4')"
)
#: Free space kept beyond an episode's bytes before it is handed to Minari (HDF5 metadata and
#: the last partial chunk of each of its datasets; h5py's chunks are at most 1 MiB).
_SPACE_MARGIN_BYTES = 8 << 20
_EXPORT_TMP = ".invaders-export-"


class _RawReward(gym.Wrapper):
    """The game's own reward instead of the shaped one (ShapedReward keeps it in the info)."""

    def step(self, action):
        obs, _shaped, terminated, truncated, info = self.env.step(action)
        return obs, info["raw_reward"], terminated, truncated, info


def make_minari_env(env_config: str, observations: str = "agent", reward: str = "shaped"):
    """The env a dataset was exported from (the entry point ``recover_environment`` calls).

    Args:
        env_config: :meth:`collector.env.EnvConfig.to_json` of the recordings.
        observations: ``agent`` (the agent's MDP) or ``rgb`` (one emulator frame per step).
        reward: ``shaped`` (thesis B.1) or ``raw`` (the game's).
    """
    config = EnvConfig.from_json(env_config)
    if observations not in ENV_IDS or reward not in ("shaped", "raw"):
        raise InvadersError(f"unknown view {observations!r} / reward {reward!r}")
    env = (
        make_agent_env(config)
        if observations == "agent"
        else ShapedReward(make_env(config), config)
    )
    return _RawReward(env) if reward == "raw" else env


for _view, _id in ENV_IDS.items():
    if _id not in gym.registry:
        gym.register(_id, entry_point="collector.export_minari:make_minari_env")


def _agent_episode(ep: Episode, reward: str) -> dict[str, Any]:
    view = ep.agent_view()
    obs = np.stack(list(ep.agent_observations(final=True)))
    t = len(obs) - 1
    if t != len(view.actions):
        raise InvadersError(
            f"{ep.recording.path} episode {ep.name}: {t} agent steps re-simulated, "
            f"{len(view.actions)} recorded"
        )
    rewards = view.rewards if reward == "shaped" else view.raw_rewards.astype(np.float64)
    return {"observations": obs, "actions": view.actions.astype(np.int64), "rewards": rewards}


def _rgb_episode(ep: Episode, reward: str) -> dict[str, Any]:
    frames = np.concatenate([ep.reset_frame()[None], ep.frames[:]])
    raw = ep.rewards.astype(np.int64)
    if reward == "raw":
        rewards = raw.astype(np.float64)
    else:
        lives = ep.lives
        lost = (
            np.zeros(len(raw))
            if lives is None
            else -np.diff(np.concatenate([[ep.reset_lives], lives.astype(np.int64)]))
        )
        rewards = shaped_rewards(raw, lost, ep.recording.env_config)
    return {"observations": frames, "actions": ep.actions.astype(np.int64), "rewards": rewards}


def _buffers(files: list[Path], observations: str, reward: str, progress) -> Iterator[Any]:
    from minari.data_collector import EpisodeBuffer

    index = 0
    for f in files:
        with Recording(f) as rec:
            for ep in rec:
                if ep.length == 0:
                    continue
                if observations == "rgb" and not ep.has_frames:
                    raise InvadersError(
                        f"{f} has no frames; 'invaders replay {f} --write-frames OUT' adds them"
                    )
                data = (_agent_episode if observations == "agent" else _rgb_episode)(ep, reward)
                steps = len(data["actions"])
                done = np.zeros(steps, dtype=bool)
                terminations, truncations = done.copy(), done.copy()
                (terminations if ep.terminated else truncations)[-1] = True
                progress(f"{f} episode {ep.name}: {steps} steps")
                yield EpisodeBuffer(
                    id=index,
                    seed=int(ep.seed),
                    observations=data["observations"],
                    actions=data["actions"],
                    rewards=np.asarray(data["rewards"], dtype=np.float64).tolist(),
                    terminations=terminations.tolist(),
                    truncations=truncations.tolist(),
                )
                index += 1


@contextlib.contextmanager
def _datasets_root(root: Path):
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _buffer_bytes(buf) -> int:
    """What an episode buffer takes as Minari stores it (uncompressed arrays)."""
    arrays = (buf.observations, buf.actions, buf.rewards, buf.terminations, buf.truncations)
    return sum(np.asarray(a).nbytes for a in arrays)


def _check_space(folder: Path, buf, final: Path) -> None:
    """Refuse, before Minari's HDF5 writes begin, an episode the disk has no room for: HDF5
    failing half-way through a write (a full disk) can end the process with SIGSEGV when its
    objects are freed, so the room is checked first, as plain file writes are not."""
    need = _buffer_bytes(buf) + _SPACE_MARGIN_BYTES
    st = os.statvfs(folder)
    free = st.f_bavail * st.f_frsize
    if free < need:
        raise InvadersError(
            f"cannot write the Minari dataset {final}: the disk has {free / 1e6:.1f} MB free "
            f"and episode {buf.id} needs about {need / 1e6:.1f} MB"
        )


def _remove_empty(folders: list[Path]) -> None:
    for folder in folders:
        with contextlib.suppress(OSError):
            folder.rmdir()  # only if empty


def _remove_orphan_exports(root: Path) -> None:
    """Remove the temporary folders of exports killed mid-way (their process is gone)."""
    for tmp in root.glob(f"{_EXPORT_TMP}*"):
        pid = tmp.name.removeprefix(_EXPORT_TMP)
        orphan = pid.isdigit() and int(pid) != os.getpid() and not pid_alive(int(pid))
        if orphan and tmp.is_dir() and not tmp.is_symlink():
            shutil.rmtree(tmp, ignore_errors=True)


def default_root() -> Path:
    """Minari's local datasets folder: ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``."""
    env = os.environ.get("MINARI_DATASETS_PATH")
    return Path(env) if env else Path.home() / ".minari" / "datasets"


def export_minari(
    recordings: str | os.PathLike,
    dataset_id: str,
    *,
    observations: str = "agent",
    reward: str = "shaped",
    root: str | os.PathLike | None = None,
    progress=print,
) -> Path:
    """Write the recordings at ``recordings`` (a file or folder) as Minari dataset ``dataset_id``.

    Built in a temporary folder under ``root`` and moved into place once complete, so a failed
    export leaves nothing. Returns the dataset's folder ``root/<namespace>/<name>-vN``.
    """
    if not isinstance(dataset_id, str) or not _DATASET_ID.fullmatch(dataset_id):
        raise InvadersError(f"--dataset-id {dataset_id!r:.80} must look like NAMESPACE/NAME-vN")
    try:
        import minari
    except ImportError:
        raise InvadersError(INSTALL_HINT) from None
    if observations not in ENV_IDS:
        raise InvadersError(f"--observations must be agent or rgb, not {observations!r}")
    if reward not in ("shaped", "raw"):
        raise InvadersError(f"--reward must be shaped or raw, not {reward!r}")
    root = Path(root) if root is not None else default_root()
    final = root / dataset_id
    if final.exists():
        raise InvadersError(f"the Minari dataset {final} already exists; choose another version")
    files, _journals = find_recordings(recordings)
    if not files:
        raise InvadersError(f"{recordings} holds no finished recordings")
    configs = set()
    sources = set()
    for f in files:
        with Recording(f) as rec:
            configs.add(rec.metadata["env_config"])
            sources.add(rec.source)
            rec.check_rom()
    if len(configs) != 1:
        raise InvadersError(f"{recordings} mixes recordings of different env configs")
    env_config = configs.pop()
    spec = dataclasses.replace(
        gym.spec(ENV_IDS[observations]),
        kwargs={"env_config": env_config, "observations": observations, "reward": reward},
    )
    made = missing_folders(final.parent)  # removed again if the export fails
    try:
        root.mkdir(parents=True, exist_ok=True)
        _remove_orphan_exports(root)
        tmp = Path(root) / f"{_EXPORT_TMP}{os.getpid()}"
        tmp.mkdir()
    except OSError as exc:
        _remove_empty(made)
        raise InvadersError(f"cannot write under {root}: {exc.strerror}") from None
    done = False
    try:
        with _datasets_root(tmp):
            buffers = _buffers(files, observations, reward, progress)
            first = next(buffers, None)
            if first is None:
                raise InvadersError(f"{recordings} holds no episodes with frames to export")
            _check_space(tmp, first, final)
            dataset = minari.create_dataset_from_buffers(
                dataset_id,
                [first],
                env=spec,
                algorithm_name=", ".join(sorted(sources)),
                author="invaders-lab",
                description=(
                    f"Space Invaders episodes exported by invaders-lab from {len(files)} "
                    f"recordings ({', '.join(sorted(sources))}); observations: {observations}, "
                    f"reward: {reward}."
                ),
                requirements=["ale-py>=0.10", "gymnasium>=1.0"],
                jpeg_encoding=False,
            )
            for buf in buffers:
                _check_space(tmp, buf, final)
                dataset.update_dataset_from_buffer([buf])
        final.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp / dataset_id, final)
        ns_meta = tmp / dataset_id.split("/")[0] / "namespace_metadata.json"
        if ns_meta.exists() and not (final.parent / ns_meta.name).exists():
            shutil.copy(ns_meta, final.parent / ns_meta.name)
        done = True
    except (OSError, ValueError) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else _first_line(exc)
        raise InvadersError(f"cannot write the Minari dataset {final}: {why}") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        if not done:
            _remove_empty(made)
    return final
