"""A SYNTHETIC cohort standing in for the thesis's participants (5.5.1: 39 episodes from 12
people) until real human data is imported. Not from the thesis.

Twelve scripted "participants" (``P01`` .. ``P12``), each a :class:`collector.scripted.Style`:
where on the track they play, how much they hide under shields, their firing rhythm, reaction
delay, how well they dodge alien shots, key holding, lapses, hesitation after a lost life and
random slips. Each participant's
episodes are recorded like a person's session: one file ``DIR/<player>/synthetic-<player>.h5``,
``player`` = the participant id, ``source = scripted:cohort`` (so ``--source scripted:cohort`` or
``--player P01`` select them, and ``--source human`` never does), with the root attributes
``synthetic = True`` and ``style`` (the Style as JSON).

``sessions`` K (``invaders cohort --sessions K``; NOT from the thesis, default 1 = the thesis's
39 episodes): each participant comes back for K sessions of its thesis count of episodes, so
K times as many episodes, for per-player measurements that need more than the thesis's 3-4
episodes a person. Session 1 is the file above, unchanged; session ``s`` >= 2 is
``DIR/<player>/synthetic-<player>-session<s>.h5`` (root attribute ``session = s``) and holds
the participant's next episodes with new game seeds (:func:`record_cohort`).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from collector.env import EnvConfig
from collector.errors import InvadersError
from collector.journal import journal_path
from collector.recording import Recording
from collector.schema import make_header
from collector.scripted import EpsilonNoise, ScriptedEpisode, Style, StyledPlayer, record_policy

COHORT_SOURCE = "scripted:cohort"


@dataclass(frozen=True)
class Participant:
    player: str
    episodes: int
    habit: str  # one line, for people reading the cohort
    style: Style


#: 12 participants, 39 episodes (three play 4, the others 3), as in thesis 5.5.1.
COHORT: tuple[Participant, ...] = (
    Participant(
        "P01",
        4,
        "cautious: hides under shields, fires steadily, holds keys",
        Style(
            shield_bias=0.85,
            dwell=80,
            fire_period=5,
            fire_regularity=0.3,
            hold=0.4,
            reaction=1,
            dodge=0.9,
            dodge_width=18,
        ),
    ),
    Participant(
        "P02",
        4,
        "sniper: stops to shoot, metronome rhythm, precise",
        Style(
            shield_bias=0.6,
            dwell=60,
            fire_period=6,
            fire_regularity=0.8,
            move_fire=0.1,
            deadband=1,
            dodge=0.8,
            dodge_width=16,
        ),
    ),
    Participant(
        "P03",
        4,
        "spray and pray: runs about firing on the move, some slips, dodges late",
        Style(
            shield_bias=0.3,
            dwell=12,
            fire_period=2,
            move_fire=0.8,
            epsilon=0.05,
            dodge=0.5,
            dodge_width=12,
        ),
    ),
    Participant(
        "P04",
        3,
        "stays on the left half, occasional lapses",
        Style(
            x_range=(35, 80),
            shield_bias=0.6,
            dwell=80,
            fire_period=4,
            lapse=0.01,
            dodge=0.8,
            dodge_width=16,
        ),
    ),
    Participant(
        "P05",
        3,
        "stays on the right half, holds keys",
        Style(
            x_range=(70, 117),
            shield_bias=0.7,
            dwell=70,
            fire_period=4,
            hold=0.5,
            dodge=0.85,
            dodge_width=16,
        ),
    ),
    Participant(
        "P06",
        3,
        "jittery novice: many slips, slow and imprecise steering, rarely dodges",
        Style(
            epsilon=0.12,
            reaction=3,
            fire_period=3,
            deadband=4,
            shield_bias=0.5,
            dwell=60,
            dodge=0.4,
            dodge_width=10,
        ),
    ),
    Participant(
        "P07",
        3,
        "slow reactions, overshoots, dodges early, waits after losing a life",
        Style(
            reaction=5,
            dwell=60,
            fire_period=5,
            respawn_wait=25,
            shield_bias=0.6,
            dodge=0.7,
            dodge_width=20,
        ),
    ),
    Participant(
        "P08",
        3,
        "distracted: long lapses, likes cover",
        Style(
            lapse=0.03,
            lapse_steps=20,
            fire_period=4,
            shield_bias=0.7,
            dwell=60,
            dodge=0.8,
            dodge_width=16,
        ),
    ),
    Participant(
        "P09",
        3,
        "centre camper: the middle shield, regular fire",
        Style(
            x_range=(60, 90),
            shield_bias=0.7,
            dwell=100,
            fire_period=4,
            fire_regularity=0.9,
            dodge=0.9,
            dodge_width=14,
        ),
    ),
    Participant(
        "P10",
        3,
        "sweeper: always moving across the screen, fires on the move",
        Style(
            shield_bias=0.2,
            dwell=8,
            fire_period=3,
            fire_regularity=0.6,
            move_fire=0.5,
            dodge=0.6,
            dodge_width=12,
        ),
    ),
    Participant(
        "P11",
        3,
        "key holder: long presses, a few slips",
        Style(
            hold=0.7,
            fire_period=4,
            epsilon=0.03,
            shield_bias=0.6,
            dwell=60,
            dodge=0.8,
            dodge_width=16,
        ),
    ),
    Participant(
        "P12",
        3,
        "hesitant: waits long after a lost life, fires rarely, likes cover",
        Style(
            respawn_wait=40,
            lapse=0.01,
            reaction=2,
            fire_period=7,
            shield_bias=0.7,
            dwell=70,
            dodge=0.9,
            dodge_width=18,
        ),
    ),
)
COHORT_EPISODES = sum(p.episodes for p in COHORT)
#: participant k's episode seeds are seed + 100 k + i: K sessions of at most 4 episodes stay
#: below the next participant's first
MAX_SESSIONS = 100 // max(p.episodes for p in COHORT)


def check_sessions(sessions: object) -> int:
    """``--sessions``: an int from 1 to :data:`MAX_SESSIONS`."""
    if type(sessions) is not int or not 1 <= sessions <= MAX_SESSIONS:
        raise InvadersError(
            f"--sessions must be a whole number from 1 to {MAX_SESSIONS} (beyond it a "
            f"participant's game seeds would reach the next one's), not {sessions!r}"
        )
    return sessions


def participant_path(out_dir: str | Path, participant: Participant, session: int = 1) -> Path:
    """The file of a participant's ``session`` (1: the thesis-sized cohort's one file)."""
    tail = "" if session == 1 else f"-session{session}"
    return Path(out_dir) / participant.player / f"synthetic-{participant.player}{tail}.h5"


def participant_header(
    participant: Participant, config: EnvConfig, seed: int, session: int = 1
) -> dict:
    header = make_header(config, COHORT_SOURCE, player=participant.player)
    header["synthetic"] = True
    header["style"] = participant.style.to_json()
    header["habit"] = participant.habit
    header["epsilon"] = float(participant.style.epsilon)
    header["base_seed"] = int(seed)
    if session > 1:  # session 1's header stays the thesis-sized cohort's
        header["session"] = int(session)
    return header


def _episode_seed(seed: int, index: int, session: int = 1) -> int:
    """The game seed of the first episode of participant ``index``'s ``session``: participant
    k's episode i (counted over its sessions) has game seed seed + 100 k + i."""
    return seed + 100 * index + (session - 1) * COHORT[index].episodes


