"""Who played this? Player identification from a clip of play (NOT from the thesis; issue 21).

Behavioural stylometry (McIlroy-Young et al., NeurIPS 2021, for chess) asks which of a set of
known players made a sample of play. Here the sample is a clip of ``clip_seconds`` (15 s: 225
agent steps at frame skip 4) of one episode, seen as the agent sees it, so recorded people,
imported datasets and agents' rollouts are treated alike.

* **Features** (:func:`identify_features`, :data:`FEATURE_NAMES`; 127 per clip), from the
  newest 84x84 frames and the actions: the 94 of :func:`models.clips.clip_features` (the
  classifier two-sample test's: actions, action pairs, the ship's track, the screen at the
  clip's end), the mean and spread over the clip of eight per-step measures of
  :func:`step_features` (the ship seen, its x, its moves, the shield above it, anything lit in
  the gap where alien shots fall near it, the aliens left, their block's place relative to the
  ship, their lowest row: 16), the firing rhythm and key holding (mean and spread of the steps
  between fire presses, presses per step, mean and spread of the length of a held action: 5),
  and a 12-bin histogram of the ship's x (12).
* **Model** (:class:`models.networks.PlayerClassifier`): a multinomial logistic regression on
  the standardised features. On the synthetic cohort it was measured against a temporal
  convolutional network on the per-step features, which overfitted the 27 training episodes
  (held-out top-1 0.67 against 0.88; ``benchmarks/RESULTS.md``, "Who played this?").
* **Training** (:class:`Identify`): full-batch Adam on the mean cross-entropy, players weighted
  equally, plus ``l2 / 2 |W|^2``; the training clips overlap (one starts every
  ``stride_seconds``). The split is by episode within each player
  (:func:`models.data.held_out_by_player`): each player with two or more episodes keeps at
  least one out of training. Every ``val_every`` updates the held-out clips (non-overlapping)
  are scored and logged; the weights are the last ones, not chosen on the held-out clips, so
  the report's accuracy is not selected on its own test set.
* **Open set** (:class:`OpenSet`; issue 31): the classifier always names one of its players,
  so a clip is also scored for novelty: its squared Mahalanobis distance to the named player's
  mean training clip, on the 85 :data:`NOVELTY_FEATURES` (the standardised features but the
  screen and the aliens left, which say where in a game a clip is), with the pooled
  within-player covariance plus :data:`OPEN_SET_RIDGE` on its diagonal, divided by that
  player's spread (the 90th percentile of the distances of each of its training episodes'
  clips to the mean of its other training episodes: how far a new episode of the player
  lands). A clip farther than the held-out clips' :data:`OPEN_SET_KEEP` quantile of that
  score (each held-out clip scored against its own player) is ``unknown``: about 5% of a
  known player's unseen clips, by construction. The softmax probability was measured first
  and cannot do this: scripted random play gets a median top probability of 0.94
  (``benchmarks/RESULTS.md``, "An open-set identifier").
* **Seen**: the checkpoint keeps the training episodes (file sha256, episode index), so a clip
  of an episode the identifier was trained on is marked ``seen``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from collector.env import EnvConfig
from collector.env_config import ACTION_NAMES, FRAME_RATE
from collector.errors import InvadersError
from collector.text import is_player_name
from models.checkpoint import checkpoint_file, load_checkpoint, load_state
from models.clips import FEATURE_NAMES as CLIP_FEATURE_NAMES
from models.clips import clip_features
from models.common import RunDir
from models.configs import IdentifyConfig
from models.data import RecordingDataset
from models.loop import check_finite, fit
from models.networks import PlayerClassifier, slot

__all__ = [
    "FEATURE_NAMES",
    "UNKNOWN",
    "Identifier",
    "IdentifyConfig",
    "OpenSet",
    "load_identifier",
    "train",
]

KIND = "identify"
N_ACTIONS = len(ACTION_NAMES)
#: Rows of the 84x84 agent view: the ship's, the aliens' descent, the shields', and the gap
#: between the shields and the ship through which alien shots fall.
SHIP_ROWS = slice(74, 78)
ALIEN_ROWS = slice(10, 62)
SHIELD_ROWS = slice(62, 70)
GAP_ROWS = slice(70, 74)
LIT = 40  # a pixel brighter than this is lit (the background is 0)
STEP_FEATURE_NAMES: tuple[str, ...] = (
    *(f"action_{a}" for a in ACTION_NAMES),
    "ship_seen",
    "ship_x",
    "ship_dx",
    "shield_above",
    "shot_near",
    "aliens_left",
    "aliens_x_from_ship",
    "aliens_lowest",
)
TRACK = STEP_FEATURE_NAMES[N_ACTIONS:]
X_BINS = 12
FIRING = (
    ACTION_NAMES.index("FIRE"),
    ACTION_NAMES.index("RIGHTFIRE"),
    ACTION_NAMES.index("LEFTFIRE"),
)
FEATURE_NAMES: tuple[str, ...] = (
    *CLIP_FEATURE_NAMES,
    *(f"{name}_mean" for name in TRACK),
    *(f"{name}_std" for name in TRACK),
    "fire_gap_mean",
    "fire_gap_std",
    "fire_presses",
    "held_mean",
    "held_std",
    *(f"ship_x_fine_bin{i}" for i in range(X_BINS)),
)
#: a clip shorter than this many steps is not classified (``predict``: the episode is skipped)
MIN_CLIP_STEPS = 16
_SHA256 = re.compile(r"^[0-9a-f]{64}$")
#: the answer for a clip too far from every player (see :class:`OpenSet`)
UNKNOWN = "unknown"
#: the share of held-out clips of known players that the open-set threshold keeps named
OPEN_SET_KEEP = 0.95
#: added to the diagonal of the pooled within-player covariance (standardised units): 127
#: features from 27 episodes' overlapping clips are nearly collinear
OPEN_SET_RIDGE = 0.3
#: a player's own spread: this quantile of its training clips' distances to the mean of its
#: other training episodes
OPEN_SET_SPREAD = 0.9
#: the features novelty is measured on: all but the screen at the clip's end (the c2st's 40)
#: and the aliens left, which say where in a game a clip is, not how it is played
NOVELTY_FEATURES: tuple[str, ...] = tuple(
    name
    for name in FEATURE_NAMES
    if not name.startswith("screen_")
    and name
    not in ("aliens_lit", "shields_lit", "aliens_left", "aliens_right", "aliens_left_mean",
            "aliens_left_std")
)  # fmt: skip
NOVELTY_COLUMNS = [FEATURE_NAMES.index(name) for name in NOVELTY_FEATURES]


def clip_steps_of(clip_seconds: float, env_config: EnvConfig) -> int:
    """Agent steps in ``clip_seconds`` of game time (225 for 15 s at frame skip 4)."""
    return max(1, round(clip_seconds * FRAME_RATE / env_config.frame_skip))


def step_features(newest: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """:data:`STEP_FEATURE_NAMES` of each agent step of an episode: float32 ``(T, 14)`` from its
    newest frames ``uint8 (T, 84, 84)`` and actions ``(T,)``."""
    frames = np.asarray(newest)
    actions = np.asarray(actions, dtype=np.int64)
    if frames.ndim != 3 or len(frames) != len(actions):
        raise InvadersError("an episode's frames and actions do not match")
    if actions.size and (actions.min() < 0 or actions.max() >= N_ACTIONS):
        raise InvadersError(f"an episode has actions outside 0-{N_ACTIONS - 1}")
    t, _, width = frames.shape
    out = np.zeros((t, len(STEP_FEATURE_NAMES)), dtype=np.float32)
    out[np.arange(t), actions] = 1.0
    lit = frames > LIT
    ship = lit[:, SHIP_ROWS].any(axis=1)  # (T, W)
    count = ship.sum(axis=1)
    cols = np.arange(width)
    x = np.where(count > 0, (ship * cols).sum(axis=1) / np.maximum(count, 1), np.nan)
    seen = ~np.isnan(x)
    out[:, 6] = seen
    xf = np.where(seen, x / width, 0.5)
    out[:, 7] = xf
    dx = np.zeros(t)
    both = seen[1:] & seen[:-1]
    dx[1:][both] = np.diff(x)[both] / 4.0  # the ship moves about 4 columns a step
    out[:, 8] = np.clip(dx, -1.0, 1.0)
    # what is above the ship, in a band of columns around it
    xi = np.where(seen, np.round(x), width // 2).astype(np.int64)
    near = np.abs(cols[None, :] - xi[:, None])  # (T, W)
    shields = lit[:, SHIELD_ROWS].mean(axis=1)  # (T, W): lit share of each column
    out[:, 9] = np.where(near <= 3, shields, 0).sum(axis=1) / 7.0
    gap = lit[:, GAP_ROWS].any(axis=1)
    out[:, 10] = (gap & (near <= 8)).any(axis=1)
    aliens = lit[:, ALIEN_ROWS]  # (T, rows, W)
    out[:, 11] = aliens.mean(axis=(1, 2)) * 10.0
    alien_cols = aliens.any(axis=1)
    n_cols = alien_cols.sum(axis=1)
    centre = (alien_cols * cols).sum(axis=1) / np.maximum(n_cols, 1)
    out[:, 12] = np.where(n_cols > 0, (centre - np.where(seen, x, centre)) / width, 0.0)
    rows_lit = aliens.any(axis=2)  # (T, rows)
    lowest = np.where(rows_lit.any(axis=1), rows_lit.shape[1] - np.argmax(rows_lit[:, ::-1], 1), 0)
    out[:, 13] = lowest / rows_lit.shape[1]
    return out


def clip_ends(length: int, clip_steps: int, stride: int | None = None) -> np.ndarray:
    """The last steps of an episode's clips, one every ``stride`` steps (default
    ``clip_steps``: non-overlapping, the held-out clips). An episode shorter than a clip but of
    at least :data:`MIN_CLIP_STEPS` steps is one clip of its whole length."""
    ends = np.arange(clip_steps - 1, length, stride or clip_steps, dtype=np.int64)
    if not len(ends) and length >= MIN_CLIP_STEPS:
        ends = np.array([length - 1], dtype=np.int64)
    return ends


def identify_features(episode, ends: np.ndarray, clip_steps: int) -> np.ndarray:
    """:data:`FEATURE_NAMES` of the clips of ``episode`` (``newest``, ``actions``) that end at
    steps ``ends``: float64 ``(len(ends), 127)``. A clip is ``clip_steps`` long, or the episode
    up to its end where that is shorter."""
    actions = np.asarray(episode.actions, dtype=np.int64)
    steps = step_features(episode.newest, actions)
    ends = np.asarray(ends, dtype=np.int64)
    lengths = np.minimum(clip_steps, ends + 1)  # only a short episode's one clip is shorter
    base_of = np.empty((len(ends), len(CLIP_FEATURE_NAMES)))
    for n in np.unique(lengths):
        base_of[lengths == n] = clip_features(episode, ends[lengths == n], int(n))
    rows = []
    for e, n, base in zip(ends, lengths, base_of, strict=True):
        track = steps[e - n + 1 : e + 1, N_ACTIONS:]
        a = actions[e - n + 1 : e + 1]
        fire = np.isin(a, FIRING)
        onsets = np.flatnonzero(fire[1:] & ~fire[:-1])
        gaps = np.diff(onsets) if len(onsets) >= 2 else np.zeros(1)
        change = np.flatnonzero(a[1:] != a[:-1])
        held = np.diff(np.concatenate([[-1], change, [n - 1]]))  # lengths of runs of one action
        x = track[:, 1][track[:, 0] > 0]
        hist = np.histogram(x, X_BINS, (0.0, 1.0))[0] / max(len(x), 1)
        rhythm = [gaps.mean() / 10, gaps.std() / 10, len(onsets) / n, held.mean() / 10]
        rhythm.append(held.std() / 10)
        rows.append(np.concatenate([base, track.mean(0), track.std(0), rhythm, hist]))
    return np.array(rows, dtype=np.float64).reshape(len(rows), len(FEATURE_NAMES))


@dataclass
class OpenSet:
    """Novelty of a clip for each player (see the module docstring): ``score(z)`` is the
    squared Mahalanobis distance of the :data:`NOVELTY_FEATURES` of standardised features ``z``
    to each player's mean, over the player's spread; a clip whose named player scores above
    ``threshold`` is unknown."""

    means: torch.Tensor  # float64 (players, novelty features), standardised units
    precision: torch.Tensor  # float64 (novelty features, novelty features)
    spread: torch.Tensor  # float64 (players,)
    threshold: float
    keep: float  # the held-out quantile the threshold is
    held_out_clips: int  # the clips it was calibrated on

    @classmethod
    def fit(
        cls,
        z: torch.Tensor,
        y: torch.Tensor,
        episode: torch.Tensor,
        val_z: torch.Tensor,
        val_y: torch.Tensor,
        players: int,
    ) -> OpenSet | None:
        """From the training clips ``z`` (standardised, all features) of players ``y`` and
        episodes ``episode`` and the held-out ``val_z`` / ``val_y``; None without held-out
        clips (the identifier is then closed-set)."""
        if not len(val_y):
            return None
        z = z.double()[:, NOVELTY_COLUMNS]
        means = torch.stack([z[y == k].mean(0) for k in range(players)])
        resid = z - means[y]
        cov = resid.T @ resid / len(resid)
        ridge = OPEN_SET_RIDGE * torch.eye(len(cov), dtype=cov.dtype)
        precision = torch.linalg.inv(cov + ridge)

        def distance(x: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
            return torch.einsum("cf,fg,cg->c", x - mean, precision, x - mean)

        # how far a new episode of each player lands: each training episode's clips against
        # the mean of the player's other training episodes (the clips of one episode are alike,
        # so the training clips' own distances would flatter a player of few episodes)
        spread = torch.full((players,), float("nan"), dtype=torch.float64)
        for k in range(players):
            mine = y == k
            away = [
                distance(z[mine & (episode == e)], z[mine & (episode != e)].mean(0))
                for e in torch.unique(episode[mine])
                if bool((mine & (episode != e)).any())
            ]
            if away:
                spread[k] = torch.quantile(torch.cat(away), OPEN_SET_SPREAD)
        if bool(spread.isnan().all()):  # no player has two training episodes: their own clips
            own = torch.einsum("cf,fg,cg->c", resid, precision, resid)
            spread = torch.stack(
                [torch.quantile(own[y == k], OPEN_SET_SPREAD) for k in range(players)]
            )
        spread = torch.where(spread.isnan(), spread.nanmedian(), spread).clamp_min(1e-12)
        fitted = cls(means, precision, spread, 0.0, OPEN_SET_KEEP, len(val_y))
        held = fitted.score(val_z)[torch.arange(len(val_y)), val_y]
        fitted.threshold = float(torch.quantile(held, OPEN_SET_KEEP))
        return fitted

    def score(self, z: torch.Tensor) -> torch.Tensor:
        """``(clips, players)`` novelty of standardised features ``z (clips, 127)``."""
        diff = z.double()[:, None, NOVELTY_COLUMNS] - self.means[None]
        return torch.einsum("cpf,fg,cpg->cp", diff, self.precision, diff) / self.spread

    def to_checkpoint(self) -> dict[str, Any]:
        return {
            "means": self.means,
            "precision": self.precision,
            "spread": self.spread,
            "threshold": self.threshold,
            "keep": self.keep,
            "held_out_clips": self.held_out_clips,
            "novelty_features": list(NOVELTY_FEATURES),
        }

    @classmethod
    def from_checkpoint(cls, saved: Any, path: Path, players: int) -> OpenSet:
        """The checkpoint's ``open_set``, checked: shapes, finite values, a positive threshold."""
        n = len(NOVELTY_FEATURES)
        shapes = {"means": (players, n), "precision": (n, n), "spread": (players,)}
        ok = isinstance(saved, dict) and all(
            isinstance(saved.get(k), torch.Tensor)
            and saved[k].dtype == torch.float64
            and tuple(saved[k].shape) == shape
            and bool(torch.isfinite(saved[k]).all())
            for k, shape in shapes.items()
        )
        ok = (
            ok
            and saved.get("novelty_features") == list(NOVELTY_FEATURES)
            and bool((saved["spread"] > 0).all())
            and all(type(saved.get(k)) is float for k in ("threshold", "keep"))
            and math.isfinite(saved["threshold"])
            and saved["threshold"] > 0
            and 0 < saved["keep"] <= 1
            and type(saved.get("held_out_clips")) is int
            and saved["held_out_clips"] >= 1
        )
        if not ok:
            raise InvadersError(f"{path} is damaged: its 'open_set' is not an open-set threshold")
        return cls(**{k: saved[k] for k in (*shapes, "threshold", "keep", "held_out_clips")})


