"""The object-state observation: the game's objects read from the 128-byte RAM (issue 32).

Per agent step a fixed-length float32 vector of :data:`NUM_FEATURES` numbers, each in [0, 1]
(positions in screen pixels divided by the screen's width or height, flags 0 or 1, fractions),
and a history of the last :data:`HISTORY` steps: the observation is float32
:data:`OBSERVATION_SHAPE` ``(HISTORY, NUM_FEATURES)``, oldest step first, with zero rows before
the episode's first step, exactly as ``FrameStackObservation(padding_type="zero")`` pads the
pixel view. docs/objects.md gives each feature's RAM address, scaling and how it was checked
against the screen.

Which RAM: the observation before agent step ``j`` reads the RAM after emulator frame
``j * frame_skip - 1`` (the reset RAM for ``j = 0``): the frame the pixel view's newest frame
ends on. (The emulator draws a frame from the RAM of the frame before, so the screen shows the
RAM one frame older; the tests account for that.)

The kind ``objects-action`` (:data:`OBJECT_KINDS`) adds to each step's vector the one-hot of
the agent action taken at the step before (all zeros at an episode's first step):
:data:`ACTION_OBSERVATION_SHAPE` ``(HISTORY, NUM_FEATURES + 6)``, from a recording's actions
shifted by one agent step (:func:`with_previous_action`) or the action a live env last stepped.
The kind ``objects-action-danger`` adds to that the :func:`danger_map`: which 8-pixel bins
beside the cannon hold an alien shot coming down (:data:`DANGER_OBSERVATION_SHAPE`).

Numpy only: no emulator, no torch. Recordings (:func:`episode_object_observations`) and the live
envs (``collector.env.make_agent_env(config, observation="objects")``) both call
:func:`object_features` and :func:`stack_history`, so the two cannot differ.
"""

from __future__ import annotations

import numpy as np

from collector.env_config import ACTION_NAMES, RAM_SIZE
from collector.errors import InvadersError

#: Steps of history in an observation: the pixel view's 4-frame stack spans the same time, so
#: objects and pixels agents see equally far back (velocities of shots and the ship, the grid's
#: direction) and differ only in what they see.
HISTORY = 4

SCREEN_WIDTH, SCREEN_HEIGHT = 160, 210

# RAM addresses (indices into the 128 bytes, i.e. address - 0x80). docs/objects.md says how each
# was checked against the screen and where OCAtari's Space Invaders extraction agrees.
RAM_GRID_Y = 16  # the alien grid's height: its top row's top edge is at screen row 31 + 2 * value
RAM_ALIENS_LEFT = 17  # aliens alive (0-36): the popcount of the six row bytes
RAM_ALIEN_ROWS = (23, 22, 21, 20, 19, 18)  # row bytes, top row first; bit c = column c from left
RAM_GRID_X = 26  # the grid's left edge: column 0's left pixel is at screen column value - 1
RAM_SHIP_X = 28  # the ship's left pixel is at screen column value - 1
RAM_SAUCER_X = 30  # the saucer's left pixel is at screen column value - 1; 180: no saucer
RAM_SHIELDS = 43  # 3 shields x 9 bytes: byte b is screen rows 157 + 2b, 158 + 2b; bit 7 leftmost
RAM_VISIBLE = 24  # bit 6: the shields are drawn (the game hides them once the aliens come low)
SHIELDS_SHOWN = 0x40
RAM_LIVES = 73  # lives (ALE's lives() reads the same byte)
RAM_PHASE_TIMER = 74  # counts down one a frame; set to 128 when the ship is hit, 64 as a ship comes
#: (height byte, x byte) of the two alien shots and the player's shot; a height of 246 is no shot.
RAM_SHOTS = ((81, 83), (82, 84), (85, 87))
NO_SAUCER = 180
NO_SHOT = 246
#: A shot whose height byte is above this is below the playfield (falling off the screen).
SHOT_LOWEST = 95
SHIELDS, SHIELD_BYTES = 3, 9
ROWS = COLS = 6

