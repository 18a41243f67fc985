"""Continuations of people's games on a Ray cluster (issue 37, docs/takeover.md,
docs/cluster.md): ``rollout --from-human --cluster``.

A takeover (:class:`TakeoverJob`) is sent as tasks of starts drawn here: checkpoints and the
source recordings as bytes (each checked against its sha256), the starts and seeds. The worker
replays the source episodes to the starts, verified, plays the continuations and sends back one
file, which is checked and kept in a parts folder; all parts are merged into the one file the
local run (:func:`analysis.takeover.takeover`) writes, and a run cut short resumes from its
parts. The connection, the tasks' retries and Ctrl-C are :mod:`analysis.cluster`'s.
"""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from analysis.cluster import (
    CONTINUATIONS_PER_TASK,
    bytes_sha256,
    cancel,
    check_episodes_per_task,
    checked_name,
    connect,
    read_files,
    received_checkpoints,
    remote,
    setup_worker,
    sigint,
    task_answer,
    wait_for,
)
from collector.errors import InvadersError

#: A part of a takeover: continuations ``FIRST .. FIRST + COUNT - 1`` (``part-FIRST-COUNT.h5``).
_PART = re.compile(r"^part-(\d{5,})-(\d{5,})\.h5$")


def part_name(first: int, count: int) -> str:
    return f"part-{first:05d}-{count:05d}.h5"


def parts_folder(path: Path) -> Path:
    """Where the parts of the takeover file ``path`` wait until all are there."""
    return path.with_name(path.name.removesuffix(".h5") + ".parts")


@dataclass(frozen=True)
class TakeoverJob:
    """Continuations of ``spec``'s policy (rebuilt on a worker from its checkpoint files, as a
    rollout's) into the one file ``path``: continuation ``c`` from ``moments[c]`` (the
    :class:`collector.takeover.StartMoment` s in file, episode and frame order) with the action
    stream :func:`analysis.rollout.episode_rng` ``(seed, c)``, ``steps`` agent steps, in the
    source recordings' game ``config``, under the name ``label``: what
    :func:`analysis.takeover.takeover` plays here."""

    spec: Any
    moments: tuple
    path: Path
    config: Any
    label: str
    seed: int
    steps: int
    store_frames: bool = False
    overwrite: bool = False

    @property
    def parts(self) -> Path:
        return parts_folder(self.path)


class TakeoverInterrupted(Exception):
    """Ctrl-C during a takeover on the cluster: ``kept`` of ``total`` continuations came back
    and wait in ``parts`` for the same command to play the rest."""

    def __init__(self, parts: Path, kept: int, total: int):
        super().__init__(parts, kept, total)
        self.parts, self.kept, self.total = parts, kept, total


def _check_part(path: Path, job: TakeoverJob, first: int, count: int, shown_as: Path) -> None:
    """Refuse (one sentence) a part that does not hold continuations ``first .. first + count -
    1`` of ``job``: the same game, name, seed, steps and frames, and each episode from its
    planned start (named relative to the parts folder), with its seed, at most ``steps``
    agent steps long and with values every reader accepts."""
    from collector.recording import Recording

    planned = job.moments[first : first + count]
    with Recording(path, shown_as=shown_as) as rec:
        meta = rec.metadata
        same = (
            rec.env_config == job.config
            and (rec.source, rec.player) == (f"agent:{job.label}", job.label)
            and rec.has_frames == job.store_frames
            and meta.get("continuation_steps") == job.steps
            and meta.get("rollout_seed") == job.seed
            and len(rec) == count
        )
        for ep, m in zip(rec, planned, strict=False):
            if not same:
                break
            same = ep.start == m.start(job.parts) and ep.seed == m.seed
            same = same and 1 <= ep.agent_steps <= job.steps
            ep.check_values()
    if not same:
        raise InvadersError(
            f"{shown_as} does not hold continuations {first}-{first + count - 1} of this takeover"
        )


