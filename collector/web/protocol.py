"""The websocket protocol of ``invaders serve``: what a page may send (each message checked
against its schema before anything reads it), the frame kinds the server sends, and the limits
on both (docs/online-studies.md)."""

from __future__ import annotations

import json
from typing import Any

from collector.screens import KEY_BITS

#: Key codes the page may send (``KeyboardEvent.code``): the game's, the screens', and what a
#: name may be typed with (a character that cannot be in a name is refused by the name screen).
ALLOWED_CODES = frozenset(
    [*KEY_BITS, "Enter", "NumpadEnter", "Escape", "Backspace"]
    + [f"Key{c}" for c in "ABCDEFGHIJKLMNOPQRSTUVWXYZ"]
    + [f"Digit{d}" for d in "0123456789"]
    + [f"Numpad{d}" for d in "0123456789"]
    + ["Minus", "Period", "Comma", "Slash", "Semicolon", "Quote", "Equal", "Backquote"]
    + ["BracketLeft", "BracketRight", "Backslash"]
)
MAX_MESSAGE_BYTES = 256  # a client message is one small JSON object (256 bytes pass, 257 not)
#: A close frame holds 125 bytes: the 2-byte code and at most this much reason (UTF-8).
MAX_CLOSE_REASON_BYTES = 123
USER_AGENT_CHARS = 300
FRAME_BLANK, FRAME_INDEXED, FRAME_RGB = 0, 1, 2


class ProtocolError(Exception):
    """A client message that breaks the protocol: its connection is closed with this reason."""


def check_message(raw: str) -> dict[str, Any]:
    """A client text message, checked against its schema (:class:`ProtocolError` if not)."""
    if len(raw.encode()) > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"a message of more than {MAX_MESSAGE_BYTES} bytes")
    try:
        msg = json.loads(raw)
    except ValueError:
        raise ProtocolError("a message that is not JSON") from None
    if not isinstance(msg, dict) or not isinstance(msg.get("t"), str):
        raise ProtocolError("a message that is not a JSON object with a type 't'")
    kind = msg["t"]
    if kind == "key":
        if set(msg) != {"t", "code", "down", "char"}:
            raise ProtocolError("a key message without exactly code, down and char")
        code, down, char = msg["code"], msg["down"], msg["char"]
        if not isinstance(code, str) or code not in ALLOWED_CODES:
            raise ProtocolError(f"a key code that is not one of the page's: {str(code)[:30]!r}")
        if not isinstance(down, bool):
            raise ProtocolError("a key message whose 'down' is not true or false")
        if not isinstance(char, str) or len(char) > 1 or (char and not char.isprintable()):
            raise ProtocolError("a key message whose 'char' is not one printable character")
        return msg
    if kind == "pong":
        if set(msg) != {"t", "id"} or type(msg["id"]) is not int:
            raise ProtocolError("a pong message without exactly an integer id")
        return msg
    raise ProtocolError(f"a message of unknown type {kind[:20]!r}")


def close_reason(text: str) -> bytes:
    """``text`` as a close frame's reason: at most MAX_CLOSE_REASON_BYTES of UTF-8, cut at a
    character's boundary (a cut character would make the browser fail the whole close)."""
    return text.encode()[:MAX_CLOSE_REASON_BYTES].decode("utf-8", "ignore").encode()


def clean_user_agent(text: str) -> str:
    """The browser's user agent as stored: printable ASCII, at most USER_AGENT_CHARS."""
    return "".join(c for c in text if " " <= c <= "~")[:USER_AGENT_CHARS]
