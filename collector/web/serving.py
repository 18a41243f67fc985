"""Running a :class:`collector.web.server.StudyServer`: its aiohttp site on a socket and, when
it has workers, the worker processes (:class:`collector.web.pool.WorkerPool`) that play its
sessions, until asked to stop. Above both modules, so that neither imports the other back.
"""

from __future__ import annotations

import asyncio
import socket
from collections.abc import Callable

from aiohttp import web

from collector.web.pool import WARM_WAIT_S, WorkerPool
from collector.web.server import StudyServer


async def serve(server: StudyServer, sock: socket.socket, stop: asyncio.Event,
                serving: Callable[[], None] = lambda: None) -> None:  # fmt: skip
    """Serve on ``sock`` until ``stop`` is set, then end every session cleanly; ``serving`` is
    called once the site is up and the workers are warm (or WARM_WAIT_S has passed): the
    moment to give out the study's address."""
    if server.workers:
        server.pool = WorkerPool(server, server.workers)
        server.pool.start()
    # keepalive_timeout closes a connection that has not sent a whole request in that time
    # (an idle socket, headers sent byte by byte) as well as an idle kept-alive one.
    runner = web.AppRunner(
        server.app(),
        handle_signals=False,
        access_log=None,
        keepalive_timeout=server.header_timeout_s,
        shutdown_timeout=5.0,
    )
    await runner.setup()
    site = web.SockSite(runner, sock)
    await site.start()
    try:
        if server.pool is not None:
            warm, stopped = (asyncio.ensure_future(c) for c in (server.pool.warm(), stop.wait()))
            await asyncio.wait([warm, stopped], return_when=asyncio.FIRST_COMPLETED)
            if warm.done() and warm.result() < len(server.pool.workers):
                server.log(f"{warm.result()} of {len(server.pool.workers)} worker processes "
                           f"were warm after {WARM_WAIT_S:g} s; serving anyway")  # fmt: skip
            warm.cancel()
            stopped.cancel()
        if not stop.is_set():
            serving()
        await stop.wait()
    finally:
        await runner.cleanup()
        if server.pool is not None:
            await server.pool.close()
        server.close()
