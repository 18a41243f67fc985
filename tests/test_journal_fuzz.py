"""Damaged journals: ``recover`` keeps every intact record and never deletes what it skipped.

A journal of an abandoned session (a discarded game, two finished episodes, one open one) is
damaged at many offsets (bit flips, zeroed or random runs, deleted or inserted bytes). For each,
``recover`` must build a recording holding every frame of every episode whose begin record and
blocks up to that point are intact, byte for byte, and keep the damaged journal beside it.
"""

import numpy as np
import pytest

from collector.errors import InvadersError
from collector.journal import read_journal

from . import fuzzing


@pytest.fixture(scope="module")
def journal_base(tmp_path_factory):
    return fuzzing.prepare_journal_base(tmp_path_factory.mktemp("jfuzz"))


def run_seed(journal_base, tmp_path, seed):
    ref, data, layout = journal_base
    damaged, span, how = fuzzing.damage_journal(data, np.random.default_rng(seed))
    problem = fuzzing.check_recover(ref, tmp_path / "j.h5.journal", damaged, span, layout)
    assert not problem, f"seed {seed} ({how} at {span}): {problem}"


@pytest.mark.parametrize("seed", range(40))
def test_recover_keeps_every_intact_record(journal_base, tmp_path, seed):
    run_seed(journal_base, tmp_path, seed)


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(1000, 1300))
def test_recover_keeps_every_intact_record_many_more(journal_base, tmp_path, seed):
    run_seed(journal_base, tmp_path, seed)


def test_damage_in_the_middle_keeps_the_records_after_it(journal_base, tmp_path):
    _ref, data, layout = journal_base
    blocks = [r for r in layout if r.kind == 3 and r.episode == 0]
    hit = blocks[1]  # the second block of episode 0
    damaged = bytearray(data)
    damaged[hit.offset + hit.size // 2] ^= 0x40
    journal = tmp_path / "m.h5.journal"
    journal.write_bytes(bytes(damaged))
    contents = read_journal(journal)
    assert [ep.index for ep in contents.episodes] == [0, 1, 2]
    assert contents.episodes[0].length == 32 and contents.episodes[0].end is None
    assert contents.skipped and not contents.lossless
    from .conftest import run_cli

    result = run_cli("recover", str(journal))
    assert result.returncode == 0, result.stderr
    assert "skipped" in result.stdout and "m.h5.damaged-journal" in result.stdout
    assert not journal.exists()
    assert (tmp_path / "m.h5.damaged-journal").read_bytes() == bytes(damaged)


def test_a_journal_without_its_header_is_refused_and_kept(journal_base, tmp_path):
    _ref, data, _layout = journal_base
    journal = tmp_path / "h.h5.journal"
    journal.write_bytes(data[:25] + bytes(200) + data[225:])
    with pytest.raises(InvadersError, match="session header is missing"):
        fuzzing.recover(journal)
    assert journal.exists() and not (tmp_path / "h.h5").exists()


@pytest.mark.parametrize("level", [0, 10, "3", True])
def test_a_journal_header_with_a_bad_frame_level_is_refused_and_kept(tmp_path, level):
    from collector.env import EnvConfig
    from collector.journal import JournalWriter
    from collector.schema import make_header

    journal = tmp_path / "l.h5.journal"
    w = JournalWriter(journal, make_header(EnvConfig(), "human", "p"), frame_level=level)
    w.close()
    w.release()
    with pytest.raises(InvadersError, match="'frame_level' is not a zlib level from 1 to 9"):
        read_journal(journal)
    assert journal.exists()