def plan_takeover(job: TakeoverJob, per_task: int | None) -> tuple[list, list, list]:
    """``(kept, chunks, stale)``: the parts already in ``job.parts`` (a killed run's, each
    checked, as ``(first, count)``), the ``(first, count)`` of each task still to play (the
    continuations no part holds, ``per_task`` at a time), and with ``job.overwrite`` the part
    files to remove before playing (then every continuation is played again). A part that is
    not this job's is refused in one sentence (unless ``job.overwrite``), and so is a file in
    the folder that is not a part (never removed); nothing is removed here."""
    per_task = check_episodes_per_task(per_task) or CONTINUATIONS_PER_TASK
    covered = [False] * len(job.moments)
    kept, stale = [], []
    folder = job.parts
    if folder.is_symlink() or (folder.exists() and not folder.is_dir()):
        raise InvadersError(f"{folder} exists and is not a folder; not using it")
    names = sorted(p.name for p in folder.iterdir()) if folder.is_dir() else []
    for name in names:
        if name.startswith("."):  # a temporary file of a write cut short
            continue
        found = _PART.match(name)
        path = folder / name
        if found is not None and name != part_name(int(found[1]), int(found[2])):
            found = None  # a number written otherwise (part-000001-...) is not one of ours
        if found is None or path.is_symlink() or not path.is_file():
            raise InvadersError(f"{folder} holds {name}, which is not a part of a takeover")
        if job.overwrite:
            stale.append(path)
            continue
        first, count = int(found[1]), int(found[2])
        if count < 1 or first + count > len(covered) or any(covered[first : first + count]):
            raise InvadersError(
                f"{path} holds other continuations than this takeover's; --overwrite replaces them"
            )
        try:
            _check_part(path, job, first, count, shown_as=path)
        except InvadersError as exc:
            raise InvadersError(f"{exc}; --overwrite replaces it") from None
        covered[first : first + count] = [True] * count
        kept.append((first, count))
    chunks = []
    c = 0
    while c < len(covered):
        if covered[c]:
            c += 1
            continue
        end = c
        while end < len(covered) and not covered[end] and end - c < per_task:
            end += 1
        chunks.append((c, end - c))
        c = end
    return kept, chunks, stale


def task_plan(job: TakeoverJob, first: int, count: int) -> dict:
    """What a task of continuations ``first .. first + count - 1`` of ``job`` is sent beside
    the files (:func:`takeover_task`)."""
    moments = job.moments[first : first + count]
    return {
        "spec": job.spec,
        "moments": moments,
        # each source file once: its path here, and its name relative to the parts folder
        "sources": list(dict.fromkeys((str(m.file), m.start(job.parts).file) for m in moments)),
        "first": first,
        "config": job.config,
        "label": job.label,
        "seed": job.seed,
        "steps": job.steps,
        "store_frames": job.store_frames,
    }


def write_part(job: TakeoverJob, first: int, count: int, answer: Any) -> Path:
    """Write a task's answer (:func:`takeover_task`: one ``(name, bytes)``) into ``job``'s
    parts folder, atomically and only after it checks (:func:`_check_part`): the expected name,
    and in it continuations ``first .. first + count - 1`` of ``job``; else one sentence."""
    from collector.outputs import atomic_write, check_target, writable_folder

    name = part_name(first, count)
    if not (
        isinstance(answer, list)
        and len(answer) == 1
        and isinstance(answer[0], tuple | list)
        and len(answer[0]) == 2
        and isinstance(answer[0][1], bytes)
    ):
        raise InvadersError("a worker sent back something other than one file of continuations")
    checked_name(answer[0][0], {name})
    data = answer[0][1]
    path = writable_folder(job.parts) / name
    check_target(path, overwrite=False)
    atomic_write(
        path,
        lambda tmp: tmp.write_bytes(data),
        check=lambda tmp: _check_part(tmp, job, first, count, shown_as=path),
    )
    return path


def takeover_task(plan: dict, device: str, threads: int, checkpoints: int, *blobs) -> list:
    """The body of a takeover task on a worker: rebuild the policy of ``plan["spec"]`` from the
    first ``checkpoints`` ``blobs`` (as a rollout task does), write the source recordings (the
    rest of ``blobs``, ``(name, bytes, sha256)``, one per ``plan["sources"]``) into a temporary
    folder, each checked against its sha256, bring the emulator to each start by a verified
    replay of its episode there (:func:`collector.takeover.start_states`), play through
    :func:`analysis.takeover.play_continuations` (as here, continuation ``c`` with the stream
    ``(seed, c)``), and send back the one part file.

    Each source is written where its name relative to the parts folder (``plan["sources"]``
    holds it beside the caller's path) leads from the part's folder on the worker, so the part
    names its sources exactly as a part written by the caller would."""
    import dataclasses

    import torch

    from analysis.rollout import episode_rng
    from analysis.takeover import play_continuations
    from collector.takeover import start_states
    from models.policy import build

    setup_worker(threads)
    with tempfile.TemporaryDirectory(prefix="invaders-takeover-") as tmp:
        tmp = Path(tmp)
        moved = received_checkpoints(tmp, list(plan["spec"].checkpoints), blobs[:checkpoints])
        sources = plan["sources"]
        ups = max((Path(rel).parts.count("..") for _, rel in sources), default=0)
        out = tmp.joinpath("w", *([".up"] * ups))  # as deep as the names climb
        out.mkdir(parents=True)
        copies: dict[str, Path] = {}
        for (source, rel), (name, data, sha) in zip(sources, blobs[checkpoints:], strict=True):
            if bytes_sha256(data) != sha:
                raise InvadersError(f"the recording {name} arrived damaged on a worker")
            copy = Path(os.path.normpath(out / rel))
            if not copy.is_relative_to(tmp / "w") or copy.exists():
                raise InvadersError(f"a takeover task cannot lay out the recording {rel!r}")
            copy.parent.mkdir(parents=True, exist_ok=True)
            copy.write_bytes(data)
            copies[source] = copy
        moments = [dataclasses.replace(m, file=copies[str(m.file)]) for m in plan["moments"]]
        states = start_states(moments)  # refuses a copy whose sha256 is not the moment's
        policy = build(moved(plan["spec"]), torch.device(device))
        first, seed = plan["first"], plan["seed"]
        part = out / part_name(first, len(moments))
        play_continuations(
            policy,
            moments,
            states,
            part,
            plan["config"],
            seed=seed,
            steps=plan["steps"],
            label=plan["label"],
            streams=lambda c, _moment: episode_rng(seed, first + c),
            store_frames=plan["store_frames"],
            progress=False,
        )
        return read_files(out, [part.name])


