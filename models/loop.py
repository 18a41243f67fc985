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

import dataclasses
import math
import signal
import sys
import threading
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import torch

from collector.env import EnvConfig
from collector.errors import InvadersError
from models.common import (
    Progress,
    RunDir,
    load_checkpoint,
    restore_rng,
    rng_state,
    save_checkpoint,
)
from models.configs import Config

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
) -> int:
    """Train ``make(rng)`` into ``run`` until ``total`` (in the algorithm's unit); returns the
    count reached, rounded up to whole updates.

    ``config`` needs ``seed`` and ``save_every``; it is written to ``config.json`` with
    ``record`` (extra facts such as the device or the agent a discriminator learned against).
    The checkpoint holds the algorithm's state, the counters, the random streams and the
    ``env_config`` the run plays in, which is what loading the policy later yields.
    """
    torch.manual_seed(config.seed)  # before networks are built: their init is seeded too
    rng = np.random.default_rng(config.seed)
    algo = make(rng)
    updates = 0
    if resume:
        ckpt = load_checkpoint(
            run.checkpoint, algo.kind, env_config.agent_obs_shape, optimizers=algo.optimizers
        )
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
                "obs_shape": list(env_config.agent_obs_shape),
                "env_config": env_config.to_json(),
                **(record or {}),
            },
        )

    spu = algo.steps_per_update
    progress = Progress(end * spu, unit=algo.unit, start=updates * spu)
    shown: dict[str, Any] = dict.fromkeys(algo.figures, "not yet")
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
        progress.close()
        algo.close()
        run.close()
    return updates * algo.steps_per_update