def is_recorded(path: Path, participant: Participant, config: EnvConfig) -> bool:
    """Whether ``path`` already holds this participant's complete session (for ``resume``).

    Raises if it holds something else, so that resuming never writes over other data.
    """
    if not path.exists():
        return False
    with Recording(path) as rec:
        attrs = rec.metadata
        same = (
            rec.source == COHORT_SOURCE
            and rec.player == participant.player
            and attrs.get("style") == participant.style.to_json()
            and rec.env_config == config
        )
        if not same:
            raise InvadersError(
                f"{path} is not participant {participant.player}'s cohort session with this "
                "style and environment; move it away or pass --overwrite"
            )
        if len(rec) != participant.episodes or not all(ep.complete for ep in rec):
            raise InvadersError(
                f"{path} holds {len(rec)} of {participant.player}'s {participant.episodes} "
                "episodes; move it away or pass --overwrite"
            )
    return True


def record_cohort(
    out_dir: str | Path,
    *,
    seed: int = 0,
    config: EnvConfig | None = None,
    store_frames: bool = True,
    overwrite: bool = False,
    resume: bool = False,
    sessions: int = 1,
    on_participant: Callable[[Participant, Path, str], None] | None = None,
    on_episode: Callable[[ScriptedEpisode], None] | None = None,
) -> list[Path]:
    """Record the synthetic cohort: ``sessions`` session files per participant under
    ``out_dir`` (:func:`participant_path`), each of the participant's thesis count ``n`` of
    episodes.

    Participant ``k`` (0-based) plays its episode ``i`` (counted over its sessions: session
    ``s`` holds ``i = (s - 1) n .. s n - 1``) with game seed ``seed + 100 k + i`` and RNG
    ``default_rng([k, b, i - (s - 1) n])``, where ``b`` is the session's first game seed, so
    every episode can be reproduced alone and session 1 is the thesis-sized cohort's file
    whatever ``sessions`` is. With ``resume``, sessions already complete are kept
    (``on_participant`` is told ``"kept"``); ``overwrite`` rewrites them all. Returns the
    ``12 sessions`` file paths, participant by participant.
    """
    if overwrite and resume:
        raise InvadersError("--overwrite and --resume exclude each other")
    check_sessions(sessions)
    config = config or EnvConfig()
    planned = [
        (k, participant, session, participant_path(out_dir, participant, session))
        for k, participant in enumerate(COHORT)
        for session in range(1, sessions + 1)
    ]
    if not (overwrite or resume):  # refused before anything is recorded
        there = [path for *_, path in planned if path.exists() or journal_path(path).exists()]
        if there:
            raise InvadersError(
                f"{out_dir} already holds {len(there)} of the cohort's {len(planned)} sessions "
                "(from " + there[0].name + "); pass --resume to keep them and record the rest, "
                "or --overwrite to record them all again"
            )
    paths = []
    for k, participant, session, path in planned:
        paths.append(path)
        if resume and journal_path(path).exists():
            raise InvadersError(
                f"{journal_path(path)} is left from an interrupted run; remove it (it is "
                "synthetic and is recorded again) or run 'invaders recover' on it"
            )
        if resume and is_recorded(path, participant, config):
            if on_participant:
                on_participant(participant, path, "kept")
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        ep_seed = _episode_seed(seed, k, session)
        policy = EpsilonNoise(StyledPlayer(participant.style), participant.style.epsilon)
        record_policy(
            policy,
            str(path),
            participant_header(participant, config, ep_seed, session),
            episodes=participant.episodes,
            seed=ep_seed,
            rng_key=(k,),
            store_frames=store_frames,
            overwrite=overwrite,
            on_episode=on_episode,
        )
        if on_participant:
            on_participant(participant, path, "recorded")
    return paths


