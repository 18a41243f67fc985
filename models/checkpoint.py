"""A run's checkpoint: finding it, writing it, reading it, and checking what it (and its run
folder) holds before anything uses it. The one module that knows a checkpoint file.

Loading (:func:`load_checkpoint`) reads top to bottom in this file: the file of a run
(:func:`checkpoint_file`), its zip members' CRCs (:func:`check_zip`), ``torch.load`` with
``weights_only=True``, its format, version, kind and observation shape, the run folder's
``config.json`` (:func:`read_run_config`: a checkpoint in another kind of run's folder is
refused), every field of the payload (:func:`check_checkpoint`), and a state dict into a
network (:func:`load_state`). Writing is :func:`save_checkpoint` (atomic) and
:func:`save_networks`.

A checkpoint is loaded with ``torch.load(weights_only=True)`` (no code runs), but what it holds
can still be damaged or foreign: a zip member whose CRC fails, a string where a state dict
belongs, weights containing NaN, an optimiser state of another network, ``step: "abc"``.
:func:`check_checkpoint` refuses all of these in one sentence; :class:`Checkpoint` turns a missing
key into one too. ``config.json`` and ``data.json`` are checked field by field against the
config dataclass's types (:func:`check_config`) and the layout ``train`` writes
(:func:`check_data_json`).
"""

from __future__ import annotations

import io
import json
import re
import zipfile
from pathlib import Path
from typing import Any

import torch

from collector.env import EnvConfig
from collector.errors import InvadersError
from collector.outputs import atomic_write

CHECKPOINT_FORMAT = "invaders-lab checkpoint"
#: 2: every checkpoint publishes its networks in ``slots`` (version 1 is upgraded on load)
CHECKPOINT_VERSION = 2

#: Payload keys that hold a module's state dict (at any depth).
STATE_DICT_KEYS = ("model", "policy", "best_policy", "discriminator", "value", "state")
COUNTER_KEYS = ("step", "update", "iteration", "best_step")
_SHA256 = re.compile(r"^[0-9a-f]{64}$")


# -- finding, writing, reading -------------------------------------------------------------------
def checkpoint_file(run: str | Path) -> Path:
    """The checkpoint of ``run``: a run folder's ``checkpoint.pt``, or the file itself."""
    p = Path(run)
    return p / "checkpoint.pt" if p.is_dir() else p


def save_checkpoint(path: Path, kind: str, payload: dict[str, Any]) -> None:
    """Write atomically (temporary file + rename), so a crash never leaves half a checkpoint.

    ``payload`` may hold tensors, state dicts and plain Python values only: checkpoints are
    loaded with ``torch.load(weights_only=True)``.
    """
    data = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "kind": kind, **payload}
    # Serialised in memory, then written as plain bytes: a full disk is then the OS's own
    # "No space left on device", not torch's zip writer failing mid-way.
    buf = io.BytesIO()
    torch.save(data, buf)
    atomic_write(path, lambda tmp: tmp.write_bytes(buf.getbuffer()))


def save_networks(
    path: Path, kind: str, networks: dict[str, torch.nn.Module], env_config, **extra: Any
) -> None:
    """A checkpoint that publishes ``networks`` (role -> network, e.g. ``{"policy": net}``)
    trained in ``env_config``, without a training state: what ``fit`` writes for users of a
    run, for tools and tests that make networks by other means."""
    from collector.env import observation_shape
    from models.networks import observation_of, slot

    # what its networks read (issue 32): pixels, or objects for the Objects* networks
    reads = {observation_of(net) for net in networks.values()} or {"pixels"}
    if len(reads) > 1:
        raise ValueError("a checkpoint's networks must read one kind of observation")
    payload = {
        "slots": {role: slot(net) for role, net in networks.items()},
        "obs_shape": list(observation_shape(env_config, reads.pop())),
        "env_config": env_config.to_json(),
        "step": 0,
        **extra,
    }
    save_checkpoint(Path(path), kind, payload)


