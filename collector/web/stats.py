"""What a study server counts (``invaders serve --stats-file``, read by the load benchmark) and
the last line it prints: how many sessions were saved, and how many were not."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from collector.text import plural


@dataclass
class ServerStats:
    """What the load benchmark reads (``--stats-file``): every played frame's lateness when it
    left for its client, and when its session thread handed it over (after stepping and
    encoding it), and frame counts."""

    #: Whether each frame's timings are kept (the three lists below, ~100 bytes a frame: 0.6 GB
    #: an hour at 32 participants): only for ``--stats-file``, so that memory stays flat.
    timings: bool = True
    lateness_s: list[float] = field(default_factory=list)
    handoff_s: list[float] = field(default_factory=list)
    sent_at: list[float] = field(default_factory=list)  # when each left (time.monotonic's clock)
    frames_recorded: int = 0
    frames_sent: int = 0
    frames_dropped: int = 0
    bytes_sent: int = 0
    sessions: int = 0
    saved: int = 0  # sessions whose file (or answers) were saved
    not_saved: int = 0  # sessions that failed to save (a play session's journal is kept)
    nothing: int = 0  # sessions that recorded nothing (no game begun, no answer given)
    # How the workers' games started (collector/start_states.py), told by each at its exit:
    starts_restored: int = 0  # from a start state made off the worker's loop
    starts_on_loop: int = 0  # reset on the loop (the ROM loaded there: no state had come)
    states_refused: int = 0  # start states that failed their checks
    emulators_reused: int = 0  # taken from a worker's spares (made idle, or given back)
    emulators_made_in_play: int = 0  # made for a game while others played
    emulators_made_idle: int = 0  # made while the worker had no game

    def as_json(self) -> dict[str, Any]:
        return {
            "lateness_ms": [round(x * 1000, 3) for x in self.lateness_s],
            "handoff_ms": [round(x * 1000, 3) for x in self.handoff_s],
            "sent_at": [round(x, 4) for x in self.sent_at],
            "frames_recorded": self.frames_recorded,
            "frames_sent": self.frames_sent,
            "frames_dropped": self.frames_dropped,
            "bytes_sent": self.bytes_sent,
            "sessions": self.sessions,
            "saved": self.saved,
            "not_saved": self.not_saved,
            "nothing": self.nothing,
            "starts_restored": self.starts_restored,
            "starts_on_loop": self.starts_on_loop,
            "states_refused": self.states_refused,
            "emulators_reused": self.emulators_reused,
            "emulators_made_in_play": self.emulators_made_in_play,
            "emulators_made_idle": self.emulators_made_idle,
        }

    def exit_line(self) -> str:
        """The server's last line: how many sessions were saved, and how many were not."""
        if not self.not_saved:
            return f"the study server stopped; every session is saved ({self.saved} saved)"
        return (
            f"the study server stopped; {self.saved} saved, {plural(self.not_saved, 'session')} "
            "NOT saved (the lines above name each one's journal; 'invaders recover FILE' "
            "finishes it)"
        )
