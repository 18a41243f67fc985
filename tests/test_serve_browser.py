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

from collector.answers import read_answers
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
        # The typed id ended the first session; the page went on under ?participant= (so a
        # reload keeps it, and a proxy routes the game to the id's server).
        assert page.url.endswith("/?participant=P01"), page.url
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


# -- the participant's page (issue 33) --------------------------------------------------------
@pytest.fixture
def chromium():
    """A Chromium to open pages of any window size in (``chromium.new_page(viewport=...)``)."""
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        try:
            yield browser
        finally:
            browser.close()


def small_page(chromium, width: int = 1366, height: int = 640):
    page = chromium.new_page(viewport={"width": width, "height": height}, bypass_csp=True)
    failed: list[str] = []  # every request the server refused (a favicon 404, say)
    page.on("response", lambda r: failed.append(f"{r.status} {r.url}") if r.status >= 400 else 0)
    return page, failed


def inside_the_window(page, *selectors: str) -> dict[str, dict]:
    """The bounding boxes of ``selectors`` and of the panel's last line (read at one instant:
    the panel is rebuilt as its texts change), each checked to lie inside the window."""
    size = page.viewport_size
    boxes = page.evaluate(
        """(selectors) => {
          const box = (e) => { const r = e.getBoundingClientRect();
                               return {x: r.x, y: r.y, width: r.width, height: r.height}; };
          const out = {};
          for (const s of selectors) out[s] = box(document.querySelector(s));
          out["last panel line"] = box(document.querySelector("#panel-lines").lastElementChild);
          return out;
        }""",
        list(selectors),
    )
    for name, box in boxes.items():
        assert box["width"] > 0 and box["height"] > 0, (name, box)
        assert box["x"] >= 0 and box["y"] >= 0, (name, box)
        assert box["x"] + box["width"] <= size["width"], (name, box, size)
        assert box["y"] + box["height"] <= size["height"], (name, box, size)
    return boxes


def overlay_text(page) -> str:
    return page.inner_text("#overlay")


COMPLETION_URL = "https://app.prolific.com/submissions/complete?cc=C7Q2XK"


def test_a_reload_mid_game_resumes_then_judging_then_one_completion_screen_at_1366x640(
    tmp_path,
    chromium,
    recording_path,
    agent_path,  # noqa: F811
):
    """One participant, in a 1366x640 window, of a study of two games, two clips and a
    completion code and URL: game 1 is left by a reload (the page asks first); the page comes
    back with "game 2 of 2" (no third game); the end of the games leads to the judging part
    through one screen; Esc in judging is a pause that Enter goes on from; the last screen is
    the one thank-you, with the code and the link. Nothing is cut off, and no request fails."""
    study = judging_study(tmp_path, recording_path, agent_path, participant="link")
    text = study.read_text().replace("games = 0", "games = 2\nmax_episode_frames = 150")
    study.write_text(
        'consent = "I agree."\n'
        + text
        + f'\n[completion]\ncode = "C7Q2XK"\nurl = "{COMPLETION_URL}"\n'
    )
    page, failed = small_page(chromium)
    dialogs: list[str] = []

    def leave(dialog):
        dialogs.append(dialog.type)
        dialog.accept()

    page.on("dialog", leave)
    with serving(tmp_path, study) as server:
        hint = server.process.stdout.readline()
        assert f"{server.url}?participant=ID" in hint, hint  # the link to give
        page.goto(server.url + "?participant=B1")
        page.check("#agree")
        page.click("#begin")
        in_state(page, "start")
        page.keyboard.press("Enter")
        in_state(page, "playing")
        page.reload()  # mid-game: the page asks first; the participant leaves anyway
        page.wait_for_selector("#resume:not([hidden])", timeout=WAIT_MS)
        assert dialogs == ["beforeunload"]
        assert "played 1 of your 2 games" in page.inner_text("#resume")
        shot(page, tmp_path, "web-welcome-back.png")
        page.check("#agree")
        page.click("#begin")
        in_state(page, "start")
        assert "Game  2 of 2" in page.inner_text("#panel")
        page.keyboard.press("Enter")
        in_state(page, "playing")
        page.wait_for_function("document.getElementById('panel').innerText.includes('00:01')")
        boxes = inside_the_window(page, "#screen", "#panel", "#hint", "#canvas")
        screen = boxes["#screen"]
        assert abs(screen["width"] / screen["height"] - 480 / 630) < 0.01  # the aspect kept
        assert screen["height"] < 630 and page.is_visible("#hint")
        shot(page, tmp_path, "web-small-window.png")
        in_state(page, "game_over")
        assert "Enter: finish" in overlay_text(page)  # the study's last game
        page.keyboard.press("Enter")
        in_state(page, "summary")
        summary = overlay_text(page)
        assert "go on to judging clips" in summary and "close" not in summary
        page.keyboard.press("Space")
        page.wait_for_selector('body[data-screen="between"]', timeout=WAIT_MS)
        assert "2 short clips" in page.inner_text("#between")
        shot(page, tmp_path, "web-next-part.png")
        page.click("#go-on")
        in_state(page, "ready")
        assert page.is_hidden("#hint")  # keys matter only in a game
        page.keyboard.press("Escape")
        in_state(page, "summary")
        paused = overlay_text(page)
        assert "JUDGING PAUSED" in paused and "Enter: go on judging" in paused
        assert "run again" not in paused and "saved" not in paused  # nothing judged yet
        page.keyboard.press("Enter")
        in_state(page, "ready")
        assert "Clip 1 of 2" in overlay_text(page)
        page.keyboard.press("Enter")
        in_state(page, "answer")
        page.keyboard.press("KeyA")
        page.keyboard.press("Digit3")
        in_state(page, "ready")
        page.keyboard.press("Escape")
        in_state(page, "summary")
        page.keyboard.press("Space")
        in_state(page, "finished")
        assert page.inner_text("#message-title") == "Thank you"
        assert page.inner_text("#completion-code") == "C7Q2XK"
        assert page.get_attribute("#completion-link", "href") == COMPLETION_URL
        assert "Everything you did is saved" in page.inner_text("#message-text")
        shot(page, tmp_path, "web-done.png")
    assert failed == [], failed  # no favicon 404, nothing else refused
    games = sessions(tmp_path)
    assert len(games) == 2 and {g.parent.name for g in games} == {"B1"}
    lengths = []
    for path in games:
        with Recording(path) as rec:
            lengths += [(ep.length, ep.complete) for ep in rec.episodes]
    assert sorted(c for _, c in lengths) == [False, True] and len(lengths) == 2, lengths
    (answer,) = read_answers(tmp_path / "sessions/judgements.jsonl").answers()
    assert answer["judge"] == "B1" and answer["answer"] == "agent"


