"""Matched judging (issue 37): from one start, a judge sees the person's own continuation or an
agent's, never both unless the study is paired; the clips of a start open on the same screen;
the answers name the start and the report groups by it. Headless, through JudgeSession."""

import dataclasses
import shutil
import threading
import time
from collections import Counter

import h5py
import numpy as np
import pytest

from analysis.judgements import JudgementReport, matched_scores
from analysis.rollout import ScriptedAgent
from analysis.takeover import takeover
from collector.answers import read_answers
from collector.clip_draw import draw_matched, judge_order, matched_clips
from collector.errors import InvadersError
from collector.judging import ClipFrames, JudgeSession, JudgingStudy
from collector.recording import Recording
from collector.replay import EpisodeFrames
from collector.screens import KeyInput
from collector.web.study import study_from
from invaders.cli import main
from models.policy import UniformSpec, build

from .conftest import SHORT

STEPS = 8  # agent steps per continuation: clips of 8 * 4 + 1 frames
STARTS = 4


@pytest.fixture(scope="module")
def study_files(recording_path, tmp_path_factory):
    """A person's recording (frames stored) and two agents' continuations of the same 4
    starts: uniform (re-simulated clips), and a scripted random player with its frames
    stored."""
    root = tmp_path_factory.mktemp("matched")
    people = root / "people"
    people.mkdir()
    person = people / "shield_shoot.h5"
    shutil.copy(recording_path, person)
    agent = build(UniformSpec(SHORT))
    flags = {"starts": STARTS, "steps": STEPS, "progress": False}
    a = takeover(agent, person, root / "out", seed=3, name="uniform", **flags)
    scripted = ScriptedAgent("random", env_config=SHORT)
    b = takeover(scripted, person, root / "out", seed=3, name="random", store_frames=True, **flags)
    return root, person, a, b


def _judge(session: JudgeSession, answer: str = "KeyH") -> None:
    """Every clip of ``session``: watch, answer, confidence 2."""
    replies = {"ready": [KeyInput("Enter")], "answer": [KeyInput(answer), KeyInput("Digit2")]}
    deadline = time.monotonic() + 120  # a stuck session fails, it does not hang
    while time.monotonic() < deadline:
        if session.state == "summary":
            return
        session.step(replies.get(session.state, []))
        session.screen_shown()
        time.sleep(0.001)  # matched clips are prepared on a thread: leave it the GIL
    raise AssertionError(f"the session is stuck in {session.state}")


def _prepared(clip: ClipFrames) -> ClipFrames:
    """``clip`` once it can play."""
    deadline = time.monotonic() + 120
    while not clip.prepare():
        assert time.monotonic() < deadline, "the clip was never prepared"
        time.sleep(0.01)
    return clip


def test_unpaired_never_shows_both_clips_of_a_start_and_is_balanced(study_files):
    _root, _person, a, b = study_files
    _frames, starts = draw_matched([str(a), str(b)], clips=4, design="unpaired", seed=0)
    assert len(starts) == 4 and all(len(s.agents) == 2 for s in starts)
    as_person = Counter()
    for judge in (f"j{i}" for i in range(40)):
        clips = matched_clips(starts, "unpaired", 0, judge)
        assert clips == matched_clips(starts, "unpaired", 0, judge)  # seeded per judge
        shown = Counter(c.matched_start for c in clips)
        assert sorted(shown.values()) == [1, 1, 1, 1]  # one clip of each start, never two
        truths = Counter(c.truth for c in clips)
        assert truths == {"human": 2, "agent": 2}  # balanced within each judge
        agents = Counter(c.file for c in clips if c.truth == "agent")
        assert sorted(agents.values()) == [1, 1]  # and over the agents
        as_person.update(c.matched_start for c in clips if c.truth == "human")
    assert len(as_person) == 4 and all(10 <= n <= 30 for n in as_person.values())