def _episode_data(ep, index: int, named):
    """The episode ``ep`` of a part as episode ``index`` of the takeover file, its start named
    ``named`` (relative to that file's folder): its columns, checkpoints, frames and attributes
    as recorded (the derived ones and the digest are written again by the writer)."""
    import numpy as np

    from collector.journal import encode_frames_chunk
    from collector.recording import EpisodeData
    from collector.schema import CHUNK_FRAMES, COLUMNS, METADATA_DIGEST

    derived = {"score", "shaped_score", "length", "agent_steps", METADATA_DIGEST}
    attrs = {k: v for k, v in ep.attrs.items() if k not in derived} | named.attrs()
    chunks = None
    if ep.has_frames:
        frames = ep.frames
        chunks = [
            (s, encode_frames_chunk(np.asarray(frames[s : s + CHUNK_FRAMES])))
            for s in range(0, ep.length, CHUNK_FRAMES)
        ]
    columns = {name: np.asarray(getattr(ep, name)) for name in COLUMNS}
    return EpisodeData(index, columns, ep.checkpoints, attrs, chunks, reset_ram=ep.reset_ram)


def merge_takeover(job: TakeoverJob, parts: list[tuple[int, int]]) -> Path:
    """Write the parts ``(first, count)`` (covering every continuation of ``job``) into the one
    file ``job.path`` through the one recording writer (atomically, read back before it is in
    place), each start named relative to that file's folder; then remove the parts."""
    from collector.outputs import check_target
    from collector.recording import Recording, write_recording
    from collector.takeover import continuation_header

    parts = sorted(parts)
    if [f for f, _ in parts] != [sum(n for _, n in parts[:i]) for i in range(len(parts))] or (
        sum(n for _, n in parts) != len(job.moments)
    ):
        raise InvadersError(f"the parts in {job.parts} do not hold every continuation once")
    files = [job.parts / part_name(f, n) for f, n in parts]
    named = [m.start(job.path.parent) for m in job.moments]
    header = continuation_header(job.config, job.label, job.seed, job.steps)
    header["has_frames"] = job.store_frames

    def episodes():
        c = 0
        for path in files:
            with Recording(path) as rec:
                for ep in rec:
                    yield _episode_data(ep, c, named[c])
                    c += 1

    check_target(job.path, overwrite=job.overwrite)
    write_recording(job.path, header, episodes(), how="clean")
    for path in files:
        path.unlink()
    with contextlib.suppress(OSError):  # kept where anything else is in it
        job.parts.rmdir()
    return job.path


