"""Load on ``invaders serve``: N simulated participants playing at once.

    python benchmarks/bench_serve.py [--participants 1 4 16 32] [--seconds 15] [--workers N]
    python benchmarks/bench_serve.py --servers 2 --proxy nginx [--participants 2 8 32 64]

For each N, a real server process (``invaders serve --allow-slow``) and N websocket clients on
loopback in this process (with ``--servers K --proxy nginx``: K servers, each with its own
--out and ``--trusted-proxy 127.0.0.1``, behind nginx running docs/nginx-study.conf, which
routes each client by its ?participant= id; the clients talk to nginx only), each playing
like a scripted player: Enter to start, then a random move/fire key pressed or released every
2-30 frames, pongs to every ping. After ``--seconds`` of play every client presses Esc and
waits for its session to be saved. Reported per N:

* lateness of the server's frames (p50, p99, max): when a played frame was handed to its
  websocket, after its deadline on the session's pacer; and the part of it spent before the
  session's thread handed the frame to the event loop (waking up, stepping, recording,
  encoding): the rest is the event loop's wait for the CPU and the GIL;
* frames per second each participant's game achieved (60 is real time; below it the game ran
  in slow motion on the server, every frame still recorded): the played frames the servers
  handed to the websockets in the window, per participant; beside it the frames the clients
  counted in the window (the same, unless this process's clients fell behind reading: at 32 on
  two cores they counted 60-72 a second while the servers sent 60, backlog read late);
* frames recorded (the server's files) against frames delivered (game frames the clients
  received: one more per game, its first screen), and frames the server dropped for a slow
  client (from what it sees, never from the recording);
* bytes per second per participant (what its client received);
* CPU per participant: the servers' user+system CPU (their processes, their worker
  processes and each worker's start-state maker) over the play window, per participant, as a
  share of one core; per frame the participants received, split into the front's and the
  workers' (makers included), against the baseline's per frame: the same work (step, record
  with frames, encode the frame) of a bare GameSession,
  timed in a fresh process before and after each level, unthrottled and paced at 60 Hz by
  its own pacer as the window plays it (a paced frame costs more: it starts on caches that
  other processes used while it slept, as a server's frame does), so the ratio is what
  serving a frame costs beyond a bare GameSession's, whatever the frame rate reached; nginx's
  CPU per frame;
* games' starts (the servers' stats, each worker's counts at its exit): games started from a start
  state made off the worker's loop, games reset on it (the ROM loaded there: no state had come),
  emulators taken from the worker's spares (made while it was idle, or given back by an ended
  session), made for a game, made while the worker was idle;
* files: every session's file present and verified (``replay --verify``: each episode
  re-simulated to its RAM, rewards and stored frames), no journal left, and the server's exit
  line saying every session is saved (with several servers: how many files each holds). Any
  missing or unverified file fails the run.

Load comes from this process's clients too: both share the machine's cores (the clients' CPU
over the window is a column). To see the server with its load generator out of the way, as
remote browsers would be, run the bench with its own session's scheduling weight lowered (the
servers and nginx start in sessions of their own, so they keep theirs)::

    sh -c 'echo 19 > /proc/self/autogroup; exec nice -n 19 python benchmarks/bench_serve.py ...'
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
MOVE_KEYS = ["ArrowLeft", "ArrowRight", "KeyA", "KeyD", "Space"]


def baseline_frame_cost(
    frames: int = 600, fps: float | None = None, frame_level: int | None = None
) -> float:
    """CPU seconds per frame of one GameSession: step, record with frames (compressed at the
    server's ``frame_level``; None: the format's), and the server's frame encoding (palette
    indices, zlib level 1); unthrottled, or paced at ``fps`` by its own pacer as the window
    plays it (sleeping between frames, as a server's worker does: each frame then starts on
    caches other processes have used meanwhile). The clock stops once its journal's writer
    thread has written every block handed to it (before round 6 an unthrottled run stopped
    with most of the frames' compression still queued, uncounted: about half a frame's work)."""
    from collector.game import GameSession
    from collector.recording import RecordingWriter
    from collector.screens import KeyInput

    if frame_level is not None:  # as the server's sessions write (collector.web.server)
        RecordingWriter.journal_options = {"frame_level": frame_level}
    with tempfile.TemporaryDirectory() as tmp:
        s = GameSession(player="B0", out_dir=tmp, seed=0, fps=fps, allow_slow=True, spin=False)
        s.step([KeyInput("Enter")])
        s.step([KeyInput("ArrowRight")])
        s.restart_clock()
        s.writer._journal.flush()
        indices = np.zeros((210, 160), dtype=np.uint8)
        start = time.process_time()
        for i in range(frames):
            s.step([KeyInput("Space", i % 20 < 10)])
            s.recorder.stepper.ale.getScreen(indices)
            zlib.compress(indices.data, 1)
            s.pace()
        s.writer._journal.flush()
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


def cpu_seconds(pids: list[int]) -> tuple[float, float]:
    """User+system CPU of the processes ``pids`` and of all their descendants (a server's
    worker processes and each worker's start-state maker, nginx's workers): (theirs, their
    descendants')."""
    ticks, parents = {}, {}
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            fields = (proc / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        ticks[int(proc.name)] = int(fields[11]) + int(fields[12])
        parents[int(proc.name)] = int(fields[1])
    roots = set(pids)

    def descends(pid: int) -> bool:
        while pid in parents and pid > 1:
            pid = parents[pid]
            if pid in roots:
                return True
        return False

    own = sum(t for pid, t in ticks.items() if pid in roots)
    below = sum(t for pid, t in ticks.items() if pid not in roots and descends(pid))
    tick = os.sysconf("SC_CLK_TCK")
    return own / tick, below / tick


#: The servers' counts of their games' starts (``--stats-file``; each worker's at its exit).
START_COUNTS = (
    "starts_restored", "starts_on_loop", "states_refused", "emulators_reused",
    "emulators_made_in_play", "emulators_made_idle",
)  # fmt: skip


def starts_counted(stats: list[dict]) -> np.ndarray:
    """The servers' start counts summed, in :data:`START_COUNTS`' order."""
    return np.array([[s.get(name, 0) for name in START_COUNTS] for s in stats]).sum(axis=0)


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

            async def send(text: str) -> None:
                # The session may have ended (its game over, the study's games played) and the
                # server be closing the socket: the next receive says so, a send just fails.
                with contextlib.suppress(ConnectionResetError):
                    await ws.send_str(text)

            key = lambda code, down: send(  # noqa: E731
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
                        await send(json.dumps({"t": "pong", "id": m["id"]}))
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


async def load(url: str, n: int, seconds: float, servers: list[int], proxy: int | None) -> dict:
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
        proxies = [proxy] if proxy else []
        cpu0, nginx0, t0 = cpu_seconds(servers), cpu_seconds(proxies), time.monotonic()
        clients0 = time.process_time()  # this process: the clients standing in for browsers
        await asyncio.sleep(seconds)
        cpu1, nginx1, t1 = cpu_seconds(servers), cpu_seconds(proxies), time.monotonic()
        clients1 = time.process_time()
        for c in clients:
            c.counting = False
            c.stop = True
        await asyncio.wait_for(asyncio.gather(*tasks), 120)
    window = t1 - t0
    return {
        "window": (t0, t1),
        "window_s": window,
        "front_cpu_s": cpu1[0] - cpu0[0],
        "workers_cpu_s": cpu1[1] - cpu0[1],
        "cpu_s": sum(cpu1) - sum(cpu0),
        "nginx_cpu_s": sum(nginx1) - sum(nginx0),
        "clients_cpu_s": clients1 - clients0,
        "delivered": sum(c.frames for c in clients),
        "window_frames": sum(c.window_frames for c in clients),
        "bytes_per_s": sum(c.window_bytes for c in clients) / window / n,
        "ended": sum(c.ended for c in clients),
    }


def nginx_config(folder: Path, port: int, upstreams: list[str], extra: str = "") -> Path:
    """docs/nginx-study.conf listening on ``port`` with ``upstreams`` as its servers, inside a
    main file of its own (its pid, logs and temporary files in ``folder``); ``extra`` is added
    to its location (tests/test_serve_nginx.py names the answering server in a header)."""
    site = (ROOT / "docs" / "nginx-study.conf").read_text()
    site = site.replace("listen 127.0.0.1:8000;", f"listen 127.0.0.1:{port};")
    servers = "".join(f"    server {u};\n" for u in upstreams)
    site, n = re.subn(r"(    server 127\.0\.0\.1:800[12];\n)+", servers, site)
    assert n == 1, "docs/nginx-study.conf no longer lists its example servers"
    site = site.replace("proxy_pass http://invaders_study;", "proxy_pass http://invaders_study;"
                        + extra)  # fmt: skip
    (folder / "site.conf").write_text(site)
    temp = "".join(f"    {k}_temp_path {folder}/{k};\n" for k in
                   ("client_body", "proxy", "fastcgi", "uwsgi", "scgi"))  # fmt: skip
    main = folder / "nginx.conf"
    main.write_text(
        ("user root;\n" if os.geteuid() == 0 else "")
        + f"worker_processes auto;\ndaemon off;\npid {folder}/nginx.pid;\n"
        f"error_log {folder}/error.log;\nevents {{ worker_connections 1024; }}\n"
        f"http {{\n    access_log off;\n{temp}    include {folder}/site.conf;\n}}\n"
    )
    return main


def nginx_binary() -> str | None:
    return shutil.which("nginx") or (
        "/usr/sbin/nginx" if os.access("/usr/sbin/nginx", os.X_OK) else None
    )


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop_group(child: subprocess.Popen) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(child.pid, signal.SIGTERM)
    child.wait(timeout=120)


def run_level(
    n: int, seconds: float, tmp: Path, serve_flags: list[str], servers: int, pin: bool = False
) -> dict:
    """N clients against ``servers`` servers (more than one: behind nginx, as
    docs/nginx-study.conf routes them), each with its own --out. ``pin``: server ``k``, its
    workers and their makers run on core ``k`` only (``taskset``), standing in for one host
    each."""
    study = tmp / "study.toml"
    study.write_text('[play]\ngames = "unlimited"\n')
    level = Path(tempfile.mkdtemp(prefix=f"level-{n}-{servers}-", dir=tmp))  # N may repeat
    children, outs, stats_files, log_files = [], [], [], []
    proxy = None
    try:
        urls = []
        for k in range(servers):
            outs.append(level / f"sessions-{k}")
            stats_files.append(level / f"stats-{k}.json")
            log_files.append(level / f"log-{k}.txt")  # its log (kept with BENCH_SERVE_LOGS)
            taskset = ["taskset", "-c", str(k % os.cpu_count())] if pin else []
            child = subprocess.Popen(
                [*taskset, sys.executable, "-m", "invaders", "serve", "--out", str(outs[-1]),
                 "--study", str(study), "--port", "0", "--allow-slow",
                 "--max-sessions", str(max(n, 1) + 4), "--stats-file", str(stats_files[-1]),
                 *(["--trusted-proxy", "127.0.0.1"] if servers > 1 else []), *serve_flags],
                stdout=subprocess.PIPE, stderr=log_files[-1].open("w"), text=True, cwd=ROOT,
                start_new_session=True,
            )  # fmt: skip
            children.append(child)
            urls.append(re.search(r"at (http://\S+/)", child.stdout.readline()).group(1))
        url = urls[0]
        if servers > 1:
            port = free_port()
            upstreams = [re.search(r"//(.+)/", u).group(1) for u in urls]
            conf = nginx_config(level, port, upstreams)
            proxy = subprocess.Popen(
                [nginx_binary(), "-p", str(level), "-c", str(conf)],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
            )  # fmt: skip
            url = f"http://127.0.0.1:{port}/"
            wait_answering(url, proxy)
        got = asyncio.run(
            load(url, n, seconds, [c.pid for c in children], proxy.pid if proxy else None)
        )
    finally:
        for child in children:
            stop_group(child)
        if proxy is not None:
            stop_group(proxy)
    exit_lines = [(c.stdout.read().strip().splitlines() or ["(none)"])[-1] for c in children]
    if os.environ.get("BENCH_SERVE_LOGS"):  # a folder to keep the servers' logs in
        for f in [*log_files, *stats_files]:
            shutil.copy(f, Path(os.environ["BENCH_SERVE_LOGS"]) / f"{level.name}-{f.name}")
    stats = [json.loads(f.read_text()) for f in stats_files]
    late = np.concatenate([s["lateness_ms"] for s in stats])
    handoff = np.concatenate([s["handoff_ms"] for s in stats])
    sent = np.concatenate([s["sent_at"] for s in stats])
    t0, t1 = got["window"]
    in_window = late[(sent >= t0) & (sent <= t1)]  # every participant playing, none arriving
    got["played"] = len(in_window)  # what the servers sent in the window (played frames)
    checked = [verified_files(out) for out in outs]
    got.update(
        window_p50=float(np.percentile(in_window, 50)),
        window_p99=float(np.percentile(in_window, 99)),
        window_max=float(in_window.max()),
        window_late_4ms=float(np.mean(in_window > 4.0)),
        handoff_p50=float(np.percentile(handoff, 50)),
        handoff_p99=float(np.percentile(handoff, 99)),
        recorded=sum(s["frames_recorded"] for s in stats),
        dropped=sum(s["frames_dropped"] for s in stats),
        p50=float(np.percentile(late, 50)),
        p99=float(np.percentile(late, 99)),
        max=float(late.max()),
        late_4ms=float(np.mean(late > 4.0)),
        files=sum(len(list(out.rglob("*.h5"))) for out in outs),
        file_bytes=sum(f.stat().st_size for out in outs for f in out.rglob("*.h5")),
        spread=[len(list(out.rglob("*.h5"))) for out in outs],
        verified=sum(ok for ok, _ in checked),
        saved=sum(s["saved"] for s in stats),
        problems=[p for _, problems in checked for p in problems],
        exit_line="; ".join(exit_lines),
        starts=starts_counted(stats),
    )
    return got


def wait_answering(url: str, proxy: subprocess.Popen) -> None:
    import urllib.error
    import urllib.request

    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if proxy.poll() is not None:
            raise SystemExit(f"nginx exited at once (exit code {proxy.returncode})")
        try:
            with urllib.request.urlopen(url + "api/study?route=0", timeout=5):
                return
        except (urllib.error.URLError, OSError):
            time.sleep(0.1)
    raise SystemExit("nginx did not answer within 60 s")


def fresh_baseline(frame_level: int | None) -> np.ndarray:
    """:func:`baseline_frame_cost` unthrottled and paced at 60 Hz, in a fresh process (as fresh
    as the servers it is compared with: nothing imported or warmed by this one)."""
    level = [] if frame_level is None else ["--frame-compression", str(frame_level)]
    r = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), "--baseline-only", *level],
        capture_output=True, text=True, cwd=ROOT, check=True,
    )  # fmt: skip
    return np.array([float(x) for x in r.stdout.split()[-2:]])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--participants", type=int, nargs="+", default=[1, 4, 16, 32])
    ap.add_argument("--seconds", type=float, default=15.0, help="play window per level")
    ap.add_argument(
        "--workers",
        type=int,
        default=None,
        help="each server's --workers (default: its own: one per core, growing to four)",
    )
    ap.add_argument(
        "--servers",
        type=int,
        default=1,
        help="servers, each with its own --out; more than one needs --proxy nginx",
    )
    ap.add_argument(
        "--proxy",
        choices=["nginx"],
        default=None,
        help="in front of the servers: nginx running docs/nginx-study.conf (routing by id)",
    )
    ap.add_argument(
        "--frame-compression",
        type=int,
        default=None,
        metavar="LEVEL",
        help="each server's --frame-compression (default: its own); the bare GameSession "
        "compresses its frames at the same level",
    )
    ap.add_argument(
        "--pin",
        action="store_true",
        help="server k (its workers too) on core k only, a stand-in for one host each: with "
        "--workers 1, one pinned server against two behind nginx shows what a second host adds",
    )
    ap.add_argument("--baseline-only", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    level = args.frame_compression
    if args.baseline_only:
        print(baseline_frame_cost(frame_level=level),
              baseline_frame_cost(300, fps=60.0, frame_level=level))  # fmt: skip
        return
    if args.servers < 1 or (args.servers > 1) != (args.proxy is not None):
        raise SystemExit("bench_serve: --servers 2 or more goes with --proxy nginx, and only so")
    if args.proxy == "nginx" and nginx_binary() is None:
        raise SystemExit("bench_serve: --proxy nginx needs nginx (apt-get install nginx)")
    serve_flags = [] if args.workers is None else ["--workers", str(args.workers)]
    if level is not None:
        serve_flags += ["--frame-compression", str(level)]
    from collector.web.server import SERVE_FRAME_LEVEL

    bare_level = SERVE_FRAME_LEVEL if level is None else level  # the servers' frames' level
    print("load average before: " + " ".join(f"{x:.1f}" for x in os.getloadavg()))
    setup = f"{args.servers} server(s)" + (" behind nginx" if args.proxy else "")
    setup += ", server k pinned to core k" if args.pin else ""
    print(f"{setup}; the baselines (step, record, encode one frame of a bare GameSession, "
          f"unthrottled and paced at 60 Hz; frames at zlib level {bare_level}, as the servers') "
          "are timed in a fresh process before and after each level")  # fmt: skip
    print(
        "| N | frames/s per participant (the clients counted) | lateness in the play window "
        "p50 / p99 / max (ms) | "
        "frames > 4 ms late in the window | lateness of every played frame (arrivals too) "
        "p50 / p99 / max (ms) | of which stepped and encoded, p50 / p99 (ms) | "
        "frames > 4 ms late, all | recorded | delivered | dropped | file KB per frame | "
        "KB/s per participant | CPU per participant "
        "(% of a core) | server CPU per frame (ms): front + workers | a bare GameSession's "
        "(ms): unthrottled / paced at 60 Hz | server vs bare: unthrottled / paced | "
        "nginx CPU per frame (ms) | the clients' CPU (% of a core) | files verified (per server) | "
        "games started from a start state / reset on the loop; emulators from the spares / "
        "made for a game / made idle | load average (1 min) after |"
    )
    print("|---" * 21 + "|")
    failed = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.participants:
            before = fresh_baseline(bare_level)
            r = run_level(n, args.seconds, Path(tmp), serve_flags, args.servers, args.pin)
            cost, paced = (before + fresh_baseline(bare_level)) / 2
            per = r["cpu_s"] / r["window_s"] / n
            fps = r["played"] / r["window_s"] / n
            counted = r["window_frames"] / r["window_s"] / n  # by the clients
            frames = max(r["played"], 1)
            per_frame = r["cpu_s"] / frames  # fronts and workers together
            nginx = f"{r['nginx_cpu_s'] / frames * 1e3:.3f}" if args.proxy else "-"
            starts = r["starts"]
            print(
                f"| {n} | {fps:.1f} ({counted:.1f}) | "
                f"{r['window_p50']:.2f} / {r['window_p99']:.2f} / "
                f"{r['window_max']:.1f} | {100 * r['window_late_4ms']:.2f}% | "
                f"{r['p50']:.2f} / {r['p99']:.2f} / {r['max']:.1f} | "
                f"{r['handoff_p50']:.2f} / {r['handoff_p99']:.2f} | "
                f"{100 * r['late_4ms']:.2f}% | {r['recorded']:,} | {r['delivered']:,} | "
                f"{r['dropped']:,} | {r['file_bytes'] / max(r['recorded'], 1) / 1000:.2f} | "
                f"{r['bytes_per_s'] / 1000:.1f} | {100 * per:.1f} | "
                f"{per_frame * 1e3:.3f}: {r['front_cpu_s'] / frames * 1e3:.3f} + "
                f"{r['workers_cpu_s'] / frames * 1e3:.3f} | {cost * 1e3:.3f} / "
                f"{paced * 1e3:.3f} | {per_frame / cost:.2f}x / {per_frame / paced:.2f}x | "
                f"{nginx} | {100 * r['clients_cpu_s'] / r['window_s']:.0f}% | "
                f"{r['verified']} of {n} ({' + '.join(map(str, r['spread']))}) | "
                f"{starts[0]} / {starts[1]}; {starts[3]} / {starts[4]} / {starts[5]} | "
                f"{os.getloadavg()[0]:.1f} |",
                flush=True,
            )
            if r["verified"] != n or r["files"] != n or r["ended"] != n or r["saved"] != n:
                failed.append(
                    f"N = {n}: {r['verified']} of {n} files verified ({r['files']} files, "
                    f"{r['ended']} pages told the end, the servers saved {r['saved']}); "
                    f"{'; '.join(r['problems']) or 'no other problem found'}; the servers' "
                    f"last lines: {r['exit_line']}"
                )
    if failed:
        raise SystemExit(
            "bench_serve: not every session was saved and verified:\n" + "\n".join(failed)
        )


if __name__ == "__main__":
    main()
