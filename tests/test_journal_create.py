"""A journal is locked from the moment its name exists (issue 33: a session of another process
that found a just-created, not yet locked journal took it for a leftover and deleted it)."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import pytest

from collector import journal
from collector.errors import InvadersError
from collector.journal import JournalWriter


def test_a_new_journal_is_already_locked_when_its_name_appears(tmp_path, monkeypatch):
    seen = []
    real_link = os.link

    def link(src, dst, *args, **kwargs):
        real_link(src, dst, *args, **kwargs)
        seen.append(journal._is_locked(Path(dst)))  # what another process would find

    monkeypatch.setattr(journal.os, "link", link)
    path = tmp_path / "P01.h5.journal"
    writer = JournalWriter(path, {"player": "P01"})
    try:
        assert seen == [True]
        assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]  # no staged name left
        # A second session of the same name is told it is being recorded, and deletes nothing.
        with pytest.raises(InvadersError, match="being recorded by a running session"):
            JournalWriter(path, {"player": "P01"})
        assert path.exists()
    finally:
        writer.abandon()


def test_without_hard_links_the_journal_is_created_in_place(tmp_path, monkeypatch):
    def no_link(*args, **kwargs):
        raise OSError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(journal.os, "link", no_link)
    path = tmp_path / "P01.h5.journal"
    writer = JournalWriter(path, {"player": "P01"})
    try:
        assert journal._is_locked(path)
        assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]
    finally:
        writer.abandon()