class RayTakeovers:
    """Takeovers as Ray tasks of ``per_task`` continuations each (default
    :data:`CONTINUATIONS_PER_TASK`), each asking for ``cpus`` CPUs and ``gpus`` GPUs: every
    part is written into the job's parts folder as it arrives, after it is checked; the one file
    is written when all are there. A run cut short keeps its parts, and the same job resumes
    from them (:func:`plan_takeover`)."""

    def __init__(
        self,
        ray,
        *,
        device: str = "cpu",
        cpus: float = 1,
        gpus: float = 0,
        per_task: int | None = None,
    ):
        self.ray = ray
        self.device = device
        self.cpus = cpus
        self.per_task = check_episodes_per_task(per_task)
        self._task = remote(ray, takeover_task, cpus=cpus, gpus=gpus)
        self._blobs: dict[str, Any] = {}  # file path -> object ref of (name, bytes, sha)
        self._pending: dict[Any, tuple[TakeoverJob, int, int]] = {}  # ref -> (job, first, count)
        self._kept: dict[TakeoverJob, list[tuple[int, int]]] = {}  # the parts in place

    def _blob(self, path: Path, sha256: str | None = None):
        key = str(path)
        if key not in self._blobs:
            try:
                data = Path(path).read_bytes()
            except OSError as exc:
                raise InvadersError(f"cannot read {path} ({exc.strerror})") from None
            digest = bytes_sha256(data)
            if sha256 is not None and digest != sha256:
                raise InvadersError(f"{path} has changed since its starts were drawn")
            self._blobs[key] = self.ray.put((Path(path).name, data, digest))
        return self._blobs[key]

    def submit(self, job: TakeoverJob) -> tuple:
        """Start the tasks of the continuations of ``job`` that no part holds yet; returns the
        handle for :meth:`result`."""
        kept, chunks, stale = plan_takeover(job, self.per_task)
        for path in stale:  # --overwrite: played again
            path.unlink()
        self._kept[job] = kept
        threads = max(1, int(self.cpus))
        refs = []
        with sigint.held():  # Ctrl-C between Ray's calls, not inside them
            checkpoints = [self._blob(Path(ref.path)) for ref in job.spec.checkpoints]
            for first, count in chunks:
                plan = task_plan(job, first, count)
                digests = {str(m.file): m.sha256 for m in plan["moments"]}
                blobs = [self._blob(Path(s), digests[s]) for s, _rel in plan["sources"]]
                # the files as top-level arguments: Ray resolves only those object refs
                ref = self._task.remote(
                    plan, self.device, threads, len(checkpoints), *checkpoints, *blobs
                )
                self._pending[ref] = (job, first, count)
                refs.append(ref)
        sigint.check()
        return job, tuple(refs)

    def _write(self, ref, answer) -> None:
        job, first, count = self._pending.pop(ref)
        write_part(job, first, count, answer)
        self._kept[job].append((first, count))

    def result(self, handle: tuple) -> Path:
        """Wait for the tasks of ``handle`` (writing every part that arrives meanwhile, of any
        job), then write the job's one file; returns it."""
        job, refs = handle
        wait_for(
            self.ray,
            self._pending,
            refs,
            lambda r: self._write(r, task_answer(self.ray, r, "a takeover task")),
        )
        return merge_takeover(job, self._kept.pop(job))

    def kept(self, job: TakeoverJob) -> int:
        """How many of ``job``'s continuations are in its parts folder."""
        return sum(n for _, n in self._kept.get(job, []))

    def close(self) -> None:
        """Cancel what is still running (Ctrl-C, or an error in another task)."""
        cancel(self.ray, self._pending)


def takeover_on_cluster(
    policy,
    data: str | Path,
    out: str | Path,
    *,
    address: str,
    spec,
    starts: int,
    steps: int,
    seed: int = 0,
    sampling: str = "uniform",
    name: str | None = None,
    store_frames: bool = False,
    overwrite: bool = False,
    per_task: int | None = None,
    device: str = "cpu",
) -> Path:
    """:func:`analysis.takeover.takeover` with its continuations played as Ray tasks on the
    cluster at ``address`` (:func:`connect`), ``per_task`` continuations a task: the same
    starts, the same file, the same continuations. ``policy`` is ``spec`` built here (its name
    and game are checked here, before any cluster is asked; a worker builds ``spec``). A
    finished file of the same continuations is kept as it is; a run cut short (Ctrl-C:
    :class:`TakeoverInterrupted`, a failed task, a killed command) keeps the parts that came
    back, and the same command plays only the rest. The rollout command passes it to
    :func:`analysis.takeover.cmd_takeover` as its ``play``."""
    from analysis.takeover import already_played, takeover_file, takeover_plan

    config, moments, label = takeover_plan(
        policy, data, starts=starts, steps=steps, seed=seed, sampling=sampling, name=name
    )
    path = takeover_file(Path(out), label)
    if path.exists() and not overwrite and already_played(path, moments, seed, steps):
        return path
    job = TakeoverJob(
        spec, tuple(moments), path, config, label, seed, steps, store_frames, overwrite
    )
    plan_takeover(job, per_task)  # a parts folder that is not this takeover's: refused here
    gpus = 1 if str(device).startswith("cuda") else 0
    with connect(address) as ray:
        executor = RayTakeovers(ray, device=str(device), gpus=gpus, per_task=per_task)
        try:
            return executor.result(executor.submit(job))
        except KeyboardInterrupt:
            raise TakeoverInterrupted(job.parts, executor.kept(job), len(moments)) from None
        finally:
            executor.close()
