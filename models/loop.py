"""The one training loop: :func:`fit` runs any :class:`Algorithm`.

An algorithm is an object with a small interface: ``update()`` does one update and returns its
metrics row; ``state_dict()`` / ``load_state_dict()`` carry everything a checkpoint needs. ``fit``
owns the rest, once for every algorithm: seeding, resume, the checkpoint cadence, the metrics
file, the progress line and Ctrl-C.

Ctrl-C is held until the update in progress ends, then a checkpoint is saved and the run stops:
a checkpoint is only ever written between two updates, where the step count, the weights, the
optimiser, the random streams and the metrics file agree, so a resumed run continues exactly
(bit for bit where the algorithm reads no env, as behavioural cloning). A second Ctrl-C stops
at once and keeps the last checkpoint.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import signal
import sys
import threading
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import torch

from collector.env import EnvConfig, observation_shape
from collector.errors import InvadersError
from collector.objects import is_objects
from models.checkpoint import load_checkpoint, save_checkpoint
from models.common import Progress, RunDir, restore_rng, rng_state
from models.configs import Config
from models.networks import N_ACTIONS

#: Games of a run that restarts at update ``n`` use seeds from ``seed + GAME_SEED_STRIDE * n``,
#: so a resumed run starts new games rather than replaying its first ones.
GAME_SEED_STRIDE = 1009


class Algorithm(Protocol):
    """What :func:`fit` needs of an algorithm."""

    #: checkpoint kind, e.g. ``"a2c"``
    kind: str
    #: what ``--steps`` counts: ``"steps"`` (agent steps), ``"updates"`` or ``"iterations"``
    unit: str
    #: how far one :meth:`update` moves that count (A2C: envs x steps per env)
    steps_per_update: int
    #: metrics shown on the progress line (columns of the row :meth:`update` returns)
    figures: tuple[str, ...]
    #: its optimiser states in the checkpoint by dotted path, each with the state dict whose
    #: parameters it optimises (checked before a resume loads them)
    optimizers: dict[str, str]
    #: True once the algorithm wants no more updates (the discriminator's early stopping):
    #: :func:`fit` then saves and returns before ``total``
    finished: bool

    def start(self, game_seed: int) -> None:
        """Open whatever the updates play in (after a resume has loaded the state)."""

    def update(self) -> dict[str, Any]:
        """One update; its metrics row for ``metrics.csv`` ("" where a value is not measured).
        Raise :class:`NonFinite` instead of stepping on a NaN or infinite loss."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """Tensors and plain values only (checkpoints load with ``weights_only=True``)."""
        ...

    def published(self) -> dict[str, dict]:
        """The networks a user of the run loads, as checkpoint slots by role (``policy``,
        ``discriminator``; see :func:`models.networks.slot`): the checkpoint's ``slots``."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...

    def close(self) -> None: ...

    # Optional: ``kept() -> Kept``, the weights that ``published()`` holds, for the run's last
    # line; without it the run is said to keep its last weights.


#: The held-out log-likelihood of the uniform policy, ln(1/6) nats per step: a policy that
#: never beats it predicts the held-out actions no better than chance.
UNIFORM_LOGLIK = -math.log(N_ACTIONS)


@dataclasses.dataclass(frozen=True)
class Kept:
    """Which weights a run's checkpoint publishes: ``what`` completes "kept ..." (e.g. "the
    weights of update 200 (best validation log-likelihood -1.790)"); ``val_loglik`` is their
    held-out log-likelihood where one was measured (a fine-tuned BC's starting weights are
    validated before any row of ``metrics.csv``)."""

    what: str
    val_loglik: float | None = None


class Trained(int):
    """What :func:`fit` returns: the count reached (an ``int``, as before), with ``kept``, the
    sentence fragment naming the weights kept, and ``warnings``, one sentence each."""

    kept: str
    warnings: tuple[str, ...]

    def __new__(cls, count: int, kept: str = "the last weights", warnings=()) -> Trained:
        made = super().__new__(cls, count)
        made.kept, made.warnings = kept, tuple(warnings)
        return made