def test_a_judge_of_an_unpaired_study_answers_once_per_start(study_files, tmp_path):
    _root, _person, a, b = study_files
    out = tmp_path / "answers.jsonl"
    study = JudgingStudy(human=[], agent=[], out=out, clips=2, seed=1, matched=[str(a), str(b)])
    try:
        for judge in ("ann", "bob"):
            session = JudgeSession(study=study, judge=judge, fps=None, ready_min_s=0.0)
            _judge(session)
            session.close()
    finally:
        study.close()
    answers = read_answers(out).answers()
    assert len(answers) == 4
    for judge in ("ann", "bob"):
        mine = [r for r in answers if r["judge"] == judge]
        starts = Counter((r["start_file"], r["start_episode"], r["start_frame"]) for r in mine)
        assert sorted(starts.values()) == [1, 1]
        assert Counter(r["truth"] for r in mine) == {"human": 1, "agent": 1}
    with Recording(a) as ra, Recording(b) as rb:  # the start each answer names is its clip's
        named = {(str(p), ep.index): ep.start for p, r in ((a, ra), (b, rb)) for ep in r}
    for r in answers:
        assert r["frames"] == STEPS * 4 + 1
        if r["truth"] == "human":  # the person's clip: their recording, from the start's screen
            assert (r["file"], r["start"]) == (r["start_file"], r["start_frame"] - 1)
            assert r["start_agents"] == ["agent:random", "agent:uniform"]  # who continues it
        else:  # an agent's: its continuation, from the screen it begins from
            start = named[(r["file"], r["episode"])]
            assert r["start"] == -1
            assert (r["start_episode"], r["start_frame"]) == (start.episode, start.frame)
    matched = JudgementReport(answers).markdown().partition("Matched (the same starts")[2]
    for source in {r["source"] for r in answers if r["truth"] == "agent"}:
        assert f"| {source} | " in matched  # a row per agent source, grouped by start


def test_a_paired_study_shows_both_clips_of_every_start(study_files, tmp_path):
    _root, _person, a, _b = study_files
    out = tmp_path / "paired.jsonl"
    session = JudgeSession(matched=[str(a)], design="paired", out=out, judge="cat", clips=4,
                           seed=2, fps=None, ready_min_s=0.0)  # fmt: skip
    _judge(session, "KeyA")
    session.close()
    study = read_answers(out).study
    assert study["design"] == "paired" and study["clip_frames"] == STEPS * 4 + 1
    answers = read_answers(out).answers()
    by_start: dict[tuple, list[str]] = {}
    for r in answers:
        by_start.setdefault((r["start_file"], r["start_episode"], r["start_frame"]), []).append(
            r["truth"]
        )
    assert len(by_start) == 2 and all(sorted(t) == ["agent", "human"] for t in by_start.values())
    (score,) = matched_scores(answers)  # all answered agent: every start half right
    assert score.per_start == ((1, 2), (1, 2)) and score.accuracy == 0.5
    assert (score.person_said_human, score.agent_said_human) == (0, 0)


def test_both_clips_of_a_start_open_on_the_identical_screen(study_files):
    _root, person, a, b = study_files
    # one start (seed 4: one where the ship is not exploding, so the players move it)
    _frames, starts = draw_matched([str(a), str(b)], clips=2, design="paired", seed=4)
    differs = []
    with Recording(person) as rec:
        for s in starts:
            f = s.person.start_frame
            recorded = rec.episode(s.person.episode).frames
            clips = [_prepared(ClipFrames(c)) for c in (s.person, *s.agents)]
            try:
                assert {c.simulated for c in clips[1:]} == {True, False}  # b's frames stored
                for c in clips:
                    assert c.clip.frames == STEPS * 4 + 1
                    assert np.array_equal(c[0], recorded[f - 1])  # the start's screen, for all
                for i in (1, 16, STEPS * 4):  # the person's clip is their recording on
                    assert np.array_equal(clips[0][i], recorded[f - 1 + i])
                for c in clips[1:]:  # an agent's is its continuation, re-simulated or stored
                    with Recording(c.clip.file) as cont:
                        frames = EpisodeFrames(cont.episode(c.clip.episode))
                        try:
                            assert np.array_equal(c[STEPS * 4], frames[STEPS * 4 - 1])
                        finally:
                            frames.close()
                    differs += [
                        not np.array_equal(c[i], clips[0][i]) for i in range(1, STEPS * 4 + 1)
                    ]
            finally:
                for c in clips:
                    c.close()
    assert any(differs)  # the agents played otherwise: the comparisons above can fail


