"""Recorded agent environments for rollouts, stepped here or in worker processes.

A rollout plays ``n`` agent envs (``make_agent_env``), each recording its episodes frame by frame
through :class:`collector.recorder.FrameRecording` into its own file. Stepping the emulators and
recording costs more than the batched policy call (see ``benchmarks/RESULTS.md``), so
:class:`EnvWorkers` spreads the envs over worker processes, which step their share at the same
time. Both :class:`RecordedEnvs` (in this process) and the envs a worker pool opens answer the
same calls, and give the same observations for the same actions and seeds: the caller steps in
lockstep and decides every reset seed, so where an env runs never changes a rollout.

The workers import only this package (no torch), ignore Ctrl-C (the caller discards their
files), and live across rows of a sweep: :meth:`EnvWorkers.open` starts a new set of files.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from collector.env import EnvConfig, make_agent_env
from collector.errors import InvadersError
from collector.recorder import FrameRecording
from collector.recording import RecordingWriter
from collector.settings import check_number

#: How long shutdown waits for a worker's answer, then for it to exit, before killing it.
SHUTDOWN_WAIT_S = 10.0


@dataclass
class EnvState:
    """What the caller sees of one env after a reset or step."""

    obs: np.ndarray  # uint8 (frame_stack, 84, 84), or float32 (4, features) on objects
    ram: np.ndarray  # uint8 (128,): scripted players act on it
    lives: int
    done: bool = False  # terminated or truncated


class RecordedEnvs:
    """Agent envs in this process, env ``i`` recording into ``paths[i]``.

    Args:
        config: the environment settings (recorded in each file's header).
        paths: one recording file per env.
        header: the recording header (``collector.schema.make_header``), or one per path (the
            rows of a lambda sweep play together, each under its own name).
        store_frames: also store RGB frames.
        overwrite: replace existing files (only once the new ones are complete).
        indices: which envs of a larger set these are (workers hold a share); default all.
        observation: what the agents see, ``pixels`` or ``objects`` (issue 32), or one per path
            (rows of policies of both kinds play together); the recordings are the same.
    """

    def __init__(
        self,
        config: EnvConfig,
        paths: list[Path],
        header: dict | list[dict],
        *,
        store_frames: bool = False,
        overwrite: bool = False,
        indices: list[int] | None = None,
        observation: str | list[str] = "pixels",
    ):
        self.indices = list(range(len(paths))) if indices is None else list(indices)
        headers = per_path(header, paths)
        observations = per_path(observation, paths)
        self.writers: dict[int, RecordingWriter] = {}
        self.envs = {}
        try:
            for i, p, h, seen in zip(self.indices, paths, headers, observations, strict=True):
                w = RecordingWriter(p, h, store_frames=store_frames, overwrite=overwrite)
                self.writers[i] = w
                self.envs[i] = make_agent_env(
                    config, frame_wrapper=lambda e, w=w: FrameRecording(e, w), observation=seen
                )
        except BaseException:
            self.discard()
            raise

    def _state(self, i: int, obs, done: bool = False) -> EnvState:
        ale = self.envs[i].unwrapped.ale
        return EnvState(np.asarray(obs), ale.getRAM(), int(ale.lives()), done)

    def reset(self, seeds: dict[int, int]) -> dict[int, EnvState]:
        """Start a new episode in each env ``i`` of ``seeds`` with game seed ``seeds[i]``."""
        out = {}
        for i, seed in seeds.items():
            obs, _ = self.envs[i].reset(seed=int(seed))
            out[i] = self._state(i, obs)
        return out

    def step(self, actions: dict[int, int]) -> dict[int, EnvState]:
        """One agent step in each env ``i`` of ``actions``."""
        out = {}
        for i, a in actions.items():
            obs, _r, terminated, truncated, _ = self.envs[i].step(int(a))
            out[i] = self._state(i, obs, bool(terminated or truncated))
        return out

    def _release(self) -> list[RecordingWriter]:
        """Close the envs and hand over their writers, once: later calls find none."""
        for env in self.envs.values():
            env.close()
        writers = list(self.writers.values())
        self.envs, self.writers = {}, {}
        return writers

    def close(self) -> None:
        """Finalise every file (each becomes a complete recording); if one cannot be written
        (a full disk), the files not yet finalised are dropped."""
        writers = self._release()
        try:
            for w in writers:
                w.close()
        except BaseException:
            for w in reversed(writers):
                if not w.closed:
                    w.discard()
            raise

    def discard(self) -> None:
        """Drop every file, finished episodes included: nothing half-done stays on disk."""
        for w in reversed(self._release()):  # the writer that made the folder goes last
            w.discard()

    def keep_finished(self) -> list[Path]:
        """Drop the episodes in progress and finalise the files with the finished ones (a file
        left with none is removed); returns the files kept."""
        kept = []
        for w in self._release():
            if w.in_episode:
                w.discard_episode()
            if w.episodes_written:
                kept.append(w.close())
            else:
                w.discard()
        return kept


def per_path(header, paths: list) -> list:
    """One header (or observation kind) per path: ``header`` itself when it is a list (of as
    many), else repeated."""
    if not isinstance(header, list):
        return [header] * len(paths)
    if len(header) != len(paths):
        raise ValueError(f"{len(header)} headers for {len(paths)} recording files")
    return list(header)


def _worker(conn) -> None:
    """Serve the caller's calls; quiet however it ends (a Ctrl-C, the caller gone)."""
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the caller handles Ctrl-C and discards
        _serve(conn)
    except (KeyboardInterrupt, BrokenPipeError, ConnectionResetError, EOFError):
        pass  # the caller is gone or stopping; its shutdown decides what stays on disk
    finally:
        with contextlib.suppress(OSError):
            conn.close()


def _serve(conn) -> None:
    envs: RecordedEnvs | None = None
    try:
        while True:
            cmd, arg = conn.recv()  # EOFError: the caller is gone
            try:
                if cmd == "open":
                    envs = RecordedEnvs(**arg)
                    result = None
                elif cmd == "reset":
                    result = envs.reset(arg)
                elif cmd == "step":
                    result = envs.step(arg)
                elif cmd in ("close", "discard", "keep_finished"):
                    result = getattr(envs, cmd)() if envs is not None else None
                    envs = None
                elif cmd == "quit":
                    conn.send(("ok", None))
                    return
                else:
                    raise ValueError(f"unknown command {cmd!r}")
            except Exception as exc:  # report it with its traceback; the caller raises it
                kind = "invaders" if isinstance(exc, InvadersError) else type(exc).__name__
                conn.send(("error", (kind, str(exc), traceback.format_exc())))
                continue
            conn.send(("ok", result))
    except BaseException:
        if envs is not None:  # leave nothing half-written
            envs.discard()
        raise


class EnvWorkers:
    """``workers`` processes that hold and step recorded agent envs; use as a context manager.

    ``open(...)`` takes the :class:`RecordedEnvs` arguments and returns an object with the same
    ``reset``/``step``/``close``/``discard`` calls, env ``i`` living in worker ``i % workers``.
    """

    def __init__(self, workers: int):
        check_number(workers, "--workers", minimum=1)
        # forkserver: a fresh interpreter per worker, not a fork of a process running torch
        ctx = mp.get_context("forkserver" if os.name == "posix" else "spawn")
        self.conns = []
        self.procs = []
        # Answers not yet read, per worker: a Ctrl-C can land while the caller waits for one,
        # and the next call must not take that late answer for its own.
        self.unread: list[int] = []
        for _ in range(workers):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(child,), daemon=True)
            proc.start()
            child.close()
            self.conns.append(parent)
            self.procs.append(proc)
            self.unread.append(0)

    def __enter__(self) -> EnvWorkers:
        return self

    def __exit__(self, *exc) -> None:
        self.shutdown()

    @property
    def size(self) -> int:
        return len(self.conns)

    def _call(self, calls: dict[int, tuple[str, object]]) -> dict[int, object]:
        for w in calls:
            while self.unread[w]:
                self.conns[w].recv()
                self.unread[w] -= 1
        for w, msg in calls.items():
            self.conns[w].send(msg)
            self.unread[w] += 1
        results, error = {}, None
        for w in calls:  # collect every answer before raising, so the pipes stay in step
            try:
                status, value = self.conns[w].recv()
                self.unread[w] -= 1
            except (EOFError, OSError):
                status, value = "error", ("RuntimeError", f"env worker {w} died", "")
            if status == "ok":
                results[w] = value
            elif error is None:
                error = value
        if error is not None:
            kind, message, trace = error
            if kind == "invaders":
                raise InvadersError(message)
            # a bug in the worker: its own traceback says where
            raise RuntimeError(
                f"env worker failed: {kind}: {message}\n--- in the worker ---\n{trace}"
            )
        return results

    def open(
        self,
        config: EnvConfig,
        paths: list[Path],
        header: dict | list[dict],
        *,
        store_frames: bool = False,
        overwrite: bool = False,
        observation: str | list[str] = "pixels",
    ) -> PooledEnvs:
        return PooledEnvs(self, config, paths, header, store_frames, overwrite, observation)

    def shutdown(self) -> None:
        """Ask every worker to quit, wait (bounded) for each, then kill any still there."""
        for w, conn in enumerate(self.conns):
            with contextlib.suppress(OSError, EOFError):
                while self.unread[w] and conn.poll(SHUTDOWN_WAIT_S):
                    conn.recv()
                    self.unread[w] -= 1
                conn.send(("quit", None))
                if conn.poll(SHUTDOWN_WAIT_S):
                    conn.recv()
            conn.close()
        for proc in self.procs:
            proc.join(timeout=SHUTDOWN_WAIT_S)
            if proc.is_alive():
                proc.kill()
                proc.join()
        self.conns, self.procs = [], []


