"""Past one host (issue 33, item 5): two ``invaders serve`` processes, each with its own --out,
behind Debian's nginx running docs/nginx-study.conf on loopback. A participant id reaches the
same server every time, ids spread over both, and a game played through nginx (its requests
carrying ?participant= as the page's do) is a verified file in that server's folder."""

from __future__ import annotations

import asyncio
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest

from .conftest import run_cli
from .test_serve import ROOT, Participant, play_one_game, serving, study_file, wait_for
from .test_serve_safety import verified

aiohttp = pytest.importorskip("aiohttp", reason="the server needs the extra 'web' (aiohttp)")

NGINX = shutil.which("nginx") or (
    "/usr/sbin/nginx" if os.access("/usr/sbin/nginx", os.X_OK) else None
)
pytestmark = pytest.mark.skipif(
    NGINX is None, reason="nginx is not installed (apt-get install nginx; .ci/run does)"
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def nginx_conf(folder: Path, port: int, upstreams: list[str]) -> Path:
    """docs/nginx-study.conf with the test's ports, inside a main file of its own (its pid, logs
    and temporary files in ``folder``); each response names the server that answered."""
    site = (ROOT / "docs" / "nginx-study.conf").read_text()
    site = site.replace("listen 127.0.0.1:8000;", f"listen 127.0.0.1:{port};")
    servers = "".join(f"    server {u};\n" for u in upstreams)
    site, n = re.subn(r"(    server 127\.0\.0\.1:800[12];\n)+", servers, site)
    assert n == 1
    named = "\n        add_header X-Study-Server $upstream_addr always;"
    site = site.replace(
        "proxy_pass http://invaders_study;", "proxy_pass http://invaders_study;" + named
    )
    (folder / "site.conf").write_text(site)
    temp = "".join(f"    {k}_temp_path {folder}/{k};\n" for k in
                   ("client_body", "proxy", "fastcgi", "uwsgi", "scgi"))  # fmt: skip
    main = folder / "nginx.conf"
    main.write_text(
        ("user root;\n" if os.geteuid() == 0 else "")
        + f"worker_processes 1;\ndaemon off;\npid {folder}/nginx.pid;\n"
        f"error_log {folder}/error.log;\nevents {{ worker_connections 256; }}\n"
        f"http {{\n    access_log off;\n{temp}    include {folder}/site.conf;\n}}\n"
    )
    return main


def test_two_servers_behind_nginx_one_participant_one_server(tmp_path):
    study = study_file(tmp_path, "[play]\ngames = 1\nmax_episode_frames = 120\n")
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    with (
        serving(tmp_path / "a", study, "--workers", "1") as a,
        serving(tmp_path / "b", study, "--workers", "1") as b,
    ):
        upstreams = [re.search(r"//(.+)/", s.url).group(1) for s in (a, b)]
        folders = dict(zip(upstreams, (tmp_path / "a" / "sessions", tmp_path / "b" / "sessions"),
                           strict=True))  # fmt: skip
        port = free_port()
        conf = nginx_conf(tmp_path, port, upstreams)
        proxy = subprocess.Popen(
            [NGINX, "-p", str(tmp_path), "-c", str(conf)],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True,
        )  # fmt: skip
        url = f"http://127.0.0.1:{port}/"
        try:

            async def servers_of(ids: list[str], times: int) -> dict[str, set[str]]:
                seen: dict[str, set[str]] = {i: set() for i in ids}
                async with aiohttp.ClientSession() as http:
                    for _ in range(times):
                        for i in ids:
                            async with http.get(url + f"api/study?participant={i}") as r:
                                assert r.status == 200
                                seen[i].add(r.headers["X-Study-Server"])
                return seen

            def answering() -> bool:
                try:
                    return bool(asyncio.run(servers_of(["P00"], 1)))
                except (aiohttp.ClientError, OSError):
                    assert proxy.poll() is None, proxy.stderr.read().decode()
                    return False

            wait_for(answering, "nginx to answer", 30)
            ids = [f"P{i:02d}" for i in range(40)]
            seen = asyncio.run(servers_of(ids, 3))
            assert all(len(s) == 1 for s in seen.values()), seen  # the same server every time
            assert {next(iter(s)) for s in seen.values()} == set(upstreams)  # both used

            # A game through nginx: the POST and the websocket reach the id's server.
            player = Participant(url, participant="P07")
            player.query = "?participant=P07"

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
        finally:
            os.killpg(proxy.pid, signal.SIGTERM)
            proxy.wait(timeout=30)
            proxy.stderr.close()
            wait_for(lambda: not group_alive(proxy.pid), "nginx's workers to go", 30)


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
