"""Checking what a checkpoint or a run folder holds before anything uses it.

A checkpoint is loaded with ``torch.load(weights_only=True)`` (no code runs), but what it holds
can still be damaged or foreign: a zip member whose CRC fails, a string where a state dict
belongs, weights containing NaN, an optimiser state of another network, ``step: "abc"``.
:func:`check_checkpoint` refuses all of these in one sentence; :class:`Checkpoint` turns a missing
key into one too. ``config.json`` and ``data.json`` are checked field by field against the
config dataclass's types (:func:`check_config`) and the layout ``train`` writes
(:func:`check_data_json`).
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
import zipfile
from pathlib import Path
from typing import Any

import torch

from collector.env import EnvConfig
from collector.errors import InvadersError

#: Payload keys that hold a module's state dict.
STATE_DICT_KEYS = ("model", "policy", "best_policy", "discriminator", "value")
#: (optimiser key, checkpoint kind) -> the state dict whose parameters it optimises.
OPTIMIZER_OF = {
    ("optimizer", "a2c"): "model",
    ("optimizer", "gail"): "model",
    ("optimizer", "bc"): "policy",
    ("optimizer", "discriminator"): "discriminator",
    ("disc_optimizer", "gail"): "discriminator",
    ("value_opt", "trpo"): "value",
}
COUNTER_KEYS = ("step", "update", "iteration", "best_step")
_SHA256 = re.compile(r"^[0-9a-f]{64}$")


class Checkpoint(dict):
    """A checkpoint's payload; a missing key is an :class:`InvadersError` naming the file."""

    def __init__(self, data: dict, path: Path):
        super().__init__(data)
        self.path = path

    def __getitem__(self, key):
        try:
            value = super().__getitem__(key)
        except KeyError:
            raise InvadersError(f"{self.path} is damaged: it has no {key!r}") from None
        if isinstance(value, dict) and not isinstance(value, Checkpoint) and key == "trpo":
            return Checkpoint(value, self.path)
        return value


def check_zip(path: Path) -> None:
    """Refuse a zip-format checkpoint whose members fail their CRC (torch does not check)."""
    if not zipfile.is_zipfile(path):
        return
    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
        raise InvadersError(f"{path} is a damaged checkpoint ({exc})") from None
    if bad is not None:
        raise InvadersError(f"{path} is a damaged checkpoint: {bad} fails its CRC check")


def _check_state_dict(state: Any, path: Path, what: str) -> None:
    if not isinstance(state, dict) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()
    ):
        raise InvadersError(f"{path}: {what!r} is not a state dict of named tensors")
    for name, tensor in state.items():
        if tensor.is_floating_point() and not torch.isfinite(tensor).all():
            raise InvadersError(f"{path}: {what}.{name} holds NaN or infinite weights")


def _check_optimizer(opt: Any, params: dict | None, path: Path, what: str) -> None:
    if (
        not isinstance(opt, dict)
        or not isinstance(opt.get("state"), dict)
        or not isinstance(opt.get("param_groups"), list)
        or not all(
            isinstance(g, dict) and isinstance(g.get("params"), list) for g in opt["param_groups"]
        )
    ):
        raise InvadersError(f"{path}: {what!r} is not an optimiser state")
    ids = [i for g in opt["param_groups"] for i in g["params"]]
    for slot in opt["state"].values():
        if not isinstance(slot, dict):
            raise InvadersError(f"{path}: {what!r} is not an optimiser state")
        for value in slot.values():
            if (
                isinstance(value, torch.Tensor)
                and value.is_floating_point()
                and not torch.isfinite(value).all()
            ):
                raise InvadersError(f"{path}: {what!r} holds NaN or infinite values")
    if params is None:
        return
    shapes = [tuple(t.shape) for t in params.values()]
    if len(ids) != len(shapes):
        raise InvadersError(
            f"{path}: {what!r} optimises {len(ids)} tensors but the network has {len(shapes)}; "
            "it belongs to another network"
        )
    for j, (pid, shape) in enumerate(zip(ids, shapes, strict=True)):
        slot = opt["state"].get(pid, {})
        for name, value in slot.items() if isinstance(slot, dict) else ():
            if isinstance(value, torch.Tensor) and value.dim() and tuple(value.shape) != shape:
                raise InvadersError(
                    f"{path}: {what!r} state {name} of tensor {j} has shape "
                    f"{tuple(value.shape)}, the network's is {shape}: it belongs to another "
                    "network"
                )


def _check_rng(rng: Any, path: Path) -> None:
    if (
        not isinstance(rng, dict)
        or not isinstance(rng.get("numpy"), str)
        or not isinstance(rng.get("torch"), torch.Tensor)
        or rng["torch"].dtype != torch.uint8
    ):
        raise InvadersError(f"{path}: its random-number state is damaged")


def check_checkpoint(data: dict, path: Path) -> Checkpoint:
    """Check the payload's structure, types and values; returns it as a :class:`Checkpoint`."""
    kind = data.get("kind")
    parts = [(k, data) for k in data]
    trpo = data.get("trpo")
    if trpo is not None:
        if not isinstance(trpo, dict):
            raise InvadersError(f"{path}: 'trpo' is not a TRPO state")
        parts += [(k, trpo) for k in trpo]
    for key, owner in parts:
        value = owner[key]
        if key in STATE_DICT_KEYS and not (key == "best_policy" and value is None):
            _check_state_dict(value, path, key)
        elif key in COUNTER_KEYS and (
            not isinstance(value, int) or isinstance(value, bool) or value < 0
        ):
            raise InvadersError(f"{path}: {key!r} is {value!r}, not a count")
        elif key == "rng":
            _check_rng(value, path)
        elif key == "obs_shape" and (
            not isinstance(value, list | tuple)
            or not all(isinstance(v, int) and v > 0 for v in value)
        ):
            raise InvadersError(f"{path}: 'obs_shape' is {value!r}, not a shape")
        elif key == "env_config":
            if not isinstance(value, str):
                raise InvadersError(f"{path}: 'env_config' is not text")
            try:
                EnvConfig.from_json(value)
            except InvadersError as exc:
                raise InvadersError(f"{path}: {exc}") from None
    for (key, owner_kind), params_key in OPTIMIZER_OF.items():
        owner = trpo if owner_kind == "trpo" else data
        if owner is None or key not in owner or (owner_kind not in (kind, "trpo")):
            continue
        params = owner.get(params_key)
        _check_optimizer(owner[key], params if isinstance(params, dict) else None, path, key)
    return Checkpoint(data, path)


