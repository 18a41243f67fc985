"""Ray as the engine beyond one machine (the optional ``cluster`` extra).

What moves to the workers is the work that takes the time; the caller keeps the plan, the
seeds and every file:

- a rollout (:class:`RolloutJob`) is sent as *what to play*: checkpoint files as bytes (checked
  against their sha256 and loaded with ``torch.load(weights_only=True)`` on the worker), lambda,
  seeds and env config. The worker plays it through the same :func:`analysis.rollout.rollout`
  into a temporary folder and sends the recording files back as bytes, which the caller writes
  into the results folder. No pickled model ever comes back.
- a training run of a sweep (:mod:`analysis.sweep`) runs ``invaders train`` on the worker and
  sends back its run folder's files.
- a takeover (:mod:`analysis.cluster_takeover`, ``rollout --from-human --cluster``) is sent as
  tasks of starts drawn here: checkpoints and the source recordings as bytes (each checked
  against its sha256), the starts and seeds. The worker replays the source episodes to the
  starts, verified, plays the continuations and sends back one file, which is checked and kept
  in a parts folder; all parts are merged into the one file the local run writes, and a run
  cut short resumes from its parts.

Each task sets its own torch threads (Ray gives a worker one) and registers the ALE envs
itself. A task whose worker or node dies is retried by Ray (``max_retries``), as is one that
failed with an ``OSError``; bad input (an :class:`InvadersError`) fails at once, in one sentence.

Both executors here answer ``submit(job) -> handle`` and ``result(handle) -> paths``, so the
evaluation and the rollout command pick one and otherwise run as before.
"""

from __future__ import annotations

import _thread
import contextlib
import hashlib
import logging
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from collector.errors import InvadersError

INSTALL_HINT = (
    "--cluster needs Ray, which the default install leaves out: install the cluster extra with "
    "pip install -e \".[cluster]\" (or pip install 'ray>=2.40')"
)
# A dead worker or node is retried this many times; so is a task that raised OSError.
MAX_RETRIES = 3
#: The longest wait for a task in one call into Ray: a Ctrl-C is raised between two.
WAIT_S = 0.25


def import_ray():
    """The ``ray`` module, or one sentence on how to install it."""
    try:
        import ray
    except ImportError:
        raise InvadersError(INSTALL_HINT) from None
    return ray


def ray_available() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


#: How long ``--cluster auto`` or ``HOST:PORT`` waits for an address to answer at all.
REACH_TIMEOUT_S = 10.0
#: Ray's switch between a node reachable from other machines and a loopback-only one: with it
#: off, a node's address 127.0.0.1 is kept (not replaced by the machine's external address), so
#: GCS, raylet, workers, driver and the agents all listen on loopback. Read by Ray at import and
#: by every process a node starts, so it is set in the environment and in ``ray_constants``.
_RAY_CLUSTER_SWITCH = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
LOOPBACK = "127.0.0.1"
_switch_before: dict[str, Any] = {}  # the switch's values before a local node changed them


@contextlib.contextmanager
def connect(address: str, *, num_cpus: int | None = None) -> Iterator[Any]:
    """Connect to a Ray cluster for the duration of the block; yields the ``ray`` module.

    ``address``: ``auto`` (the cluster this machine is part of, from ``ray start`` or
    ``RAY_ADDRESS``; with none running, a local one is started for this command), ``local``
    (always a local one, of ``num_cpus`` CPUs, stopped at the end), or a cluster's
    ``HOST:PORT`` / ``ray://HOST:PORT``. A connection made here is closed at the end; one
    already open in this process (``ray.init`` by the caller) is used and left open.

    A local node started here (:class:`LocalNode`) runs in its own session, listens on
    loopback only, and is gone at the end, with its folder. An address that does not answer
    (``HOST:PORT``, or ``RAY_ADDRESS`` under ``auto``) fails in one sentence within
    :data:`REACH_TIMEOUT_S` seconds. Ctrl-C while the block runs (:class:`_Sigint`) ends it
    with ``KeyboardInterrupt`` and the same bounded clean-up; one pressed while Ray connects,
    or while it is cleaned up, is kept for when that is done.
    """
    ray = import_ray()
    if ray.is_initialized():
        yield ray
        return
    if not isinstance(address, str) or not address.strip():
        raise InvadersError("--cluster takes auto, local or a Ray address such as HOST:6379")
    common = {"log_to_driver": False, "logging_level": "WARNING"}
    nodes: list[LocalNode] = []  # the local node, once it exists
    with sigint.installed():
        try:
            try:
                if address == "local":
                    _start_local(ray, num_cpus, common, nodes)
                elif address == "auto":
                    env_address = os.environ.get("RAY_ADDRESS", "").strip()
                    if env_address and env_address != "auto":
                        _check_reachable(env_address, what=f"{env_address} (RAY_ADDRESS)")
                    try:
                        with sigint.held():
                            ray.init(address="auto", **common)
                    except ConnectionError:
                        if env_address and env_address != "auto":
                            raise
                        print("no running Ray cluster found; starting a local one", file=sys.stderr)
                        _start_local(ray, num_cpus, common, nodes)
                else:
                    _check_reachable(address)
                    with sigint.held():
                        ray.init(address=address, **common)
            except (ConnectionError, ValueError, RuntimeError) as exc:
                first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                raise InvadersError(
                    f"cannot connect to the Ray cluster at {address!r} ({first})"
                ) from None
            sigint.check()  # a Ctrl-C kept while Ray connected
            yield ray
        finally:
            with sigint.held():  # a second Ctrl-C does not cut the clean-up short
                _disconnect(ray, nodes[0] if nodes else None)
        sigint.check()  # the block was done, but Ctrl-C came during the clean-up


