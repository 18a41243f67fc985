"""Sessions on threads of the server's process (``--workers 0`` plays there; judging always runs
there, beside its answers file): each on its own thread with its own pacer, exactly the loop of
the pygame window (the keys that arrived, one emulator frame, what the screen shows, the wait for
the next frame's deadline), so blocking work (finalising a recording, an fsync'd answer, seeking
a re-simulated clip) stalls only its own participant."""

from __future__ import annotations

import contextlib
from typing import Any

from collector.errors import InvadersError
from collector.game import GameSession
from collector.judging import JudgeSession
from collector.web.connection import _STOP, Connection, _settle
from collector.web.endings import end_judge, end_play
from collector.web.page_sessions import WebGameSession, WebJudgeSession
from collector.web.screen import Screen


def new_session(server: Any, conn: Connection) -> GameSession | JudgeSession:
    """The session a websocket of ``server`` (a StudyServer) plays on a thread of its own: a
    play session's file is made by ``server.open_recording``; a judge id judges in one page."""
    if conn.part == "play":
        return WebGameSession(
            server,
            **server.play_options(conn),
            begin_attrs=conn.begin_attrs(),
            episode_attrs=conn.episode_attrs,
        )
    return WebJudgeSession(
        study=server.judging,
        judge=conn.participant,
        fps=server.fps,
        ready_min_s=server.ready_min_s,
        suggest=False,  # a page never offers another judge's id
        claim=server.judges.claim,
        spin=False,
        show_paths=False,
    )


def run_session(server: Any, conn: Connection) -> None:
    """The loop of the pygame window, with the page as its screen; then the session is
    closed and the page and the log are told, truthfully, whether it was saved."""
    session = conn.session
    screen = Screen(conn)
    playing = isinstance(session, GameSession)
    failure: str | None = None
    try:
        if playing:
            session.restart_clock()
        while session.state != "done":
            frames = session.recorder.frames if playing and session.recorder else 0
            session.step(conn.drain_inputs())
            if playing and session.recorder is not None:
                server.count(frames_recorded=max(session.recorder.frames - frames, 0))
            if session.state == "done":
                break
            if playing:
                screen.game_frame(session, session.pacer.due)
            else:
                screen.clip_frame(session)
            screen.texts(session, session.state)
            if not playing:
                session.screen_shown()
            session.pace()
    except InvadersError as exc:  # a full disk: the sentence says what and where
        failure = str(exc)
    except Exception as exc:  # a bug must not take the server down: end this session
        failure = f"the session failed: {exc!r}"
    try:
        session.close()  # finalises a file the loop left open
    except InvadersError as exc:
        failure = failure or str(exc)
    except Exception as exc:
        failure = failure or f"closing the session failed: {exc!r}"
    try:
        if playing:
            end_play(server, conn, session, failure)
        else:
            end_judge(server, conn, session, failure)
    finally:
        conn.send(_STOP)
        with contextlib.suppress(RuntimeError):  # the loop has closed: nobody waits
            conn.loop.call_soon_threadsafe(_settle, conn.done)
