"""Takeover (issue 37): start states from recordings, and continuations that replay verifies."""

import dataclasses
import shutil

import h5py
import numpy as np
import pytest

from analysis.rollout import CohortSpec, ScriptedAgent
from analysis.takeover import _actor, takeover
from collector.cohort import COHORT, participant_header
from collector.env import FrameStepper, screen_hash
from collector.errors import InvadersError
from collector.objects import episode_object_observations
from collector.recording import Recording
from collector.replay import EpisodeFrames, file_sha256, replay_episode
from collector.schema import CONTINUATION_MINOR, stamp_metadata
from collector.scripted import EpsilonNoise, StyledPlayer, record_policy, record_scripted
from collector.takeover import (
    WARMUP_STEPS,
    Continuations,
    _stratified,
    continuation_header,
    game_phase,
    sample_starts,
    start_states,
)
from invaders.cli import main
from models.policy import UniformSpec, build

from .conftest import SHORT

STEPS = 8  # agent steps per continuation


@pytest.fixture(scope="module")
def source(recording_path, tmp_path_factory):
    """A copy of the session-wide shield_shoot recording (epsilon 0.1, seed 7, frames stored)."""
    path = tmp_path_factory.mktemp("takeover") / "people" / "shield_shoot.h5"
    path.parent.mkdir()
    shutil.copy(recording_path, path)
    return path


@pytest.fixture(scope="module")
def states(source):
    return start_states(sample_starts([source], 3, steps=STEPS, seed=11))


def test_starts_are_seeded_sorted_and_never_closer_than_k_steps_to_the_end(source):
    a = sample_starts([source], 20, steps=STEPS, seed=5)
    assert a == sample_starts([source], 20, steps=STEPS, seed=5)
    assert a != sample_starts([source], 20, steps=STEPS, seed=6)
    assert [(m.episode, m.frame) for m in a] == sorted((m.episode, m.frame) for m in a)
    assert len({(m.episode, m.frame) for m in a}) == 20
    with Recording(source) as rec:
        for m in a:
            assert m.frame == 4 * m.step and m.seed == rec.episode(m.episode).seed
            assert WARMUP_STEPS < m.step <= rec.episode(m.episode).length // 4 - STEPS
    phased = sample_starts([source], 20, steps=STEPS, seed=5, sampling="phase")
    assert all(0 <= m.phase < 4 for m in phased)
    with pytest.raises(InvadersError, match="fewer than --starts"):
        sample_starts([source], 10_000, steps=STEPS, seed=5)
    with pytest.raises(InvadersError, match="sampling"):
        sample_starts([source], 2, steps=STEPS, seed=5, sampling="by-mood")


def test_phase_sampling_splits_the_starts_as_evenly_as_the_phases_allow():
    phase = np.array([0] * 50 + [1] * 3 + [2] * 20)  # no starts in phase 3
    chosen = _stratified(np.random.default_rng(0), phase, 30)
    assert len(set(chosen.tolist())) == 30
    assert np.bincount(phase[chosen], minlength=4).tolist() == [14, 3, 13, 0]
    ram = np.zeros((3, 128), dtype=np.uint8)
    ram[:, 17] = [36, 19, 0]  # aliens left: a new wave, 17 killed, all killed
    assert game_phase(ram).tolist() == [0, 1, 3]


def test_the_state_restored_at_a_start_is_the_recorded_state(source, states):
    stepper = FrameStepper(SHORT)
    try:
        with Recording(source) as rec:
            for s in states:
                ep, f = rec.episode(s.moment.episode), s.moment.frame
                s.restore(stepper)
                assert np.array_equal(stepper.ram, ep.ram[f - 1])
                assert screen_hash(stepper.screen()) == screen_hash(ep.frames[f - 1])
                assert stepper.at_decision and stepper.frame_number == ep.frame_number[f - 1]
                stepper.step(int(ep.actions[f]))  # and it goes on as the recording did
                assert np.array_equal(stepper.ram, ep.ram[f])
    finally:
        stepper.close()


def _watched(act, seen):
    """``act``, keeping each observation it is given in ``seen`` (None: not kept)."""

    def watched(obs, ram, lives):
        if seen is not None:
            seen.append(obs.copy())
        return act(obs, ram, lives)

    return watched


def _play(states, path, noise_seed, seen=None):
    """shield_shoot (epsilon 0.1) continuing from ``states`` with noise stream
    ``default_rng([noise_seed, episode])``, as ``invaders scripted --seed 7`` seeds it."""
    agent = ScriptedAgent("shield_shoot", 0.1, env_config=SHORT)
    header = continuation_header(SHORT, "scripted_shield_shoot", noise_seed, STEPS)
    with Continuations(SHORT, path, header) as played:
        for s in states:
            act = _actor(agent, s, np.random.default_rng([noise_seed, s.moment.episode]))
            assert played.play(s, _watched(act, seen), STEPS) == STEPS
    return path


