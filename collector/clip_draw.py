"""The clips of a judging study (``invaders judge``, ``invaders serve``), drawn from the
recordings: :func:`draw_clips` (a function of the recordings and the seed alone, so every judge
of one answers file sees the same clips), each judge's order (:func:`judge_order`: shuffled by
the seed and the judge's id), and the answers file's study line (:func:`study_header`).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from collector.answers import FORMAT, FORMAT_VERSION
from collector.env_config import FRAME_RATE as FPS
from collector.errors import InvadersError
from collector.recording import Recording, find_recordings


@dataclass(frozen=True)
class Clip:
    """One clip: ``frames`` frames of an episode from frame ``start``."""

    file: str  # absolute path of the recording
    episode: int
    start: int
    frames: int
    truth: str  # "human" or "agent": which list it was given in
    source: str  # the recording's source, e.g. "human" or "agent:a2c"

    @property
    def key(self) -> tuple[str, int, int, int]:
        return (self.file, self.episode, self.start, self.frames)


def _segments(paths: list[Path], truth: str, frames: int, rng) -> dict[str, list[Clip]]:
    """Non-overlapping clips of every episode at least ``frames`` long, by source: each
    episode is cut into whole clips from a random offset. Frames-only imported episodes are
    left out unless their screens were mapped to ALE's colours with no pixel left unknown
    (``palette_unknown_pixels`` 0, an AGC import): another emulator's palette would be a clue
    to their source."""
    by_source: dict[str, list[Clip]] = {}
    for path in paths:
        with Recording(path) as rec:
            rec.check_rom()
            for ep in rec:
                whole = ep.length // frames
                in_ale_colours = ep.replayable or ep.attrs.get("palette_unknown_pixels") == 0
                if whole == 0 or not in_ale_colours:
                    continue
                offset = int(rng.integers(0, ep.length - whole * frames + 1))
                starts = offset + frames * np.arange(whole)
                by_source.setdefault(rec.source, []).extend(
                    Clip(str(path), ep.index, int(s), frames, truth, rec.source) for s in starts
                )
    return by_source


def _take(by_source: dict[str, list[Clip]], n: int, rng) -> list[Clip]:
    """``n`` clips, spread evenly over the sources (round robin over shuffled pools)."""
    pools = []
    for source in sorted(by_source):
        pool = list(by_source[source])
        rng.shuffle(pool)
        pools.append(pool)
    out: list[Clip] = []
    while len(out) < n and any(pools):
        for pool in pools:
            if pool and len(out) < n:
                out.append(pool.pop())
    return out


def recording_files(paths: list[str]) -> list[Path]:
    files: list[Path] = []
    for p in paths:
        found, _journals = find_recordings(p)
        files.extend(found)
    return sorted({f.resolve() for f in files})


#: What draw_clips' sentences call the study's settings: the command line's flags (``invaders
#: serve`` passes its study file's keys, ``judging.clips`` and so on).
FLAG_NAMES = {"clips": "--clips", "clip_seconds": "--clip-seconds", "human": "--human",
              "agent": "--agent"}  # fmt: skip


def draw_clips(
    human: list[str], agent: list[str], *, clips: int, clip_frames: int, seed: int,
    names: dict[str, str] = FLAG_NAMES,
) -> list[Clip]:  # fmt: skip
    """The study's clips: ``clips / 2`` from the human recordings and as many from the agent
    recordings, from random points of random episodes, spread evenly over each side's
    sources. A function of the recordings and ``seed`` only. ``names``: what the sentences
    call the settings (:data:`FLAG_NAMES`)."""
    if clips < 2 or clips % 2:
        raise InvadersError(f"{names['clips']} must be an even number of at least 2, not {clips}")
    if clip_frames < 1:
        raise InvadersError(f"{names['clip_seconds']} must be more than 0")
    files = {"human": recording_files(human), "agent": recording_files(agent)}
    both = sorted(set(files["human"]) & set(files["agent"]))
    if both:
        raise InvadersError(f"{both[0]} is given both as {names['human']} and as {names['agent']}")
    rng = np.random.default_rng(seed)
    chosen = []
    for truth, paths in files.items():
        pools = _segments(paths, truth, clip_frames, rng)
        available = sum(len(p) for p in pools.values())
        if available < clips // 2:
            raise InvadersError(
                f"the {truth} recordings hold {available} clips of {clip_frames / FPS:g} s "
                f"(in replayable episodes at least that long); ask for fewer {names['clips']} (now "
                f"{clips}, half {truth}) or a shorter {names['clip_seconds']}"
            )
        chosen += _take(pools, clips // 2, rng)
    return chosen


def judge_order(clips: list[Clip], seed: int, judge: str) -> list[Clip]:
    """The study's clips in this judge's order: shuffled by the seed and the judge id."""
    rng = np.random.default_rng([seed, zlib.crc32(judge.encode())])
    return [clips[i] for i in rng.permutation(len(clips))]


def study_header(human, agent, clips: int, clip_frames: int, seed: int) -> dict:
    """The answers file's first line: the study's settings and the recordings its clips are
    drawn from (each file and its episodes' lengths)."""

    def described(paths):
        out = []
        for f in recording_files(paths):
            with Recording(f) as rec:
                out.append({"file": str(f), "lengths": [int(x) for x in rec.lengths]})
        return out

    return {
        "kind": "study",
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "seed": int(seed),
        "clips": int(clips),
        "clip_frames": int(clip_frames),
        "human": described(human),
        "agent": described(agent),
    }
