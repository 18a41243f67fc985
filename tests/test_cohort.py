"""The synthetic cohort that stands in for the thesis's 12 participants (5.5.1)."""

import os
import re

import numpy as np
import pytest

from collector.cohort import (
    COHORT,
    COHORT_EPISODES,
    COHORT_SOURCE,
    CohortProgress,
    participant_path,
    record_cohort,
    style_of,
)
from collector.env import EnvConfig, FrameStepper
from collector.errors import InvadersError
from collector.recording import Recording
from collector.replay import replay_episode
from tests.conftest import run_cli

TINY = EnvConfig(max_episode_frames=240)


@pytest.fixture(scope="module")
def cohort_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("cohort")
    record_cohort(out, seed=5, config=TINY, store_frames=False)
    return out


def test_cohort_is_the_thesis_size_with_distinct_participants():
    assert len(COHORT) == 12 and COHORT_EPISODES == 39
    assert len({p.player for p in COHORT}) == 12
    assert len({p.style for p in COHORT}) == 12


def test_each_participant_is_one_labelled_synthetic_session(cohort_dir):
    files = sorted(cohort_dir.glob("*/*.h5"))
    assert [f.parent.name for f in files] == [p.player for p in COHORT]
    for participant in COHORT:
        path = participant_path(cohort_dir, participant)
        with Recording(path) as rec:
            assert rec.source == COHORT_SOURCE and rec.player == participant.player
            assert rec.metadata["synthetic"] is True or rec.metadata["synthetic"] == 1
            assert style_of(rec) == participant.style
            assert len(rec) == participant.episodes
            assert len({ep.seed for ep in rec}) == participant.episodes


def test_every_cohort_episode_replays_exactly(cohort_dir):
    stepper = FrameStepper(TINY)
    try:
        for path in sorted(cohort_dir.glob("*/*.h5")):
            with Recording(path) as rec:
                for ep in rec:
                    assert replay_episode(ep, stepper).ok, (path, ep.name)
    finally:
        stepper.close()


def test_participants_play_differently_and_reproducibly(cohort_dir, tmp_path):
    hists = []
    for participant in COHORT:
        with Recording(participant_path(cohort_dir, participant)) as rec:
            acts = np.concatenate([ep.agent_view().actions for ep in rec])
        hists.append(np.bincount(acts, minlength=6) / len(acts))
    hists = np.array(hists)
    # no two participants share an action histogram to within 2 points on every action
    gaps = np.abs(hists[:, None] - hists[None]).max(-1)[np.triu_indices(12, 1)]
    assert gaps.min() > 0.02
    again = tmp_path / "again"
    record_cohort(again, seed=5, config=TINY, store_frames=False)
    for participant in COHORT:
        with (
            Recording(participant_path(cohort_dir, participant)) as a,
            Recording(participant_path(again, participant)) as b,
        ):
            for ea, eb in zip(a, b, strict=True):
                np.testing.assert_array_equal(ea.actions, eb.actions)


def test_resume_keeps_complete_sessions_and_refuses_foreign_files(tmp_path):
    out = tmp_path / "c"
    record_cohort(out, config=TINY, store_frames=False)
    first = participant_path(out, COHORT[0])
    stamp = os.stat(first).st_mtime_ns
    participant_path(out, COHORT[-1]).unlink()
    told = []
    record_cohort(
        out,
        config=TINY,
        store_frames=False,
        resume=True,
        on_participant=lambda p, path, what: told.append((p.player, what)),
    )
    assert os.stat(first).st_mtime_ns == stamp
    assert told[0] == ("P01", "kept") and told[-1] == ("P12", "recorded")
    with pytest.raises(InvadersError, match=r"already holds 12 of .* pass --resume to keep them"):
        record_cohort(out, config=TINY, store_frames=False)
    # the same folder with another environment is not this cohort: refused, nothing written
    with pytest.raises(InvadersError, match="not participant P01"):
        record_cohort(out, config=EnvConfig(max_episode_frames=300), resume=True)
    assert os.stat(first).st_mtime_ns == stamp


def test_the_progress_line_counts_kept_episodes_and_times_the_recorded_ones():
    now = [100.0]
    progress = CohortProgress(lambda: now[0])
    progress.kept(COHORT[0])  # already there: counted, but it took no time
    kept = COHORT[0].episodes
    now[0] = 110.0
    left = COHORT_EPISODES - kept - 1
    assert progress.episode() == f"[{kept + 1}/{COHORT_EPISODES} episodes, 10 s, ETA {10 * left} s]"
    now[0] = 120.0
    assert progress.episode().endswith(f"20 s, ETA {10 * (left - 1)} s]")
    for _ in range(left - 1):
        line = progress.episode()
    assert line == f"[{COHORT_EPISODES}/{COHORT_EPISODES} episodes, 20 s]"


def test_cohort_command_and_source_selection(tmp_path):
    out = tmp_path / "cli"
    done = run_cli("cohort", "--out", str(out), "--no-frames", "--max-frames", "120")
    assert done.returncode == 0, done.stderr
    assert "SYNTHETIC" in done.stdout and "SYNTHETIC" in done.stderr
    # overall progress after every episode, with an ETA until the last one
    assert re.search(r"\[1/39 episodes, [\d,]+ s, ETA [\d,]+ s\]", done.stderr), done.stderr
    assert re.search(r"\[39/39 episodes, [\d,]+ s\]", done.stderr)
    assert done.stderr.count("/39 episodes") == 39
    again = run_cli("cohort", "--out", str(out), "--no-frames", "--max-frames", "120")
    assert again.returncode == 2 and "Traceback" not in again.stderr
    refusal = again.stderr.strip().splitlines()[-1]  # after the cohort's description
    assert "already holds 12 of the cohort's 12 sessions" in refusal
    assert "pass --resume to keep them" in refusal and "--overwrite" in refusal
    resumed = run_cli("cohort", "--out", str(out), "--no-frames", "--max-frames", "120", "--resume")
    assert resumed.returncode == 0 and resumed.stderr.count("kept") == 12


def test_synthetic_cohort_never_counts_as_human(cohort_dir):
    from models.data import RecordingDataset

    with pytest.raises(InvadersError):
        RecordingDataset([str(cohort_dir)], sources=["human"])
    data = RecordingDataset([str(cohort_dir)], sources=["scripted:cohort"], players=["P03"])
    assert data.describe()["files"][0]["path"].endswith("synthetic-P03.h5")
