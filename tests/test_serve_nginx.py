"""Past one host (issue 33, item 5): two ``invaders serve`` processes, each with its own --out,
behind Debian's nginx running docs/nginx-study.conf on loopback. A participant id reaches the
same server every time, ids spread over both, and a game played through nginx (its requests
carrying ?participant= as the page's do) is a verified file in that server's folder; an id
typed in the page goes on on its own server too, one page of it at a time. (nginx's
configuration is made by benchmarks/bench_serve.py, whose --servers 2 --proxy nginx runs the
same.)"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest

from benchmarks.bench_serve import free_port, nginx_binary, nginx_config

from .conftest import run_cli
from .test_serve import Participant, play_one_game, serving, study_file, wait_for
from .test_serve_safety import verified

aiohttp = pytest.importorskip("aiohttp", reason="the server needs the extra 'web' (aiohttp)")

NGINX = nginx_binary()
pytestmark = pytest.mark.skipif(
    NGINX is None, reason="nginx is not installed (apt-get install nginx; .ci/run does)"
)


def group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


@contextlib.contextmanager
def behind_nginx(tmp_path: Path, study: Path, *flags: str):
    """Two ``invaders serve`` (folders a/sessions, b/sessions) behind nginx running
    docs/nginx-study.conf: yields (nginx's URL, {upstream address: its sessions folder}).
    nginx is stopped with its process group, and checked gone."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    with (
        serving(tmp_path / "a", study, "--workers", "1", *flags) as a,
        serving(tmp_path / "b", study, "--workers", "1", *flags) as b,
    ):
        upstreams = [re.search(r"//(.+)/", s.url).group(1) for s in (a, b)]
        folders = dict(zip(upstreams, (tmp_path / "a" / "sessions", tmp_path / "b" / "sessions"),
                           strict=True))  # fmt: skip
        port = free_port()
        # each response names the server that answered
        named = "\n        add_header X-Study-Server $upstream_addr always;"
        conf = nginx_config(tmp_path, port, upstreams, named)
        proxy = subprocess.Popen(
            [NGINX, "-p", str(tmp_path), "-c", str(conf)],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True,
        )  # fmt: skip
        url = f"http://127.0.0.1:{port}/"
        try:

            def answering() -> bool:
                try:
                    return bool(asyncio.run(servers_of(url, ["route=0"], 1)))
                except (aiohttp.ClientError, OSError):
                    assert proxy.poll() is None, proxy.stderr.read().decode()
                    return False

            wait_for(answering, "nginx to answer", 30)
            yield url, folders
        finally:
            os.killpg(proxy.pid, signal.SIGTERM)
            proxy.wait(timeout=30)
            proxy.stderr.close()
            wait_for(lambda: not group_alive(proxy.pid), "nginx's workers to go", 30)


async def servers_of(url: str, queries: list[str], times: int) -> dict[str, set[str]]:
    """The servers that answered ``api/study?QUERY``, for each query (``times`` each)."""
    seen: dict[str, set[str]] = {q: set() for q in queries}
    async with aiohttp.ClientSession() as http:
        for _ in range(times):
            for q in queries:
                async with http.get(url + f"api/study?{q}") as r:
                    assert r.status == 200
                    seen[q].add(r.headers["X-Study-Server"])
    return seen


def test_two_servers_behind_nginx_one_participant_one_server(tmp_path):
    """An id in the link reaches one server every time (ids spread over both), and its game
    there verifies; an id typed in the page ("ask") likewise, one page of it at a time."""
    study = study_file(tmp_path, "[play]\ngames = 1\nmax_episode_frames = 120\n")
    with behind_nginx(tmp_path, study, "--trusted-proxy", "127.0.0.1") as (url, folders):
        upstreams = list(folders)
        ids = [f"P{i:02d}" for i in range(40)]
        seen = asyncio.run(servers_of(url, [f"participant={i}" for i in ids], 3))
        seen = {q.split("=")[1]: s for q, s in seen.items()}
        assert all(len(s) == 1 for s in seen.values()), seen  # the same server every time
        assert {next(iter(s)) for s in seen.values()} == set(upstreams)  # both used

        # A game through nginx: the POST and the websocket reach the id's server.
        player = Participant(url, participant="P07")

        async def play():
            async with aiohttp.ClientSession() as http:
                return await player.run(play_one_game(), http)

        start = time.monotonic()
        asyncio.run(play())
        assert player.end["outcome"] == "saved", (player.end, time.monotonic() - start)
        (server,) = seen["P07"]
        (path,) = sorted(folders[server].rglob("*.h5"))
        assert path.parent.name == "P07"
        (other,) = set(upstreams) - {server}
        assert not list(folders[other].rglob("*.h5"))
        assert verified(path)  # as replay --verify
        # The servers' folders read as one study (the other has nothing yet).
        r = run_cli("inspect", *map(str, folders.values()), "--json")
        assert r.returncode == 0, r.stderr
        assert [e["player"] for e in json.loads(r.stdout)["episodes"]] == ["P07"]
        # An id typed in the page (no id in the link) plays on its own server alone too.
        typed_id_plays_on_its_own_server(url, folders)