def load_checkpoint(
    path: str | Path,
    kinds: tuple[str, ...] | str,
    obs_shape: tuple[int, ...] | None = None,
    optimizers: dict[str, str] | None = None,
) -> Checkpoint:
    """Load a checkpoint written by :func:`save_checkpoint`, refusing anything else.

    Args:
        path: a checkpoint file, or a run folder (its ``checkpoint.pt``).
        kinds: the kinds acceptable here, e.g. ``("a2c", "gail")``.
        obs_shape: the observation shape the caller will feed; must match the checkpoint's.
        optimizers: see :func:`check_checkpoint` (a resuming algorithm's).

    A checkpoint in a run folder whose ``config.json`` names another kind of run (an A2C
    checkpoint copied into a BC run) is refused: the folder's config and data would be read as
    its own.
    """
    p = checkpoint_file(path)
    kinds = (kinds,) if isinstance(kinds, str) else kinds
    if not p.exists():
        raise InvadersError(f"{p}: no such checkpoint")
    check_zip(p)
    try:
        data = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a damaged or foreign file
        raise InvadersError(f"{p} is not a readable checkpoint ({type(exc).__name__})") from None
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        raise InvadersError(f"{p} is not an invaders checkpoint")
    if data.get("version") == 1:
        data = upgrade_version_1(data, p)
    if data.get("version") != CHECKPOINT_VERSION:
        raise InvadersError(
            f"{p} is checkpoint version {data.get('version')}; this reads {CHECKPOINT_VERSION}"
        )
    if data.get("kind") not in kinds:
        raise InvadersError(
            f"{p} is a checkpoint of kind {data.get('kind')!r}, but this needs "
            f"{' or '.join(repr(k) for k in kinds)}"
        )
    if obs_shape is not None and tuple(data.get("obs_shape", ())) != tuple(obs_shape):
        raise InvadersError(
            f"{p} was trained on observations of shape "
            f"{tuple(data.get('obs_shape', ()))}, not {tuple(obs_shape)}"
        )
    _check_run_kind(p, data["kind"])
    return check_checkpoint(data, p, optimizers)


def _check_run_kind(checkpoint: Path, kind: str) -> None:
    """Refuse a checkpoint lying in the run folder of another kind of run."""
    config = checkpoint.parent / "config.json"
    if not config.is_file():
        return  # a checkpoint file on its own
    saved = read_run_config(config)
    if saved["kind"] != kind:
        raise InvadersError(
            f"{checkpoint} is a checkpoint of kind {kind!r}, but it lies in the folder of a "
            f"{saved['kind']} run ({config}); move it to a run folder of its own"
        )


def load_state(module: torch.nn.Module, state: dict[str, Any], path: Path | str) -> None:
    """Load a checked state dict into ``module``; one that does not fit it is one sentence."""
    if not isinstance(state, dict):
        raise InvadersError(f"{path} is damaged: where a state dict belongs it holds {state!r:.40}")
    try:
        module.load_state_dict(state)
    except (RuntimeError, KeyError, TypeError, ValueError, AttributeError) as exc:
        first = str(exc).splitlines()[0]
        raise InvadersError(f"{path} does not fit this network ({first})") from None


class Checkpoint(dict):
    """A checkpoint's payload; a missing key is an :class:`InvadersError` naming the file (in a
    section of it, such as ``trpo`` or ``slots``, too)."""

    def __init__(self, data: dict, path: Path):
        super().__init__(data)
        self.path = path

    def __getitem__(self, key):
        try:
            value = super().__getitem__(key)
        except KeyError:
            raise InvadersError(f"{self.path} is damaged: it has no {key!r}") from None
        if _is_section(key, value) and not isinstance(value, Checkpoint):
            return Checkpoint(value, self.path)
        return value


def _is_section(key: str, value: Any) -> bool:
    """A nested part of the payload (``trpo``, ``slots``, a slot, ``early_stop``): a dict that
    is neither a state dict nor an optimiser state."""
    return (
        isinstance(value, dict)
        and key not in STATE_DICT_KEYS
        and "param_groups" not in value
        and not any(isinstance(v, torch.Tensor) for v in value.values())
    )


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


def _check_slots(slots: Any, path: Path) -> None:
    """``slots``: role -> ``{"network": NAME, "state": STATE_DICT}``, each network one that may
    fill that role (:data:`models.networks.SLOT_NETWORKS`)."""
    from models.networks import SLOT_NETWORKS

    if not isinstance(slots, dict):
        raise InvadersError(f"{path}: 'slots' does not list the networks it holds")
    for role, entry in slots.items():
        allowed = SLOT_NETWORKS.get(role)
        if allowed is None:
            raise InvadersError(f"{path}: its slot {role!r} is not one this version knows")
        if not isinstance(entry, dict) or set(entry) != {"network", "state"}:
            raise InvadersError(f"{path}: its {role} slot is damaged")
        if entry["network"] not in allowed:
            raise InvadersError(
                f"{path}: its {role} slot holds a {entry['network']!r}, not one of "
                f"{', '.join(allowed)}"
            )
        _check_state_dict(entry["state"], path, f"slots.{role}")