@pytest.mark.slow  # a server started and stopped per case: ~14 s each on the shared machine
@pytest.mark.parametrize("how", ["SIGTERM", "SIGKILL", "SIGSTOP"])
def test_the_page_says_the_server_went_within_2_s(tmp_path, chromium, how):
    """Mid-game the server stops (SIGTERM: it saves the game and says so), its front dies
    (SIGKILL: the worker that has the game's socket saves the game and says so, then closes
    it) or falls silent (SIGSTOP: no close, and only the pings stop: the worker's frames go
    on): within 2 s the page says so, and the game is no longer shown; a silent server that
    comes back (SIGCONT) gets the game shown again."""
    import signal
    import time

    study = study_file(
        tmp_path,
        """
        participant = "link"
        [play]
        games = 1
        max_episode_frames = 20000
        """,
    )
    page, _ = small_page(chromium, 860, 700)
    with serving(tmp_path, study) as server:
        page.goto(server.url + "?participant=S1")
        page.click("#begin")
        in_state(page, "start")
        page.keyboard.press("Enter")
        in_state(page, "playing")
        page.wait_for_function("document.getElementById('panel').innerText.includes('00:01')")
        went = time.monotonic()
        os.kill(server.process.pid, getattr(signal, how))
        title = "Connection lost" if how == "SIGSTOP" else "The study has stopped"
        try:
            page.wait_for_function(
                f"document.getElementById('message-title').textContent === {title!r}",
                timeout=WAIT_MS,
            )
            told_s = time.monotonic() - went
            assert page.is_hidden("#game")
            if how == "SIGSTOP":
                shot(page, tmp_path, "web-connection-lost.png")
        finally:
            if how == "SIGSTOP":
                os.kill(server.process.pid, signal.SIGCONT)
        if how == "SIGSTOP":  # the server is back: so is the game
            page.wait_for_selector("#game:not([hidden])", timeout=WAIT_MS)
            in_state(page, "playing")
        if how != "SIGSTOP":
            page.wait_for_function(
                "document.getElementById('message-text').textContent.includes('is saved')",
                timeout=WAIT_MS,
            )
            if how == "SIGTERM":
                shot(page, tmp_path, "web-stopped.png")
        if how != "SIGSTOP":
            server.process.wait(timeout=60)
    print(f"{how}: the page said so {told_s:.2f} s after the signal")  # (pytest -s shows it)
    assert told_s < 2.0, told_s
