"""The clips of a judging study (``invaders judge``, ``invaders serve``), drawn from the
recordings: :func:`draw_clips` (a function of the recordings and the seed alone, so every judge
of one answers file sees the same clips), each judge's order (:func:`judge_order`: shuffled by
the seed and the judge's id), and the answers file's study line (:func:`study_header`).

A *matched* study (issue 37, docs/takeover.md "Matched judging") draws its clips from starts
instead: :func:`draw_matched` pairs each continuation of ``invaders rollout --from-human`` with
the person's own clip from the same start, and :func:`matched_clips` gives each judge either
the person's or an agent's clip of each start (``unpaired``), or both (``paired``).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from collector.answers import FORMAT, FORMAT_VERSION, MATCHED_DESIGNS
from collector.env_config import FRAME_RATE as FPS
from collector.env_config import EnvConfig
from collector.errors import InvadersError
from collector.recording import Recording, find_recordings
from collector.text import plural


@dataclass(frozen=True)
class Clip:
    """One clip: ``frames`` frames of an episode from frame ``start`` (-1: the screen the
    episode begins from, a matched continuation's start screen)."""

    file: str  # absolute path of the recording
    episode: int
    start: int
    frames: int
    truth: str  # "human" or "agent": which list it was given in
    source: str  # the recording's source, e.g. "human" or "agent:a2c"
    # matched clips only (None otherwise): the start both sources' clips begin from, as the
    # person's recording (absolute path), episode and frame (frames played before it)
    start_file: str | None = None
    start_episode: int | None = None
    start_frame: int | None = None
    # the person's clip of a matched start: the sources of the agents that continue it (so a
    # report knows the starts each agent was judged against, whoever saw which clip)
    start_agents: tuple[str, ...] | None = None

    @property
    def key(self) -> tuple[str, int, int, int]:
        return (self.file, self.episode, self.start, self.frames)

    @property
    def matched_start(self) -> tuple[str, int, int] | None:
        """The start of a matched clip; None for a clip of a whole-game study."""
        if self.start_file is None:
            return None
        return (self.start_file, self.start_episode, self.start_frame)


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


#: How a matched study shows a start: ``unpaired``, each judge sees the person's clip OR an
#: agent's from it; ``paired``, each judge sees both (in a random order).
DESIGNS = MATCHED_DESIGNS


@dataclass(frozen=True)
class MatchedStart:
    """One start of a matched study: the person's own clip from it and every agent
    continuation's (one per continuations file that continues it), all of one length."""

    person: Clip
    agents: tuple[Clip, ...]


def _continuations(path: Path, names: dict[str, str]) -> tuple[int, EnvConfig, str, list]:
    """The continuation steps ``K`` of a file of ``invaders rollout --from-human`` and its
    episodes with their starts; any other file is refused in one sentence."""
    flag = names.get("matched", "--matched")
    with Recording(path) as rec:
        rec.check_rom()
        steps = rec.metadata.get("continuation_steps")
        episodes = [(ep.index, ep.start, ep.length) for ep in rec]
        if steps is None or not episodes or any(start is None for _, start, _ in episodes):
            raise InvadersError(
                f"{path} holds no continuations (episodes that name their start), so it cannot "
                f"be {flag}: give files written by 'invaders rollout --from-human'"
            )
        return int(steps), rec.env_config, rec.source, episodes


def draw_matched(
    matched: list[str], *, clips: int, design: str, seed: int, names: dict[str, str] = FLAG_NAMES
) -> tuple[int, list[MatchedStart]]:
    """The starts of a matched study and its clip length in frames: ``clips`` starts
    (``unpaired``: each judge sees one clip of each) or ``clips / 2`` (``paired``: both),
    drawn with ``seed`` from the starts the continuation files ``matched`` continue. Every
    clip opens on the start's screen and plays the ``K`` agent steps after it: the person's
    is cut from their recording (frame ``start_frame - 1`` on), an agent's is its
    continuation (from frame -1, the screen it begins from). A continuation the game ended
    before its ``K`` steps is left out. A file that holds no continuations, files of other
    ``K``, a source recording that is missing, changed (SHA-256) or of another game are refused
    in one sentence each. A function of the files and ``seed`` only."""
    from collector.replay import file_sha256, source_path

    flag = names.get("matched", "--matched")
    if design not in DESIGNS:
        raise InvadersError(
            f"{names.get('design', 'the design')} must be one of {', '.join(DESIGNS)}, not "
            f"{design!r:.40}"
        )
    if clips < 2 or clips % 2:
        raise InvadersError(f"{names['clips']} must be an even number of at least 2, not {clips}")
    paths = recording_files(matched)
    if not paths:
        raise InvadersError(f"{flag} names no recordings")
    digests: dict[Path, str] = {}
    sources: dict[Path, tuple[EnvConfig, str, list[int]]] = {}  # game, source, episode lengths
    steps_of: dict[int, Path] = {}
    by_start: dict[tuple[str, int, int], list[Clip]] = {}
    people: dict[tuple[str, int, int], Clip] = {}
    for path in paths:
        steps, config, source, episodes = _continuations(path, names)
        steps_of.setdefault(steps, path)
        if len(steps_of) > 1:
            (k1, a), (k2, b) = sorted(steps_of.items())[:2]
            raise InvadersError(
                f"{a} holds continuations of {k1} steps and {b} of {k2}: the clips of a "
                f"matched study play one length, so give {flag} files of one --steps"
            )
        clip_frames = steps * config.frame_skip + 1  # the start's screen, then K steps
        for index, start, length in episodes:
            where = f"{path} episode {index}"
            person_file = source_path(path, start).resolve()
            if not person_file.is_file():
                raise InvadersError(f"{where} continues {person_file}, which is missing")
            if person_file not in digests:
                digests[person_file] = file_sha256(person_file)
            if digests[person_file] != start.sha256:
                raise InvadersError(
                    f"{where} continues {person_file}, which has changed since it was played "
                    "(its SHA-256 differs)"
                )
            key = (str(person_file), start.episode, start.frame)
            if key not in people:
                if person_file not in sources:  # read once per file
                    with Recording(person_file) as src:
                        sources[person_file] = (src.env_config, src.source, list(src.lengths))
                src_config, human_source, lengths = sources[person_file]
                if src_config != config or start.episode >= len(lengths):
                    raise InvadersError(
                        f"{where} continues {person_file}, which holds no such episode of its game"
                    )
                if not 1 <= start.frame <= lengths[start.episode] - clip_frames + 1:
                    raise InvadersError(
                        f"{where} starts at frame {start.frame} of {person_file} episode "
                        f"{start.episode}, which does not hold {steps} agent steps after it"
                    )
                people[key] = Clip(
                    str(person_file), start.episode, start.frame - 1, clip_frames, "human",
                    human_source, *key,
                )  # fmt: skip
            if length < clip_frames - 1:  # the game ended before its K steps
                continue
            agent = Clip(str(path), index, -1, clip_frames, "agent", source, *key)
            by_start.setdefault(key, []).append(agent)
    wanted = clips if design == "unpaired" else clips // 2
    keys = sorted(by_start)
    if len(keys) < wanted:
        raise InvadersError(
            f"the {flag} files continue {plural(len(keys), 'start')} (with all their steps "
            f"played), fewer than the {wanted} a {design} study of {names['clips']} {clips} "
            "needs; ask for fewer clips"
        )
    rng = np.random.default_rng(seed)
    chosen = sorted(rng.choice(len(keys), size=wanted, replace=False).tolist())
    starts = []
    for i in chosen:
        agents = tuple(by_start[keys[i]])
        continued_by = tuple(sorted({c.source for c in agents}))
        starts.append(MatchedStart(replace(people[keys[i]], start_agents=continued_by), agents))
    return clip_frames, starts


def matched_clips(starts: list[MatchedStart], design: str, seed: int, judge: str) -> list[Clip]:
    """This judge's clips of a matched study (before :func:`judge_order` shuffles them).

    ``unpaired``: one clip of each start, the person's for exactly half of the starts (chosen
    by the seed and the judge's id) and an agent's for the others; where several agents
    continue a start, the one shown least to this judge so far (ties by the same stream), so
    the agents' shares are even too. ``paired``: the person's clip of every start and one
    agent's, chosen likewise."""
    rng = np.random.default_rng([seed, zlib.crc32(judge.encode()), 1])
    as_person = set(rng.permutation(len(starts))[: len(starts) // 2].tolist())
    if design == "paired":
        as_person = set()
    shown: dict[str, int] = {}
    out: list[Clip] = []
    for i, s in enumerate(starts):
        if design == "paired":
            out.append(s.person)
        if i in as_person:
            out.append(s.person)
            continue
        fewest = min(shown.get(c.file, 0) for c in s.agents)
        least = [c for c in s.agents if shown.get(c.file, 0) == fewest]
        agent = least[int(rng.integers(len(least)))]
        shown[agent.file] = fewest + 1
        out.append(agent)
    return out


def judge_order(clips: list[Clip], seed: int, judge: str) -> list[Clip]:
    """The study's clips in this judge's order: shuffled by the seed and the judge id."""
    rng = np.random.default_rng([seed, zlib.crc32(judge.encode())])
    return [clips[i] for i in rng.permutation(len(clips))]


def study_header(
    human, agent, clips: int, clip_frames: int, seed: int, matched=None, design: str = "unpaired"
) -> dict:
    """The answers file's first line: the study's settings and the recordings its clips are
    drawn from (each file and its episodes' lengths); a matched study's also names its
    continuation files (``matched``) and its ``design``."""

    def described(paths):
        out = []
        for f in recording_files(paths):
            with Recording(f) as rec:
                out.append({"file": str(f), "lengths": [int(x) for x in rec.lengths]})
        return out

    header = {
        "kind": "study",
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "seed": int(seed),
        "clips": int(clips),
        "clip_frames": int(clip_frames),
        "human": described(human),
        "agent": described(agent),
    }
    if matched:
        header.update(matched=described(matched), design=design)
    return header
