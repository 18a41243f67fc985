"""Load on ``invaders serve``: N simulated participants playing at once.

    python benchmarks/bench_serve.py [--participants 1 4 16 32] [--seconds 15] [--workers N]

For each N, a real server process (``invaders serve --allow-slow``) and N websocket clients on
loopback in this process, each playing like a scripted player: Enter to start, then a random
move/fire key pressed or released every 2-30 frames, pongs to every ping. After ``--seconds``
of play every client presses Esc and waits for its session to be saved. Reported per N:

* lateness of the server's frames (p50, p99, max): when a played frame was handed to its
  websocket, after its deadline on the session's pacer; and the part of it spent before the
  session's thread handed the frame to the event loop (waking up, stepping, recording,
  encoding): the rest is the event loop's wait for the CPU and the GIL;
* frames per second each participant's game achieved (60 is real time; below it the game ran
  in slow motion on the server, every frame still recorded);
* frames recorded (the server's files) against frames delivered (game frames the clients
  received: one more per game, its first screen), and frames the server dropped for a slow
  client (from what it sees, never from the recording);
* bytes per second per participant (what its client received);
* CPU per participant: the server's user+system CPU (its process and its worker processes)
  over the play window, per participant, as a share of one core; and against the baseline: the
  same work (step, record with frames, encode the frame) for 60 frames, timed unthrottled in
  this process; and per frame the participants received, against the baseline's per frame
  (what serving a frame costs beyond a bare GameSession's, whatever the frame rate reached);
* files: every session's file present and verified (``replay --verify``: each episode
  re-simulated to its RAM, rewards and stored frames), no journal left, and the server's exit
  line saying every session is saved. Any missing or unverified file fails the run.

Load comes from this process's clients too: both share the machine's cores.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
MOVE_KEYS = ["ArrowLeft", "ArrowRight", "KeyA", "KeyD", "Space"]


def baseline_frame_cost(frames: int = 600) -> float:
    """CPU seconds per frame of one GameSession unthrottled: step, record with frames, and the
    server's frame encoding (palette indices, zlib level 1)."""
    from collector.game import GameSession
    from collector.screens import KeyInput

    with tempfile.TemporaryDirectory() as tmp:
        s = GameSession(player="B0", out_dir=tmp, seed=0, fps=None)
        s.step([KeyInput("Enter")])
        s.step([KeyInput("ArrowRight")])
        indices = np.zeros((210, 160), dtype=np.uint8)
        start = time.process_time()
        for i in range(frames):
            s.step([KeyInput("Space", i % 20 < 10)])
            s.recorder.stepper.ale.getScreen(indices)
            zlib.compress(indices.data, 1)
        cost = (time.process_time() - start) / frames
        s.request_stop()
        s.step([])
    return cost


def verified_files(out: Path) -> tuple[int, list[str]]:
    """How many of the ``.h5`` files under ``out`` verify, and what is wrong with the others
    (a journal left is a session not saved)."""
    from collector.env import FrameStepper
    from collector.recording import Recording
    from collector.replay import replay_episode

    problems = [f"{j} was left (its session was not saved)" for j in sorted(out.rglob("*.journal"))]
    ok, stepper = 0, None
    try:
        for path in sorted(out.rglob("*.h5")):
            with Recording(path) as rec:
                stepper = stepper or FrameStepper(rec.env_config)
                bad = [
                    ep.name
                    for ep in rec.episodes
                    if not replay_episode(ep, stepper, check_frames=True).ok
                ]
                if bad or not len(rec):
                    problems.append(f"{path}: episodes {bad or 'none'} do not verify")
                else:
                    ok += 1
    finally:
        if stepper is not None:
            stepper.close()
    return ok, problems