Key = tuple[str, int]  # an episode: (its file's sha256, its index in the file)


@dataclass
class Identifier:
    """A trained player identifier: the probability of each player for clips, and (open set)
    which clips are none of its players'."""

    model: PlayerClassifier
    players: list[str]
    clip_steps: int
    env_config: EnvConfig
    device: torch.device
    path: Path
    #: None: a checkpoint from before the open set (issue 31): it names a player for every clip
    open_set: OpenSet | None = None
    #: the episodes it was trained on (None: an older checkpoint, which does not say)
    trained: frozenset[Key] | None = None

    @torch.inference_mode()
    def probabilities(self, features: np.ndarray) -> np.ndarray:
        """``(clips, players)`` from :func:`identify_features` ``(clips, 127)``."""
        if not len(features):
            return np.zeros((0, len(self.players)))
        logits = self.model(torch.from_numpy(features).to(self.device))
        return torch.softmax(logits, dim=-1).cpu().numpy()

    @torch.inference_mode()
    def answers(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(probabilities (clips, players), named (clips,))``: ``named`` is each clip's
        player index, or -1 for unknown (its novelty for the top player is above the open-set
        threshold; a closed-set identifier names the top player always)."""
        probs = self.probabilities(features)
        named = probs.argmax(axis=1) if len(probs) else np.zeros(0, dtype=np.int64)
        if self.open_set is not None and len(probs):
            z = (torch.from_numpy(features).double() - self.model.mean.cpu()) / self.model.std.cpu()
            novelty = self.open_set.score(z).numpy()[np.arange(len(named)), named]
            named = np.where(novelty > self.open_set.threshold, -1, named)
        return probs, named

    def episode_probabilities(self, episode) -> np.ndarray:
        """``(clips, players)`` for an episode's non-overlapping clips (see :func:`clip_ends`)."""
        return self.episode_answers(episode)[0]

    def episode_answers(self, episode) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`answers` for an episode's non-overlapping clips (see :func:`clip_ends`)."""
        ends = clip_ends(len(episode.actions), self.clip_steps)
        return self.answers(identify_features(episode, ends, self.clip_steps))

    def was_trained_on(self, key: Key) -> bool | None:
        """Whether the episode ``(file sha256, index)`` was a training episode (None: the
        checkpoint does not say)."""
        return None if self.trained is None else key in self.trained


def load_identifier(run: str | Path, device: torch.device | None = None) -> Identifier:
    """The identifier of an ``identify train`` run folder (or its checkpoint)."""
    device = device or torch.device("cpu")
    path = checkpoint_file(run)
    ckpt = load_checkpoint(path, KIND)
    players, clip_steps, features = ckpt["players"], ckpt["clip_steps"], ckpt["features"]
    if not (
        isinstance(players, list)
        and len(players) >= 2
        and all(is_player_name(p) for p in players)
        and len(set(players)) == len(players)
    ):
        raise InvadersError(f"{path} is damaged: its 'players' is not a list of player names")
    if not (type(clip_steps) is int and clip_steps >= 1):
        raise InvadersError(f"{path} is damaged: its 'clip_steps' is not a positive count")
    if features != list(FEATURE_NAMES):
        raise InvadersError(f"{path} was trained on other features than this version computes")
    model = PlayerClassifier(len(players), len(FEATURE_NAMES))
    load_state(model, ckpt["slots"]["identifier"]["state"], path)
    env_config = EnvConfig.from_json(ckpt["env_config"])
    # an identifier trained before issue 31 has neither: it loads, closed-set (predict says so)
    open_set = ckpt.get("open_set")
    if open_set is not None:
        open_set = OpenSet.from_checkpoint(open_set, path, len(players))
    trained = ckpt.get("trained_episodes")
    if trained is not None:
        trained = _trained_episodes(trained, path)
    model = model.to(device).eval()
    return Identifier(model, players, clip_steps, env_config, device, path, open_set, trained)


def _trained_episodes(saved: Any, path: Path) -> frozenset[Key]:
    if not (
        isinstance(saved, list)
        and all(
            isinstance(e, list | tuple)
            and len(e) == 2
            and isinstance(e[0], str)
            and _SHA256.match(e[0])
            and type(e[1]) is int
            and e[1] >= 0
            for e in saved
        )
    ):
        raise InvadersError(
            f"{path} is damaged: its 'trained_episodes' is not a list of (sha256, episode)"
        )
    return frozenset((sha, index) for sha, index in saved)


class Identify:
    """Player identification as a :class:`models.loop.Algorithm` (one update: one full-batch
    step over every training clip)."""

    kind = KIND
    unit = "updates"
    steps_per_update = 1
    figures = ("loss", "val_top1")
    finished = False
    optimizers = {"optimizer": "model"}  # noqa: RUF012 - read only

    def __init__(
        self,
        cfg: IdentifyConfig,
        data: RecordingDataset,
        players: list[str],
        device: torch.device,
    ):
        self.cfg, self.device, self.players = cfg, device, players
        self.clip_steps = n = clip_steps_of(cfg.clip_seconds, data.env_config)
        stride = clip_steps_of(cfg.stride_seconds, data.env_config)
        x, y, episode = clips_of(data, data.train.episodes, players, n, stride)
        missing = [p for k, p in enumerate(players) if not (y == k).any()]
        if missing:
            raise InvadersError(
                f"{', '.join(missing)} {'has' if len(missing) == 1 else 'have'} no training "
                f"episode of at least {MIN_CLIP_STEPS} agent steps; give more recordings"
            )
        self.x, self.y = torch.from_numpy(x).to(device), torch.from_numpy(y).to(device)
        counts = np.bincount(y, minlength=len(players)).astype(np.float64)
        # every player weighs the same, however much of it was recorded
        self.weight = torch.from_numpy(len(y) / (len(players) * counts)).to(device)
        val_x, val_y, _ = clips_of(data, data.val.episodes, players, n)
        self.val_x, self.val_y = (
            torch.from_numpy(val_x).to(device),
            torch.from_numpy(val_y).to(device),
        )
        self.model = PlayerClassifier(len(players), len(FEATURE_NAMES)).to(device)
        self.model.standardise_by(self.x)
        # depends on the training and held-out clips only, not on the weights: fixed here
        z = [(v.double() - self.model.mean) / self.model.std for v in (self.x, self.val_x)]
        episode_of = torch.from_numpy(episode).to(device)
        self.open_set = OpenSet.fit(z[0], self.y, episode_of, z[1], self.val_y, len(players))
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=cfg.learning_rate)
        self.updates = 0

    def start(self, game_seed: int) -> None:
        pass  # plays no games

    def update(self) -> dict[str, Any]:
        logits = self.model(self.x)
        ce = F.cross_entropy(logits, self.y, weight=self.weight)
        loss = ce + self.cfg.l2 / 2 * self.model.linear.weight.square().sum()
        check_finite(loss, "the identification loss")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.updates += 1
        row: dict[str, Any] = {
            "steps": self.updates,
            "loss": float(loss.detach()),  # float() of a tensor that needs grad warns
            "train_top1": float((logits.argmax(-1) == self.y).double().mean()),
            "val_top1": "",
            "val_top3": "",
            "val_loglik": "",
        }
        if self.updates % self.cfg.val_every == 0 or self.updates == self.cfg.updates:
            row.update(self.held_out_scores())
        return row

    @torch.inference_mode()
    def held_out_scores(self) -> dict[str, float | str]:
        """Top-1, top-3 accuracy and mean log-probability of the true player over the held-out
        clips ("" without any)."""
        if not len(self.val_y):
            return {"val_top1": "", "val_top3": "", "val_loglik": ""}
        logp = torch.log_softmax(self.model(self.val_x), -1)
        own = logp.gather(1, self.val_y[:, None])
        rank = (logp > own).sum(-1)
        return {
            "val_top1": float((rank == 0).double().mean()),
            "val_top3": float((rank < 3).double().mean()),
            "val_loglik": float(own.mean()),
        }

    def state_dict(self) -> dict[str, Any]:
        state = {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "step": self.updates,
        }
        if self.open_set is not None:
            state["open_set"] = {k: _cpu(v) for k, v in self.open_set.to_checkpoint().items()}
        return state

    def published(self) -> dict[str, dict]:
        return {"identifier": slot(self.model)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        load_state(self.model, state["model"], "the checkpoint")
        try:
            self.optimizer.load_state_dict(state["optimizer"])
        except (ValueError, KeyError, TypeError, RuntimeError):
            raise InvadersError("the checkpoint's optimiser state does not fit") from None
        self.updates = state["step"]

    def close(self) -> None:
        pass


def _cpu(value):
    return value.cpu() if isinstance(value, torch.Tensor) else value


def clips_of(
    data: RecordingDataset,
    episodes,
    players: list[str],
    clip_steps: int,
    stride: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Features ``(clips, 127)``, player indices ``(clips,)`` and episode indices (into
    ``episodes``) of the clips of ``episodes`` (of ``data``) whose player is one of
    ``players``: one every ``stride`` steps (default non-overlapping)."""
    index = {p: k for k, p in enumerate(players)}
    player_of = dict(zip(map(id, data.all.episodes), data.episode_players, strict=True))
    xs, ys = [np.zeros((0, len(FEATURE_NAMES)))], [np.zeros(0, dtype=np.int64)]
    es = [np.zeros(0, dtype=np.int64)]
    for i, e in enumerate(episodes):
        k = index.get(player_of[id(e)])
        ends = clip_ends(len(e), clip_steps, stride)
        if k is None or not len(ends):
            continue
        xs.append(identify_features(e, ends, clip_steps))
        ys.append(np.full(len(ends), k, dtype=np.int64))
        es.append(np.full(len(ends), i, dtype=np.int64))
    return np.concatenate(xs), np.concatenate(ys), np.concatenate(es)


def trained_players(data: RecordingDataset) -> list[str]:
    """The players the model can name: those with a training episode, sorted; two at least."""
    by_episode = dict(zip(map(id, data.all.episodes), data.episode_players, strict=True))
    players = sorted({by_episode[id(e)] for e in data.train.episodes})
    if len(players) < 2:
        raise InvadersError(
            f"identification needs recordings of at least two players; these hold "
            f"{len(players)} ({', '.join(players) or 'none'})"
        )
    return players


def train(
    cfg: IdentifyConfig,
    data: RecordingDataset,
    run: RunDir,
    device: torch.device,
    resume: bool = False,
    record: dict[str, Any] | None = None,
) -> int:
    """Train an identifier into ``run``; returns the updates done (see :func:`models.loop.fit`).
    The checkpoint and ``config.json`` record the players, the clip length, the features and
    the training episodes; the checkpoint also holds the open-set threshold (:class:`OpenSet`)."""
    players = trained_players(data)
    if resume:
        saved = run.read_config().get("players")
        if saved != players:
            raise InvadersError(
                f"{run.path} was trained on the players {', '.join(map(str, saved or []))}; "
                "resume with the same recordings"
            )
    sha_of = {str(f["path"]): str(f["sha256"]) for f in data.files}
    facts = {
        "players": players,
        "clip_steps": clip_steps_of(cfg.clip_seconds, data.env_config),
        "features": list(FEATURE_NAMES),
        # what `predict` marks as seen
        "trained_episodes": sorted([sha_of[str(e.path)], e.index] for e in data.train.episodes),
    }
    return fit(
        lambda rng: Identify(cfg, data, players, device),
        run,
        config=cfg,
        total=cfg.updates,
        env_config=data.env_config,
        resume=resume,
        record={**(record or {}), **facts},
    )
