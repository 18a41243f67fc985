"""Games started without loading the ROM on a server's tick loop (issue 33).

Starting an emulator costs a worker of ``invaders serve`` 110-220 ms holding the GIL, while the
other games of that worker wait: ``FrameStepper.reset(seed)`` is gymnasium's seeded
``AtariEnv.reset``, which seeds the emulator and loads the ROM again (``loadROM``), and a
session's first game also makes its emulator (``make_env``). Two things take both off the loop:

* **Start states**: the emulator's state right after ``reset(seed)`` (its no-op starts and its
  random generator included: ``cloneState(include_rng=True)``, ~14 KB) and its screen are made
  by a *maker*, a process forked from the worker (:func:`maker_main`), for the seeds a session
  will need (its first game's, its base seed drawn ahead; the next game's while the last one's
  score shows: a session's game ``i`` uses ``base_seed + i``), and sent back as bytes.
  :class:`StartStates` asks for them, checks each (:func:`load_start_state`) and hands it to
  the session's :class:`collector.env.FrameStepper`, which restores it (``restoreState``,
  ~0.1 ms) instead of resetting. A game whose state has not come is reset as before, counted.
* **Spare emulators** (:class:`SpareSteppers`): a session's stepper goes back to its worker when
  the session ends and serves the next one (a restored state makes what it played before
  irrelevant: tests/test_start_states.py proves it bit for bit); a worker makes spares while it
  has no game to step.

The recording does not change: a restored start is the reset's, RAM, screen, lives, frame
numbers and the sticky actions' generator, so every file verifies as before.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import zlib
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from collector.env_config import SCREEN_SHAPE, EnvConfig, noop_start_frames, rom_md5
from collector.errors import InvadersError

#: A start state's size: Space Invaders' is ~14.4 KB (RAM, TIA, CPU, the generator).
STATE_MIN_BYTES = 1_000
STATE_MAX_BYTES = 64_000
#: A state names its cartridge (the ROM's md5) in its first bytes.
STATE_HEADER_BYTES = 128
#: Start states a worker keeps (least recently used dropped first): ~14 KB each.
STATES_KEPT = 256
#: Emulators a maker keeps, one per environment config (a server has one).
MAKER_CONFIGS = 4
#: How long a game about to begin waits for the maker to start (and make its emulator).
MAKER_START_S = 30.0
#: Spare emulators a worker keeps (each ~10 MB), and how many it makes while idle.
SPARES_MAX = 4
SPARES_IDLE = 4


@dataclasses.dataclass(frozen=True)
class StartState:
    """A game's start made elsewhere: the emulator's state (``ale_py.ALEState``) and its screen,
    as palette indices and RGB (a state holds no frame buffer: restored, the emulator still
    shows what it played before)."""

    emulator: Any
    indices: np.ndarray  # (210, 160) uint8
    rgb: np.ndarray  # SCREEN_SHAPE uint8


def make_start_state(stepper, seed: int) -> tuple[bytes, bytes, bytes]:
    """``stepper`` reset to ``seed`` (the blocking way), as the bytes :func:`load_start_state`
    reads: the emulator's state with its generator, and its screen (indices, RGB), compressed."""
    stepper.start_states = None
    stepper.reset(seed)
    indices = np.zeros(SCREEN_SHAPE[:2], dtype=np.uint8)
    stepper.ale.getScreen(indices)
    state = stepper.ale.cloneState(include_rng=True).__getstate__()
    return state, zlib.compress(indices.data, 1), zlib.compress(stepper.screen().data, 1)


def _screen(data: Any, shape: tuple[int, ...], seed: int, what: str) -> np.ndarray:
    size = int(np.prod(shape))
    if not isinstance(data, bytes) or len(data) > size:
        raise InvadersError(f"the start state of seed {seed} has no {what} screen")
    try:
        inflater = zlib.decompressobj()
        raw = inflater.decompress(data, size)  # at most the screen's size, whatever it holds
    except zlib.error:
        raise InvadersError(f"the {what} screen of seed {seed}'s start state is broken") from None
    if len(raw) != size or inflater.unconsumed_tail:
        raise InvadersError(f"the {what} screen of seed {seed}'s start state is not {size:,} bytes")
    return np.frombuffer(raw, dtype=np.uint8).reshape(shape)