#: ``ray.shutdown()`` of this driver gets this long before the local node is killed under it.
SHUTDOWN_WAIT_S = 5.0
#: A local node's own stop (Ray's, on SIGTERM) gets this long before what is left is killed.
NODE_STOP_WAIT_S = 1.0


def _disconnect(ray, node: LocalNode | None) -> None:
    """``ray.shutdown()``, bounded: after :data:`SHUTDOWN_WAIT_S` the local node is killed
    (a driver whose node is gone stops waiting for it); then the node is stopped."""
    watchdog = threading.Timer(SHUTDOWN_WAIT_S, node.kill) if node is not None else None
    if watchdog is not None:
        watchdog.daemon = True
        watchdog.start()
    try:
        if ray.is_initialized():
            ray.shutdown()
    finally:
        if watchdog is not None:
            watchdog.cancel()
        if node is not None:
            node.stop()
            _restore_cluster_switch()


def _start_local(ray, num_cpus: int | None, common: dict, nodes: list) -> None:
    """Start a node for this command, bound to loopback, and connect this driver to it. The
    node goes into ``nodes`` as soon as it exists, so that the caller stops it whatever
    happens after."""
    from ray._private import ray_constants

    with sigint.held():
        nodes.append(LocalNode(num_cpus))
        _switch_before.update(
            env=os.environ.get(_RAY_CLUSTER_SWITCH), ray=ray_constants.ENABLE_RAY_CLUSTER
        )
        os.environ[_RAY_CLUSTER_SWITCH] = "0"  # for the processes the node starts
        ray_constants.ENABLE_RAY_CLUSTER = False  # for this driver, which read it at import
    sigint.check()
    started = time.monotonic()
    address = nodes[0].start()  # Ctrl-C while it starts: raised here, the node is stopped
    with sigint.held():  # a Ctrl-C inside ray.init left a half-made driver
        ray.init(address=address, _node_ip_address=LOOPBACK, **common)
        cpus = int(ray.cluster_resources().get("CPU", 0))
    sigint.check()
    print(
        f"started a local Ray node ({cpus} CPUs) in {time.monotonic() - started:.1f} s",
        file=sys.stderr,
        flush=True,
    )


def _restore_cluster_switch() -> None:
    from ray._private import ray_constants

    if not _switch_before:
        return
    env = _switch_before.pop("env")
    if env is None:
        os.environ.pop(_RAY_CLUSTER_SWITCH, None)
    else:
        os.environ[_RAY_CLUSTER_SWITCH] = env
    ray_constants.ENABLE_RAY_CLUSTER = _switch_before.pop("ray")


#: How long a local node may take to start (about 3-10 s on 2 shared cores).
NODE_START_TIMEOUT_S = 120.0
# The launcher: dies with this process (PR_SET_PDEATHSIG, set before exec so that no Python
# code runs between fork and exec here), then becomes `ray start --head --block`.
_LAUNCH = """import ctypes, os, signal, sys
ctypes.CDLL(None).prctl(1, signal.SIGKILL, 0, 0, 0)
if os.getppid() != int(sys.argv[1]):
    sys.exit(1)
os.execv(sys.executable, [sys.executable, "-m", "ray.scripts.scripts", *sys.argv[2:]])
"""


