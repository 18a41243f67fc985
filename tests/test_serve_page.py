"""The participant's page of `invaders serve` (issue 33), the server's side of it: a
participant's games hold across reloads and returns (counted from their files and journals,
live ones too), a bad id is refused before consent in a participant's words, the study's
completion code and URL are checked.
tests/test_serve_browser.py drives the page itself in Chromium."""

from __future__ import annotations

import asyncio

import pytest

from collector.env import EnvConfig
from collector.errors import InvadersError
from collector.recording import Recording
from collector.screens import KeyInput
from collector.web.page_sessions import WebGameSession
from collector.web.recordings import games_played
from collector.web.study import Study, study_from

from .test_serve import DEADLINE_S, Participant
from .test_serve_safety import files_and_journals, local_server

aiohttp = pytest.importorskip("aiohttp", reason="the server needs the extra 'web' (aiohttp)")

from collector.web import server as web  # noqa: E402 (after the skip: it imports aiohttp)

TWO_GAMES = Study(participant="link", games=2, env=EnvConfig(max_episode_frames=90))


async def budget(http, url: str, participant: str) -> tuple[int, dict]:
    async with http.get(url + "api/participant", params={"id": participant}) as r:
        return r.status, await r.json()


def leave_mid_game(at_frames: int = 20):
    """A script: Enter at the start, then the tab closes (a reload) mid-game."""

    async def script(p: Participant):
        if p.state == "start" and "start" not in p.states[:-1]:
            p.states.append("pressed")
            await p.press("Enter")
        if p.state == "playing" and p.frames >= at_frames:
            return False

    return script


def play_to_the_end():
    """A script: Enter at the start and at game over (for as long as games are left), any key
    on the last screen; what the last screens said is in ``p.screens``."""

    async def script(p: Participant):
        last = p.screens[-1] if p.screens else None
        if last is None or getattr(p, "answered", None) is last:
            return
        p.answered = last  # one press per screen
        if p.state in ("start", "game_over"):
            await p.press("Enter")
        elif p.state == "summary":
            await p.press("Space", " ")

    return script


def test_a_participants_games_hold_across_a_reload_and_a_return(tmp_path):
    """Two games a participant: a reload mid-game 1 (the next page asks at once, while that
    session is still being finalised) leaves one game to play, shown as game 2 of 2; once it
    is played, a return gets no game, and an id typed in the name screen is counted alike."""
    out = tmp_path / "sessions"
    with local_server(out, TWO_GAMES, fps=None) as local:

        async def main():
            async with aiohttp.ClientSession() as http:
                assert await budget(http, local.url, "R1") == (
                    200, {"participant": "R1", "games_played": 0, "games_left": 2}
                )  # fmt: skip
                first = Participant(local.url, participant="R1")
                await first.run(leave_mid_game(), http, DEADLINE_S)
                status, left = await budget(http, local.url, "R1")  # at once, as a reload
                second = Participant(local.url, participant="R1")
                await second.run(play_to_the_end(), http, DEADLINE_S)
                after = await budget(http, local.url, "R1")
                third = Participant(local.url, participant="R1")
                await third.run(play_to_the_end(), http, DEADLINE_S)
                return status, left, second, after, third

        status, left, second, after, third = asyncio.run(main())
    assert status == 200 and left["games_played"] == 1 and left["games_left"] == 1, left
    panels = ["\n".join(t for t, _, _ in s["panel"]) for s in second.screens]
    assert any("Game  2 of 2" in p for p in panels) and not any("Game  1 of" in p for p in panels)
    over = [s["overlay"] for s in second.screens if s["state"] == "game_over"]
    assert over and "Enter: finish" in over[-1][1]  # the study's last game: no next game
    assert second.end["outcome"] == "saved"
    assert after[1]["games_played"] == 2 and after[1]["games_left"] == 0, after
    # A return with no game left: a screen saying so, nothing recorded, no new file.
    assert third.states == ["summary"] and third.end["outcome"] == "nothing"
    assert third.screens[-1]["overlay"][0] == "ALL GAMES PLAYED"
    files, journals = files_and_journals(out)
    assert journals == [] and len(files) == 2, files
    lengths = []
    for path in files:
        with Recording(path) as rec:
            lengths.append([(ep.length, ep.complete) for ep in rec.episodes])
    assert sorted(len(x) for x in lengths) == [1, 1]
    assert sorted(x[0][1] for x in lengths) == [False, True]  # game 1 stopped, game 2 over
    assert games_played(out, "R1") == 2 and games_played(out, "nobody") == 0
    # An id typed in the name screen ("ask" studies) ends that session (nothing recorded): the
    # page goes on in a session under ?participant=, whose games are counted the same way.
    typed = WebGameSession(None, out_dir=out, episodes=2, fps=None, spin=False)
    typed.step([KeyInput("KeyR", True, "R"), KeyInput("Digit1", True, "1")])
    typed.step([KeyInput("Enter", True, "")])
    assert typed.player == "R1" and typed.state == "done" and typed.identified
    assert typed.writer is None
    named = WebGameSession(None, player="R1", out_dir=out, episodes=2, fps=None, spin=False)
    assert named.state == "summary" and named.budget_spent