def cpu_seconds(pid: int) -> float:
    """User+system CPU of the server process and of its children (its worker processes)."""
    total = 0
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            fields = (proc / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(proc.name) == pid or int(fields[1]) == pid:
            total += int(fields[11]) + int(fields[12])
    return total / os.sysconf("SC_CLK_TCK")


class Client:
    def __init__(self, index: int, seed: int):
        self.name = f"B{index:02d}"
        self.rng = np.random.default_rng(seed)
        self.state = None
        self.frames = 0  # game frames received
        self.bytes = 0
        self.window_frames = 0
        self.window_bytes = 0
        self.counting = False
        self.next_change = 0
        self.held: set[str] = set()
        self.stop = False
        self.ended = False

    async def run(self, url: str, http) -> None:
        import aiohttp

        query = f"?participant={self.name}"  # as the page's requests (what a proxy routes by)
        while True:  # the server gives one address 16 unused tokens at once (429: wait)
            r = await http.post(
                url + "api/session" + query, json={"part": "play", "participant": self.name}
            )
            if r.status != 429:
                break
            await asyncio.sleep(0.1 + 0.2 * self.rng.random())
        body = await r.json()
        if "token" not in body:
            raise SystemExit(f"{self.name}: the server refused a session: {body}")
        async with http.ws_connect(url + "ws/" + body["token"] + query) as ws:
            key = lambda code, down: ws.send_str(  # noqa: E731
                json.dumps({"t": "key", "code": code, "down": down, "char": ""})
            )
            escaped = False
            while True:
                msg = await ws.receive()
                if msg.type == aiohttp.WSMsgType.BINARY:
                    self.bytes += len(msg.data)
                    if self.counting:
                        self.window_bytes += len(msg.data)
                    if msg.data[0] == 1:
                        self.frames += 1
                        self.window_frames += self.counting
                        if self.state == "playing" and self.frames >= self.next_change:
                            code = MOVE_KEYS[int(self.rng.integers(len(MOVE_KEYS)))]
                            down = code not in self.held
                            (self.held.add if down else self.held.discard)(code)
                            await key(code, down)
                            self.next_change = self.frames + int(self.rng.integers(2, 30))
                elif msg.type == aiohttp.WSMsgType.TEXT:
                    self.bytes += len(msg.data)
                    if self.counting:
                        self.window_bytes += len(msg.data)
                    m = json.loads(msg.data)
                    if m["t"] == "ping":
                        await ws.send_str(json.dumps({"t": "pong", "id": m["id"]}))
                    elif m["t"] == "screen":
                        self.state = m["state"]
                        if self.state in ("start", "game_over"):
                            await key("Enter", True)
                            await key("Enter", False)
                        elif self.state == "summary":
                            await key("Space", True)
                    elif m["t"] == "end":
                        self.ended = True
                else:
                    break
                if self.stop and not escaped:
                    escaped = True
                    await key("Escape", True)


async def load(url: str, n: int, seconds: float, pid: int) -> dict:
    import aiohttp

    clients = [Client(i, seed=i) for i in range(n)]
    async with aiohttp.ClientSession() as http:
        tasks = [asyncio.create_task(c.run(url, http)) for c in clients]
        deadline = time.monotonic() + 240
        while not all(c.state == "playing" for c in clients):
            if time.monotonic() > deadline:
                raise SystemExit("the clients did not all start playing within 240 s")
            await asyncio.sleep(0.05)
        await asyncio.sleep(1.0)  # past the sessions' first frames
        for c in clients:
            c.counting = True
        cpu0, t0 = cpu_seconds(pid), time.monotonic()
        await asyncio.sleep(seconds)
        cpu1, t1 = cpu_seconds(pid), time.monotonic()
        for c in clients:
            c.counting = False
            c.stop = True
        await asyncio.wait_for(asyncio.gather(*tasks), 120)
    window = t1 - t0
    return {
        "window_s": window,
        "cpu_s": cpu1 - cpu0,
        "delivered": sum(c.frames for c in clients),
        "window_frames": sum(c.window_frames for c in clients),
        "bytes_per_s": sum(c.window_bytes for c in clients) / window / n,
        "ended": sum(c.ended for c in clients),
    }


def run_level(n: int, seconds: float, tmp: Path, serve_flags: list[str]) -> dict:
    study = tmp / "study.toml"
    study.write_text('[play]\ngames = "unlimited"\n')
    stats_file = tmp / f"stats-{n}.json"
    out = tmp / f"sessions-{n}"
    child = subprocess.Popen(
        [sys.executable, "-m", "invaders", "serve", "--out", str(out), "--study", str(study),
         "--port", "0", "--allow-slow", "--max-sessions", str(max(n, 1) + 4),
         "--stats-file", str(stats_file), *serve_flags],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=ROOT,
        start_new_session=True,
    )  # fmt: skip
    try:
        url = re.search(r"at (http://\S+/)", child.stdout.readline()).group(1)
        got = asyncio.run(load(url, n, seconds, child.pid))
    finally:
        os.killpg(child.pid, signal.SIGTERM)
        child.wait(timeout=120)
    exit_line = child.stdout.read().strip().splitlines()[-1:]
    stats = json.loads(stats_file.read_text())
    verified, problems = verified_files(out)
    late = np.array(stats["lateness_ms"])
    handoff = np.array(stats["handoff_ms"])
    got.update(
        handoff_p50=float(np.percentile(handoff, 50)),
        handoff_p99=float(np.percentile(handoff, 99)),
        recorded=stats["frames_recorded"],
        dropped=stats["frames_dropped"],
        p50=float(np.percentile(late, 50)),
        p99=float(np.percentile(late, 99)),
        max=float(late.max()),
        late_4ms=float(np.mean(late > 4.0)),
        files=len(list(out.rglob("*.h5"))),
        verified=verified,
        saved=stats["saved"],
        problems=problems,
        exit_line=exit_line[0] if exit_line else "(none)",
    )
    return got


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--participants", type=int, nargs="+", default=[1, 4, 16, 32])
    ap.add_argument("--seconds", type=float, default=15.0, help="play window per level")
    ap.add_argument(
        "--workers",
        type=int,
        default=None,
        help="the server's --workers (default: its own default, one per core)",
    )
    args = ap.parse_args()
    serve_flags = [] if args.workers is None else ["--workers", str(args.workers)]
    print("load average before: " + " ".join(f"{x:.1f}" for x in os.getloadavg()))
    cost = baseline_frame_cost()
    print(f"baseline: {cost * 1e3:.2f} ms CPU per frame unthrottled (step, record, encode): "
          f"{cost * 60 * 100:.1f}% of a core for one participant at 60 frames/s")  # fmt: skip
    print(
        "| N | frames/s per participant | lateness p50 / p99 / max (ms) | of which stepped and "
        "encoded, p50 / p99 (ms) | frames > 4 ms late | "
        "recorded | delivered | dropped | KB/s per participant | CPU per participant "
        "(% of a core) | vs baseline | server CPU per frame (ms) | vs a bare GameSession's | "
        "files verified | load average (1 min) after |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    failed = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.participants:
            r = run_level(n, args.seconds, Path(tmp), serve_flags)
            per = r["cpu_s"] / r["window_s"] / n
            fps = r["window_frames"] / r["window_s"] / n
            per_frame = r["cpu_s"] / max(r["window_frames"], 1)  # front and workers together
            print(
                f"| {n} | {fps:.1f} | {r['p50']:.2f} / {r['p99']:.2f} / {r['max']:.1f} | "
                f"{r['handoff_p50']:.2f} / {r['handoff_p99']:.2f} | "
                f"{100 * r['late_4ms']:.2f}% | {r['recorded']:,} | {r['delivered']:,} | "
                f"{r['dropped']:,} | {r['bytes_per_s'] / 1000:.1f} | {100 * per:.1f} | "
                f"{per / (cost * 60):.2f}x | {per_frame * 1e3:.2f} | {per_frame / cost:.2f}x | "
                f"{r['verified']} of {n} | "
                f"{os.getloadavg()[0]:.1f} |",
                flush=True,
            )
            if r["verified"] != n or r["files"] != n or r["ended"] != n or r["saved"] != n:
                failed.append(
                    f"N = {n}: {r['verified']} of {n} files verified ({r['files']} files, "
                    f"{r['ended']} pages told the end, the server saved {r['saved']}); "
                    f"{'; '.join(r['problems']) or 'no other problem found'}; the server's "
                    f"last line: {r['exit_line']}"
                )
    if failed:
        raise SystemExit(
            "bench_serve: not every session was saved and verified:\n" + "\n".join(failed)
        )


if __name__ == "__main__":
    main()
