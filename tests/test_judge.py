"""`invaders judge`: whole judging sessions driven by posted key events (SDL dummy driver), a
crash mid-session and its resume, and the report's numbers on hand-worked values."""

import json
import math
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pygame
import pytest

from analysis.judgements import JudgementReport, d_prime, read_judgements, wilson_interval
from collector.answers import ANSWERS, read_answers
from collector.clip_draw import draw_clips
from collector.env import EnvConfig, FrameStepper
from collector.errors import InvadersError
from collector.judge import JudgeWindow
from collector.judging import JudgeSession
from collector.recording import Recording
from collector.screens import KeyInput
from collector.scripted import record_scripted

from .conftest import run_cli
from .play_driver import Driver, in_state, key

ROOT = Path(__file__).resolve().parent.parent
CLIP_SECONDS = 0.5  # 30 frames: short clips keep the sessions fast


@pytest.fixture(scope="module")
def agent_path(tmp_path_factory, short_config):
    """The 'agent' side: a random player's episodes, recorded without frames (re-simulated)."""
    path = tmp_path_factory.mktemp("agent") / "random.h5"
    record_scripted(
        "random", str(path), episodes=2, seed=11, config=short_config, store_frames=False
    )
    return path


def at(index: int, state: str, **more):
    """True while clip ``index`` (1-based) is in ``state`` (and the session's ``more`` hold)."""

    def cond(s) -> bool:
        return (
            s.index == index
            and s.state == state
            and all(getattr(s, k) == v for k, v in more.items())
        )

    return cond


def judging(human, agent, out, *steps, **kwargs) -> JudgeWindow:
    """A judge session on these recordings, driven by ``steps`` (short clips, unthrottled)."""
    kwargs = {"clips": 4, "clip_seconds": CLIP_SECONDS, "seed": 0, "scale": 1, **kwargs}
    kwargs.setdefault("ready_min_s", 0.0)
    return JudgeWindow(
        human=[str(human)], agent=[str(agent)], out=out, fps=None, on_tick=Driver(*steps), **kwargs
    )


def expected_frame(clip, i: int) -> np.ndarray:
    """Frame ``i`` of a clip, independently: the file's, or re-simulated from the seed."""
    with Recording(clip.file) as rec:
        ep = rec.episode(clip.episode)
        if ep.has_frames:
            return ep.frames[clip.start + i]
        stepper = FrameStepper(rec.env_config)
        stepper.reset(ep.seed)
        for a in ep.actions[: clip.start + i + 1]:
            stepper.step(int(a))
        screen = stepper.screen()
        stepper.close()
        return screen


def game_area(s) -> np.ndarray:
    """What the window shows in its game area (scale 1: 210x160)."""
    return pygame.surfarray.array3d(s.window.surface).transpose(1, 0, 2)[:210, :160].copy()