def load_start_state(data: Any, seed: int, config: EnvConfig) -> StartState:
    """The start in ``data`` (what :func:`make_start_state` made, from a maker), checked before
    any emulator takes it: three bytes objects of plausible sizes, a state ``ale_py`` reads, as
    many frames into its game as ``seed``'s no-op starts, and two screens of the right size.
    Anything else is one sentence (InvadersError)."""
    import ale_py

    if not (isinstance(data, tuple) and len(data) == 3):
        raise InvadersError(
            f"the start state of seed {seed} is {type(data).__name__}, not (state, screens)"
        )
    emulator, indices, rgb = data
    if not isinstance(emulator, bytes):
        raise InvadersError(
            f"the start state of seed {seed} is {type(emulator).__name__}, not bytes"
        )
    if not STATE_MIN_BYTES <= len(emulator) <= STATE_MAX_BYTES:
        raise InvadersError(
            f"the start state of seed {seed} has {len(emulator):,} bytes, outside the "
            f"{STATE_MIN_BYTES:,}-{STATE_MAX_BYTES:,} an emulator state has"
        )
    if rom_md5(config.game).encode() not in emulator[:STATE_HEADER_BYTES]:
        raise InvadersError(f"the start state of seed {seed} is not one of this game's emulator")
    try:
        state = ale_py.ALEState(emulator)
    except Exception:  # ale_py raises SystemError for bytes it cannot read
        raise InvadersError(f"the start state of seed {seed} is not an emulator state") from None
    frames = state.getEpisodeFrameNumber()
    # NoopStarts resets without them when the no-ops alone end the game (a huge noop_max).
    if frames not in (noop_start_frames(seed, config.noop_max), 0):
        raise InvadersError(
            f"the start state of seed {seed} is {frames} frames into its game, not at its start"
        )
    return StartState(
        state, _screen(indices, SCREEN_SHAPE[:2], seed, "indexed"),
        _screen(rgb, SCREEN_SHAPE, seed, "RGB"),
    )  # fmt: skip


# -- the maker: a process of the worker's own ----------------------------------------------------
def maker_main(fd: int, config_json: str, stepper=None) -> None:
    """The maker's loop: it makes an emulator of ``config_json`` (its worker's study's), says
    ``"ready"`` on the socket ``fd``, then answers each request ``(config JSON, seed)`` with
    ``(config JSON, seed, what make_start_state made, or a sentence)``, at its worker's
    priority: every state it is asked for is one a game waits for, or made while the worker
    is idle (at nice 19, or SCHED_IDLE, it starved when 32 games played, and half their first
    games were reset on their loops). It ignores Ctrl-C and SIGTERM (they reach the server's
    whole process group; its worker stops it) and ends when its worker's end of the socket
    closes. ``stepper``: an emulator of ``config_json`` to make them with (a forked maker's
    copy of its worker's spare)."""
    from collector.env import FrameStepper

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    pipe = Connection(fd)
    steppers: collections.OrderedDict[str, FrameStepper] = collections.OrderedDict()
    if stepper is not None:
        stepper.keeper = None  # this process's own copy
        steppers[config_json] = stepper
    else:
        with contextlib.suppress(InvadersError):  # else told with the first request's answer
            steppers[config_json] = FrameStepper(EnvConfig.from_json(config_json))
    try:
        pipe.send("ready")
    except OSError:
        return
    while True:
        try:
            request = pipe.recv()
        except (EOFError, OSError):
            break
        key = request if isinstance(request, tuple) and len(request) == 2 else (None, None)
        config_json, seed = key
        try:
            if not isinstance(config_json, str) or type(seed) is not int:
                raise InvadersError("a start state request is (config JSON, seed)")
            stepper = steppers.pop(config_json, None)
            if stepper is None:
                stepper = FrameStepper(EnvConfig.from_json(config_json))
                if len(steppers) >= MAKER_CONFIGS:
                    steppers.popitem(last=False)[1].close()
            steppers[config_json] = stepper
            answer: tuple | str = make_start_state(stepper, seed)
        except InvadersError as exc:
            answer = str(exc)
        except Exception as exc:  # a bug: told to the worker, which resets the blocking way
            answer = f"making a start state failed: {exc!r}"
        try:
            pipe.send((*key, answer))
        except OSError:
            break
    for stepper in steppers.values():
        stepper.close()