def _walk(data: dict, prefix: str = "") -> list[tuple[str, str, Any]]:
    """Every ``(dotted path, key, value)`` of the payload, sections included."""
    out = []
    for key, value in data.items():
        out.append((prefix + key, key, value))
        if _is_section(key, value) and prefix + key != "slots":  # slots: _check_slots
            out += _walk(value, f"{prefix}{key}.")
    return out


def _lookup(data: dict, dotted: str) -> Any:
    for part in dotted.split("."):
        data = data.get(part) if isinstance(data, dict) else None
    return data


def check_checkpoint(
    data: dict, path: Path, optimizers: dict[str, str] | None = None
) -> Checkpoint:
    """Check the payload's structure, types and values; returns it as a :class:`Checkpoint`.

    ``optimizers``: the resuming algorithm's optimiser states by dotted path, each with the
    state dict whose parameters it optimises (e.g. ``{"optimizer": "model"}``), so that an
    optimiser of another network is refused before it is loaded."""
    if "trpo" in data and not isinstance(data["trpo"], dict):
        raise InvadersError(f"{path}: 'trpo' is not a TRPO state")
    for dotted, key, value in _walk(data):
        if dotted == "slots":
            _check_slots(value, path)
        elif key in STATE_DICT_KEYS and not (key == "best_policy" and value is None):
            _check_state_dict(value, path, dotted)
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
    for key, params_key in (optimizers or {}).items():
        opt = _lookup(data, key)
        if opt is not None:
            params = _lookup(data, params_key)
            _check_optimizer(opt, params if isinstance(params, dict) else None, path, key)
    return Checkpoint(data, path)


# -- run folders ---------------------------------------------------------------------------------
def config_from_saved(config_cls: type, saved: Any, path: Path) -> Any:
    """Build ``config_cls`` from a saved object (a ``config.json``'s ``config``, a manifest's
    arguments), each value checked against its field's declared type and range, exactly as its
    flag is (:func:`models.configs.check_field`), but named by the file and the field.

    A field saved under its former name (``formerly``) is read as the field; a field the file
    lacks takes the value such files ran with (``absent``), else the default: the settings
    layer's :meth:`collector.settings.Settings.from_saved`."""
    return config_cls.from_saved(saved, path)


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


def read_json(path: Path) -> Any:
    """A JSON file of a run folder; unreadable or not JSON is one sentence."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InvadersError(f"cannot read {path} ({exc})") from None


def read_run_config(path: Path) -> dict:
    """A run folder's ``config.json``, read and checked (:func:`check_run_config`)."""
    return check_run_config(read_json(path), path)


def read_data_json(path: Path) -> dict:
    """A run folder's ``data.json``, read and checked (:func:`check_data_json`)."""
    return check_data_json(read_json(path), path)


# -- older checkpoints ---------------------------------------------------------------------------
def upgrade_version_1(data: dict, path: Path) -> dict:
    """A version-1 checkpoint (before ``slots``) as version 2.

    Version 1 kept each kind's networks under keys of its own; this is the one place that knows
    them. The weights a user loads were: BC's best validation policy, an A2C or A2C-GAIL
    generator's actor-critic, a TRPO-GAIL generator's policy, a GAIL run's discriminator, and a
    standalone discriminator's best weights (early stopping) or else its last."""
    kind = data.get("kind")
    slots: dict[str, dict] = {}
    if kind == "bc":
        slots["policy"] = {"network": "PolicyNet", "state": data.get("best_policy")}
        if slots["policy"]["state"] is None:
            slots["policy"]["state"] = data.get("policy")
    elif kind == "a2c" or (kind == "gail" and data.get("generator") != "trpo"):
        slots["policy"] = {"network": "ActorCritic", "state": data.get("model")}
    elif kind == "gail":
        slots["policy"] = {"network": "PolicyNet", "state": data.get("policy")}
    if kind == "gail":
        slots["discriminator"] = {"network": "Discriminator", "state": data.get("discriminator")}
    elif kind == "discriminator":
        best = data.get("best_discriminator")
        state = best if best is not None else data.get("discriminator")
        slots["discriminator"] = {"network": "Discriminator", "state": state}
    missing = [role for role, entry in slots.items() if entry["state"] is None]
    if not slots or missing:
        raise InvadersError(
            f"{path} is a version-1 checkpoint of kind {kind!r} without its "
            f"{' and '.join(missing) or 'networks'}; it cannot be read"
        )
    return {**data, "version": 2, "slots": slots}
