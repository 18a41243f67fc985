"""Small wording helpers shared by the command-line messages, and the rule for player names."""

from __future__ import annotations

import re

from collector.errors import InvadersError

#: A player name (a participant id, a policy's or an agent's name): it names a folder, a file
#: stem and a row of every table, so it is one short token of safe characters.
PLAYER_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,39}")
PLAYER_NAME_RULE = (
    "1-40 letters, digits, '_', '.' or '-' (it names a folder), starting with a letter or digit"
)


def plural(count: int, word: str, many: str | None = None) -> str:
    """``1 file``, ``2 files``, ``1,200 steps`` (``many`` for irregular plurals)."""
    return f"{count:,} {word if count == 1 else many or word + 's'}"


def is_player_name(name: object) -> bool:
    """Whether ``name`` is a player name exactly as stored (no surrounding spaces)."""
    return isinstance(name, str) and PLAYER_NAME.fullmatch(name) is not None


def check_player_name(name: str) -> str:
    """``name`` without surrounding spaces, if that is a player name; else one sentence."""
    name = name.strip()
    if not is_player_name(name):
        raise InvadersError(f"player name {name[:80]!r} must be {PLAYER_NAME_RULE}")
    return name