def test_the_report_groups_matched_answers_by_start():
    def answer(start, truth, said, source, agents=("agent:x",)):
        a = {"judge": "j", "truth": truth, "answer": said, "source": source,
             "start_file": "p.h5", "start_episode": 0, "start_frame": start}  # fmt: skip
        return {**a, "start_agents": list(agents)} if truth == "human" else a

    answers = [
        answer(20, "human", "human", "human"),  # start 20: 2 of 2 right
        answer(20, "agent", "agent", "agent:x"),
        answer(24, "human", "agent", "human"),  # start 24: 0 of 1 (only the person's judged)
        answer(28, "agent", "agent", "agent:x"),  # start 28: 2 of 3 right
        answer(28, "agent", "human", "agent:x"),
        answer(28, "human", "human", "human"),
        answer(32, "agent", "human", "agent:y"),  # agent:y's starts: 0 of 1, and 1 of 1
        answer(36, "human", "human", "human", agents=("agent:y",)),
    ]
    x, y = matched_scores(answers)
    assert x.source == "agent:x" and x.per_start == ((2, 2), (0, 1), (2, 3))
    assert x.accuracy == pytest.approx((1 + 0 + 2 / 3) / 3)
    spread = np.std([1, 0, 2 / 3], ddof=1) / np.sqrt(3) * 1.959963984540054
    assert x.accuracy + spread > 1 and x.interval == (0.0, 1.0)  # clipped both sides
    half = x.per_start[:1] + x.per_start[2:]  # without start 24: clipped above only
    spread = np.std([1, 2 / 3], ddof=1) / np.sqrt(2) * 1.959963984540054
    clipped = dataclasses.replace(x, per_start=half)
    assert clipped.interval == pytest.approx((clipped.accuracy - spread, 1.0))
    assert (x.person_said_human, x.person_answers, x.agent_said_human, x.agent_answers) == (
        2, 3, 1, 3,
    )  # fmt: skip
    assert y.per_start == ((0, 1), (1, 1)) and y.accuracy == 0.5 and y.interval == (0.0, 1.0)
    assert matched_scores([{k: v for k, v in a.items() if "start" not in k} for a in answers]) == []
    csv = JudgementReport(answers).csv_text()
    assert "\nmatched,agent:x,agent,6,0.333333," in csv and ",3,0." in csv


def test_bad_matched_input_is_one_sentence(study_files, tmp_path, capsys):
    root, person, a, _b = study_files

    def refused(match, **kwargs):
        with pytest.raises(InvadersError, match=match) as e:
            study = {"human": [], "agent": [], "clips": 4, **kwargs}
            JudgingStudy(out=tmp_path / "x.jsonl", **study)
        assert ". " not in str(e.value)
        assert not (tmp_path / "x.jsonl").exists()  # nothing left behind

    refused("holds no continuations", matched=[str(person)])
    other_k = takeover(build(UniformSpec(SHORT)), person, root / "k4", starts=2, steps=4,
                       seed=3, progress=False)  # fmt: skip
    refused("of 4 steps and .* of 8", matched=[str(a), str(other_k)])
    refused("must be one of unpaired, paired", matched=[str(a)], design="both")
    refused("do not go with --matched", matched=[str(a)], human=[str(person)])
    refused("fewer than the 8", matched=[str(a)], design="paired", clips=16)
    moved = tmp_path / "moved"  # the continuations without their source beside them
    moved.mkdir()
    shutil.copy(a, moved / a.name)
    refused("which is missing", matched=[str(moved / a.name)])
    (tmp_path / "people").mkdir()  # the source there again, changed
    shutil.copy(person, tmp_path / "people" / person.name)
    shutil.copytree(a.parent, tmp_path / "out")
    with h5py.File(tmp_path / "people" / person.name, "r+") as f:
        f["episodes/000/ram"][1, 0] ^= 1
    refused("has changed since it was played", matched=[str(tmp_path / "out" / a.name)])
    out = str(tmp_path / "x.jsonl")
    assert main(["judge", "--matched", str(a), "--clip-seconds", "3", "--out", out]) == 2
    assert "--clip-seconds does not go with --matched" in capsys.readouterr().err
    flags = ["--human", str(person), "--agent", str(a), "--paired", "--out", out]
    assert main(["judge", *flags]) == 2
    assert "--paired is a design of matched studies" in capsys.readouterr().err
    where = root / "study.toml"
    for table, match in (
        ({"matched": "out", "design": "both"}, "judging.design must be 'unpaired' or 'paired'"),
        ({"matched": "out", "clip_seconds": 3}, "judging.clip_seconds does not go with"),
        ({"human": "people", "agent": "out", "design": "paired"}, "give judging.matched"),
    ):
        with pytest.raises(InvadersError, match=match):
            study_from({"play": {"games": 0}, "judging": table}, where)
    study = study_from({"play": {"games": 0}, "judging": {"matched": "out"}}, where).judging
    assert study.matched == (str(a.parent.resolve()),) and study.design == "unpaired"


