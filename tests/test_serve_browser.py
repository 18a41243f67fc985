"""The study page in a real headless Chromium (Debian's ``chromium``, driven by Playwright with it
as the executable): a participant agrees, types their id, plays a game with real key events, and
the recording verifies; a judge answers a clip. Pictures of the pages:

    INVADERS_SCREENSHOTS=docs pytest tests/test_serve_browser.py

writes web-consent.png, web-name.png, web-play.png, web-judge.png and web-answer.png there."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from collector.judge import read_answers
from collector.recording import Recording

from .conftest import run_cli
from .test_judge import agent_path  # noqa: F401 (the fixture)
from .test_serve import judging_study, serving, sessions, study_file

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
sync_api = pytest.importorskip("playwright.sync_api", reason="Playwright for Python is missing")
pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(CHROMIUM is None, reason="no chromium (apt-get install chromium)"),
]
WAIT_MS = 60_000


@pytest.fixture
def page():
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        try:
            # the page forbids eval (its CSP); Playwright's wait_for_function needs it
            yield browser.new_page(viewport={"width": 860, "height": 700}, bypass_csp=True)
        finally:
            browser.close()


def shot(page, tmp_path: Path, name: str) -> Path:
    path = tmp_path / name
    page.screenshot(path=str(path))
    if folder := os.environ.get("INVADERS_SCREENSHOTS"):
        shutil.copy(path, Path(folder) / name)
    return path


def in_state(page, state: str) -> None:
    page.wait_for_selector(f'body[data-state="{state}"]', timeout=WAIT_MS)


def game_pixels(page) -> int:
    """How many distinct colours the game canvas shows (a real frame has several)."""
    return page.evaluate(
        """() => {
          const c = document.getElementById("canvas");
          const d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
          const seen = new Set();
          for (let i = 0; i < d.length; i += 4) seen.add((d[i] << 16) | (d[i + 1] << 8) | d[i + 2]);
          return seen.size;
        }"""
    )


def test_a_participant_plays_in_the_browser_and_the_game_verifies(tmp_path, page):
    study = study_file(
        tmp_path,
        """
        title = "A browser study"
        instructions = "Play one short game."
        consent = "I agree that my key presses are recorded."
        [play]
        games = 1
        max_episode_frames = 400
        """,
    )
    with serving(tmp_path, study) as server:
        page.goto(server.url)
        page.wait_for_selector("#begin")
        assert page.inner_text("h1") == "A browser study" and page.is_disabled("#begin")
        shot(page, tmp_path, "web-consent.png")
        page.check("#agree")
        page.click("#begin")
        in_state(page, "name")
        page.keyboard.type("P ")  # a space is refused, and the screen says so
        page.wait_for_function("document.body.innerText.includes('No spaces')", timeout=WAIT_MS)
        assert "then press Enter" in page.inner_text("#overlay")  # both lines show
        page.keyboard.type("01")
        shot(page, tmp_path, "web-name.png")
        page.keyboard.press("Enter")
        in_state(page, "start")
        page.keyboard.press("Enter")
        in_state(page, "playing")
        page.keyboard.down("ArrowRight")
        page.keyboard.down("Space")
        page.wait_for_function(
            "document.getElementById('panel').innerText.includes('Game time  00:03')",
            timeout=WAIT_MS,
        )
        assert game_pixels(page) > 3 and page.is_hidden("#overlay")  # nothing over the game
        assert "Player  P01" in page.inner_text("#panel")
        shot(page, tmp_path, "web-play.png")
        page.keyboard.up("Space")
        page.keyboard.up("ArrowRight")
        in_state(page, "game_over")
        page.keyboard.press("Enter")
        in_state(page, "summary")
        page.keyboard.press("Space")
        page.wait_for_selector("#message:not([hidden])", timeout=WAIT_MS)
        assert page.inner_text("#message-title") == "Thank you"
    (path,) = sessions(tmp_path)
    assert path.parent.name == "P01"
    with Recording(path) as rec:
        ep = rec[0]
        assert rec.source == "human" and ep.complete and ep.length == 400
        assert ep.attrs["client"] == "browser" and "Chrome" in ep.attrs["user_agent"]
        assert ep.attrs["rtt_samples"] > 0 and ep.attrs["rtt_p95_ms"] < 1000
        assert {2, 4} & set(ep.actions.tolist())  # RIGHT or RIGHTFIRE: the held keys played
    r = run_cli("replay", str(path), "--verify")
    assert r.returncode == 0, r.stdout + r.stderr


def test_a_judge_answers_a_clip_in_the_browser(tmp_path, page, recording_path, agent_path):  # noqa: F811
    """A two-part study: a short game under the id typed in its name screen, then judging
    under the same id (not asked again)."""
    study = judging_study(tmp_path, recording_path, agent_path)
    text = study.read_text().replace("clip_seconds = 0.5", "clip_seconds = 2")
    study.write_text(text.replace("games = 0", "games = 1\nmax_episode_frames = 120"))
    with serving(tmp_path, study) as server:
        page.goto(server.url)
        page.click("#begin")
        in_state(page, "name")
        page.keyboard.type("J7")
        page.keyboard.press("Enter")
        in_state(page, "start")
        page.keyboard.press("Enter")
        in_state(page, "game_over")
        page.keyboard.press("Enter")
        in_state(page, "summary")
        page.keyboard.press("Space")
        page.click("#go-on")  # the page's screen between the parts
        in_state(page, "ready")
        assert "Judge  J7" in page.inner_text("#panel")
        assert "Clip 1 of 2" in page.inner_text("#overlay")
        page.keyboard.press("Enter")
        in_state(page, "playing")
        page.wait_for_function(
            "document.getElementById('panel').innerText.includes('Clip time left   1.')",
            timeout=WAIT_MS,
        )
        assert game_pixels(page) > 3
        shot(page, tmp_path, "web-judge.png")
        in_state(page, "answer")
        page.keyboard.press("KeyH")
        page.wait_for_function("document.body.innerText.includes('Your answer: Human')")
        shot(page, tmp_path, "web-answer.png")
        page.keyboard.press("Digit2")
        in_state(page, "ready")
        assert "Clip 2 of 2" in page.inner_text("#overlay")
        page.keyboard.press("Escape")
        in_state(page, "summary")
        summary = page.inner_text("#overlay")
        assert "1 of 2 clips judged" in summary and "1 clip to go" in summary
        page.keyboard.press("Space")
        page.wait_for_selector("#message:not([hidden])", timeout=WAIT_MS)
    answers = read_answers(tmp_path / "sessions/judgements.jsonl")
    (answer,) = answers.answers()
    assert answer["judge"] == "J7" and answer["answer"] == "human" and answer["confidence"] == 2
    (game,) = sessions(tmp_path)
    assert game.parent.name == "J7"
