"""The study file of ``invaders serve`` (TOML): what participants read, agree to, play and judge.

Every value is type- and range-checked here, and an unknown key is an error, so a typo in a
study is one sentence at start-up and never a surprise in front of a participant. Paths in the
``[judging]`` table are relative to the study file (they are the researcher's, never a
participant's). See docs/study-example.toml.
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from collector.env_config import EnvConfig, check_recordable
from collector.errors import InvadersError
from collector.inputs import read_regular_file
from collector.settings import Settings, option

PARTICIPANT_MODES = ("ask", "link")
MAX_TEXT = 20_000  # characters of instructions or consent (they are sent to every page)
MAX_CODE = 100  # characters of a completion code
MAX_URL = 2000  # characters of a completion URL


@dataclass(frozen=True)
class Judging(Settings):
    """The optional judging part: the blind human-or-agent test of ``invaders judge``."""

    human: tuple[str, ...] = option((), "human recordings", flag=False)
    agent: tuple[str, ...] = option((), "agent recordings", flag=False)
    # a matched study (docs/takeover.md "Matched judging"): continuations instead of both
    matched: tuple[str, ...] = option((), "continuations of rollout --from-human", flag=False)
    design: str = option("unpaired", "a matched study's: unpaired or paired", flag=False)
    clips: int = option(20, "clips, half human", minimum=2, maximum=10_000, flag=False)
    clip_seconds: float = option(
        15.0, "seconds of game per clip", minimum=0.1, maximum=600, flag=False
    )
    seed: int = option(0, "draws the clips", minimum=0, maximum=2**63 - 1, flag=False)


@dataclass(frozen=True)
class Play(Settings):
    """The ``[play]`` table's own settings (its environment's are :class:`EnvConfig`'s)."""

    games: int | Literal["unlimited"] = option(
        3, "games per participant (0: no play part)", minimum=0, maximum=1000, flag=False
    )
    store_frames: bool = option(True, "store the screens", flag=False)


@dataclass(frozen=True)
class Completion:
    """What the last screen gives a participant who reached the end, as crowd-work sites
    expect: a code to paste back, and/or a link back to the site (Prolific's
    ``https://app.prolific.com/submissions/complete?cc=CODE``)."""

    code: str = ""
    url: str = ""


@dataclass(frozen=True)
class Study:
    """A study: the page's texts, how the participant id is given, the games, the judging."""

    title: str = "Space Invaders"
    instructions: str = (
        "You will play Space Invaders in this page. Every game is recorded: the keys you "
        "press and the game's screens, under the id you give, with your browser's name and "
        "how long messages take between your browser and the study server."
    )
    consent: str = ""  # empty: no consent step
    participant: str = "ask"  # "ask": typed on the page; "link": from ?participant=ID
    games: int | None = 3  # games per participant (None: until Esc; 0: no play part)
    store_frames: bool = True
    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    judging: Judging | None = None
    completion: Completion = dataclasses.field(default_factory=Completion)

    @property
    def parts(self) -> list[str]:
        """The parts a participant goes through, in order."""
        return (["play"] if self.games != 0 else []) + (["judge"] if self.judging else [])

    def public(self) -> dict[str, Any]:
        """What the page is told (no paths, nothing of the judging's sources)."""
        return {
            "title": self.title,
            "instructions": self.instructions,
            "consent": self.consent,
            "participant": self.participant,
            "games": self.games,
            "parts": self.parts,
            "clips": self.judging.clips if self.judging else 0,
            "completion": {"code": self.completion.code, "url": self.completion.url},
        }


_TOP = {"title", "instructions", "consent", "participant", "play", "judging", "completion"}
#: the ``[play]`` keys of the environment: key -> EnvConfig field (their ranges are its own)
_PLAY_ENV = {
    "sticky": "repeat_action_probability",
    "decision_interval": "decision_interval",
    "max_episode_frames": "max_episode_frames",
}
_PLAY = {"games", "store_frames", *_PLAY_ENV}
_JUDGING = {"human", "agent", "clips", "clip_seconds", "seed", "matched", "design"}
_COMPLETION = {"code", "url"}
#: The largest study file read (its three texts at 20,000 characters are at most 240 KB): a
#: larger one is refused from its size, before it is read.
MAX_STUDY_BYTES = 1 << 20
#: The deepest nesting of arrays and inline tables a study file may have (it needs 2; the TOML
#: parser recurses once a level, so thousands of levels would exhaust its stack).
MAX_NESTING = 16