@pytest.mark.slow  # a server process, and clips at the game's speed (about 15 s)
def test_the_online_judging_part_serves_a_matched_study(study_files, tmp_path):
    from .test_serve import Participant, judge_all, run, serving, study_file

    root, _person, a, b = study_files
    study = study_file(
        tmp_path,
        f"""
        [play]
        games = 0
        [judging]
        matched = ["{a}", "{b}"]
        clips = 2
        seed = 5
        """,
    )
    with serving(tmp_path, study) as server:
        (j,) = run((Participant(server.url, "judge", "J1"), judge_all([("KeyH", 2), ("KeyA", 1)])))
    answers = read_answers(tmp_path / "sessions/judgements.jsonl")
    assert answers.study["design"] == "unpaired" and len(answers.study["matched"]) == 2
    got = answers.answers()
    assert [(r["answer"], r["confidence"]) for r in got] == [("human", 2), ("agent", 1)]
    assert Counter(r["truth"] for r in got) == {"human": 1, "agent": 1}
    assert len({(r["start_file"], r["start_episode"], r["start_frame"]) for r in got}) == 2
    study_ = JudgingStudy(human=[], agent=[], out=tmp_path / "sessions/judgements.jsonl",
                          clips=2, seed=5, matched=[str(a), str(b)])  # fmt: skip
    try:  # the window's study of the same settings: the same clips, in the same order
        mine = judge_order(study_.clips_for("J1"), 5, "J1")
        assert [(r["file"], r["episode"], r["start"]) for r in got] == [
            (c.file, c.episode, c.start) for c in mine
        ]
        assert study_.order("J1") == []  # all shown already
    finally:
        study_.close()
    sent = " ".join(j.texts).lower()
    for word in ("uniform", "random", "agent:", ".h5", str(root).lower()):
        assert word not in sent


def test_a_matched_clip_is_prepared_on_a_thread_and_its_failure_raised_by_prepare(
    study_files, tmp_path, monkeypatch
):
    import collector.replay as replay

    _root, person, a, _b = study_files
    _frames, (start,) = draw_matched([str(a)], clips=2, design="paired", seed=0)
    gate, entered = threading.Event(), threading.Event()
    restore_start = replay.restore_start

    def held(*args, **kwargs):
        entered.set()
        assert gate.wait(120)
        return restore_start(*args, **kwargs)

    monkeypatch.setattr(replay, "restore_start", held)
    clip = ClipFrames(start.agents[0])
    try:
        assert entered.wait(120)  # the source's replay to the start has begun, elsewhere,
        assert not clip.prepare()  # and the session's loop goes on meanwhile
        gate.set()
        with Recording(person) as rec:
            screen = rec.episode(start.person.episode).frames[start.person.start]
        assert np.array_equal(_prepared(clip)[0], screen)
    finally:
        gate.set()
        clip.close()
    monkeypatch.undo()
    (tmp_path / "people").mkdir()  # the source changes after the study was drawn
    shutil.copy(person, tmp_path / "people" / person.name)
    shutil.copytree(a.parent, tmp_path / "out")
    copied = str(tmp_path / "out" / a.name)
    _frames, (start,) = draw_matched([copied], clips=2, design="paired", seed=0)
    with h5py.File(tmp_path / "people" / person.name, "r+") as f:
        f["episodes/000/ram"][1, 0] ^= 1
        f["episodes/001/ram"][1, 0] ^= 1
    clip = ClipFrames(start.agents[0])
    try:
        with pytest.raises(InvadersError, match="has changed since it was played"):
            _prepared(clip)
    finally:
        clip.close()


def test_a_matched_records_start_is_checked_when_read(tmp_path):
    import json

    from collector.answers import FORMAT, FORMAT_VERSION

    study = {"kind": "study", "format": FORMAT, "version": FORMAT_VERSION, "design": "paired"}
    clip = {"kind": "shown", "judge": "j", "clip": 1, "file": "/c.h5", "episode": 0, "start": -1,
            "frames": 33, "truth": "agent", "source": "agent:x", "start_file": "/p.h5",
            "start_episode": 0, "start_frame": 40}  # fmt: skip
    path = tmp_path / "answers.jsonl"

    def lines(*records):
        path.write_text("".join(json.dumps(r) + "\n" for r in (study, *records)))
        return path

    assert read_answers(lines(clip)).records == [clip]
    without = {k: v for k, v in clip.items() if k != "start_frame"}
    for bad, what in (
        ({k: v for k, v in clip.items() if not k.startswith("start_")}, r"\(start\)"),
        (without, "start_file, start_episode, start_frame"),
        ({**clip, "start_frame": -4}, "start_file, start_episode, start_frame"),
        ({**clip, "start_agents": "agent:x"}, "start_agents"),
    ):
        with pytest.raises(InvadersError, match=what):
            read_answers(lines(bad))
    with pytest.raises(InvadersError, match=r"not a valid study record \(design\)"):
        study["design"] = "both"
        read_answers(lines(clip))
