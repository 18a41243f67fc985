"""``invaders cohort --sessions K``: each participant plays K sessions of its thesis count of
episodes, with new seeds; K = 1 is the thesis-sized cohort, file for file."""

import dataclasses
from pathlib import Path

import h5py
import numpy as np
import pytest

import collector.cohort as cohort
from collector.cohort import (
    COHORT,
    COHORT_EPISODES,
    MAX_SESSIONS,
    CohortProgress,
    check_sessions,
    describe_cohort,
    participant_path,
    record_cohort,
)
from collector.env import EnvConfig
from collector.errors import InvadersError
from collector.recording import Recording
from tests.conftest import load_benchmark, run_cli

TINY = EnvConfig(max_episode_frames=60)


#: the wall-clock stamps of a recording (when it and each episode were made) and the digests
#: over them: the only things two recordings of the same cohort differ in
CLOCK = {"created", "started", "metadata_sha256"}


def content(path: Path) -> dict:
    """Every dataset's bytes and every attribute of a recording but :data:`CLOCK`."""
    out = {}

    def visit(name, obj):
        for k, v in obj.attrs.items():
            if k not in CLOCK:
                out[name, "@" + k] = v if isinstance(v, str) else np.asarray(v).tobytes()
        if isinstance(obj, h5py.Dataset):
            out[name, ""] = obj[()].tobytes() if obj.shape != () else obj[()]

    with h5py.File(path, "r") as f:
        visit("/", f)
        f.visititems(visit)
    return out


#: two participants of 2 and 1 episodes: what the recording tests of the default suite record
#: (the whole cohort's, slow, below)
SMALL = (dataclasses.replace(COHORT[0], episodes=2), dataclasses.replace(COHORT[1], episodes=1))


@pytest.fixture(scope="module")
def small():
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(cohort, "COHORT", SMALL)
        yield SMALL


@pytest.fixture(scope="module")
def two_sessions(small, tmp_path_factory):
    out = tmp_path_factory.mktemp("sessions")
    paths = record_cohort(out, seed=5, config=TINY, store_frames=False, sessions=2)
    return out, paths


def check_sessions_recorded(out: Path, participants, sessions: int, seed: int) -> None:
    """Each participant's K files hold its count of episodes each, participant k's episode i
    (over its sessions) playing game seed seed + 100 k + i; session s >= 2 says so."""
    seeds = []
    for k, participant in enumerate(participants):
        n = participant.episodes
        for session in range(1, sessions + 1):
            path = participant_path(out, participant, session)
            tail = "" if session == 1 else f"-session{session}"
            assert path == out / participant.player / f"synthetic-{participant.player}{tail}.h5"
            with Recording(path) as rec:
                assert rec.player == participant.player and len(rec) == n
                assert rec.metadata.get("session", 1) == session
                first = seed + 100 * k + (session - 1) * n
                assert [ep.seed for ep in rec] == list(range(first, first + n))
                seeds += [ep.seed for ep in rec]
    assert len(seeds) == len(set(seeds)) == sessions * sum(p.episodes for p in participants)
    assert len(list(out.glob("*/*.h5"))) == sessions * len(participants)


def test_each_participant_plays_k_sessions_of_its_count_with_new_seeds(two_sessions):
    out, paths = two_sessions
    assert paths == [participant_path(out, p, s) for p in SMALL for s in (1, 2)]
    check_sessions_recorded(out, SMALL, 2, seed=5)


def test_one_session_is_the_thesis_cohort_and_session_1_does_not_depend_on_k(
    two_sessions, tmp_path
):
    out, _ = two_sessions
    today = record_cohort(tmp_path / "default", seed=5, config=TINY, store_frames=False)
    one = record_cohort(tmp_path / "one", seed=5, config=TINY, store_frames=False, sessions=1)
    assert today == [participant_path(tmp_path / "default", p) for p in SMALL]
    assert one == [participant_path(tmp_path / "one", p) for p in SMALL]
    for a, b, participant in zip(today, one, SMALL, strict=True):
        assert content(a) == content(b)
        # the K = 2 cohort's first session is the same file, and holds no session attribute
        assert content(participant_path(out, participant)) == content(a)
        with Recording(a) as rec:
            assert "session" not in rec.metadata
    session2 = content(participant_path(out, SMALL[0], 2))
    assert session2 != content(today[0]) and session2["/", "@session"] == np.int64(2).tobytes()


def test_resume_keeps_the_sessions_there_and_records_the_new_ones(small, tmp_path):
    out = tmp_path / "c"
    record_cohort(out, config=TINY, store_frames=False)
    stamp = participant_path(out, SMALL[0]).stat().st_mtime_ns
    told = []
    record_cohort(
        out,
        config=TINY,
        store_frames=False,
        resume=True,
        sessions=2,
        on_participant=lambda p, path, what: told.append((p.player, path.name, what)),
    )
    assert told == [
        ("P01", "synthetic-P01.h5", "kept"),
        ("P01", "synthetic-P01-session2.h5", "recorded"),
        ("P02", "synthetic-P02.h5", "kept"),
        ("P02", "synthetic-P02-session2.h5", "recorded"),
    ]
    assert participant_path(out, SMALL[0]).stat().st_mtime_ns == stamp
    with pytest.raises(InvadersError, match=r"already holds 4 of the cohort's 4 sessions"):
        record_cohort(out, config=TINY, store_frames=False, sessions=2)


@pytest.mark.parametrize("bad", [0, -1, MAX_SESSIONS + 1, 2.0, True, "3"])
def test_sessions_out_of_range_are_refused_in_one_sentence(bad, tmp_path):
    with pytest.raises(InvadersError, match=r"--sessions must be a whole number from 1 to 25"):
        record_cohort(tmp_path / "x", config=TINY, sessions=bad)
    assert not (tmp_path / "x").exists()
    assert MAX_SESSIONS == 25 and check_sessions(25) == 25


def test_cli_refuses_sessions_0_and_progress_counts_every_session(tmp_path, monkeypatch):
    monkeypatch.setattr(cohort, "COHORT", COHORT)  # the whole cohort, whatever ran before
    done = run_cli("cohort", "--out", str(tmp_path / "x"), "--sessions", "0")
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "--sessions must be a whole number from 1 to 25" in done.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "x").exists()
    progress = CohortProgress(lambda: 0.0, sessions=3)
    progress.kept(COHORT[0])
    assert progress.episode().startswith(f"[5/{3 * COHORT_EPISODES} episodes")
    assert "117 episodes (3 sessions each)" in describe_cohort(3)
    assert "P01  12 episodes" in describe_cohort(3) and "P04  9 episodes" in describe_cohort(3)
    assert "(3 sessions" not in describe_cohort() and "39 episodes" in describe_cohort()


def test_the_benchmark_scores_on_the_last_sessions_and_learns_from_the_others(two_sessions):
    out, _ = two_sessions
    bench = load_benchmark("per_player_imitators")
    learning, scoring = bench.session_files(out, 1)
    assert learning == [participant_path(out, p, 1) for p in SMALL]
    assert scoring == [participant_path(out, p, 2) for p in SMALL]
    with pytest.raises(InvadersError, match=r"P01 has 2 session\(s\) .* leaves none to learn"):
        bench.session_files(out, 2)


@pytest.mark.slow
def test_the_whole_cohort_in_two_sessions(tmp_path):
    paths = record_cohort(tmp_path, seed=3, config=TINY, store_frames=False, sessions=2)
    assert len(paths) == 24
    check_sessions_recorded(tmp_path, COHORT, 2, seed=3)
