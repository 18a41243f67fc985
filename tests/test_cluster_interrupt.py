"""Ctrl-C under Ray (issue 35): ``rollout`` and ``evaluate`` with ``--cluster local``, sent
SIGINT as a terminal does (to the command's process group) while the work runs, exit 130
within 10 s, with no segfault or traceback, and leave no process of theirs or of Ray's node
(found by session and process group, from ``/proc``) and no listening socket.

It went wrong in 6 of 11 trials: a segfault in Ray's io thread after "interrupted", an
evaluation that swallowed the Ctrl-C (``Exception ignored in: <function _releaseLock>``) and
ran to its end, Ray's agents alive and listening after exit. The slow test repeats the trial
20 times for each command; the default suite plays one rollout trial.
"""

import contextlib
import logging
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest

from analysis.cluster import ray_available

from .conftest import marked_env, processes_left

SAMPLE = "recordings/sample"
needs_ray = pytest.mark.skipif(not ray_available(), reason="Ray (the cluster extra) is missing")
#: What the command prints once its local node is up and its tasks are being sent.
NODE_UP = re.compile(r"^started a local Ray node \(\d+ CPUs\)")
EXIT_WITHIN_S = 10.0
BAD_STDERR = (
    "Traceback",
    "Segmentation fault",
    "SIGSEGV",
    "Fatal Python error",
    "Exception ignored",
)


def _stat(pid: int) -> tuple[str, int, int, int] | None:
    """``(state, ppid, pgrp, session)`` of a process, or None once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return fields[0], int(fields[1]), int(fields[2]), int(fields[3])


def _all_stats() -> dict[int, tuple[str, int, int, int]]:
    found = {}
    for entry in Path("/proc").glob("[0-9]*"):
        stat = _stat(int(entry.name))
        if stat is not None:
            found[int(entry.name)] = stat
    return found


def _family(root: int) -> dict[int, tuple[str, int, int, int]]:
    """The live descendants of ``root``, and every live process sharing a session or a process
    group with one of them (Ray's workers are in groups of their own)."""
    stats = {pid: st for pid, st in _all_stats().items() if st[0] != "Z"}
    children: dict[int, list[int]] = {}
    for pid, st in stats.items():
        children.setdefault(st[1], []).append(pid)
    tree, todo = {root}, [root]
    while todo:
        for child in children.get(todo.pop(), []):
            if child not in tree:
                tree.add(child)
                todo.append(child)
    groups = {stats[p][2] for p in tree if p in stats}
    sessions = {stats[p][3] for p in tree if p in stats}
    return {
        pid: st for pid, st in stats.items() if pid in tree or st[2] in groups or st[3] in sessions
    }


def _listeners(pids: set[int]) -> list[str]:
    out = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True, check=True).stdout
    return [
        line for line in out.splitlines() if {int(p) for p in re.findall(r"pid=(\d+)", line)} & pids
    ]


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def interrupt_trial(argv: list[str], moment: str, rng: random.Random) -> dict:
    """Run ``invaders ARGV`` in a session of its own, send SIGINT to its process group (as
    Ctrl-C at a terminal does) at ``moment``, and return what happened.

    ``moment``: ``working`` -- once the command printed that its node is up (its tasks are
    sent at that point), then 0-3 s later, drawn from ``rng`` (a task starting on its worker, or
    playing); ``starting`` -- once Ray's first process exists, then 0-5 s later (the node
    starting, the driver connecting, sometimes the tasks starting).
    """
    env = {**os.environ, "PYTHONWARNINGS": "ignore", **marked_env()}
    proc = subprocess.Popen(
        [sys.executable, "-m", "invaders", *argv],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=Path(__file__).resolve().parents[1],
        start_new_session=True,
    )
    lines: list[str] = []
    node_up = threading.Event()

    def read() -> None:
        for line in proc.stderr:
            lines.append(line)
            if NODE_UP.match(line):
                node_up.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    seen: dict[int, tuple[str, int, int, int]] = {}
    cmdlines: dict[int, str] = {}

    def look() -> None:
        family = _family(proc.pid)
        for pid in family.keys() - cmdlines.keys():
            cmdlines[pid] = _cmdline(pid)
        seen.update(family)

    def leftovers() -> dict[int, str]:
        groups = {st[2] for st in seen.values()}
        sessions = {st[3] for st in seen.values()}
        return {
            pid: _cmdline(pid)
            for pid, st in _all_stats().items()
            if st[0] != "Z" and (pid in seen or st[2] in groups or st[3] in sessions)
        }

    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None:
            look()
            if moment == "working" and node_up.is_set():
                break
            if moment == "starting" and len(seen) > 1:
                break
            time.sleep(0.05)
        else:
            raise AssertionError(f"never got to {moment}: {''.join(lines)[-2000:]}")
        delay = rng.uniform(0, 3.0 if moment == "working" else 5.0)
        time.sleep(delay)  # a drawn moment after the condition, not a wait for one
        look()
        os.killpg(proc.pid, signal.SIGINT)
        sent = time.monotonic()
        try:
            returncode = proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            returncode = None
        took = time.monotonic() - sent
        reader.join(timeout=10)
        left = leftovers()
        # the node's session folder (its sockets, logs and spilled objects) is gone too
        session = re.compile(r"(/[^\s=,'\"]*/session_[\d_-]+)")
        folders = {f for c in cmdlines.values() for f in session.findall(c)}
        return dict(
            returncode=returncode,
            seconds=took,
            sent=sent,
            delay=delay,
            stderr="".join(lines),
            left=left,
            listening=_listeners(set(seen) | set(left)),
            marked=processes_left(env, grace_s=0),
            ray_seen=sum(1 for c in cmdlines.values() if "ray" in c),
            folders_left=sorted(f for f in folders if Path(f).exists()),
        )
    finally:  # a failed trial leaves nothing for the next one
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        for pid in leftovers():
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)