FEATURE_NAMES: tuple[str, ...] = (
    "ship_x",
    *(f"alien_{r}_{c}" for r in range(ROWS) for c in range(COLS)),
    "grid_x",
    "grid_y",
    "aliens_left",
    *(f"{shot}_{what}" for shot in ("shot1", "shot2", "player_shot") for what in ("on", "x", "y")),
    *(f"shield_{i}_intact" for i in range(SHIELDS)),
    "lives",
    "saucer_on",
    "saucer_x",
    "phase_timer",
)
NUM_FEATURES = len(FEATURE_NAMES)
OBSERVATION_SHAPE = (HISTORY, NUM_FEATURES)
#: index of each feature in the vector
INDEX = {name: i for i, name in enumerate(FEATURE_NAMES)}

#: The object-state observation kinds (``--observation``; docs/objects.md): ``objects`` (the 56
#: features above) and ``objects-action`` (the same plus a one-hot of the agent action taken at
#: the step before: the key a person holds, issue 32; an all-zero block at an episode's first
#: step, where no action came before).
OBJECT_KINDS = ("objects", "objects-action", "objects-action-danger")
#: numbers of the previous-action block of ``objects-action``: one per action
ACTION_FEATURES = len(ACTION_NAMES)
#: ``objects-action``'s per-step vector: the 56 object features, then the previous action's
#: one-hot (``prev_NOOP`` .. ``prev_LEFTFIRE``)
ACTION_FEATURE_NAMES = (*FEATURE_NAMES, *(f"prev_{name}" for name in ACTION_NAMES))
ACTION_OBSERVATION_SHAPE = (HISTORY, len(ACTION_FEATURE_NAMES))

#: ``objects-action-danger`` (issue 32, round 6; docs/objects.md, "With the danger map"): the
#: ``objects-action`` vector, then where the alien shots coming down are relative to the cannon:
#: one number per bin of :data:`DANGER_BIN_PX` pixels of a shot's column minus the cannon's,
#: from ``-DANGER_REACH`` to ``+DANGER_REACH``, 1 where an alien shot in the screen's lower half
#: (height byte :data:`DANGER_TOP` .. :data:`SHOT_LOWEST`) is in that bin, else 0. The same
#: offsets are in ``ship_x`` and ``shotN_x`` already, but as the difference of two numbers in
#: [0, 1] a shot a cannon's width away is 0.05 apart, and the BC did not learn to step away
#: within the preset's budget before it overfitted (benchmarks/RESULTS.md, "Dodging").
DANGER_BIN_PX = 8  # about the cannon's width (7 pixels)
#: 4 bins a side: shots fall straight down, so one farther away hits only a cannon that walks
#: under it
DANGER_REACH = 32
DANGER_BINS = 2 * DANGER_REACH // DANGER_BIN_PX
#: a shot's height byte from which it is in the screen's lower half (its top at row 93 or below;
#: the cohort's dodge rule, collector.scripted.SHOT_THREAT_Y, starts there too)
DANGER_TOP = 45
#: the cannon's column: its leftmost pixel (``RAM_SHIP_X`` - 1) plus 3, as collector.scripted
CANNON_OFFSET = 2
DANGER_FEATURE_NAMES = tuple(
    f"danger_{lo:+d}_{lo + DANGER_BIN_PX:+d}"
    for lo in range(-DANGER_REACH, DANGER_REACH, DANGER_BIN_PX)
)
DANGER_OBSERVATION_SHAPE = (HISTORY, len(ACTION_FEATURE_NAMES) + DANGER_BINS)
#: ``objects-action-danger``'s per-step vector's names: 56 + 6 + 8
DANGER_KIND_FEATURE_NAMES = (*ACTION_FEATURE_NAMES, *DANGER_FEATURE_NAMES)


def is_objects(observation: str) -> bool:
    """Whether the observation kind ``observation`` is object state read from RAM (one of
    :data:`OBJECT_KINDS`), not pixels."""
    return observation in OBJECT_KINDS


def with_action(observation: str) -> bool:
    """Whether the observation kind ``observation`` carries the previous action."""
    return observation in ("objects-action", "objects-action-danger")