class LocalNode:
    """A Ray head node for one command: ``ray start --head --block`` in a session of its own
    (``setsid``), with its own temporary folder.

    Its own session: Ctrl-C at a terminal reaches only the command's process group, not Ray's
    processes, and every process of the node (GCS, raylet, dashboard head, agents, workers,
    which Ray puts in process groups of their own, but not sessions) carries the session id,
    the launcher's pid, which Linux does not give another process while one of them lives.
    :meth:`stop` kills by that id. Its own folder: ``ray.init(address="auto")`` in another
    command does not find this node (Ray's address file is in the folder), and removing the
    folder removes the node's sockets, logs and session folder. Nothing Ray starts for
    monitoring another machine's logs or an autoscaler is started (``--no-monitor``,
    ``--include-log-monitor=false``); the dashboard's web frontend is off
    (``--include-dashboard=false``), though Ray still runs its head process (for usage stats
    only) and, under the raylet, the dashboard agent and the runtime-env agent, which every
    node needs.
    """

    def __init__(self, num_cpus: int | None = None):
        self.num_cpus = num_cpus
        # short: Ray's sockets live under it, and a socket's path may not exceed 107 bytes
        self.folder = Path(tempfile.mkdtemp(prefix="ray-", dir="/tmp"))
        self.proc: Any = None

    def start(self, timeout_s: float = NODE_START_TIMEOUT_S) -> str:
        """Start the node; returns the GCS address once the node is up (Ray writes its address
        file last). Fails in one sentence, with the last line of Ray's output."""
        import socket
        import subprocess

        with socket.socket() as s:  # a free port for the GCS (Ray's default, 6379, may be taken)
            s.bind((LOOPBACK, 0))
            port = s.getsockname()[1]
        argv = ["start", "--head", "--block", f"--port={port}", f"--node-ip-address={LOOPBACK}"]
        argv += [f"--temp-dir={self.folder}", "--include-dashboard=false"]
        argv += [f"--dashboard-host={LOOPBACK}", "--disable-usage-stats", "--no-monitor"]
        argv += ["--include-log-monitor=false"]
        if self.num_cpus is not None:
            argv.append(f"--num-cpus={self.num_cpus}")
        log = self.folder / "node.log"
        # held: a Ctrl-C inside Popen would leave the launcher running, unknown to stop()
        with open(log, "wb") as out, sigint.held():
            self.proc = subprocess.Popen(
                [sys.executable, "-c", _LAUNCH, str(os.getpid()), *argv],
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
                env={**os.environ, _RAY_CLUSTER_SWITCH: "0"},  # a loopback-only node
            )
        sigint.check()
        address, address_file = f"{LOOPBACK}:{port}", self.folder / "ray_current_cluster"
        deadline = time.monotonic() + timeout_s
        while True:
            written = ""
            with contextlib.suppress(OSError):
                written = address_file.read_text().strip()
            if written == address:
                return address
            if written:
                why = f"it listens at {written}, not at {address}"
            elif self.proc.poll() is not None:
                why = f"ray start exited with {self.proc.returncode}: {_last_line(log)}"
            elif time.monotonic() > deadline:
                why = f"not up after {timeout_s:g} s"
            else:
                time.sleep(0.1)
                continue
            raise InvadersError(f"cannot start a local Ray node ({why})")

    def processes(self) -> list[int]:
        """The live processes of the node's session (zombies are dead)."""
        if self.proc is None:
            return []
        return session_processes(self.proc.pid)

    def kill(self) -> None:
        """SIGKILL every process of the node's session."""
        for pid in self.processes():
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)

    def stop(self, wait_s: float = NODE_STOP_WAIT_S) -> None:
        """Stop the node: Ray's own stop (SIGTERM to ``ray start``) for up to ``wait_s``
        seconds, then SIGKILL for whatever is left of its session; then remove its folder."""
        import subprocess

        if self.proc is not None:
            if self.proc.poll() is None:
                with contextlib.suppress(OSError):
                    self.proc.terminate()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    self.proc.wait(timeout=wait_s)
            deadline = time.monotonic() + 10.0
            while self.processes() and time.monotonic() < deadline:
                self.kill()
                time.sleep(0.05)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout=1.0)
        shutil.rmtree(self.folder, ignore_errors=True)