# -- run folders ---------------------------------------------------------------------------------
_AT_LEAST_ONE = re.compile(r"(^|_)(steps|iterations|envs|every|size|epochs)$|^(num|g|d|val_max)_")


def check_config(config: Any, where: str | Path) -> Any:
    """Check every field of a hyperparameter dataclass against its annotation and range.

    Counts are integers (at least 1 for steps, sizes, ``*_every``), rates and coefficients
    finite numbers, and ``env`` a valid :class:`EnvConfig`. Returns ``config``.
    """
    values = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    _check_fields(type(config), values, where)
    return config


def _check_fields(config_cls: type, values: dict[str, Any], where: str | Path) -> None:
    """:func:`check_config` on the values a ``config_cls`` would be built from."""
    hints = typing.get_type_hints(config_cls)
    for name, value in values.items():
        _check_value(value, hints[name], f"{where}: {name}")
        if isinstance(value, int) and not isinstance(value, bool):
            low = 1 if _AT_LEAST_ONE.search(name) else 0
            if value < low:
                raise InvadersError(f"{where}: {name} must be at least {low}, not {value}")
        if isinstance(value, float) and name.endswith("learning_rate") and value <= 0:
            raise InvadersError(f"{where}: {name} must be positive, not {value}")
        if name == "gamma" and isinstance(value, float) and not 0 <= value <= 1:
            raise InvadersError(f"{where}: gamma must be between 0 and 1, not {value}")
    env = values.get("env")
    if isinstance(env, dict):
        try:
            EnvConfig(**env)
        except TypeError as exc:
            raise InvadersError(
                f"{where}: env has a field this version does not know ({exc})"
            ) from None


def _check_value(value: Any, kind: Any, where: str) -> None:
    origin = typing.get_origin(kind)
    if origin in (typing.Union, types.UnionType):
        for option in typing.get_args(kind):
            try:
                _check_value(value, option, where)
                return
            except InvadersError:
                continue
        raise InvadersError(f"{where} is {value!r}, not a {kind}")
    if origin is typing.Literal:
        if value not in typing.get_args(kind):
            raise InvadersError(f"{where} is {value!r}, not one of {typing.get_args(kind)}")
        return
    if kind is type(None):
        ok = value is None
    elif kind is bool:
        ok = isinstance(value, bool)
    elif kind is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif kind is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    elif kind is str:
        ok = isinstance(value, str)
    else:
        ok = isinstance(value, origin or kind) if isinstance(origin or kind, type) else True
    if not ok:
        name = getattr(kind, "__name__", str(kind))
        raise InvadersError(
            f"{where} is {value!r}, not {'an' if name[0] in 'aeiou' else 'a'} {name}"
        )


def config_from_saved(config_cls: type, saved: Any, path: Path) -> Any:
    """Build ``config_cls`` from a ``config.json``'s ``config`` object, checked."""
    if not isinstance(saved, dict):
        raise InvadersError(f"{path}: 'config' is not a JSON object")
    known = {f.name for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(saved) - known)
    if unknown:
        raise InvadersError(f"{path} has settings this version does not know: {', '.join(unknown)}")
    # A field the file lacks takes the value such runs had (``absent``), else the default.
    before = {
        f.name: f.metadata["absent"]
        for f in dataclasses.fields(config_cls)
        if "absent" in f.metadata and f.name not in saved
    }
    saved = {**before, **saved}
    # Checked by field name before the dataclass (whose own checks name the CLI flags) is built.
    defaults = {f.name: f.default for f in dataclasses.fields(config_cls)}
    _check_fields(config_cls, {**defaults, **saved}, path)
    try:
        config = config_cls(**saved)
    except (TypeError, ValueError) as exc:
        raise InvadersError(f"{path} holds an invalid config ({exc})") from None
    return check_config(config, path)


def check_run_config(saved: Any, path: Path) -> dict:
    """A ``config.json``: an object with a text ``kind`` and a ``config`` object."""
    if not isinstance(saved, dict) or not isinstance(saved.get("kind"), str):
        raise InvadersError(f"{path} is not a run config (no 'kind')")
    if not isinstance(saved.get("config"), dict):
        raise InvadersError(f"{path} is not a run config (no 'config' object)")
    return saved


def check_data_json(saved: Any, path: Path) -> dict:
    """A ``data.json``: ``files`` (each with a text ``path`` and a sha256) and an env config."""
    if not isinstance(saved, dict) or not isinstance(saved.get("files"), list):
        raise InvadersError(f"{path} is damaged: it has no list of 'files'")
    for f in saved["files"]:
        if (
            not isinstance(f, dict)
            or not isinstance(f.get("path"), str)
            or not isinstance(f.get("sha256"), str)
            or not _SHA256.match(f["sha256"])
        ):
            raise InvadersError(f"{path} is damaged: an entry of 'files' lacks a path or sha256")
    if not isinstance(saved.get("env_config"), str):
        raise InvadersError(f"{path} is damaged: 'env_config' is not text")
    return saved
