"""A served session's file: its name taken by creating its journal exclusively, its writer that
knows whether the file was finished, and the games a participant's files and journals hold
(so that a reload or a return does not give more games)."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

from collector.errors import InvadersError
from collector.game import GameSession
from collector.journal import episodes_begun, journal_path
from collector.reader import Recording
from collector.recording import RecordingWriter
from collector.schema import make_header

#: Sessions of one participant that may begin in the same second (each a file of its own).
MAX_SAME_SECOND = 1000
#: Names of new session files are chosen and created one at a time (every server of this
#: process): a name is taken by creating its journal exclusively, never by testing first.
_NAMES_LOCK = threading.Lock()


class SessionWriter(RecordingWriter):
    """A session's recording writer that knows whether its file was finished: :attr:`saved`
    only once :meth:`close` has put the checked file in place."""

    saved = False

    def __init__(self, *args: Any, journal_options: dict[str, object], **kwargs: Any):
        self.journal_options = journal_options
        super().__init__(*args, **kwargs)

    @property
    def journal_lagged(self) -> int:
        """Times the game waited for its journal's writer (a machine too busy to keep up)."""
        return self._journal.lagged

    def close(self, **attrs: object) -> Path:
        if self.closed:  # a second close (after a failure) returns without trying again
            return super().close(**attrs)
        path = super().close(**attrs)
        self.saved = True
        return path


def open_session_file(out_dir: Path, session: GameSession, frame_level: int) -> SessionWriter:
    """A new session file ``out_dir/<participant>/<UTC second>[-n].h5`` whose name is taken by
    creating its journal exclusively (O_EXCL): a name some session holds (its journal or its
    file exists) is skipped for the next suffix, whichever server or process holds it; its
    frames are written at zlib level ``frame_level``."""
    stamp = time.strftime("%Y-%m-%dT%H-%M-%SZ", time.gmtime())
    folder = out_dir / session.player
    header = make_header(session.config, "human", session.player)
    header["base_seed"] = session.base_seed
    # One at a time in this process: a name is never tried by two threads at once, nor is
    # the folder's write test (its probe file is named by the process).
    with _NAMES_LOCK:
        for n in range(1, MAX_SAME_SECOND + 1):
            path = folder / (f"{stamp}.h5" if n == 1 else f"{stamp}-{n}.h5")
            try:
                return SessionWriter(
                    path, header, store_frames=session.store_frames,
                    journal_options={"frame_level": frame_level, "background": True},
                )  # fmt: skip
            except InvadersError:
                if not (path.exists() or journal_path(path).exists()):
                    raise  # not a name taken: a full disk, a folder that cannot be made
    raise InvadersError(
        f"more than {MAX_SAME_SECOND} sessions of {session.player} began at {stamp}"
    )


def games_played(out_dir: Path, participant: str) -> int:
    """The games ``participant`` has begun in the study whose sessions go to ``out_dir``: the
    episodes of their finished files and of their sessions' journals (live ones too, from the
    records' headers), so that a reload mid-game or a return does not give more games. A file
    being finalised is counted once (its ``.h5`` once in place, else its journal)."""
    folder = out_dir / participant
    try:
        names = {p.name for p in folder.iterdir()}
    except OSError:
        return 0
    stems = {n for n in names if n.endswith(".h5")}
    stems |= {n.removesuffix(".journal") for n in names if n.endswith(".h5.journal")}
    played = 0
    for stem in stems:
        path = folder / stem
        begun = 0 if path.is_file() else episodes_begun(journal_path(path))
        if not begun and path.is_file():  # in place (perhaps since the listing)
            try:
                with Recording(path) as rec:
                    begun = len(rec)
            except InvadersError:
                begun = episodes_begun(journal_path(path))  # damaged: what its journal holds
        played += begun
    return played