def with_danger(observation: str) -> bool:
    """Whether the observation kind ``observation`` carries the danger map."""
    return observation == "objects-action-danger"


def kind_shape(observation: str) -> tuple[int, int]:
    """One observation's shape of an object kind: ``(HISTORY, 56)``, ``(HISTORY, 62)`` or
    ``(HISTORY, 70)``."""
    if not is_objects(observation):
        raise InvadersError(f"{observation!r} is not an object observation kind")
    if with_danger(observation):
        return DANGER_OBSERVATION_SHAPE
    return ACTION_OBSERVATION_SHAPE if with_action(observation) else OBSERVATION_SHAPE


def kind_of_features(features: int) -> str:
    """The object kind whose per-step vector has ``features`` numbers (56 or 62)."""
    for kind in OBJECT_KINDS:
        if kind_shape(kind)[-1] == features:
            return kind
    raise InvadersError(f"no object observation has {features} numbers per step")


def _bits(byte: np.ndarray) -> np.ndarray:
    """``(..., 8)`` bits of each byte, bit 0 first."""
    return (byte[..., None] >> np.arange(8, dtype=np.uint8)) & 1


def object_features(ram: np.ndarray) -> np.ndarray:
    """The object vector of each RAM: uint8 ``(..., 128)`` -> float32 ``(..., NUM_FEATURES)``."""
    ram = np.asarray(ram)
    if ram.dtype != np.uint8 or ram.ndim < 1 or ram.shape[-1] != RAM_SIZE:
        raise InvadersError(
            f"the RAM has shape {ram.shape} {ram.dtype}, not (..., {RAM_SIZE}) uint8"
        )
    r = ram.astype(np.float32)
    out = np.empty((*ram.shape[:-1], NUM_FEATURES), dtype=np.float32)
    out[..., INDEX["ship_x"]] = (r[..., RAM_SHIP_X] - 1) / SCREEN_WIDTH
    rows = ram[..., list(RAM_ALIEN_ROWS)]  # (..., 6), top row first
    alive = _bits(rows)[..., :COLS]  # (..., 6, 6): [row, column]
    first = INDEX["alien_0_0"]
    out[..., first : first + ROWS * COLS] = alive.reshape(*ram.shape[:-1], ROWS * COLS)
    out[..., INDEX["grid_x"]] = (r[..., RAM_GRID_X] - 1) / SCREEN_WIDTH
    out[..., INDEX["grid_y"]] = (31 + 2 * r[..., RAM_GRID_Y]) / SCREEN_HEIGHT
    out[..., INDEX["aliens_left"]] = r[..., RAM_ALIENS_LEFT] / (ROWS * COLS)
    for name, (ya, xa) in zip(("shot1", "shot2", "player_shot"), RAM_SHOTS, strict=True):
        on = ram[..., ya] <= SHOT_LOWEST
        out[..., INDEX[f"{name}_on"]] = on
        out[..., INDEX[f"{name}_x"]] = np.where(on, (r[..., xa] - 2) / SCREEN_WIDTH, 0.0)
        out[..., INDEX[f"{name}_y"]] = np.where(on, (2 * r[..., ya] + 3) / SCREEN_HEIGHT, 0.0)
    shields = ram[..., RAM_SHIELDS : RAM_SHIELDS + SHIELDS * SHIELD_BYTES]
    intact = _bits(shields).reshape(*ram.shape[:-1], SHIELDS, SHIELD_BYTES * 8).sum(-1)
    first = INDEX["shield_0_intact"]
    shown = (ram[..., RAM_VISIBLE] & SHIELDS_SHOWN) != 0
    out[..., first : first + SHIELDS] = np.where(
        shown[..., None], intact / np.float32(SHIELD_BYTES * 8), 0.0
    )
    out[..., INDEX["lives"]] = np.minimum(r[..., RAM_LIVES], 3) / 3
    saucer = ram[..., RAM_SAUCER_X] != NO_SAUCER
    out[..., INDEX["saucer_on"]] = saucer
    out[..., INDEX["saucer_x"]] = np.where(saucer, (r[..., RAM_SAUCER_X] - 1) / SCREEN_WIDTH, 0.0)
    out[..., INDEX["phase_timer"]] = r[..., RAM_PHASE_TIMER] / 255
    return np.clip(out, 0.0, 1.0, out=out)


