"""Recordings (format version 1; docs/recording-format.md documents every field): the public facade.

The parts live in three modules; import from here:

* :mod:`collector.writer` - :class:`RecordingWriter` and its per-frame :class:`FrameRecord`,
  :func:`finalise` (journal -> ``.h5``) and :func:`write_recording`, the one writer of files.
* :mod:`collector.reader` - :class:`Recording`, :class:`Episode`, file discovery, the
  ``inspect`` row, and the agent-step view of frame-level data.
* :mod:`collector.recovery` - :func:`recover` (``invaders recover``).
"""

from collector.reader import (
    EPISODES,
    AgentSteps,
    Episode,
    FrameArray,
    Recording,
    agent_step_rewards,
    episode_name,
    find_recordings,
    inspect_row,
)
from collector.recovery import recover
from collector.writer import (
    EpisodeData,
    FrameRecord,
    RecordingWriter,
    finalise,
    write_atomically,
    write_recording,
)

__all__ = [
    "EPISODES",
    "AgentSteps",
    "Episode",
    "EpisodeData",
    "FrameArray",
    "FrameRecord",
    "Recording",
    "RecordingWriter",
    "agent_step_rewards",
    "episode_name",
    "finalise",
    "find_recordings",
    "inspect_row",
    "recover",
    "write_atomically",
    "write_recording",
]