def load_study(path: str | Path) -> Study:
    """Read and check a study file; any problem is one :class:`InvadersError` sentence that
    names the file and, for a value, its key as ``table.key`` (``judging.clips``)."""
    path = Path(path)
    if not path.is_file():
        raise InvadersError(f"{path} is not a file" if path.exists() else f"{path}: no such file")
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise InvadersError(f"cannot read {path}: {exc.strerror}") from None
    if size > MAX_STUDY_BYTES:
        raise InvadersError(
            f"study file {path} holds {size:,} bytes, more than a study file can "
            f"({MAX_STUDY_BYTES:,}); it was not read"
        )
    raw = read_regular_file(path, MAX_STUDY_BYTES)  # a regular file, still within the bound
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise InvadersError(f"{path} is not a TOML study file (it is not UTF-8 text)") from None
    if nesting_depth(text) > MAX_NESTING:
        raise InvadersError(
            f"study file {path} nests arrays or inline tables more than {MAX_NESTING} deep, "
            "deeper than any study"
        )
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InvadersError(f"{path} is not a valid TOML study file ({exc})") from None
    except RecursionError:  # a nesting the count above missed; never a traceback
        raise InvadersError(f"study file {path} nests too deep to be read") from None
    return study_from(data, path)


#: What can end a string (or start an escape in it), by its opening quote.
_STRING_STOP = {
    '"': re.compile(r'["\\\n]'),
    "'": re.compile(r"['\n]"),
    '"""': re.compile(r'["\\]'),
    "'''": re.compile(r"'"),
}


def nesting_depth(text: str) -> int:
    """The deepest nesting of ``[`` and ``{`` in TOML ``text``, strings and comments left out
    (a table header ``[play]`` counts 1). Stops counting once past :data:`MAX_NESTING`."""
    depth = deepest = i = 0
    n = len(text)
    while i < n:
        c = text[i]
        if c in "\"'":
            quote = c * 3 if text.startswith(c * 3, i) else c
            stop = _STRING_STOP[quote]
            i += len(quote)
            while (found := stop.search(text, i)) is not None:
                i = found.start()
                if text[i] == "\\":
                    i += 2  # an escaped character, a quote too
                elif text[i] == "\n" and len(quote) == 1:
                    break  # an unclosed one-line string: the parser says so
                elif text.startswith(quote, i):
                    i += len(quote)
                    break
                else:
                    i += 1
            else:
                return deepest  # an unclosed string: the parser says so
        elif c == "#":
            end = text.find("\n", i)
            i = n if end < 0 else end
        else:
            if c in "[{":
                depth += 1
                deepest = max(deepest, depth)
                if deepest > MAX_NESTING:
                    return deepest
            elif c in "]}":
                depth = max(depth - 1, 0)
            i += 1
    return deepest


def study_from(data: dict[str, Any], path: Path) -> Study:
    where = f"study file {path}"
    _known(data, _TOP, where, "the study file")
    texts = {k: _text(data, k, where) for k in ("title", "instructions", "consent") if k in data}
    participant = data.get("participant", "ask")
    if participant not in PARTICIPANT_MODES:
        raise InvadersError(f"{where}: participant must be 'ask' or 'link', not {participant!r}")
    play = _table(data, "play", where)
    _known(play, _PLAY, where, "its table [play]")
    own = Play.from_table({k: v for k, v in play.items() if k not in _PLAY_ENV}, where, "play.")
    games = None if own.games == "unlimited" else own.games
    store_frames = own.store_frames
    env_keys = {k: v for k, v in play.items() if k in _PLAY_ENV}
    env = EnvConfig.from_table(env_keys, where, "play.", keys=_PLAY_ENV, only=_PLAY_ENV.values())
    # at start-up, not when the first game begins
    check_recordable(env, f"{where}, play.decision_interval")
    judging = None
    if "judging" in data:
        table = _table(data, "judging", where)
        _known(table, _JUDGING, where, "its table [judging]")
        judging = _judging(table, path, where)
        if judging.clips % 2:
            raise InvadersError(
                f"{where}: judging.clips must be an even number (half human, half agent), "
                f"not {judging.clips}"
            )
        both = sorted(set(judging.human) & set(judging.agent))
        if both:
            raise InvadersError(f"{where}: judging.human and judging.agent both name {both[0]}")
    study = Study(**texts, participant=participant, games=games, store_frames=store_frames,
                  env=env, judging=judging, completion=_completion(data, where))  # fmt: skip
    if not study.parts:
        raise InvadersError(f"{where}: the study has neither games to play nor clips to judge")
    return study