def test_a_scripted_players_continuations_with_its_own_noise_seeds_are_its_recording(
    source, states, tmp_path
):
    seen = []
    path = _play(states, tmp_path / "again.h5", 7, seen)
    differs, views = [], {}
    with Recording(path) as cont, Recording(source) as rec:
        assert cont.schema_minor == CONTINUATION_MINOR and len(cont) == len(states)
        for i, (ep, s) in enumerate(zip(cont, states, strict=True)):
            f, n = s.moment.frame, STEPS * 4
            orig = rec.episode(s.moment.episode)
            assert ep.length == n and ep.attrs["start_frame"] == f
            assert not ep.attrs["start_file"].startswith("/")  # relative: the two can move
            assert (path.parent / ep.attrs["start_file"]).resolve() == source.resolve()
            for column in ("actions", "rewards", "lives", "frame_number", "ram"):
                assert np.array_equal(getattr(ep, column), getattr(orig, column)[f : f + n])
            assert np.array_equal(ep.reset_ram, orig.ram[f - 1])
            # at the start the agent sees what the agent view of the recording shows there
            if s.moment.episode not in views:
                views[s.moment.episode] = list(orig.agent_observations())
            assert np.array_equal(seen[STEPS * i], views[s.moment.episode][s.moment.step])
        with Recording(_play(states, tmp_path / "other.h5", 8)) as other:
            pairs = zip(other, cont, strict=True)
            differs = [not np.array_equal(a.actions, b.actions) for a, b in pairs]
    assert any(differs)  # other noise, other play: the comparison above can fail


def test_a_continuation_passes_replay_verify_and_names_a_missing_or_changed_source(
    source, tmp_path, capsys
):
    people = tmp_path / "people"
    people.mkdir()
    copy = people / source.name
    shutil.copy(source, copy)
    agent = build(UniformSpec(SHORT))  # a policy on observations, as a run's would be
    flags = ["--from-human", str(copy), "--starts", "2", "--steps", str(STEPS), "--seed", "3"]
    assert main(["rollout", "--agent", "uniform", *flags, "--out", str(tmp_path / "out")]) == 0
    out = tmp_path / "out" / "uniform-takeover.h5"
    assert "2 continuations of uniform" in capsys.readouterr().out
    assert main(["replay", str(out), "--verify"]) == 0  # the commands, in this process
    assert capsys.readouterr().out.count(" ok (") == 2
    made = out.stat().st_mtime_ns  # the same continuations again: the finished file is kept
    assert takeover(agent, copy, out.parent, starts=2, steps=STEPS, seed=3, progress=False) == out
    assert out.stat().st_mtime_ns == made
    with pytest.raises(InvadersError, match="holds other continuations"):
        takeover(agent, copy, out.parent, starts=2, steps=STEPS, seed=4, progress=False)
    with Recording(out) as rec:  # its screens re-simulated from the start (playback, judge)
        ep = rec.episodes[1]
        frames = EpisodeFrames(ep)
        try:
            assert [screen_hash(frames[i]) for i, _ in ep.checkpoints[1:]] == [
                h for _, h in ep.checkpoints[1:]
            ]
        finally:
            frames.close()
        with pytest.raises(InvadersError, match="is a continuation"):
            ep.reset_frame()
        with pytest.raises(InvadersError, match="its agent view is not built yet"):
            next(ep.agent_observations())
    with h5py.File(copy, "r+") as f:  # the source changes: its RAM at frame 1
        f["episodes/000/ram"][1, 0] ^= 1
    with Recording(out) as rec, pytest.raises(InvadersError, match="has changed since") as e:
        replay_episode(rec.episodes[0])
    assert str(e.value).count(". ") == 0
    copy.unlink()
    with Recording(out) as rec, pytest.raises(InvadersError, match="which is missing"):
        replay_episode(rec.episodes[0])


def test_a_recording_that_does_not_verify_gives_no_start_states(source, tmp_path):
    bad = tmp_path / "bad.h5"
    shutil.copy(source, bad)
    with h5py.File(bad, "r+") as f:
        f["episodes/000/ram"][40, 3] ^= 1
    moments = [m for m in sample_starts([bad], 6, steps=STEPS, seed=2) if m.episode == 0]
    assert moments
    with pytest.raises(InvadersError, match="does not verify up to frame"):
        start_states(moments)