def danger_map(ram: np.ndarray) -> np.ndarray:
    """The danger map of each RAM (``objects-action-danger``): uint8 ``(..., 128)`` -> float32
    ``(..., DANGER_BINS)``, bin ``b`` 1 where an alien shot in the screen's lower half has its
    column minus the cannon's in ``[-DANGER_REACH + b * DANGER_BIN_PX, ... + DANGER_BIN_PX)``."""
    ram = np.asarray(ram)
    if ram.dtype != np.uint8 or ram.ndim < 1 or ram.shape[-1] != RAM_SIZE:
        raise InvadersError(
            f"the RAM has shape {ram.shape} {ram.dtype}, not (..., {RAM_SIZE}) uint8"
        )
    r = ram.astype(np.int64)
    cannon = r[..., RAM_SHIP_X] + CANNON_OFFSET
    out = np.zeros((*ram.shape[:-1], DANGER_BINS), dtype=np.float32)
    for ya, xa in RAM_SHOTS[:2]:  # the two alien shots
        offset = (r[..., xa] - 2) - cannon  # the shot's column (as shotN_x) minus the cannon's
        b = (offset + DANGER_REACH) // DANGER_BIN_PX
        near = (r[..., ya] >= DANGER_TOP) & (r[..., ya] <= SHOT_LOWEST) & (b >= 0)
        near &= b < DANGER_BINS
        out += near[..., None] & (np.arange(DANGER_BINS) == b[..., None])
    return np.minimum(out, 1.0, out=out)  # two shots in one bin: still 1


def action_one_hot(actions: np.ndarray) -> np.ndarray:
    """The one-hot of each action: int ``(...)`` -> float32 ``(..., ACTION_FEATURES)``; an
    action of -1 (none) is an all-zero row."""
    actions = np.asarray(actions, dtype=np.int64)
    if np.any((actions < -1) | (actions >= ACTION_FEATURES)):
        raise InvadersError(f"an action is outside 0-{ACTION_FEATURES - 1}: {actions}")
    return (actions[..., None] == np.arange(ACTION_FEATURES)).astype(np.float32)


def previous_actions(actions: np.ndarray) -> np.ndarray:
    """The action before each agent step of an episode: int ``(T,)`` -> int64 ``(T,)``, the
    actions shifted by one step, -1 (none) at the first step."""
    actions = np.asarray(actions, dtype=np.int64)
    return np.concatenate([np.full(min(1, len(actions)), -1, np.int64), actions[:-1]])


def with_previous_action(features: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """``objects-action``'s per-step vectors of an episode: float32 ``(T, 56)`` object features
    and int ``(T,)`` actions taken at each step -> ``(T, 62)``, each step's features then the
    one-hot of the action taken at the step before (zeros at the first step)."""
    features = np.asarray(features, dtype=np.float32)
    if len(features) != len(actions):
        raise InvadersError(f"{len(features)} steps of features but {len(actions)} actions")
    return np.concatenate([features, action_one_hot(previous_actions(actions))], axis=-1)


def stack_history(features: np.ndarray, history: int = HISTORY) -> np.ndarray:
    """Each step's observation from an episode's per-step vectors: float32 ``(T, F)`` ->
    ``(T, history, F)``, oldest first, zero rows before the first step."""
    features = np.asarray(features, dtype=np.float32)
    t = len(features)
    padded = np.concatenate([np.zeros((history - 1, *features.shape[1:]), np.float32), features])
    index = np.arange(t)[:, None] + np.arange(history)[None, :]
    return padded[index]


def step_vectors(ram: np.ndarray, action, observation: str) -> np.ndarray:
    """Each step's own vector in the object kind ``observation`` from the RAM after it and
    the action that led to it (-1: none, at a reset): uint8 ``(..., 128)`` and int ``(...)`` ->
    float32 ``(..., F)``: the features, then for ``objects-action`` the action's one-hot, then
    for ``objects-action-danger`` the danger map. The one layout of a step's vector, for the
    live env (:class:`ObjectHistory`) and the vector env alike."""
    parts = [object_features(ram)]
    if with_action(observation):
        parts.append(action_one_hot(action))
    if with_danger(observation):
        parts.append(danger_map(ram))
    return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=-1)