def type_id(name: str):
    """A script: type ``name`` in the name screen, then Enter."""

    async def script(p: Participant):
        if p.state == "name" and not getattr(p, "typed", False):
            p.typed = True
            for c in name:
                await p.press(f"Key{c}" if c.isalpha() else f"Digit{c}", c)
            await p.press("Enter")

    return script


def typed_id_plays_on_its_own_server(url: str, folders: dict[str, Path]) -> None:
    """Two pages of an "ask" study whose ?route= keys reach different servers: each types the
    same id, which ends its first session ("identified", nothing recorded); each goes on under
    ?participant=ID, as the page does, so both reach the id's own server: the first plays,
    the second is refused while it does (and after it, has no game left)."""
    routes = asyncio.run(servers_of(url, [f"route=r{i}" for i in range(40)], 1))
    by_server = {next(iter(s)): q for q, s in routes.items()}
    assert len(by_server) == 2, routes  # a route to each server
    home = next(iter(asyncio.run(servers_of(url, ["participant=Q5"], 1))["participant=Q5"]))

    async def main():
        async with aiohttp.ClientSession() as http:
            namers = []
            for route in by_server.values():  # one page's first session on each server
                page = Participant(url, participant=None)
                page.query = "?" + route
                namers.append(await page.run(type_id("Q5"), http))
            first, second = Participant(url, "play", "Q5"), Participant(url, "play", "Q5")
            playing, refused = asyncio.Event(), {}

            async def script(p: Participant):
                if p.state == "start" and not getattr(p, "began", False):
                    p.began = True
                    await p.press("Enter")
                elif p.state == "playing" and p.frames >= 30 and not playing.is_set():
                    playing.set()
                    async with http.post(
                        url + "api/session?participant=Q5",
                        json={"part": "play", "participant": "Q5"},
                    ) as r:  # the second page's session, meanwhile
                        refused["while"] = (r.status, await r.json())
                    await p.press("Escape")
                elif p.state == "summary":
                    await p.press("Space", " ")

            await first.run(script, http)
            await second.run(script, http)  # after it: no game left
            return namers, first, refused, second

    from collector.web.server import ALREADY_PLAYING

    namers, first, refused, second = asyncio.run(main())
    for page in namers:
        assert page.end["outcome"] == "identified" and page.end["participant"] == "Q5", page.end
        assert page.frames == 0
    assert refused["while"] == (409, {"error": ALREADY_PLAYING})
    assert first.end["outcome"] == "saved"
    assert second.states == ["summary"] and second.end["outcome"] == "nothing"
    (path,) = sorted(folders[home].glob("Q5/*.h5"))
    assert verified(path)
    (other,) = set(folders) - {home}
    assert not (folders[other] / "Q5").exists()  # not a file, not a journal


def test_judgements_read_the_answers_of_several_servers_as_one_study(tmp_path):
    """Each server's --out holds its own judgements.jsonl: the folders (or the files) together
    are one study; a folder with no answers file is one sentence."""
    from analysis.judgements import read_judgements
    from collector.errors import InvadersError

    from .test_full_disk import _answers

    for server in ("a", "b"):
        (tmp_path / server).mkdir()
        _answers(tmp_path / server / "judgements.jsonl")
    both = read_judgements([tmp_path / "a", tmp_path / "b"])
    files = read_judgements(
        [tmp_path / "a" / "judgements.jsonl", tmp_path / "b" / "judgements.jsonl"]
    )
    assert len(both.answers) == len(files.answers) == 2
    (tmp_path / "c").mkdir()
    with pytest.raises(InvadersError, match=r"c holds no answers file \(judgements.jsonl\)$"):
        read_judgements([tmp_path / "c"])