class _Forked:
    """A forked maker's process: what :meth:`StartStates.close` and tests ask of a Popen."""

    def __init__(self, pid: int):
        self.pid = pid
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            with contextlib.suppress(ChildProcessError):
                pid, status = os.waitpid(self.pid, os.WNOHANG)
                if pid:
                    self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() > deadline:
                raise subprocess.TimeoutExpired("the start state maker", timeout)
            time.sleep(0.005)  # a polling interval: it exits at once when its socket closes
        return self.returncode

    def kill(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(self.pid, signal.SIGKILL)


class StartStates:
    """A worker's start states: asked of its maker one at a time (a game about to begin first,
    a session's next game after), kept until used or pushed out (:data:`STATES_KEPT`), and
    handed out by :meth:`provider`; ``counts`` says how many games started from a state
    (``restored``), how many were reset the blocking way because none had come (``blocking``)
    and how many states were refused (``refused``)."""

    def __init__(self, log=None):
        self.log = log or (lambda line: None)
        self.process: subprocess.Popen | None = None
        self.pipe: Connection | None = None
        self.ready: collections.OrderedDict[tuple[str, int], Any] = collections.OrderedDict()
        self.asked: dict[tuple[str, int], float] = {}  # requested (queued or sent) -> when
        self.urgent: collections.deque[tuple[str, int]] = collections.deque()
        self.later: collections.deque[tuple[str, int]] = collections.deque()
        self.in_flight: tuple[str, int] | None = None
        self.started_at = time.monotonic()
        self.ready_at: float | None = None  # when the maker said it is ready
        self.counts = {"restored": 0, "blocking": 0, "refused": 0}

    def start(self, config: EnvConfig, stepper=None) -> None:
        """Start the maker, with an emulator of ``config``: forked from this process (its
        modules imported already: a worker starts with a crowd arriving, when a second import
        would delay every game's start; ``stepper``, an emulator of ``config`` made already, is
        its own copy), else a new Python process."""
        ours, theirs = socket.socketpair()
        self.started_at = time.monotonic()
        if hasattr(os, "fork"):
            pid = os.fork()
            if pid == 0:  # the maker: nothing of this process is used but its modules
                try:
                    ours.close()
                    fd = theirs.fileno()
                    os.closerange(3, fd)  # the worker's pipe and files stay the worker's
                    os.closerange(fd + 1, os.sysconf("SC_OPEN_MAX"))
                    maker_main(fd, config.to_json(), stepper)
                finally:
                    os._exit(0)  # none of this process's exit handlers
            theirs.close()
            self.process = _Forked(pid)
            self.pipe = Connection(ours.detach())
            return
        code = (  # Ctrl-C reaches the server's whole group: ignored from the first line
            "import signal; signal.signal(signal.SIGINT, signal.SIG_IGN); "
            "signal.signal(signal.SIGTERM, signal.SIG_IGN); "
            "from collector.start_states import maker_main; "
            f"maker_main({theirs.fileno()}, {config.to_json()!r})"
        )
        self.process = subprocess.Popen(
            [sys.executable, "-c", code], pass_fds=[theirs.fileno()], stdin=subprocess.DEVNULL,
            close_fds=True,
        )  # fmt: skip
        theirs.close()
        self.pipe = Connection(ours.detach())

    def fileno(self) -> int | None:
        return None if self.pipe is None else self.pipe.fileno()

    def close(self) -> None:
        """Close the maker's socket (it exits) and wait for it."""
        if self.pipe is not None:
            with contextlib.suppress(OSError):
                self.pipe.close()
            self.pipe = None
        self.ready.clear()  # no emulator state left for the interpreter's exit to find
        if self.process is not None:
            try:
                self.process.wait(5.0)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
            self.process = None

    # -- asking ---------------------------------------------------------------------------------
    def want(self, config: EnvConfig, seed: int, urgent: bool = False) -> None:
        """Ask for ``seed``'s start state unless it is here or asked for already."""
        key = (config.to_json(), int(seed))
        if self.pipe is None or key in self.ready or key in self.asked:
            return
        self.asked[key] = time.monotonic()
        (self.urgent if urgent else self.later).append(key)
        self._send_next()

    def waiting(self, config: EnvConfig, seed: int, within: float) -> bool:
        """Whether ``seed``'s state is asked for, not here yet, and asked less than ``within``
        seconds ago, or since the maker became ready (a game about to begin may wait that long
        for it; while the maker starts, up to MAKER_START_S)."""
        asked = self.asked.get((config.to_json(), int(seed)))
        if asked is None:
            return False
        now = time.monotonic()
        if self.ready_at is None:
            return now - self.started_at < MAKER_START_S
        return now - max(asked, self.ready_at) < within

    def hurry(self, config: EnvConfig, seed: int) -> None:
        """``seed``'s state next (a game waits for it), unless it is being made already."""
        key = (config.to_json(), int(seed))
        if key in self.asked and key != self.in_flight:
            for queue in (self.urgent, self.later):
                with contextlib.suppress(ValueError):
                    queue.remove(key)
            self.urgent.appendleft(key)

    def _send_next(self) -> None:
        # Sent before the maker says it is ready too: its socket keeps them until it reads.
        while self.in_flight is None and (self.urgent or self.later):
            key = (self.urgent or self.later).popleft()
            if key not in self.asked:
                continue  # already here (asked twice)
            try:
                self.pipe.send(key)
            except OSError:
                self._maker_gone("its socket broke")
                return
            self.in_flight = key

    def receive(self) -> None:
        """Take every answer waiting (the worker's loop calls this when the socket is readable)."""
        if self.pipe is None:
            return
        try:
            while self.pipe.poll(0):
                answer = self.pipe.recv()
                if answer == "ready" and self.ready_at is None:
                    self.ready_at = time.monotonic()
                else:
                    self._answer(answer)
        except (EOFError, OSError):
            self._maker_gone(f"it ended (exit code {self.process and self.process.poll()})")
            return
        self._send_next()

    def _answer(self, answer: Any) -> None:
        key, self.in_flight = self.in_flight, None
        self.asked.pop(key, None)
        try:
            if not (isinstance(answer, tuple) and len(answer) == 3 and answer[:2] == key):
                raise InvadersError(f"the start state maker answered {type(answer).__name__} "
                                    f"for a request of seed {key[1]}")  # fmt: skip
            if isinstance(answer[2], str):
                raise InvadersError(answer[2])
            self.ready[key] = load_start_state(answer[2], key[1], EnvConfig.from_json(key[0]))
        except InvadersError as exc:
            self.counts["refused"] += 1
            self.log(f"a start state was refused: {exc}")
            return
        while len(self.ready) > STATES_KEPT:
            self.ready.popitem(last=False)

    def _maker_gone(self, why: str) -> None:
        self.log(f"the start state maker stopped ({why}); games start the blocking way")
        with contextlib.suppress(OSError):
            self.pipe.close()
        self.pipe = None
        self.asked.clear()
        self.urgent.clear()
        self.later.clear()
        self.in_flight = None

    # -- using ----------------------------------------------------------------------------------
    def take(self, config: EnvConfig, seed: int):
        """``seed``'s checked state (kept: a restarted game uses it again); None, counted, when
        it has not come (the stepper resets the blocking way)."""
        key = (config.to_json(), int(seed))
        state = self.ready.get(key)
        if state is None:
            self.counts["blocking"] += 1
            return None
        self.ready.move_to_end(key)
        self.counts["restored"] += 1
        return state

    def provider(self, config: EnvConfig):
        """What a :class:`collector.env.FrameStepper` of ``config`` asks first at each reset."""
        return lambda seed: self.take(config, seed)


class SpareSteppers:
    """A worker's idle emulators, by environment config, at most :data:`SPARES_MAX`. A session
    takes one for its first game (counted ``spare``; one made there and then, counted
    ``made_in_play``, if none is) and its stepper comes back when the session closes it
    (``close`` hands it back, from whichever thread finishes the session's file); one more than
    the pool holds is closed."""

    def __init__(self):
        self.lock = threading.Lock()
        self.spares: list = []
        self.counts = {"spare": 0, "made_in_play": 0, "made_idle": 0}

    def take(self, config: EnvConfig, start_states=None):
        from collector.env import FrameStepper

        with self.lock:
            stepper = next((s for s in self.spares if s.config == config), None)
            if stepper is not None:
                self.spares.remove(stepper)
                self.counts["spare"] += 1
        if stepper is None:
            stepper = FrameStepper(config)
            self.counts["made_in_play"] += 1
        stepper.keeper = self.give_back
        stepper.start_states = start_states
        return stepper

    def give_back(self, stepper) -> None:
        stepper.start_states = None
        with self.lock:
            if any(s is stepper for s in self.spares):
                return  # closed twice
            if len(self.spares) < SPARES_MAX:
                self.spares.append(stepper)
                return
        stepper.keeper = None
        stepper.close()

    def short(self, config: EnvConfig) -> bool:
        """Whether fewer than :data:`SPARES_IDLE` emulators of ``config`` are spare."""
        with self.lock:
            return sum(s.config == config for s in self.spares) < SPARES_IDLE

    def make_one(self, config: EnvConfig) -> None:
        """One spare more (while the worker has no game to step: it takes ~0.2 s)."""
        from collector.env import FrameStepper

        stepper = FrameStepper(config)
        stepper.keeper = self.give_back
        self.counts["made_idle"] += 1
        self.give_back(stepper)

    def close(self) -> None:
        with self.lock:
            spares, self.spares = self.spares, []
        for stepper in spares:
            stepper.keeper = None
            stepper.close()
