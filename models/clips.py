"""Features of a clip of play, from the agent view and the actions (NOT from the thesis): what
the classifier two-sample test (:mod:`analysis.c2st`) and the player identifier
(:mod:`models.identify`) see of a clip. Recorded people, imported data and rollouts are treated
alike: only an episode's newest 84x84 frames and its actions are read.

:func:`clip_features` (:data:`FEATURE_NAMES`, 94 per clip): the clip's action histogram (6), its
action-pair histogram (36) and how often the action changes (1); the ship's track over the clip,
read from the ship's rows of the newest frames (share of steps with no ship, mean and spread of
x, mean speed, share of steps moving, a 6-bin histogram of x: 11); and the screen at the clip's
last step: the frame pooled to 6x6 (36) and the lit share of the aliens', shields' rows and the
leftmost and rightmost lit alien columns (4).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from collector.env_config import ACTION_NAMES
from collector.errors import InvadersError

N_ACTIONS = len(ACTION_NAMES)
#: Rows of the 84x84 agent view: the ship's, the aliens' (their whole descent) and the shields'.
SHIP_ROWS = slice(74, 78)
ALIEN_ROWS = slice(10, 62)
SHIELD_ROWS = slice(62, 70)
#: A pixel brighter than this is lit (the background is 0).
LIT = 40
POOL = 6
X_BINS = 6

FEATURE_NAMES: tuple[str, ...] = (
    *(f"action_{a}" for a in ACTION_NAMES),
    *(f"pair_{a}_{b}" for a in ACTION_NAMES for b in ACTION_NAMES),
    "action_changes",
    "ship_absent",
    "ship_x_mean",
    "ship_x_std",
    "ship_speed",
    "ship_moving",
    *(f"ship_x_bin{i}" for i in range(X_BINS)),
    *(f"screen_{r}_{c}" for r in range(POOL) for c in range(POOL)),
    "aliens_lit",
    "shields_lit",
    "aliens_left",
    "aliens_right",
)


class ClipSource(Protocol):
    """An episode at the agent's timescale, e.g. :class:`models.data.EpisodeSteps`."""

    newest: np.ndarray  # uint8 (T, 84, 84): the newest frame of each observation
    actions: np.ndarray  # int (T,)