def session_processes(sid: int) -> list[int]:
    """The pids of the live (not zombie) processes in session ``sid``, from ``/proc``."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        # after the name: state, ppid, pgrp, session
        if len(fields) > 3 and fields[0] != "Z" and int(fields[3]) == sid:
            found.append(int(stat.parent.name))
    return found


def _last_line(path: Path) -> str:
    with contextlib.suppress(OSError):
        lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines()]
        lines = [ln for ln in lines if ln]
        return lines[-1][:200] if lines else ""
    return ""


class _Sigint:
    """Ctrl-C (SIGINT) while this process uses Ray (installed by :func:`connect`).

    ``KeyboardInterrupt`` is raised at once, as Python does, except where it would do harm;
    there the interrupt is kept (``pending``) and raised at the next safe point:

    - while :meth:`held`: ``ray.init`` (an interrupted one left a half-made driver that
      crashed at exit in Ray's io thread), starting the node's launcher, the calls of
      :class:`RayRollouts` into Ray, and the clean-up. The code that holds it calls
      :meth:`check` when it is done.
    - inside :mod:`logging` or :mod:`threading`: e.g. in logging's lock release after a fork,
      the exception is printed as "Exception ignored" and lost (the command then ran to its
      end). A thread of this class delivers the interrupt again every 50 ms until it lands
      outside (no thread is started from the handler, which may have interrupted
      :mod:`threading` itself).

    A command started with Ctrl-C ignored (``nohup``, ``cmd &`` in a script) keeps ignoring it.
    """

    RETRY_S = 0.05

    def __init__(self):
        self.active = False
        self.pending = False
        self.holding = 0
        self._lock = threading.Lock()
        self._redelivered = False  # the next SIGINT is the thread's, not the user's
        self._wake = threading.Event()
        self._stop = threading.Event()

    @contextlib.contextmanager
    def installed(self) -> Iterator[None]:
        previous = signal.getsignal(signal.SIGINT)
        if self.active or previous in (signal.SIG_IGN, None):
            yield
            return
        try:
            signal.signal(signal.SIGINT, self._handle)
        except ValueError:  # not the main thread: signals are not ours to handle
            yield
            return
        self.active, self.pending, self._redelivered = True, False, False
        self._stop.clear()
        retry = threading.Thread(target=self._retry, name="invaders-sigint", daemon=True)
        retry.start()
        try:
            yield
        finally:
            with self._lock:
                self.active = False
            self._stop.set()
            self._wake.set()
            retry.join()
            signal.signal(signal.SIGINT, previous)

    @contextlib.contextmanager
    def held(self) -> Iterator[None]:
        self.holding += 1
        try:
            yield
        finally:
            self.holding -= 1

    def check(self) -> None:
        """Raise the ``KeyboardInterrupt`` kept, if any (not while held)."""
        if self.pending and not self.holding:
            self.pending = False
            raise KeyboardInterrupt

    def _handle(self, signum, frame) -> None:
        if self._redelivered:
            self._redelivered = False
        else:
            self.pending = True
        if not self.pending or self.holding:
            return
        if _in_fragile_code(frame):
            self._wake.set()
            return
        self.pending = False
        raise KeyboardInterrupt

    def _retry(self) -> None:
        while not self._stop.is_set():
            self._wake.wait()
            self._wake.clear()
            if self._stop.wait(self.RETRY_S):
                return
            with self._lock:
                if self.active and self.pending and not self.holding:
                    self._redelivered = True
                    _thread.interrupt_main(signal.SIGINT)


_FRAGILE = {os.path.normcase(m.__file__) for m in (logging, threading)}


def _in_fragile_code(frame) -> bool:
    while frame is not None:
        if os.path.normcase(frame.f_code.co_filename) in _FRAGILE:
            return True
        frame = frame.f_back
    return False


#: The one Ctrl-C handling of this process (:func:`connect` installs it; the executors hold it).
sigint = _Sigint()


def remote(ray, fn, *, cpus: float = 1, gpus: float = 0):
    """``fn`` as a Ray task asking for ``cpus``/``gpus``; retried when its worker or node
    dies, or when it raised ``OSError`` (up to :data:`MAX_RETRIES` times)."""
    return ray.remote(
        max_retries=MAX_RETRIES, retry_exceptions=[OSError], num_cpus=cpus, num_gpus=gpus
    )(fn)


def add_cluster_flag(p, what: str = "the rollouts") -> None:
    p.add_argument(
        "--cluster",
        metavar="auto|local|ADDRESS",
        default=None,
        help=f"run {what} as Ray tasks: auto (the running cluster, else a local one), "
        "local, or a cluster's HOST:PORT (needs the cluster extra; the results are the same)",
    )


#: Continuations one takeover task plays where ``--episodes-per-task`` does not say: a multiple
#: of :data:`analysis.takeover.BATCH`, so that a network policy's continuations are batched
#: as on one machine (a float32 probability may differ in its last bits between batch sizes).
#: Here, beside the flag it is the default of; :mod:`analysis.cluster_takeover` plans by it.
CONTINUATIONS_PER_TASK = 32


def add_episodes_per_task_flag(p, *, takeover: bool = False) -> None:
    """``--episodes-per-task``; ``takeover``: the command also takes ``--from-human``."""
    also = ""
    if takeover:
        also = f"; with --from-human: N continuations a task (default {CONTINUATIONS_PER_TASK})"
    p.add_argument(
        "--episodes-per-task",
        type=int,
        default=None,
        metavar="N",
        help="with --cluster: split each row's episodes into Ray tasks of N episodes (files "
        "NAME-epKKKKK-envNN.h5; default: a whole row per task; the results are the same)" + also,
    )


def _check_reachable(
    address: str, timeout_s: float = REACH_TIMEOUT_S, what: str | None = None
) -> None:
    """Fail in one sentence, and within ``timeout_s``, where nothing listens at ``HOST:PORT``
    (``ray.init`` would retry for minutes)."""
    import socket

    what = what or address
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise InvadersError(f"--cluster takes auto, local or HOST:PORT, not {what!r}")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as exc:
        why = exc.strerror or type(exc).__name__
        if isinstance(exc, TimeoutError):
            why = f"no answer within {timeout_s:g} s"
        raise InvadersError(f"cannot connect to the Ray cluster at {what} ({why})") from None


def setup_worker(threads: int) -> None:
    """What every task does first: its own torch threads, and the ALE envs registered."""
    import ale_py
    import gymnasium as gym
    import torch

    torch.set_num_threads(max(1, int(threads)))
    gym.register_envs(ale_py)


# -- files in, files out ------------------------------------------------------------------------
def bytes_sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def checked_name(name: Any, allowed: set[str] | None) -> str:
    """A file name sent back by a worker: a plain name (no folders), and an expected one."""
    if not isinstance(name, str) or not name or name in (".", "..") or Path(name).name != name:
        raise InvadersError(f"a worker sent back a file with a bad name: {name!r}")
    if allowed is not None and name not in allowed:
        raise InvadersError(f"a worker sent back an unexpected file: {name!r}")
    return name


def write_files(
    folder: Path, files: Any, *, allowed: set[str] | None = None, overwrite: bool = False
) -> list[Path]:
    """Write ``[(name, bytes), ...]`` from a worker into ``folder`` (each atomically, by a
    temporary file and a rename), after checking every name and type first."""
    if not isinstance(files, list | tuple):
        raise InvadersError("a worker sent back something other than a list of files")
    checked = []
    for item in files:
        if not (isinstance(item, tuple | list) and len(item) == 2 and isinstance(item[1], bytes)):
            raise InvadersError("a worker sent back something other than (name, bytes) pairs")
        checked.append((checked_name(item[0], allowed), item[1]))
    from collector.outputs import atomic_write, check_target, writable_folder

    writable_folder(folder)
    for name, _ in checked:  # every target checked before the first is written
        check_target(folder / name, overwrite=overwrite)
    paths = []
    for name, data in checked:
        path = folder / name
        atomic_write(path, lambda tmp, data=data: tmp.write_bytes(data))
        paths.append(path)
    return paths


def read_files(folder: Path, names: list[str] | None = None) -> list[tuple[str, bytes]]:
    """The regular files of ``folder`` (or the given ones) as ``(name, bytes)``."""
    chosen = names if names is not None else sorted(p.name for p in folder.iterdir())
    return [(n, (folder / n).read_bytes()) for n in chosen if (folder / n).is_file()]


# -- what a rollout plays -----------------------------------------------------------------------
@dataclass(frozen=True)
class RolloutJob:
    """One :func:`analysis.rollout.rollout`: the policy ``spec`` (see
    :func:`models.policy.build`; a worker rebuilds it from the checkpoint files it names), the
    folder ``out`` and the :class:`analysis.rollout.RolloutOptions`."""

    spec: Any
    out: Path
    options: Any
    #: what an evaluation takes of its episodes while they are played
    #: (:class:`analysis.rollout.MeasureSpec`), or None
    measure: Any = None

    @property
    def name(self) -> str:
        return self.options.name or self.spec.name


def check_lambda_batch(value: Any) -> int:
    """``--lambda-batch``: how many hybrid rows play together, an integer of at least 1."""
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise InvadersError(f"--lambda-batch must be a whole number of at least 1, not {value!r}")
    return value


def check_episodes_per_task(value: Any) -> int | None:
    """``--episodes-per-task``: None (a whole row per task) or a whole number of at least 1."""
    if value is None:
        return None
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise InvadersError(
            f"--episodes-per-task must be a whole number of at least 1, not {value!r}"
        )
    return value


def _chunks(episodes: int, per_task: int | None) -> list[tuple[int | None, int]]:
    """``(first episode, episodes)`` of each task of a rollout: one task for all (first None:
    the files are named as a whole rollout's), or chunks of ``per_task``."""
    if per_task is None or per_task >= episodes:
        return [(None, episodes)]
    return [(k, min(per_task, episodes - k)) for k in range(0, episodes, per_task)]


class LocalRollouts:
    """Rollouts in this process (its envs in ``pool`` if one is given), played when their
    result is asked for: the default, and what a cluster run must equal.

    Each job's policy is built from its spec on ``device`` through ``cache`` (the
    :func:`models.policy.build` cache of the whole evaluation: every checkpoint loaded once;
    None: one for this runner). A job's :class:`analysis.rollout.MeasureSpec` is taken while it
    plays (:meth:`measures`). Hybrid rows of the same networks and shared options (a
    lambda sweep: equal :attr:`models.policy.HybridSpec.batch_key`) are played
    ``lambda_batch`` at a time: asked for one, this plays it with the next ones submitted
    (:func:`analysis.rollout.rollout_rows`, one forward pass of each network per step for all
    of them) and keeps the others' files for when they are asked for. The files are the same.
    """

    def __init__(
        self,
        pool=None,
        *,
        device=None,
        keep_finished_on_interrupt: bool = False,
        lambda_batch=1,
        cache: dict | None = None,
    ):
        self.lambda_batch = check_lambda_batch(lambda_batch)
        self.pool, self.device = pool, device
        self.keep_finished_on_interrupt = keep_finished_on_interrupt
        self.cache = {} if cache is None else cache  # checkpoint -> its loaded network
        self._waiting: list[RolloutJob] = []  # submitted, not yet played, in order
        self._played: dict[RolloutJob, list[Path]] = {}  # its files, played ahead
        self._measured: dict[RolloutJob, list] = {}  # its PlayedEpisodes, until asked for
        self.completed = 0  # rollouts played so far (for an ETA)

    def submit(self, job: RolloutJob) -> RolloutJob:
        self._waiting.append(job)
        return job

    def result(self, job: RolloutJob) -> list[Path]:
        from analysis.rollout import RolloutRow, rollout_rows
        from models.policy import build

        if job in self._played:
            return self._played.pop(job)
        batch = [job] + [j for j in self._waiting if j != job and _batches_with(job, j)]
        batch = batch[: self.lambda_batch]
        policies = [build(j.spec, self.device, self.cache) for j in batch]
        opts = job.options
        rows = [
            RolloutRow(
                policy,
                j.out,
                j.name,
                j.options.episodes,
                j.options.first_episode or 0,
                j.options.first_episode is not None,
                row_measures(j.measure, self.device, self.cache),
            )
            for j, policy in zip(batch, policies, strict=True)
        ]
        files = rollout_rows(
            rows,
            num_envs=opts.num_envs,
            seed=opts.seed,
            config=opts.config or _played_in(policies[0]),
            store_frames=opts.store_frames,
            overwrite=opts.overwrite,
            progress=opts.progress,
            workers=self.pool,
            keep_finished_on_interrupt=self.keep_finished_on_interrupt,
        )
        self._waiting = [w for w in self._waiting if w not in batch]
        for j, paths, row in zip(batch, files, rows, strict=True):
            if j != job:
                self._played[j] = paths
            if row.measures is not None:
                self._measured[j] = row.measures.episodes
        self.completed += len(batch)
        return files[0]

    def measures(self, job: RolloutJob) -> list | None:
        """The :class:`analysis.rollout.PlayedEpisode` s of a job played here (after
        :meth:`result`), or None where it asked for none."""
        return self._measured.pop(job, None)

    def played_ahead(self, job: RolloutJob) -> bool:
        """Whether ``job`` was played with an earlier one and waits to be asked for."""
        return job in self._played

    def close(self) -> None:
        pass


def row_measures(measure, device, cache: dict | None):
    """The :class:`analysis.rollout.RowMeasures` that takes ``measure`` (a
    :class:`analysis.rollout.MeasureSpec`, or None) while a row plays, its discriminator
    built through ``cache``."""
    from analysis.rollout import RowMeasures
    from models.policy import build_discriminator

    if measure is None:
        return None
    disc = None
    if measure.discriminator is not None:
        disc = build_discriminator(measure.discriminator, device, cache)
    return RowMeasures(disc, measure.clip_steps)


def _played_in(policy):
    """The environment a policy plays in: the one it was trained in (a scripted player's: the
    default one, thesis B.1)."""
    from collector.env import EnvConfig

    return getattr(policy, "env_config", None) or EnvConfig()


def _batches_with(a: RolloutJob, b: RolloutJob) -> bool:
    """Whether two rollouts can play together with one forward pass of each network: hybrids
    of the same checkpoints and temperature, with the same shared options."""
    key_a, key_b = getattr(a.spec, "batch_key", None), getattr(b.spec, "batch_key", None)
    return key_a is not None and key_a == key_b and a.options.shared() == b.options.shared()


def _task_checkpoints(spec, measure) -> list:
    """The checkpoints a rollout task needs, each once: the spec's, then the measure's."""
    refs = [*spec.checkpoints, *(measure.checkpoints if measure is not None else ())]
    return list({ref.path: ref for ref in refs}.values())


def rollout_task(spec, options, measure, device: str, threads: int, *blobs) -> tuple:
    """The body of a rollout task on a worker: rebuild the policy of ``spec`` (and the
    discriminator of ``measure``, a :class:`analysis.rollout.MeasureSpec` or None) from
    ``blobs`` (one ``(name, bytes, sha256)`` per checkpoint of :func:`_task_checkpoints`, each
    written to a temporary file and checked by :func:`models.policy.build` against the spec's
    sha256), play, return the files and what ``measure`` took of each episode
    (:func:`measures_to_wire`)."""
    import torch

    from analysis.rollout import rollout
    from models.policy import build

    setup_worker(threads)
    with tempfile.TemporaryDirectory(prefix="invaders-rollout-") as tmp:
        moved = received_checkpoints(Path(tmp), _task_checkpoints(spec, measure), blobs)
        device = torch.device(device)
        cache: dict = {}  # the hybrid's discriminator and the measure's: one network
        policy = build(moved(spec), device, cache)
        measures = row_measures(moved(measure) if measure else None, device, cache)
        keywords = {**_keywords(options), "progress": False, "measures": measures}
        paths = rollout(policy, Path(tmp) / "out", **keywords)
        files = read_files(Path(tmp) / "out", [p.name for p in paths])
        return files, measures_to_wire(measures)


def received_checkpoints(tmp: Path, needed: list, blobs: tuple):
    """Write a task's checkpoint ``blobs`` (one ``(name, bytes, sha256)`` per ref of ``needed``)
    into ``tmp``, each checked against its ref's sha256; returns ``moved(spec)``: the spec (a
    dataclass) with every checkpoint it names replaced by the worker's copy."""
    import dataclasses

    from models.policy import CheckpointRef

    local: dict[str, CheckpointRef] = {}
    for i, (ref, (name, data, sha)) in enumerate(zip(needed, blobs, strict=True)):
        if bytes_sha256(data) != sha or sha != ref.sha256:
            raise InvadersError(f"the checkpoint {name} arrived damaged on a worker")
        path = tmp / f"ckpt{i}-{Path(name).name}"
        path.write_bytes(data)
        local[ref.path] = CheckpointRef(str(path), sha)

    def moved(obj):
        return dataclasses.replace(obj, **{
            f.name: local[value.path]
            for f in dataclasses.fields(obj)
            if isinstance(value := getattr(obj, f.name), CheckpointRef)
        })  # fmt: skip

    return moved


def measures_to_wire(measures) -> list[dict] | None:
    """A row's :class:`analysis.rollout.PlayedEpisode` s as plain values (numbers, names and
    numpy arrays) for a task's answer; None where none were asked for."""
    if measures is None:
        return None
    out = []
    for e in measures.episodes:
        c = e.clips
        clips = None
        if c is not None:
            clips = {"actions": c.actions, "ship_x": c.ship_x, "last": c.last_screen}
            clips |= {"screens": {int(n): v for n, v in c.screens.items()}, "width": c.width}
        out.append(
            {"k": e.k, "file": e.file, "index": e.index, "rewards": e.rewards, "clips": clips}
        )
    return out


def measures_from_wire(value: Any, allowed: set[str]) -> list:
    """:func:`measures_to_wire`'s answer from a worker, checked (types, shapes, file names) and
    made :class:`analysis.rollout.PlayedEpisode` s again."""
    import numpy as np

    from analysis.rollout import PlayedEpisode
    from models.clips import SCREEN_FEATURES, PlayedClips

    def bad() -> InvadersError:
        return InvadersError("a worker sent back measures of a rollout that do not check")

    def array(a, dtype, shape_tail=()) -> np.ndarray:
        if not isinstance(a, np.ndarray) or a.dtype != dtype or a.shape[1:] != shape_tail:
            raise bad()
        return a

    if not isinstance(value, list):
        raise bad()
    out = []
    for e in value:
        if not isinstance(e, dict) or set(e) != {"k", "file", "index", "rewards", "clips"}:
            raise bad()
        if type(e["k"]) is not int or type(e["index"]) is not int or e["file"] not in allowed:
            raise bad()
        rewards = e["rewards"]
        if rewards is not None:
            rewards = array(rewards, np.float64)
        clips, c = None, e["clips"]
        if c is not None:
            if not isinstance(c, dict) or not isinstance(c.get("screens"), dict):
                raise bad()
            actions = array(c.get("actions"), np.int64)
            ship = array(c.get("ship_x"), np.float64)
            screens = {}
            for n, v in c["screens"].items():
                if type(n) is not int or n < 1:
                    raise bad()
                screens[n] = array(v, np.float64, (SCREEN_FEATURES,))
                if len(screens[n]) != len(actions) // n:
                    raise bad()
            last = c.get("last")
            if not isinstance(last, np.ndarray) or last.shape != (SCREEN_FEATURES,):
                raise bad()
            if len(ship) != len(actions) or type(c.get("width")) is not int:
                raise bad()
            clips = PlayedClips(actions, ship, screens, last.astype(np.float64), c["width"])
        if rewards is not None and clips is not None and len(rewards) != len(clips.actions):
            raise bad()
        out.append(PlayedEpisode(e["k"], e["file"], e["index"], rewards, clips))
    return out


def _keywords(options) -> dict[str, Any]:
    import dataclasses

    return {f.name: getattr(options, f.name) for f in dataclasses.fields(options)}


def task_answer(ray, ref, what: str):
    """The answer of the task ``ref``, or one sentence: its :class:`InvadersError` as it was,
    any other failure as ``what`` failed or was lost on the cluster."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as exc:
        cause = getattr(exc, "cause", None)
        if isinstance(cause, InvadersError):
            raise InvadersError(str(cause)) from None
        why = f"{type(cause).__name__}: {cause}" if cause is not None else str(exc)
        raise InvadersError(f"{what} failed on the cluster ({why})") from None
    except ray.exceptions.RayError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InvadersError(
            f"{what} was lost on the cluster after {MAX_RETRIES} retries ({first})"
        ) from None


def cancel(ray, pending: dict) -> None:
    """Cancel the tasks whose refs are the keys of ``pending``, and forget them."""
    with sigint.held():
        for ref in list(pending):
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)
        pending.clear()


def wait_for(ray, pending: dict, refs, arrived) -> None:
    """Wait until none of ``refs`` is among ``pending`` (the refs of the tasks still running),
    handing every task that finishes meanwhile, of any job, to ``arrived(ref)``, which takes it
    out of ``pending``. Ctrl-C is raised between waits (of :data:`WAIT_S` at most), never inside
    Ray's calls."""
    while any(ref in pending for ref in refs):
        with sigint.held():
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=WAIT_S)
            for r in ready:
                arrived(r)
        sigint.check()


class RayRollouts:
    """Rollouts as Ray tasks, each asking for ``cpus`` CPUs (its torch threads) and ``gpus``
    GPUs. Results are written into their folders as they arrive, in any order, so that an
    interrupted evaluation keeps every row that finished."""

    def __init__(
        self,
        ray,
        *,
        device: str = "cpu",
        cpus: float = 1,
        gpus: float = 0,
        episodes_per_task: int | None = None,
    ):
        self.ray = ray
        self.device = device
        self.cpus, self.gpus = cpus, gpus
        self.episodes_per_task = check_episodes_per_task(episodes_per_task)
        self._task = remote(ray, rollout_task, cpus=cpus, gpus=gpus)
        self._blobs: dict[str, Any] = {}  # checkpoint path -> object ref of (name, bytes, sha)
        # object ref -> (its job, the first episode of its chunk or None), while it runs
        self._pending: dict[Any, tuple[RolloutJob, int | None]] = {}
        self._done: dict[Any, list[Path]] = {}  # object ref -> the paths written
        self._measured: dict[Any, list] = {}  # object ref -> its PlayedEpisodes

    def _blob(self, path: str):
        if path not in self._blobs:
            try:
                data = Path(path).read_bytes()
            except OSError as exc:
                raise InvadersError(f"cannot read the checkpoint {path} ({exc.strerror})") from None
            self._blobs[path] = self.ray.put((Path(path).name, data, bytes_sha256(data)))
        return self._blobs[path]

    def submit(self, job: RolloutJob) -> tuple:
        """Start ``job``'s rollout: one task, or with ``episodes_per_task`` one task per chunk
        of that many episodes (episodes ``k..``, each chunk in its own files, the same
        episodes as one task plays). Returns the handle for :meth:`result`."""
        import dataclasses

        from analysis.rollout import safe_name

        prefix = safe_name(job.name)
        if not job.options.overwrite and any(job.out.glob(f"{prefix}-*env*.h5")):
            raise InvadersError(
                f"{job.out} already holds recordings of {prefix} (pass --overwrite to replace them)"
            )
        # the worker writes into a fresh folder; the name is fixed here, where the files are
        options = dataclasses.replace(job.options, name=job.name, overwrite=False, progress=False)
        threads = max(1, int(self.cpus))
        refs = []
        with sigint.held():  # Ctrl-C between Ray's calls, not inside them
            blobs = [self._blob(ref.path) for ref in _task_checkpoints(job.spec, job.measure)]
            for first, episodes in _chunks(options.episodes, self.episodes_per_task):
                chunk = dataclasses.replace(options, episodes=episodes, first_episode=first)
                # the checkpoints as top-level arguments: Ray resolves only those object refs
                task = (job.spec, chunk, job.measure, self.device, threads, *blobs)
                ref = self._task.remote(*task)
                self._pending[ref] = (job, first)
                refs.append(ref)
        sigint.check()
        return tuple(refs)

    def _write(self, ref, answer) -> None:
        from analysis.rollout import rollout_file, safe_name

        job, first = self._pending.pop(ref)
        prefix = safe_name(job.name)
        allowed = {rollout_file(Path(), prefix, i, first).name for i in range(job.options.num_envs)}
        if not (isinstance(answer, tuple) and len(answer) == 2):
            raise InvadersError("a worker sent back something other than files and measures")
        files, measured = answer
        if measured is not None:  # checked before any file is written
            self._measured[ref] = measures_from_wire(measured, allowed)
        self._done[ref] = write_files(
            job.out, files, allowed=allowed, overwrite=job.options.overwrite
        )

    def result(self, handle: tuple) -> list[Path]:
        """Wait for the rollout of ``handle`` (all its chunks), writing every other one that
        finishes meanwhile; returns its files, sorted."""
        wait_for(self.ray, self._pending, handle, lambda r: self._write(r, self._get(r)))
        return sorted(p for ref in handle for p in self._done.pop(ref))

    def measures(self, handle: tuple) -> list | None:
        """What the rollout of ``handle`` took of its episodes while they were played (after
        :meth:`result`): every chunk's :class:`analysis.rollout.PlayedEpisode` s, or None
        where none were asked for."""
        chunks = [self._measured.pop(ref, None) for ref in handle]
        if any(c is None for c in chunks):
            return None
        return [e for c in chunks for e in c]

    def _get(self, ref):
        return task_answer(self.ray, ref, "a rollout task")

    def close(self) -> None:
        """Cancel what is still running (Ctrl-C, or an error in another row)."""
        cancel(self.ray, self._pending)


@contextlib.contextmanager
def cluster_rollouts(
    address: str | None, device, episodes_per_task: int | None = None
) -> Iterator[Any]:
    """Rollouts on the cluster at ``address`` for the block (connected at the first
    ``submit``, closed at the end), ``episodes_per_task`` episodes a task (None: a whole row),
    or ``None``: run here (``--episodes-per-task`` then needs ``--cluster``)."""
    check_episodes_per_task(episodes_per_task)
    if address is None:
        if episodes_per_task is not None:
            raise InvadersError("--episodes-per-task splits rows into Ray tasks: give --cluster")
        yield None
        return
    with contextlib.ExitStack() as stack:
        yield _ConnectOnFirstUse(address, str(device), stack, episodes_per_task)


class _ConnectOnFirstUse:
    """:class:`RayRollouts` that connects when the first rollout is submitted, so that bad
    input (checked before that) fails without waiting for a cluster."""

    def __init__(
        self, address: str, device: str, stack: contextlib.ExitStack, episodes_per_task=None
    ):
        self.address, self.device, self.stack = address, device, stack
        self.episodes_per_task = episodes_per_task
        self.executor: RayRollouts | None = None

    def _executor(self) -> RayRollouts:
        if self.executor is None:
            ray = self.stack.enter_context(connect(self.address))
            gpus = 1 if self.device.startswith("cuda") else 0
            self.executor = RayRollouts(
                ray, device=self.device, gpus=gpus, episodes_per_task=self.episodes_per_task
            )
            self.stack.callback(self.executor.close)
        return self.executor

    def submit(self, job: RolloutJob):
        return self._executor().submit(job)

    def result(self, handle) -> list[Path]:
        return self._executor().result(handle)

    def measures(self, handle) -> list | None:
        return self._executor().measures(handle)