def _judging(table: dict, path: Path, where: str) -> Judging:
    """The ``[judging]`` table: ``human`` and ``agent`` recordings, or a matched study's
    ``matched`` continuations and its ``design`` (``unpaired`` or ``paired``)."""
    if "matched" not in table:
        if "design" in table:
            raise InvadersError(
                f"{where}: judging.design is a matched study's: give judging.matched"
            )
        paths = {k: _paths(table, k, path) for k in ("human", "agent")}
    else:
        for key in ("human", "agent", "clip_seconds"):
            if key in table:
                raise InvadersError(
                    f"{where}: judging.{key} does not go with judging.matched (the person's clips "
                    "come from the recordings the continuations start in, and each clip is "
                    "their K steps)"
                )
        paths = {"matched": _paths(table, "matched", path)}
        design = table.get("design", "unpaired")
        if design not in ("unpaired", "paired"):
            raise InvadersError(
                f"{where}: judging.design must be 'unpaired' or 'paired', not {design!r:.40}"
            )
    return Judging.from_table({**table, **paths}, where, "judging.")


def _completion(data: dict, where: str) -> Completion:
    """The ``[completion]`` table: a code (printable, no spaces) and/or an http(s) URL."""
    table = _table(data, "completion", where)
    _known(table, _COMPLETION, where, "its table [completion]")
    code, url = table.get("code", ""), table.get("url", "")
    if not isinstance(code, str) or len(code) > MAX_CODE or not _one_word(code):
        raise InvadersError(
            f"{where}: completion.code must be text of at most {MAX_CODE} characters without spaces"
        )
    if not isinstance(url, str) or (url and not _web_address(url)):
        raise InvadersError(
            f"{where}: completion.url must be an http:// or https:// address of at most "
            f"{MAX_URL} characters without spaces, not {url!r:.80}"
        )
    if "completion" in data and not (code or url):
        raise InvadersError(f"{where}: the table [completion] needs a code, a url or both")
    return Completion(code, url)


def _one_word(text: str) -> bool:
    return text.isprintable() and not any(c.isspace() for c in text)


def _web_address(url: str) -> bool:
    """An http(s) address with a host, printable, without spaces (never javascript: or data:,
    which the final screen's link would run)."""
    if len(url) > MAX_URL or not _one_word(url):
        return False
    try:
        parts = urllib.parse.urlsplit(url)
        return parts.scheme in ("http", "https") and bool(parts.hostname)
    except ValueError:
        return False


def _known(data: dict, allowed: set[str], where: str, what: str) -> None:
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise InvadersError(
            f"{where}: {what} has keys this version does not know: {', '.join(unknown)} "
            f"(known: {', '.join(sorted(allowed))})"
        )


def _table(data: dict, key: str, where: str) -> dict:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise InvadersError(f"{where}: {key} must be a table ([{key}])")
    return value


def _text(data: dict, key: str, where: str) -> str:
    value = data[key]
    if not isinstance(value, str) or len(value) > MAX_TEXT:
        raise InvadersError(f"{where}: {key} must be text of at most {MAX_TEXT:,} characters")
    return value.strip()


def _paths(data: dict, key: str, study_path: Path) -> tuple[str, ...]:
    value = data.get(key)
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise InvadersError(
            f"study file {study_path}: judging.{key} must be a recording or folder, or a list "
            "of them"
        )
    base = study_path.resolve().parent
    return tuple(str((base / v).resolve()) for v in value)