class PooledEnvs:
    """A rollout's envs spread over :class:`EnvWorkers` (see :class:`RecordedEnvs`)."""

    def __init__(
        self, pool: EnvWorkers, config, paths, header, store_frames, overwrite, observation
    ):
        self.pool = pool
        n = pool.size
        self.owner = {i: i % n for i in range(len(paths))}
        headers = per_path(header, paths)
        observations = per_path(observation, paths)
        calls = {}
        for w in range(min(n, len(paths))):
            mine = [i for i in range(len(paths)) if self.owner[i] == w]
            arg = {
                "config": config,
                "paths": [paths[i] for i in mine],
                "header": [headers[i] for i in mine],
                "observation": [observations[i] for i in mine],
                "store_frames": store_frames,
                "overwrite": overwrite,
                "indices": mine,
            }
            calls[w] = ("open", arg)
        self.workers = list(calls)
        # the folders this open makes: each worker's writers remove only their own files, so
        # the last one out cannot know the folder is empty; discard() removes it here
        self.made = sorted({Path(p).parent for p in paths if not Path(p).parent.exists()})
        try:
            pool._call(calls)
        except BaseException:
            self.discard()
            raise

    def _split(self, cmd: str, per_env: dict[int, int]) -> dict[int, EnvState]:
        calls: dict[int, tuple[str, dict]] = {}
        for i, v in per_env.items():
            calls.setdefault(self.owner[i], (cmd, {}))[1][i] = v
        out: dict[int, EnvState] = {}
        for part in self.pool._call(calls).values():
            out.update(part)
        return out

    def reset(self, seeds: dict[int, int]) -> dict[int, EnvState]:
        return self._split("reset", seeds)

    def step(self, actions: dict[int, int]) -> dict[int, EnvState]:
        return self._split("step", actions)

    def close(self) -> None:
        self.pool._call({w: ("close", None) for w in self.workers})

    def keep_finished(self) -> list[Path]:
        answers = self.pool._call({w: ("keep_finished", None) for w in self.workers})
        return sorted(p for kept in answers.values() for p in kept)

    def discard(self) -> None:
        # a worker that died has nothing more to discard
        with contextlib.suppress(RuntimeError, InvadersError, OSError):
            self.pool._call({w: ("discard", None) for w in self.workers})
        for folder in reversed(self.made):
            with contextlib.suppress(OSError):  # not empty (another process wrote there): kept
                if folder.is_dir() and not folder.is_symlink() and not any(folder.iterdir()):
                    folder.rmdir()