def ship_x(newest: np.ndarray) -> np.ndarray:
    """The ship's x (column, 0-83) in each 84x84 frame ``(T, 84, 84)``: the median lit column of
    the ship's rows; nan where none is lit (the ship is hit, or between lives)."""
    lit = np.asarray(newest[:, SHIP_ROWS]).max(axis=1) > LIT  # (T, 84)
    count = lit.sum(axis=1)
    ranked = np.cumsum(lit, axis=1)
    # the median of the lit columns: the mean of the two middle ones (the same one if odd)
    lower = np.argmax(ranked >= ((count - 1) // 2 + 1)[:, None], axis=1)
    upper = np.argmax(ranked >= (count // 2 + 1)[:, None], axis=1)
    return np.where(count > 0, (lower + upper) / 2.0, np.nan)


#: the screen's features of a clip (its last step's frame): the 6x6 pool and the four lit shares
SCREEN_FEATURES = POOL * POOL + 4


def screen_features(newest_frame: np.ndarray) -> np.ndarray:
    """The screen part of a clip's features, from the newest 84x84 frame of its last step:
    the frame pooled to 6x6 (36), the lit share of the aliens' and the shields' rows and the
    leftmost and rightmost lit alien columns: float64 ``(40,)``."""
    frame = np.asarray(newest_frame, dtype=np.float64) / 255.0
    h, w = frame.shape
    pooled = frame[: h - h % POOL, : w - w % POOL]
    pooled = pooled.reshape(POOL, h // POOL, POOL, w // POOL).mean(axis=(1, 3))
    aliens = frame[ALIEN_ROWS] > LIT / 255.0
    alien_cols = np.flatnonzero(aliens.any(axis=0))
    screen = [
        aliens.mean(),
        (frame[SHIELD_ROWS] > LIT / 255.0).mean(),
        alien_cols.min() / w if len(alien_cols) else 0.5,
        alien_cols.max() / w if len(alien_cols) else 0.5,
    ]
    return np.concatenate([pooled.ravel(), screen])


@dataclass
class PlayedClips:
    """What :func:`clip_features` reads of an episode, taken step by step while it is played
    (:class:`ClipRecorder`), so that no frame is kept: the actions, the ship's x of every step
    (:func:`ship_x`) and the screen's features (:func:`screen_features`) at the last step of
    every clip of ``clip_steps`` steps (steps ``clip_steps - 1``, ``2 clip_steps - 1``, ...)
    and at the episode's last step. The features of its clips equal those of the episode's
    frames."""

    actions: np.ndarray  # int64 (T,)
    ship_x: np.ndarray  # float64 (T,), nan where no ship is seen
    screens: dict[int, np.ndarray]  # clip_steps -> float64 (T // clip_steps, 40)
    last_screen: np.ndarray  # float64 (40,): the last step's
    width: int = 84

    def screen(self, step: int) -> np.ndarray:
        """The screen's features at ``step``, a clip's last step."""
        if step == len(self.actions) - 1:
            return self.last_screen
        for n, screens in self.screens.items():
            if (step + 1) % n == 0 and (step + 1) // n <= len(screens):
                return screens[(step + 1) // n - 1]
        raise InvadersError(f"no clip features were taken at step {step} of this played episode")


class ClipRecorder:
    """Builds an episode's :class:`PlayedClips` one step at a time: :meth:`step` with the
    newest frame of the observation an action was chosen on and that action; :meth:`finish`
    after the episode's last step. ``clip_steps``: the clip lengths whose ends are kept."""

    def __init__(self, clip_steps: tuple[int, ...]):
        self.clip_steps = tuple(sorted(set(clip_steps)))
        self.actions: list[int] = []
        self.x: list[float] = []
        self.screens: dict[int, list[np.ndarray]] = {n: [] for n in self.clip_steps}
        self.newest: np.ndarray | None = None

    def step(self, newest_frame: np.ndarray, action: int) -> None:
        frame = np.asarray(newest_frame)
        self.x.append(float(ship_x(frame[None])[0]))
        self.actions.append(int(action))
        t = len(self.actions)
        for n in self.clip_steps:
            if t % n == 0:
                self.screens[n].append(screen_features(frame))
        self.newest, self.width = frame, frame.shape[-1]

    def finish(self) -> PlayedClips:
        if self.newest is None:
            raise InvadersError("an episode of no steps has no clips")
        screens = {
            n: np.array(v, dtype=np.float64).reshape(len(v), SCREEN_FEATURES)
            for n, v in self.screens.items()
        }
        return PlayedClips(
            np.array(self.actions, dtype=np.int64),
            np.array(self.x, dtype=np.float64),
            screens,
            screen_features(self.newest),
            self.width,
        )


def clip_features(episode: ClipSource, ends: np.ndarray, clip_steps: int) -> np.ndarray:
    """:data:`FEATURE_NAMES` for the clips of ``episode`` that end at steps ``ends`` (each
    ``>= clip_steps - 1``): float64 ``(len(ends), 94)``."""
    actions = np.asarray(episode.actions, dtype=np.int64)
    ends = np.asarray(ends, dtype=np.int64)
    starts = ends - clip_steps + 1
    if len(ends) and (starts.min() < 0 or ends.max() >= len(actions)):
        raise InvadersError("a clip runs past its episode")
    if actions.size and (actions.min() < 0 or actions.max() >= N_ACTIONS):
        raise InvadersError(f"an episode has actions outside 0-{N_ACTIONS - 1}")
    played = isinstance(episode, PlayedClips)
    if played:  # taken while the episode was played (analysis.rollout): no frames kept
        x_all, width = episode.ship_x, episode.width
    else:
        first = int(starts.min()) if len(ends) else 0
        last = int(ends.max()) + 1 if len(ends) else 0
        x_all = np.full(len(actions), np.nan)
        x_all[first:last] = ship_x(np.asarray(episode.newest[first:last]))
        width = episode.newest.shape[-1]
    rows = []
    for s, e in zip(starts, ends, strict=True):
        a = actions[s : e + 1]
        single = np.bincount(a, minlength=N_ACTIONS) / len(a)
        pairs = np.bincount(a[:-1] * N_ACTIONS + a[1:], minlength=N_ACTIONS**2) / (len(a) - 1)
        changes = float(np.mean(a[1:] != a[:-1]))
        x = x_all[s : e + 1]
        seen = x[~np.isnan(x)] / width
        if len(seen):
            dx = np.abs(np.diff(seen))
            track = [
                1 - len(seen) / len(x),
                seen.mean(),
                seen.std(),
                dx.mean() if len(dx) else 0.0,
                float(np.mean(dx > 0)) if len(dx) else 0.0,
                *(np.histogram(seen, X_BINS, (0.0, 1.0))[0] / len(seen)),
            ]
        else:
            track = [1.0, 0.5, 0.0, 0.0, 0.0, *np.zeros(X_BINS)]
        screen = episode.screen(int(e)) if played else screen_features(episode.newest[e])
        rows.append(np.concatenate([single, pairs, [changes], track, screen]))
    return np.array(rows, dtype=np.float64).reshape(len(ends), len(FEATURE_NAMES))
