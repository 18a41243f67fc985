"""``invaders serve``: its flags and its handler. Importing this module imports no server stack
(``invaders serve --help`` stays light); the handler imports :mod:`collector.web.server`."""

from __future__ import annotations

import argparse
import sys

from collector.errors import InvadersError
from collector.settings import check_number


def add_serve(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Serve a study to web browsers: participants read the instructions, agree, then play "
        "(and judge clips) in the page while the server runs the game for each of them, with "
        "the same environment, pacer and recorder as 'invaders play'. Every session lands in "
        "DIR/<participant>/<UTC time>.h5 (judging answers in DIR/judgements.jsonl). Needs the "
        "extra 'web' (pip install 'invaders-lab[web]'). See docs/online-studies.md."
    )
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the sessions")
    p.add_argument(
        "--study",
        default=None,
        metavar="STUDY.toml",
        help="the study file (default: 3 games, id asked on the page, no consent, no judging)",
    )
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default %(default)s: this machine only; another address "
        "makes the study reachable from the network)",
    )
    p.add_argument("--port", type=int, default=8000, help="port (default %(default)s; 0: any)")
    p.add_argument(
        "--max-sessions",
        type=int,
        default=32,
        metavar="N",
        help="participants at once; more are asked to come back later (default %(default)s)",
    )
    p.add_argument(
        "--allow-slow",
        action="store_true",
        help="do not pause a game when the server cannot hold 60 frames/s (each episode "
        "stores the rate it achieved either way)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="processes that run the games, each stepping all of its sessions from one "
        "60 Hz tick, all started (and warm) before the address is given (default: four per "
        "core, at most --max-sessions; 0: every game on a thread of the server process)",
    )
    p.add_argument(
        "--frame-compression",
        type=int,
        default=None,
        metavar="LEVEL",
        help="zlib level 1-9 of the recorded frames (default 3: less than half the CPU a frame "
        "of the level 'invaders play' writes, 4, for files about 1.3x as large; the same "
        "format: every reader and replay --verify read any level); see docs/online-studies.md",
    )
    p.add_argument(
        "--trusted-proxy",
        action="append",
        default=[],
        metavar="ADDRESS",
        help="a reverse proxy in front of the server (an address, or a network such as "
        "10.0.0.0/8; may be given again): its requests are counted, for the per-address "
        "limits, as coming from the client it names in X-Forwarded-For (or X-Real-IP). "
        "Without it, every participant behind a proxy is the proxy's one address",
    )
    p.add_argument("--stats-file", default=None, help=argparse.SUPPRESS)  # benchmarks/bench_serve
    p.set_defaults(func=cmd_serve)


def cmd_serve(args: argparse.Namespace) -> int:
    from collector.outputs import writable_folder, write_text
    from collector.web.study import Study, load_study

    check_number(args.port, "--port", minimum=0, maximum=65535)
    if args.workers is not None:
        check_number(args.workers, "--workers", minimum=0, maximum=256)
    study = load_study(args.study) if args.study else Study()
    try:
        import aiohttp  # noqa: F401
    except ImportError:
        raise InvadersError(
            "invaders serve needs aiohttp: pip install 'invaders-lab[web]'"
        ) from None
    import asyncio
    import contextlib
    import json
    import signal
    from pathlib import Path

    from collector.web.limits import parse_trusted_proxies
    from collector.web.server import StudyServer, bind, is_loopback
    from collector.web.serving import serve
    from collector.web.workers import default_workers

    workers = default_workers(args.max_sessions) if args.workers is None else args.workers
    trusted = parse_trusted_proxies(args.trusted_proxy)

    out = Path(args.out)
    sock = bind(args.host, args.port)
    existed = out.exists()
    try:
        writable_folder(out)
        server = StudyServer(
            study, out, max_sessions=args.max_sessions, allow_slow=args.allow_slow, log=_log,
            workers=workers, trusted_proxies=trusted,
            **({} if args.frame_compression is None else {"frame_level": args.frame_compression}),
        )  # fmt: skip
        server.stats.timings = bool(args.stats_file)  # else memory would grow with every frame
    except BaseException:
        sock.close()
        if not existed:  # a refused command leaves nothing behind (rmdir: only if empty)
            with contextlib.suppress(OSError):
                out.rmdir()
        raise
    host, port = sock.getsockname()[:2]
    shown = f"[{host}]" if ":" in host else host
    if not is_loopback(args.host):
        print(
            f"warning: --host {args.host} makes the study reachable from the network: anyone "
            "who can reach this machine can open a session; put it behind an HTTPS proxy "
            "(docs/online-studies.md)",
            file=sys.stderr,
        )

    def serving() -> None:
        print(f"serving {study.title!r} at http://{shown}:{port}/ ; Ctrl-C stops (open "
              f"sessions are saved); sessions go to {out}", flush=True)  # fmt: skip
        if study.participant == "link":  # the bare address only says "this link has no id"
            print(f"this study takes the participant id from the link: participants open "
                  f"http://{shown}:{port}/?participant=ID (for example ?participant=P01)",
                  flush=True)  # fmt: skip

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for s in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(s, stop.set)
        if workers:  # the address comes once they are warm (a crowd may arrive at once); said
            # once Ctrl-C stops the server cleanly (before, it would interrupt the loop's start)
            _log(f"starting {workers} worker processes for the games (--workers); the address "
                 "follows when they are ready")  # fmt: skip
        await serve(server, sock, stop, serving)

    asyncio.run(main())
    if args.stats_file:
        write_text(Path(args.stats_file), json.dumps(server.stats.as_json()))
    print(server.stats.exit_line(), flush=True)
    return 0 if not server.stats.not_saved else 1


def _log(line: str) -> None:
    print(line, file=sys.stderr, flush=True)