class ObjectHistory:
    """The rolling observation of a live env: :meth:`reset` with the first RAM, :meth:`push`
    each step's RAM (and, for ``objects-action``, the action just stepped); each returns a new
    float32 ``(HISTORY, 56)`` (``(HISTORY, 62)`` for ``objects-action``) array."""

    def __init__(self, history: int = HISTORY, observation: str = "objects"):
        self.observation = observation
        self.stack = np.zeros((history, kind_shape(observation)[-1]), dtype=np.float32)

    def reset(self, ram: np.ndarray) -> np.ndarray:
        self.stack[:] = 0.0
        return self.push(ram)

    def push(self, ram: np.ndarray, action: int | None = None) -> np.ndarray:
        """``action``: the action that led to ``ram`` (None at a reset: no action before)."""
        self.stack[:-1] = self.stack[1:]
        self.stack[-1] = step_vectors(ram, -1 if action is None else action, self.observation)
        return self.stack.copy()


def step_rams(reset_ram: np.ndarray, ram: np.ndarray, frame_skip: int) -> np.ndarray:
    """The RAM each agent step's observation reads: uint8 ``(ceil(N / frame_skip), 128)``
    from the reset RAM and the RAM after each of an episode's ``N`` frames."""
    steps = -(-len(ram) // frame_skip)
    ends = np.arange(steps) * frame_skip - 1  # the last frame before each step; -1: reset
    out = np.empty((steps, RAM_SIZE), dtype=np.uint8)
    if steps:
        out[0] = reset_ram
        out[1:] = ram[ends[1:]]
    return out


def require_ram(episode) -> None:
    """Refuses, in one sentence, an episode (a ``collector.reader.Episode``: not imported here,
    which the reader's own imports would make a cycle) that stores no RAM (a frames-only
    import)."""
    if not episode.has_ram:
        raise InvadersError(
            f"{episode.recording.path} episode {episode.name} stores no RAM (imported as "
            "frames only), so it has no object-state observation; train it on pixels"
        )


def episode_object_features(episode) -> np.ndarray:
    """Each agent step's own vector of a recorded episode (no history): float32
    ``(agent_steps, NUM_FEATURES)``, from its stored RAM (no emulator)."""
    require_ram(episode)
    cfg = episode.recording.env_config
    return object_features(step_rams(episode.reset_ram, episode.ram, cfg.frame_skip))


def episode_step_features(episode, observation: str = "objects") -> np.ndarray:
    """Each agent step's own vector of a recorded episode in the object kind ``observation``:
    :func:`episode_object_features`, and for ``objects-action`` the recorded agent-step actions
    shifted by one step (:func:`with_previous_action`): a person's previous key state; for
    ``objects-action-danger`` those and each step's :func:`danger_map` (from the same RAM)."""
    features = episode_object_features(episode)
    kind_shape(observation)  # refuses a kind that is no object kind
    if with_action(observation):
        features = with_previous_action(features, episode.agent_view().actions)
    if with_danger(observation):
        cfg = episode.recording.env_config
        rams = step_rams(episode.reset_ram, episode.ram, cfg.frame_skip)
        features = np.concatenate([features, danger_map(rams)], axis=-1)
    return features


def episode_object_observations(episode, observation: str = "objects") -> np.ndarray:
    """The observation before each agent step of a recorded episode: float32
    ``(agent_steps, HISTORY, 56)`` (``objects``), ``(agent_steps, HISTORY, 62)``
    (``objects-action``) or ``(agent_steps, HISTORY, 70)`` (``objects-action-danger``), from its
    stored RAM and actions (no emulator)."""
    return stack_history(episode_step_features(episode, observation))