class CohortProgress:
    """The overall progress line of a cohort recording: episodes done of
    :data:`COHORT_EPISODES` times the sessions, time so far and an ETA from the rate of the
    episodes recorded in this run (a kept session's episodes count as done but took no time)."""

    def __init__(self, clock: Callable[[], float], sessions: int = 1):
        self._clock, self._t0 = clock, clock()
        self.done = self.recorded = 0
        self.total = COHORT_EPISODES * sessions

    def kept(self, participant: Participant) -> None:
        self.done += participant.episodes

    def episode(self) -> str:
        """Count one recorded episode; returns the line to print."""
        self.done += 1
        self.recorded += 1
        elapsed = self._clock() - self._t0
        left = self.total - self.done
        eta = f", ETA {elapsed / self.recorded * left:,.0f} s" if left else ""
        return f"[{self.done}/{self.total} episodes, {elapsed:,.0f} s{eta}]"


def describe_cohort(sessions: int = 1) -> str:
    """The cohort as text: one line per participant."""
    each = f" ({sessions} sessions each)" if sessions > 1 else ""
    lines = [
        f"SYNTHETIC cohort ({COHORT_SOURCE}): {len(COHORT)} participants, "
        f"{COHORT_EPISODES * sessions} episodes{each}"
    ]
    for p in COHORT:
        lines.append(f"  {p.player}  {p.episodes * sessions} episodes  {p.habit}")
    return "\n".join(lines)


def style_of(rec: Recording) -> Style | None:
    """The Style stored in a cohort recording, or ``None`` for other recordings."""
    raw = rec.metadata.get("style")
    if raw is None:
        return None
    values = json.loads(raw)
    values["x_range"] = tuple(values["x_range"])
    return Style(**values)