def test_a_whole_judging_session(tmp_path, recording_path, agent_path):
    out = tmp_path / "study.jsonl"
    shots = {}

    def capture(s) -> None:  # the game area shows frame shown - 1 at the top of the loop
        shots[s.index] = (s.current, s.shown - 1, game_area(s))

    typed = [key(c) for c in (pygame.K_j, pygame.K_1)] + [key(pygame.K_RETURN)]
    script = [(lambda s: s.state == "name", typed)]
    answers = {1: (pygame.K_h, pygame.K_3), 2: (pygame.K_a, pygame.K_1)}
    answers |= {3: (pygame.K_a, pygame.K_2), 4: (pygame.K_h, pygame.K_2)}
    for clip in (1, 2, 3, 4):
        script.append((at(clip, "ready"), [key(pygame.K_RETURN)]))
        script.append((at(clip, "playing", shown=10), capture))
        if clip == 2:  # pause: the clip stands still until P again
            script.append((at(2, "playing", shown=12), [key(pygame.K_p)]))
            script.append((at(2, "paused"), [key(pygame.K_h), key(pygame.K_1)]))  # ignored
            script.append((in_state("paused", 20), lambda s: shots.setdefault("paused", s.shown)))
            script.append((at(2, "paused"), [key(pygame.K_p)]))
        if clip == 1:  # answer, then replay once (a second R does nothing), then answer
            script.append((at(1, "answer"), [key(pygame.K_a), key(pygame.K_r)]))
            replay = lambda s: shots.setdefault("replay", (s.shown - 1, game_area(s)))  # noqa: E731
            script.append((at(1, "playing", replayed=True, shown=10), replay))
            script.append((at(1, "answer", replayed=True), [key(pygame.K_r)]))
        choice, sure = answers[clip]
        script.append((at(clip, "answer"), [key(choice)]))
        script.append((at(clip, "answer"), [key(sure)]))
    script.append((lambda s: s.state == "summary", [key(pygame.K_SPACE)]))
    summary = judging(recording_path, agent_path, out, *script, seed=3).run()
    assert summary.judge == "j1" and summary.answered == 4 and summary.remaining == 0

    contents = read_answers(out)
    assert contents.study["clips"] == 4 and contents.study["clip_frames"] == 30
    kinds = [r["kind"] for r in contents.records]
    assert kinds == ["shown", "answer"] * 4  # each clip marked shown before it played
    got = contents.answers()
    assert [(a["answer"], a["confidence"]) for a in got] == [
        ("human", 3),
        ("agent", 1),
        ("agent", 2),
        ("human", 2),
    ]
    assert [a["replayed"] for a in got] == [True, False, False, False]
    assert sorted(a["truth"] for a in got) == ["agent", "agent", "human", "human"]  # balanced
    assert len({(a["file"], a["episode"], a["start"]) for a in got}) == 4
    for a in got:
        assert a["judge"] == "j1" and a["frames"] == 30 and a["response_s"] >= 0
        assert a["source"] == (
            "scripted:shield_shoot" if a["truth"] == "human" else "scripted:random"
        )
        with Recording(a["file"]) as rec:  # a clip lies inside its episode
            assert a["start"] + a["frames"] <= rec.episode(a["episode"]).length
    # the window showed the clips' own frames, from the file or re-simulated
    assert shots["paused"] == 12
    for index in (1, 2, 3, 4):
        clip, i, pixels = shots[index]
        np.testing.assert_array_equal(pixels, expected_frame(clip, i))
    assert {shots[i][0].truth for i in (1, 2, 3, 4)} == {"human", "agent"}
    assert shots["replay"][0] == 9  # the replay shows the same frames again
    np.testing.assert_array_equal(shots["replay"][1], shots[1][2])


def test_every_clip_waits_the_same_on_the_ready_screen(tmp_path, recording_path, agent_path):
    """Stored and re-simulated clips alike start no sooner than the ready screen's shortest
    wait after it opens (seeking happens behind it), so preparation time is no clue."""
    waits = {}

    def started(s) -> None:
        waits.setdefault(s.index, (s.frames.simulated, time.perf_counter() - s.ready_since))

    steps = []
    for clip in (1, 2, 3, 4):
        steps += [
            (at(clip, "ready"), [key(pygame.K_RETURN)]),
            (at(clip, "playing"), started),
            (at(clip, "answer"), [key(pygame.K_a), key(pygame.K_1)]),
        ]
    steps.append((lambda s: s.state == "summary", [key(pygame.K_SPACE)]))
    judging(
        recording_path, agent_path, tmp_path / "w.jsonl", *steps, judge="w", ready_min_s=0.3
    ).run()
    assert {simulated for simulated, _ in waits.values()} == {True, False}
    assert all(wait >= 0.3 for _, wait in waits.values())


