"""How a served session's end is told, truthfully: the page's last message (saved, failed,
nothing, or the id typed: the page goes on under it), one line in the log for a session not
saved naming the journal kept for ``invaders recover``, and the server's counts. The same for a
session on a thread of the server and one in a worker process."""

from __future__ import annotations

import contextlib
import json
from typing import TYPE_CHECKING, Any

from collector.game import GameSession
from collector.journal import journal_path
from collector.judging import JudgeSession
from collector.text import plural

if TYPE_CHECKING:
    from collector.web.connection import Connection

#: What a participant is told when their session could not be saved (one sentence each; never
#: a path: the log line names the files).
NOT_SAVED_KEPT = (
    "Your games could not be saved because of a problem on the study server; what you played "
    "is kept for the researchers to recover, so please tell them."
)
NOT_RECORDED = (
    "Your game could not be recorded because of a problem on the study server; please tell "
    "the researchers."
)
ANSWER_NOT_SAVED = (
    "Your last answer could not be saved because of a problem on the study server (the ones "
    "before it are saved); please tell the researchers."
)


def end_play(server: Any, conn: Connection, session: GameSession, failure: str | None) -> None:
    """A play session has been closed (``failure``: why it failed, if it did): the log and the
    page are told whether its file was saved. ``server`` is the StudyServer (or a worker
    process's stand-in for it: its log, counts and ``stopping``)."""
    writer = session.writer
    if failure is not None and session.recorder is not None:
        with contextlib.suppress(Exception):  # end_session stopped before closing it
            session.recorder.close()
    summary = session.summary.lines(False) if session.summary is not None else []
    if writer is not None and getattr(writer, "journal_lagged", 0):
        server.log(f"{conn.name}: its game waited {plural(writer.journal_lagged, 'time')} "
                   "for its journal (the machine could not keep up)")  # fmt: skip
    if writer is not None and writer.saved:
        outcome, text = "saved", "Saved"
        server.log(f"{conn.name}: saved {writer.path}")
        if failure is not None:
            server.log(f"{conn.name}: after its file was saved: {failure}")
    elif failure is not None:
        kept = writer is not None and journal_path(writer.path).exists()
        outcome, text = "failed", NOT_SAVED_KEPT if kept else NOT_RECORDED
        line = f"{conn.name}: NOT saved: {failure}"
        if kept and str(journal_path(writer.path)) not in failure:
            line += f"; its journal {journal_path(writer.path)} is kept for invaders recover"
        server.log(line)
    elif getattr(session, "identified", False):  # the page goes on under ?participant=
        outcome, text = "identified", ""
    else:
        outcome, text = "nothing", ""
    if outcome != "saved":
        summary = [t for t in summary if t != "Saved"] + ([text] if text else [])
    tell(server, conn, session.player, summary, outcome, text)


def end_judge(server: Any, conn: Connection, session: JudgeSession, failure: str | None) -> None:
    """A judging session has been closed: its judge id is free again, and the log and the page
    are told whether its answers were saved."""
    if session.judge is not None:
        server.judges.release(session.judge)
    summary = session.summary.lines(False) if session.summary is not None else []
    if failure is not None:
        outcome, text = "failed", ANSWER_NOT_SAVED
        server.log(f"{conn.name}: an answer was NOT saved: {failure}")
        summary = [*summary, text]
    elif getattr(session, "identified", None):  # the page goes on under ?participant=
        return tell(server, conn, session.identified, [], "identified", "")
    else:
        outcome, text = ("saved", "Saved") if session.answered else ("nothing", "")
    tell(server, conn, session.judge, summary, outcome, text)


def tell(server: Any, conn: Connection, who: str | None, summary: list[str], outcome: str,
         text: str) -> None:  # fmt: skip
    """The page's last message: what happened (``outcome``: saved, failed or nothing, with
    ``text``, the sentence for the participant; identified: the id was typed, and the page
    goes on in a session under it), and whether the server is stopping."""
    if outcome != "identified":  # (not a session's end for the participant)
        server.count(**{"not_saved" if outcome == "failed" else outcome: 1})
    message = {"t": "end", "participant": who, "summary": summary, "outcome": outcome,
               "text": text, "stopping": server.stopping}  # fmt: skip
    conn.send(json.dumps(message))