def _column(rows: list[dict[str, str]], name: str) -> list[tuple[str, float]]:
    """``(steps, value)`` of the rows where ``name`` was measured (not "" nor NaN)."""
    out = []
    for row in rows:
        try:
            value = float(row.get(name) or "nan")
        except ValueError:
            continue
        if math.isfinite(value):
            out.append((row.get("steps", ""), value))
    return out


def run_warnings(kind: str, rows: list[dict[str, str]], kept: Kept | None = None) -> list[str]:
    """One sentence for each way a finished run learnt nothing useful, from its ``metrics.csv``
    rows (as read back: strings): the held-out log-likelihood never above the uniform
    policy's; a GAIL or A2C run's mean game score never above its first measurement; a
    discriminator's held-out accuracy never above chance."""
    warnings = []
    logliks = [v for _, v in _column(rows, "val_loglik")]
    if kept is not None and kept.val_loglik is not None:
        logliks.append(kept.val_loglik)
    if kind != "identify" and logliks and max(logliks) <= UNIFORM_LOGLIK:
        warnings.append(
            f"the held-out log-likelihood never beat the uniform policy's ({UNIFORM_LOGLIK:.3f} "
            f"= -ln {N_ACTIONS}; at best {max(logliks):.3f}), so this policy predicts the "
            "held-out actions no better than chance"
        )
    scores = _column(rows, "score")
    if kind in ("a2c", "gail") and len(scores) >= 2:
        (first_at, first), best = scores[0], max(v for _, v in scores[1:])
        if best <= first:
            at = f" at step {int(float(first_at)):,}" if first_at.replace(".", "").isdigit() else ""
            warnings.append(
                f"the mean game score never beat its first measurement ({first:.1f}{at}; at "
                f"best {best:.1f} after it), so the policy did not improve"
            )
    accuracies = [v for _, v in _column(rows, "val_acc")]
    if kind == "discriminator" and accuracies and max(accuracies) <= 0.5:
        warnings.append(
            f"the held-out accuracy never beat chance (0.5; at best {max(accuracies):.3f}), so "
            "the discriminator cannot tell the agent from the data"
        )
    return warnings


def read_metrics(path) -> list[dict[str, str]]:
    """A run's ``metrics.csv`` rows (empty if it has none)."""
    try:
        with open(path, newline="") as fh:
            return list(csv.DictReader(fh))
    except FileNotFoundError:
        return []


class NonFinite(Exception):
    """A loss became NaN or infinite; :func:`fit` stops and keeps the last good checkpoint."""

    def __init__(self, what: str, value: float):
        super().__init__(what)
        self.what, self.value = what, value


def check_finite(value: torch.Tensor | float, what: str) -> None:
    v = float(value.detach()) if isinstance(value, torch.Tensor) else float(value)
    if not math.isfinite(v):
        raise NonFinite(what, v)


class Interrupted(KeyboardInterrupt):
    """Ctrl-C stopped :func:`fit`; ``saved`` says whether a checkpoint was written for it."""

    def __init__(self, saved: bool):
        super().__init__()
        self.saved = saved


class _HeldInterrupt:
    """Holds SIGINT while an update runs: the first one is noted, a second raises at once."""

    def __init__(self) -> None:
        self.pending = False
        self._previous: Any = None

    def _handler(self, signum: int, frame: Any) -> None:
        if self.pending:
            raise Interrupted(saved=False)
        self.pending = True

    def __enter__(self) -> _HeldInterrupt:
        if threading.current_thread() is threading.main_thread():  # signals reach only it
            self._previous = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