def test_a_journal_counts_the_games_it_began(tmp_path):
    """A live (or crashed) session's games come from its journal's record headers, a game
    restarted with R once, a torn last record too; a journal damaged before them counts 0."""
    from collector.journal import BEGIN, DISCARD, END, JournalWriter, episodes_begun

    path = tmp_path / "J1" / "a.h5.journal"
    path.parent.mkdir()
    journal = JournalWriter(path, {"player": "J1"})
    for kind in (BEGIN, DISCARD, BEGIN, END, BEGIN):  # game 1 restarted, game 2 begun
        journal.put_json(kind, {"index": 0})
    journal.abandon()  # as a crash leaves it (a live one reads the same)
    assert episodes_begun(path) == 2
    with open(path, "ab") as fh:
        fh.write(bytes([BEGIN]) + (40).to_bytes(4, "little") + b"\0\0\0\0{")  # torn
    assert episodes_begun(path) == 3
    assert games_played(tmp_path, "J1") == 3
    path.write_bytes(b"not a journal")
    assert episodes_begun(path) == 0 and episodes_begun(tmp_path / "none") == 0


def test_a_bad_id_is_refused_before_consent_in_a_participants_words(tmp_path):
    with local_server(tmp_path / "out", TWO_GAMES) as local:

        async def main():
            async with aiohttp.ClientSession() as http:
                return [await budget(http, local.url, i) for i in ("../x", "", "a b", "x" * 41)]

        replies = asyncio.run(main())
    for status, body in replies:
        assert status == 400 and body == {"error": web.BAD_ID}
    assert "folder" not in web.BAD_ID and "link" in web.BAD_ID


@pytest.mark.parametrize(
    ("table", "problem"),
    [
        ({"url": "javascript:alert(1)"}, "completion.url must be an http:// or https://"),
        ({"url": "ftp://example.org/x"}, "completion.url must be an http:// or https://"),
        ({"url": "https://"}, "completion.url must be"),
        ({"url": "https://example.org/a b"}, "completion.url must be"),
        ({"url": "https://x.org/" + "a" * 2000}, "completion.url must be"),
        ({"url": 3}, "completion.url must be"),
        ({"code": "C 1"}, "completion.code must be text of at most 100 characters"),
        ({"code": "C" * 101}, "completion.code must be"),
        ({"code": ["C1"]}, "completion.code must be"),
        ({}, "the table [completion] needs a code, a url or both"),
        ({"code": "C1", "redirect": True}, "[completion] has keys this version does not know"),
    ],
)
def test_completion_fields_are_checked(tmp_path, table, problem):
    with pytest.raises(InvadersError, match=problem.replace("[", r"\[").replace("]", r"\]")):
        study_from({"completion": table}, tmp_path / "s.toml")


def test_a_completion_code_and_url_reach_the_page(tmp_path):
    url = "https://app.prolific.com/submissions/complete?cc=C1ABCDEF"
    study = study_from({"completion": {"code": "C1ABCDEF", "url": url}}, tmp_path / "s.toml")
    assert study.public()["completion"] == {"code": "C1ABCDEF", "url": url}
    assert Study().public()["completion"] == {"code": "", "url": ""}
