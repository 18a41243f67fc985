"""``invaders recover``: turning an interrupted session's journal into a recording.

The journal is indexed as :func:`collector.journal.read_journal` indexes it (every record
checked, every block's values checked as the reader checks a recording's), the file is written
by the one recording writer (:func:`collector.writer.finalise`: block by block into a temporary
file beside it, then fsynced, read back and checked as the readers check it, and renamed into
place; memory does not grow with the session), and the journal is deleted only if every byte of
it was used; a journal from which anything was skipped is kept beside the result as
``x.h5.damaged-journal``, and one that cannot become a recording (a full disk, a header the
readers refuse) stays where it was. :func:`recover` refuses a journal that a running session
holds locked, and removes temporary files that a killed finalisation left.
"""

from __future__ import annotations

import os
from pathlib import Path

from collector.errors import InvadersError
from collector.journal import JournalContents, journal_path, locked_journal, read_journal
from collector.reader import Recording
from collector.writer import dispose_journal, finalise, remove_orphan_tmp


def recover(path: str | os.PathLike, *, overwrite: bool = False) -> JournalContents:
    """Turn an interrupted session's journal into a valid recording.

    Args:
        path: the recording (``x.h5``) or its journal (``x.h5.journal``).
        overwrite: replace an existing ``x.h5``.
    Returns:
        What the journal held (episodes recovered, whether it had closed cleanly, what was
        skipped and, if anything was, where the journal was kept).
    """
    p = Path(path)
    if p.name.endswith(".journal"):
        journal, out = p, p.with_name(p.name.removesuffix(".journal"))
    else:
        journal, out = journal_path(p), p
    if not journal.exists():
        if out.exists():
            raise InvadersError(f"{out} has no journal to recover from; it was finalised already")
        raise InvadersError(f"{journal}: no such file")
    if not journal.is_file():
        raise InvadersError(f"{journal} is not a regular file")
    with locked_journal(journal):
        remove_orphan_tmp(out)
        if out.exists() and not overwrite and out.is_file():
            contents = _already_finalised(journal, out)
            if contents is not None:
                # Killed between renaming the finished file into place and deleting the journal.
                dispose_journal(journal, out, contents)
                return contents
        return finalise(journal, out, overwrite=overwrite, how="recovered")


def _already_finalised(journal: Path, out: Path) -> JournalContents | None:
    """The journal's contents if ``out`` is the complete file built from it (a journal that had
    closed cleanly), else None."""
    try:
        contents = read_journal(journal)
        with Recording(out) as rec:
            lengths = list(rec.lengths)
    except InvadersError:
        return None
    if contents.closed and lengths == [ep.length for ep in contents.episodes]:
        return contents
    return None