def test_sticky_actions_continue_exactly_from_a_cloned_state(tmp_path):
    sticky = dataclasses.replace(SHORT, repeat_action_probability=0.25, max_episode_frames=240)
    path = tmp_path / "sticky.h5"
    record_scripted(
        "shield_shoot",
        str(path),
        episodes=1,
        epsilon=0.1,
        seed=4,
        config=sticky,
        store_frames=False,
    )
    states = start_states(sample_starts([path], 2, steps=STEPS, seed=1))
    agent = ScriptedAgent("shield_shoot", 0.1, env_config=sticky)
    out = tmp_path / "cont.h5"
    with Continuations(sticky, out, continuation_header(sticky, "s", 4, STEPS)) as played:
        for s in states:
            played.play(s, _actor(agent, s, np.random.default_rng([4, 0])), STEPS)
    with Recording(out) as cont, Recording(path) as rec:
        for ep, s in zip(cont, states, strict=True):
            f = s.moment.frame
            assert np.array_equal(ep.ram, rec.episode(0).ram[f : f + STEPS * 4])


@pytest.mark.parametrize("kind", ["objects", "objects-action"])
def test_an_objects_agent_sees_the_persons_last_steps_at_a_start(source, states, tmp_path, kind):
    """objects-action: the warm-up steps are the person's own actions, so the first observation
    of a continuation holds the person's previous action (and the three before it)."""
    seen = []
    header = continuation_header(SHORT, "objects", 0, STEPS)
    with Continuations(SHORT, tmp_path / "o.h5", header, observation=kind) as played:
        played.play(states[0], _watched(lambda obs, ram, lives: 0, seen), 1)
    with Recording(source) as rec:
        episode = rec.episode(states[0].moment.episode)
        views = episode_object_observations(episode, kind)
        actions = episode.agent_view().actions
    assert seen[0].shape == views[0].shape and seen[0].any(axis=1).all()  # a full history
    step = states[0].moment.step
    assert np.array_equal(seen[0], views[step])
    if kind == "objects-action":
        assert seen[0][-1, 56:].argmax() == actions[step - 1] and seen[0][-1, 56:].sum() == 1


@pytest.mark.slow  # a second player's recording; shield_shoot's test above covers the default suite
def test_a_cohort_players_continuations_with_its_own_noise_are_its_recording(tmp_path):
    """A styled player (its reaction delay, its waits and its firing rhythm are state) watches
    the game up to each start and then plays on exactly as it played."""
    k = 4  # participant P05, as record_cohort seeds it
    brief = dataclasses.replace(SHORT, max_episode_frames=240)
    who = COHORT[k]
    path, ep_seed = tmp_path / "p05.h5", 300 + 100 * k
    policy = EpsilonNoise(StyledPlayer(who.style), who.style.epsilon)
    header = participant_header(who, brief, ep_seed)
    record_policy(
        policy, str(path), header, episodes=1, seed=ep_seed, rng_key=(k,), store_frames=False
    )
    states = start_states(sample_starts([path], 3, steps=STEPS, seed=9))
    agent = build(CohortSpec(who.player, env=brief))
    out = tmp_path / "cont.h5"
    with Continuations(brief, out, continuation_header(brief, "p05", 0, STEPS)) as played:
        for s in states:
            played.play(s, _actor(agent, s, np.random.default_rng([k, ep_seed, 0])), STEPS)
    with Recording(out) as cont, Recording(path) as rec:
        for ep, s in zip(cont, states, strict=True):
            f = s.moment.frame
            assert np.array_equal(ep.actions, rec.episode(0).actions[f : f + STEPS * 4])


def test_a_source_diverging_between_two_starts_verifies_the_first_and_refuses_the_second(
    source, tmp_path
):
    people = tmp_path / "people"
    people.mkdir()
    copy = people / source.name
    shutil.copy(source, copy)
    moments = [m for m in sample_starts([copy], 8, steps=STEPS, seed=2) if m.episode == 0]
    first, second = moments[0], moments[-1]
    assert second.frame - first.frame > 8
    out = tmp_path / "cont.h5"
    header = continuation_header(SHORT, "random", 0, STEPS)
    agent = ScriptedAgent("random", env_config=SHORT)
    with Continuations(SHORT, out, header) as played:
        for s in start_states([first, second]):
            played.play(s, _actor(agent, s, np.random.default_rng(0)), STEPS)
    with h5py.File(copy, "r+") as f:  # the source diverges between the two starts
        f["episodes/000/ram"][second.frame - 4, 5] ^= 1
    digest = file_sha256(copy)
    with h5py.File(out, "r+") as f:  # and the continuations name the changed file's digest
        for g in f["episodes"].values():
            g.attrs["start_sha256"] = digest
            stamp_metadata(g.attrs)
    with Recording(out) as rec:
        assert replay_episode(rec.episodes[0]).ok
        with pytest.raises(InvadersError, match=f"does not verify up to frame {second.frame}"):
            replay_episode(rec.episodes[1])


def test_starts_without_from_human_are_refused_in_one_sentence(tmp_path, capsys):
    assert main(["rollout", "--scripted", "random", "--starts", "3", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["invaders: error: --starts and --steps go with --from-human DATA"]