@pytest.fixture(scope="module")
def four_sides(tmp_path_factory):
    """Human and agent recordings, each with frames and without: episodes of 120 frames, so
    that a seek (a fifth of a second on a busy machine) fits in the ready screen's wait."""
    folder = tmp_path_factory.mktemp("sides")
    config = EnvConfig(max_episode_frames=120)
    paths = {}
    for truth, player in (("human", "shield_shoot"), ("agent", "random")):
        for frames in (True, False):
            path = folder / f"{truth}-{frames}.h5"
            record_scripted(player, str(path), episodes=1, seed=5, config=config,
                            store_frames=frames)  # fmt: skip
            paths.setdefault(truth, []).append(str(path))
    return paths


def ready_screens(sides, out: Path, wait: float) -> dict:
    """Judge every clip through the state machine as a front end drives it (keys, step, show
    the screen), answering at once, so each re-simulated clip is sought behind its ready screen.
    By kind of clip ``(truth, re-simulated)``: when this front end showed the ready screen, and
    the session's own record of when it counted it shown and when the clip started."""
    study = {"human": sides["human"], "agent": sides["agent"], "clips": 4, "clip_seconds": 0.1}
    session = JudgeSession(**study, out=out, judge="t", seed=1, fps=None, ready_min_s=wait)
    replies = {"ready": [KeyInput("Enter")], "answer": [KeyInput("KeyH"), KeyInput("Digit1")]}
    readies, shown_at = {}, None
    try:
        deadline = time.monotonic() + 60  # a stuck session fails the test, it does not hang
        while session.state != "summary" and time.monotonic() < deadline:
            was_ready, was_playing = session.state == "ready", session.state == "playing"
            session.step(replies.get(session.state, []))
            if was_playing and session.state == "answer":  # the clip's last frame is drawn now:
                assert session.upcoming is None  # the next clip is opened after, not before it
            if was_ready and session.state == "playing":
                kind = (session.current.truth, session.frames.simulated)
                readies[kind] = (shown_at, session.ready_since, session.started_at)
            if session.state == "ready" and session.ready_since is None:
                shown_at = time.perf_counter()  # the screen is drawn now
            session.screen_shown()
    finally:
        session.close()
    return readies


def test_ready_screens_last_the_same_whatever_the_clips_source(tmp_path, four_sides):
    """Human and agent clips, stored or re-simulated: each ready screen is counted from when
    the front end showed it (never before: the step that saves an answer opens the next clip),
    lasts the shortest wait, and all four last the same to within 20 ms."""
    wait, rounds = 0.5, []
    # A leak is systematic (a seek counted in the wait shortens it every time); a busy
    # machine's scheduling is not: one of up to three rounds must hold all four within 20 ms.
    for attempt in range(3):
        readies = ready_screens(four_sides, tmp_path / f"{attempt}.jsonl", wait)
        kinds = {(t, sim) for t in ("human", "agent") for sim in (False, True)}
        assert set(readies) == kinds, readies  # seed 1 draws one clip of each kind
        assert all(since >= shown for shown, since, _ in readies.values()), readies
        durations = {kind: started - since for kind, (_, since, started) in readies.items()}
        assert min(durations.values()) >= wait, durations
        rounds.append(durations)
        if max(durations.values()) - min(durations.values()) <= 0.020:
            break
    else:
        raise AssertionError(f"ready screens differ by more than 20 ms in every round: {rounds}")


def test_the_panel_gives_no_source_away(tmp_path, recording_path, agent_path):
    seen = []
    judging(
        recording_path,
        agent_path,
        tmp_path / "s.jsonl",
        (at(1, "ready"), [key(pygame.K_RETURN)]),
        (at(1, "playing", shown=5), lambda s: seen.append(s.panel_lines())),
        (at(1, "answer"), [key(pygame.K_ESCAPE)]),
        (lambda s: s.state == "summary", [key(pygame.K_SPACE)]),
        judge="j2",
        clips=2,
    ).run()
    text = " ".join(line for line, _, _ in seen[0]).lower()
    for word in ("scripted", "random", "shield", "agent:", ".h5", "human clip"):
        assert word not in text
    assert "clip  1 of 2" in text