def problems(result: dict) -> list[str]:
    """What went wrong in a trial (nothing: an empty list)."""
    found = []
    if result["returncode"] != 130:
        found.append(f"exit {result['returncode']}")
    if result["seconds"] > EXIT_WITHIN_S:
        found.append(f"took {result['seconds']:.1f} s")
    bad = [b for b in BAD_STDERR if b in result["stderr"]]
    if bad:
        found.append(f"stderr has {bad}")
    if result["left"]:
        found.append(f"left {sorted(result['left'].values())}")
    if result["listening"]:
        found.append(f"listening {result['listening']}")
    if result["marked"]:
        found.append(f"marked processes left {result['marked']}")
    if result["folders_left"]:
        found.append(f"Ray folders left {result['folders_left']}")
    if not result["ray_seen"]:
        found.append("no Ray process was seen: the trial tested nothing")
    return found


def rollout_argv(out: Path) -> list[str]:
    return ["rollout", "--scripted", "random", "--episodes", "40", "--envs", "1",
            "--out", str(out), "--cluster", "local"]  # fmt: skip


def evaluate_argv(out: Path) -> list[str]:
    return ["evaluate", "--data", SAMPLE, "--agent", "uniform", "--episodes", "20",
            "--envs", "1", "--bootstrap", "0", "--no-c2st", "--out", str(out),
            "--cluster", "local"]  # fmt: skip


ARGV = {"rollout": rollout_argv, "evaluate": evaluate_argv}


def run_trials(command: str, moment: str, count: int, tmp: Path, seed: int = 35) -> list[dict]:
    rng = random.Random(f"{seed}-{command}-{moment}")
    results = []
    for k in range(count):
        result = interrupt_trial(ARGV[command](tmp / f"{command}-{moment}-{k}"), moment, rng)
        result["problems"] = problems(result)
        results.append(result)
    return results


def tally(results: list[dict]) -> str:
    ok = sum(1 for r in results if not r["problems"])
    worst = max(r["seconds"] for r in results)
    why = Counter(p.split(" ")[0] for r in results for p in r["problems"])
    line = f"{ok} of {len(results)} clean (slowest exit {worst:.1f} s)"
    return f"{line}; {dict(why)}" if why else line


def test_a_ctrl_c_inside_logging_is_raised_just_after_it():
    """Raised inside logging (its lock release after a fork), a KeyboardInterrupt was printed as
    "Exception ignored" and lost; it is delivered again once the code is out of logging."""
    from analysis.cluster import sigint

    class CtrlCWhileLogging(logging.Handler):
        def emit(self, record):
            signal.raise_signal(signal.SIGINT)
            self.reached_end = True

    logger = logging.getLogger("test_cluster_interrupt")
    handler = CtrlCWhileLogging()
    logger.addHandler(handler)
    after_logging = False
    try:
        with sigint.installed(), pytest.raises(KeyboardInterrupt):
            logger.warning("a record")
            after_logging = True
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                time.sleep(0.01)
    finally:
        logger.removeHandler(handler)
    assert handler.reached_end and after_logging
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_ctrl_c_while_held_waits_for_the_check_and_an_ignored_one_stays_ignored():
    from analysis.cluster import sigint

    with sigint.installed():
        with sigint.held():
            signal.raise_signal(signal.SIGINT)
            time.sleep(0.2)  # the retry thread does not deliver it while held
        with pytest.raises(KeyboardInterrupt):
            sigint.check()
        sigint.check()  # raised once
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with sigint.installed():
            signal.raise_signal(signal.SIGINT)
            sigint.check()
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)


@needs_ray
def test_one_ctrl_c_during_a_rollout_on_ray_ends_cleanly(tmp_path):
    (result,) = run_trials("rollout", "working", 1, tmp_path)
    assert result["problems"] == [], (result["problems"], result["stderr"][-3000:])
    assert "interrupted" in result["stderr"]


@needs_ray
@pytest.mark.slow
@pytest.mark.parametrize(
    ("command", "moment", "count"),
    [("rollout", "working", 20), ("evaluate", "working", 20),
     ("rollout", "starting", 5), ("evaluate", "starting", 5)],
)  # fmt: skip
def test_ctrl_c_under_ray_always_ends_the_same_way(tmp_path, command, moment, count):
    results = run_trials(command, moment, count, tmp_path)
    print(f"{command} {moment}: {tally(results)}")
    failed = [(r["delay"], r["problems"], r["stderr"][-1500:]) for r in results if r["problems"]]
    assert failed == [], tally(results)