def planned_updates(total: int, steps_per_update: int, unit: str) -> int:
    """Whole updates that reach ``total``; says so on stderr when that goes past ``total``."""
    updates = -(-total // steps_per_update)
    if updates * steps_per_update != total:
        print(
            f"note: {total:,} {unit} is not a whole number of updates of {steps_per_update:,}; "
            f"training rounds up to {updates * steps_per_update:,}",
            file=sys.stderr,
        )
    return updates


def fit(
    make: Callable[[np.random.Generator], Algorithm],
    run: RunDir,
    *,
    config: Config,
    total: int,
    env_config: EnvConfig,
    resume: bool = False,
    record: dict[str, Any] | None = None,
) -> Trained:
    """Train ``make(rng)`` into ``run`` until ``total`` (in the algorithm's unit); returns the
    count reached, rounded up to whole updates, as a :class:`Trained` that also says which
    weights the checkpoint keeps and warns where the run never beat chance or its start.

    ``config`` needs ``seed`` and ``save_every``; it is written to ``config.json`` with
    ``record`` (extra facts such as the device or the agent a discriminator learned against).
    The checkpoint holds the algorithm's state, the counters, the random streams and the
    ``env_config`` the run plays in, which is what loading the policy later yields, and the
    shape of the observations it read (``obs_shape``: pixels', or objects' where
    ``config.observation`` says so; its slots' networks say which kind).
    """
    observation = getattr(config, "observation", "pixels")
    obs_shape = observation_shape(env_config, observation)
    torch.manual_seed(config.seed)  # before networks are built: their init is seeded too
    rng = np.random.default_rng(config.seed)
    algo = make(rng)
    updates = 0
    if resume:
        ckpt = load_checkpoint(run.checkpoint, algo.kind, obs_shape, optimizers=algo.optimizers)
        updates = ckpt.get("update")
        if not isinstance(updates, int) or isinstance(updates, bool) or updates < 0:
            raise InvadersError(
                f"{run.checkpoint} does not say how many updates it holds (an older format?); "
                "it cannot be resumed"
            )
        if ckpt.get("env_config", env_config.to_json()) != env_config.to_json():
            raise InvadersError(f"{run.checkpoint} was trained in another environment")
        algo.load_state_dict(ckpt)
        restore_rng(rng, ckpt["rng"])
        run.truncate_metrics(updates * algo.steps_per_update)
    else:
        run.start()
        run.write_config(
            algo.kind, config, {"env_config": dataclasses.asdict(env_config), **(record or {})}
        )
    end = planned_updates(total, algo.steps_per_update, algo.unit)

    def save() -> None:
        save_checkpoint(
            run.checkpoint,
            algo.kind,
            {
                **algo.state_dict(),
                # torch.save stores a tensor shared with the state above once
                "slots": algo.published(),
                "step": updates * algo.steps_per_update,
                "update": updates,
                "rng": rng_state(rng),
                "obs_shape": list(obs_shape),
                "env_config": env_config.to_json(),
                **(record or {}),
            },
        )

    spu = algo.steps_per_update
    progress = Progress(end * spu, unit=algo.unit, start=updates * spu)
    shown: dict[str, Any] = dict.fromkeys(algo.figures, "not yet")
    threads = torch.get_num_threads()
    if is_objects(observation):
        # The objects networks are small (models.networks.ObjectsMLP): a second thread saves
        # nothing on their layers (BC's update ran 1.3x faster on one, median of 3 under load;
        # benchmarks/RESULTS.md, "Object state against pixels"), and the objects env's emulator
        # threads get the other core.
        torch.set_num_threads(1)
    try:
        algo.start(config.seed + GAME_SEED_STRIDE * updates)
        with _HeldInterrupt() as interrupt:
            while updates < end and not algo.finished:
                try:
                    row = algo.update()
                except NonFinite as bad:
                    raise InvadersError(
                        f"{bad.what} became {bad.value} at step "
                        f"{updates * algo.steps_per_update}; training stopped and the last good "
                        f"checkpoint ({run.checkpoint}) was kept"
                    ) from None
                updates += 1
                run.log(row)
                for name in algo.figures:
                    value = row.get(name, "")
                    if value != "" and not (isinstance(value, float) and math.isnan(value)):
                        shown[name] = value
                progress.update(updates * algo.steps_per_update, **shown)
                if interrupt.pending:
                    save()
                    raise Interrupted(saved=True)
                if updates % config.save_every == 0:
                    save()
            save()
    finally:
        torch.set_num_threads(threads)
        progress.close()
        algo.close()
        run.close()
    kept = algo.kept() if hasattr(algo, "kept") else None
    # the whole run's rows: a resumed run's metrics.csv holds those before the resume too
    warnings = run_warnings(algo.kind, read_metrics(run.metrics_path), kept)
    return Trained(
        updates * algo.steps_per_update, kept.what if kept else "the last weights", warnings
    )
