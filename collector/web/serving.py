"""Running a :class:`collector.web.server.StudyServer`: its aiohttp site on a socket and, when
it has workers, the worker processes (:class:`collector.web.workers.WorkerPool`) that play its
sessions, until asked to stop. Above both modules, so that neither imports the other back.
"""

from __future__ import annotations

import asyncio
import socket

from aiohttp import web

from collector.web.server import StudyServer
from collector.web.workers import WorkerPool


async def serve(server: StudyServer, sock: socket.socket, stop: asyncio.Event) -> None:
    """Serve on ``sock`` until ``stop`` is set, then end every session cleanly."""
    if server.workers:  # started here; a session waits for the first of them to be ready
        server.pool = WorkerPool(server, server.workers, grow_to=server.workers_up_to)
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
        await stop.wait()
    finally:
        await runner.cleanup()
        if server.pool is not None:
            await server.pool.close()
        server.close()