CHILD = textwrap.dedent(
    """
    import os, sys
    import pygame
    from collector.judge import JudgeWindow
    from tests.play_driver import Driver, key

    human, agent, out = sys.argv[1:4]

    def crash(s):
        print("crashing", flush=True)
        os._exit(9)  # no cleanup at all, as if the power went

    def at(i, state):
        return lambda s: s.index == i and s.state == state

    steps = []
    for i, (choice, sure) in enumerate([(pygame.K_h, pygame.K_1), (pygame.K_a, pygame.K_3)], 1):
        steps += [(at(i, "ready"), [key(pygame.K_RETURN)]), (at(i, "answer"), [key(choice)])]
        steps += [(at(i, "answer"), [key(sure)])]
    steps += [(at(3, "ready"), [key(pygame.K_RETURN)]), (at(3, "playing"), crash)]
    JudgeWindow(human=[human], agent=[agent], out=out, judge="crash", clips=6,
                clip_seconds=0.5, seed=8, scale=1, fps=None, on_tick=Driver(*steps),
                ready_min_s=0.0).run()
    """
)


def test_a_crash_mid_session_resumes_where_it_stopped(tmp_path, recording_path, agent_path):
    out = tmp_path / "study.jsonl"
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy", "SDL_AUDIODRIVER": "dummy"}
    r = subprocess.run(
        [sys.executable, "-c", CHILD, str(recording_path), str(agent_path), str(out)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 9 and "crashing" in r.stdout, r.stderr
    before = read_answers(out)
    assert [x["kind"] for x in before.records] == ["shown", "answer", "shown", "answer", "shown"]
    torn = b'{"kind": "answer", "judge": "cr'
    with open(out, "ab") as fh:  # and the crash tore a last write
        fh.write(torn)
    assert read_answers(out).torn_bytes == len(torn)

    seen_again = []
    steps = []
    for clip in (4, 5, 6):  # clip 3 was on screen when it crashed: it is not shown again
        steps += [
            (at(clip, "ready"), lambda s: seen_again.append(s.current.key)),
            (at(clip, "ready"), [key(pygame.K_RETURN)]),
            (at(clip, "answer"), [key(pygame.K_h), key(pygame.K_2)]),
        ]
    steps.append((lambda s: s.state == "summary", [key(pygame.K_SPACE)]))
    session = judging(recording_path, agent_path, out, *steps, judge="crash", clips=6, seed=8)
    assert session.index == 4  # the first unseen clip is the 4th of this judge's order
    summary = session.run()
    after = read_answers(out)
    assert after.torn_bytes == 0  # the torn fragment (never a saved answer) is gone
    assert after.records[:5] == before.records  # what was saved is untouched
    assert summary.answered == 3 and summary.total_answered == 5 and summary.remaining == 0
    shown = [
        (x["file"], x["episode"], x["start"], x["frames"])
        for x in after.records
        if x["kind"] == "shown"
    ]
    assert len(shown) == 6 == len(set(shown))  # every clip once, none twice
    assert set(seen_again).isdisjoint(shown[:3])
    assert [a["confidence"] for a in after.answers()] == [1, 3, 2, 2, 2]
    # another run of the same judge finds nothing left to show
    close = (lambda s: s.state == "summary", [key(pygame.K_SPACE)])
    done = judging(recording_path, agent_path, out, close, judge="crash", clips=6, seed=8)
    assert done.run().remaining == 0 and read_answers(out).records == after.records


def test_clips_are_balanced_seeded_and_inside_their_episodes(recording_path, agent_path):
    a = draw_clips([str(recording_path)], [str(agent_path)], clips=10, clip_frames=60, seed=1)
    assert a == draw_clips(
        [str(recording_path)], [str(agent_path)], clips=10, clip_frames=60, seed=1
    )
    assert a != draw_clips(
        [str(recording_path)], [str(agent_path)], clips=10, clip_frames=60, seed=2
    )
    assert [c.truth for c in a].count("human") == 5 and len({c.key for c in a}) == 10
    for c in a:  # clips of one episode do not overlap
        same = [d for d in a if (d.file, d.episode) == (c.file, c.episode) and d != c]
        assert all(d.start >= c.start + c.frames or c.start >= d.start + d.frames for d in same)
    with pytest.raises(InvadersError, match="fewer --clips"):
        draw_clips([str(recording_path)], [str(agent_path)], clips=200, clip_frames=60, seed=1)
    with pytest.raises(InvadersError, match="both as --human and as --agent"):
        folder = str(recording_path.parent)  # holds the same file
        draw_clips([str(recording_path)], [folder], clips=2, clip_frames=9, seed=0)
    with pytest.raises(InvadersError, match="even number"):
        draw_clips([str(recording_path)], [str(agent_path)], clips=3, clip_frames=60, seed=1)


def test_bad_answers_files_and_another_study_are_refused(tmp_path, recording_path, agent_path):
    args = ["judge", "--human", str(recording_path), "--agent", str(agent_path)]
    args += ["--clips", "2", "--clip-seconds", "0.5", "--judge", "x"]
    not_ours = tmp_path / "notes.jsonl"
    not_ours.write_text('{"hello": 1}\n')
    r = run_cli(*args, "--out", str(not_ours))
    assert r.returncode == 2 and "not an invaders answers file" in r.stderr
    assert not_ours.read_text() == '{"hello": 1}\n'  # untouched
    study = tmp_path / "study.jsonl"
    stop = (lambda s: True, [key(pygame.K_ESCAPE), key(pygame.K_SPACE)])
    judging(recording_path, agent_path, study, stop, judge="x", clips=2).run()
    r = run_cli(*args, "--seed", "5", "--out", str(study))
    assert r.returncode == 2 and "holds a study of other clips" in r.stderr
    lines = study.read_text().splitlines()
    study.write_text("\n".join([lines[0], "{not json", ""]))
    r = run_cli("evaluate", "--data", str(recording_path), "--compare", str(agent_path),
                "--judgements", str(study), "--out", str(tmp_path / "r"))  # fmt: skip
    assert r.returncode == 2 and "line 2 is not a JSON record" in r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "r").exists()


# -- the report ---------------------------------------------------------------------------------
def test_wilson_and_d_prime_on_hand_worked_values():
    # 8 of 10: p = 0.8, z = 1.959964, z^2 = 3.841459; centre (0.8 + 0.192073) / 1.384146 =
    # 0.716740, half-width 1.959964 * sqrt(0.016 + 0.009604) / 1.384146 = 0.226578
    low, high = wilson_interval(8, 10)
    assert low == pytest.approx(0.490162, abs=1e-6) and high == pytest.approx(0.943318, abs=1e-6)
    assert wilson_interval(0, 10) == (0.0, pytest.approx(0.277533, abs=1e-6))
    assert wilson_interval(0, 0) == (0.0, 1.0)
    # hits 8/10, false alarms 2/10 -> H = 8.5/11 = 0.772727, F = 2.5/11 = 0.227273:
    # z(0.772727) = 0.747859 and z(F) = -z(H), so d' = 1.495717
    assert d_prime(8, 10, 2, 10) == pytest.approx(1.495717, abs=1e-6)
    assert d_prime(5, 10, 5, 10) == 0.0  # chance
    # a perfect judge of 4 + 4: H = 4.5/5, F = 0.5/5 -> 2 z(0.9) = 2.563103
    assert d_prime(4, 4, 0, 4) == pytest.approx(2.563103, abs=1e-6)


def answer(judge, source, truth, said, clip):
    return {
        "kind": "answer",
        "judge": judge,
        "clip": clip,
        "file": f"/data/{source}.h5",
        "episode": 0,
        "start": 60 * clip,
        "frames": 60,
        "truth": truth,
        "source": source,
        "answer": said,
        "confidence": 2,
        "response_s": 1.5,
        "replayed": False,
    }


def test_the_report_on_worked_answers(tmp_path):
    """Judge a: human clips said human 3 of 4, agent clips said human 1 of 4 (accuracy 6/8);
    judge b: 2 of 2 and 2 of 2 (accuracy 2/4). By source: human 5 of 6, agent:x 1 of 2 and
    agent:y 2 of 4 said human."""
    rows = []
    for i, said in enumerate(["human", "human", "human", "agent"]):
        rows.append(answer("a", "human", "human", said, i))
    for i, (src, said) in enumerate([("agent:x", "agent"), ("agent:x", "human"),
                                     ("agent:y", "agent"), ("agent:y", "agent")]):  # fmt: skip
        rows.append(answer("a", src, "agent", said, 10 + i))
    rows += [answer("b", "human", "human", "human", 20 + i) for i in range(2)]
    rows += [answer("b", "agent:y", "agent", "human", 30 + i) for i in range(2)]
    report = JudgementReport(rows)
    shares = {s.source: (s.judged_human, s.answers) for s in report.sources}
    assert shares == {"human": (5, 6), "agent:x": (1, 2), "agent:y": (2, 4)}
    by_judge = {j.judge: j for j in report.judges}
    assert by_judge["a"].accuracy == 0.75 and by_judge["b"].accuracy == 0.5
    # a: H = 3.5/5 = 0.7, F = 1.5/5 = 0.3 -> 2 z(0.7) = 1.048801; b: H = F = 2.5/3 -> 0
    assert by_judge["a"].d_prime == pytest.approx(1.048801, abs=1e-6)
    assert by_judge["b"].d_prime == pytest.approx(0.0, abs=1e-12)
    md = report.markdown()
    assert "| human | human | 0.833 | [0.436, 0.970] | 6 |" in md
    assert "| a | 8 | 0.750 | 1.049 | 3/4 | 1/4 |" in md

    # the same answers through a file, as evaluate reads them
    path = tmp_path / "answers.jsonl"
    study = {"kind": "study", "format": "invaders-judgements", "version": 1}
    path.write_text("\n".join(json.dumps(x) for x in [study, *rows]) + "\n")
    again = read_judgements([path])
    assert [(s.source, s.judged_human, s.answers) for s in again.sources] == [
        (s.source, s.judged_human, s.answers) for s in report.sources
    ]
    low, high = wilson_interval(5, 6)
    assert (low, high) == pytest.approx((0.4365, 0.9699), abs=1e-4)
    assert not math.isnan(again.judges[0].d_prime)

    # and through `invaders judgements`, which prints the report and writes it with --out
    r = run_cli("judgements", str(path), "--out", str(tmp_path / "report"))
    assert r.returncode == 0, r.stderr
    assert r.stdout == md and (tmp_path / "report" / "judgements.md").read_text() == md
    again = run_cli("judgements", str(path), "--out", str(tmp_path / "report"))
    assert again.returncode == 2 and "pass --overwrite" in again.stderr
    assert "Traceback" not in again.stderr


READS_ANSWERS = """
import contextlib, io, json, sys
from invaders.cli import main
with contextlib.redirect_stdout(io.StringIO()) as out:
    code = main(["judgements", sys.argv[1]])
heavy = [m for m in ("ale_py", "gymnasium", "pygame") if m in sys.modules]
print(json.dumps({"code": code, "report": out.getvalue(), "heavy": heavy}))
"""


def test_reading_an_answers_file_imports_no_emulator_and_no_pygame(tmp_path):
    """`invaders judgements` (collector.answers under analysis.judgements) reads and reports an
    answers file without the emulator or the window."""
    path = tmp_path / "answers.jsonl"
    study = {"kind": "study", "format": "invaders-judgements", "version": 1}
    rows = [answer("a", "human", "human", "human", 0), answer("a", "agent:x", "agent", "human", 1)]
    path.write_text("\n".join(json.dumps(x) for x in [study, *rows]) + "\n")
    r = subprocess.run([sys.executable, "-c", READS_ANSWERS, str(path)], capture_output=True,
                       text=True, timeout=120, cwd=ROOT)  # fmt: skip
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    assert got["code"] == 0 and "| agent:x | agent | 1.000 |" in got["report"], r.stderr
    assert got["heavy"] == [], got


def test_evaluate_adds_the_judgements_to_the_table(tmp_path, recording_path, agent_path):
    import csv

    rows = [answer("a", "scripted:shield_shoot", "human", "human", i) for i in range(3)]
    rows += [answer("a", "scripted:random", "agent", s, 10 + i) for i, s in enumerate(ANSWERS)]
    path = tmp_path / "answers.jsonl"
    study = {"kind": "study", "format": "invaders-judgements", "version": 1}
    path.write_text("\n".join(json.dumps(x) for x in [study, *rows]) + "\n")
    # and a real session's file: judge b says "human" to all 4 clips (2 of each side)
    session = tmp_path / "session.jsonl"
    steps = []
    for i in (1, 2, 3, 4):
        steps += [(at(i, "ready"), [key(pygame.K_RETURN)])]
        steps += [(at(i, "answer"), [key(pygame.K_h), key(pygame.K_1)])]
    steps.append((lambda s: s.state == "summary", [key(pygame.K_SPACE)]))
    judging(recording_path, agent_path, session, *steps, judge="b").run()
    out = tmp_path / "r"
    r = run_cli("evaluate", "--data", str(recording_path), "--compare", str(agent_path),
                "--judgements", str(path), str(session), "--bootstrap", "200",
                "--out", str(out))  # fmt: skip
    assert r.returncode == 0, r.stderr
    with open(out / "table.csv") as fh:
        table = list(csv.DictReader(fh))
    assert [t["name"] for t in table] == ["scripted:shield_shoot", "random"]
    assert (table[0]["judged_human"], table[0]["judgements"]) == ("1", "5")
    assert (table[1]["judged_human"], table[1]["judgements"]) == ("0.75", "4")
    assert float(table[1]["judged_human_low"]) == pytest.approx(wilson_interval(3, 4)[0], abs=1e-5)
    report = (out / "judgements.md").read_text()
    assert "| scripted:random | agent | 0.750 |" in report
    assert "| b | 4 | 0.500 | 0.000 | 2/2 | 2/2 |" in report  # always "human": d' = 0
    # every statistic has its interval, and the candidate its permutation p-values
    assert table[1]["reward_score_low"] and table[1]["length_mean_high"]
    assert 0 < float(table[1]["score_p"]) <= 1 and table[0]["score_p"] == ""


def test_frames_only_imported_episodes_are_not_clips(tmp_path, agent_path):
    """An AGC import whose second trajectory ALE does not reproduce keeps it frames-only; its
    altered screen has a colour in neither palette, so no clip comes from it (colours that are
    not ALE's would give it away)."""
    from tests.human_fixtures import write_agc

    root = tmp_path / "atari_v1"
    write_agc(root, {"1": 181, "2": 150}, tamper={"2": 50})
    out = tmp_path / "agc"
    r = run_cli("import", "agc", str(root), "--out", str(out))
    assert r.returncode == 0 and "1 frames-only" in r.stdout, r.stderr
    files = sorted(out.rglob("*.h5"))
    replayable = set()
    for f in files:
        with Recording(f) as rec:
            replayable |= {(str(f.resolve()), ep.index) for ep in rec if ep.replayable}
    assert len(replayable) == 1
    # the replayable episode (181 frames) holds 9 clips of 20 frames, the other one 7 more
    clips = draw_clips([str(out)], [str(agent_path)], clips=18, clip_frames=20, seed=0)
    human = [c for c in clips if c.truth == "human"]
    assert len(human) == 9 and all((c.file, c.episode) in replayable for c in human)
    with pytest.raises(InvadersError, match=r"hold 9 clips of 0\.333333 s"):
        draw_clips([str(out)], [str(agent_path)], clips=20, clip_frames=20, seed=0)


def test_frames_only_episodes_in_ale_colours_are_clips(tmp_path, agent_path):
    """A trajectory that ALE does not reproduce (here: a reward the emulator did not give) but
    whose screens all map to ALE's colours is as good a clip as a replayable one."""
    from tests.human_fixtures import write_agc

    root = tmp_path / "atari_v1"
    write_agc(root, {"1": 181, "2": 150})
    txt = root / "trajectories/spaceinvaders/2.txt"
    lines = txt.read_text().splitlines()
    frame, reward, *rest = lines[2 + 60].split(",")  # row 60 claims 5 points more
    lines[2 + 60] = ",".join([frame, f" {int(reward) + 5}", *rest])
    txt.write_text("\n".join(lines) + "\n")
    out = tmp_path / "agc"
    r = run_cli("import", "agc", str(root), "--out", str(out))
    assert r.returncode == 0 and "1 replayable, 1 frames-only" in r.stdout, r.stdout + r.stderr
    with Recording(out / "agc_spaceinvaders_2.h5") as rec:
        assert not rec[0].replayable and rec[0].attrs["palette_unknown_pixels"] == 0
    clips = draw_clips([str(out)], [str(agent_path)], clips=16, clip_frames=20, seed=0)
    human = {Path(c.file).name for c in clips if c.truth == "human"}
    assert human == {"agc_spaceinvaders_1.h5", "agc_spaceinvaders_2.h5"}


def test_the_end_screen_counts_a_stopped_clip_and_a_judge_resumes_without_typing(
    tmp_path, recording_path, agent_path
):
    """Esc while clip 3 plays: 2 judged, 1 stopped (never shown again), 3 to go. The next
    session offers that judge's id on the name screen, so Enter goes on at clip 4."""
    out = tmp_path / "study.jsonl"
    steps = []
    for clip in (1, 2):
        steps += [(at(clip, "ready"), [key(pygame.K_RETURN)])]
        steps += [(at(clip, "answer"), [key(pygame.K_h), key(pygame.K_1)])]
    steps += [(at(3, "ready"), [key(pygame.K_RETURN)]), (at(3, "playing"), [key(pygame.K_ESCAPE)])]
    steps.append((lambda s: s.state == "summary", [key(pygame.K_SPACE)]))
    first = judging(recording_path, agent_path, out, *steps, judge="k9", clips=6).run()
    assert first.lines()[1:4] == [
        "2 of 6 clips judged",
        "1 clip stopped before an answer (not shown again)",
        "3 clips to go: run again to go on",
    ]
    offered = []
    steps = [(lambda s: s.state == "name", lambda s: offered.append(s.name_entry.lines("Judge")))]
    steps.append((lambda s: s.state == "name", [key(pygame.K_RETURN)]))
    for clip in (4, 5, 6):
        steps += [(at(clip, "ready"), [key(pygame.K_RETURN)])]
        steps += [(at(clip, "answer"), [key(pygame.K_a), key(pygame.K_2)])]
    steps.append((lambda s: s.state == "summary", [key(pygame.K_SPACE)]))
    resumed = judging(recording_path, agent_path, out, *steps, clips=6)
    assert resumed.index == 0  # the id is not known until Enter takes the offered one
    last = resumed.run()
    assert offered[0][:2] == ["Judge: k9_", "Enter: go on where you stopped (or type your id)"]
    assert last.judge == "k9" and last.answered == 3
    assert last.lines()[1:4] == [
        "5 of 6 clips judged",
        "1 clip stopped before an answer (not shown again)",
        "No clips left to judge",
    ]
