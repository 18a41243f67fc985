"""The one settings layer: every typed, ranged setting of the project, and where each comes from.

A group of settings is a frozen dataclass deriving from :class:`Settings`, each field declared
once with :func:`option` (its default, help, type by annotation, range, flag, former name) or
:func:`nested` (another group, one of several kinds: GAIL's generator). Whatever a value comes
from, it is checked once, by ``Settings.__post_init__``, against that declaration, and a bad
one is ONE sentence, the same wherever it came from, naming where:

    --num-envs must be at least 1, not 0                       (a flag, or code)
    study.toml: play.games must be at least 0, not -1          (:meth:`Settings.from_table`)
    runs/x/config.json: num_envs must be at least 1, not 0     (:meth:`Settings.from_saved`)

:func:`add_flags` adds a group's flags to an argparse parser and :meth:`Settings.from_flags`
builds the group from the parsed namespace. This module imports neither torch nor the emulator:
``--help`` of every command is built from it.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import types
import typing
from collections.abc import Iterable, Mapping
from typing import Any, ClassVar, Literal

from collector.errors import InvadersError

MISSING = dataclasses.MISSING


def option(
    default: Any,
    help: str,
    *,
    minimum: float | None = None,
    above: float | None = None,
    maximum: float | None = None,
    below: float | None = None,
    also: tuple = (),
    nonempty: bool = False,
    flag: str | bool | None = None,
    named: str | None = None,
    formerly: str | None = None,
    absent: Any = MISSING,
    **cli: Any,
):
    """A setting: its default, its help text, and the range it must lie in (``minimum`` and
    ``maximum`` inclusive, ``above`` and ``below`` exclusive; ``also``: values allowed outside
    it, such as 0 for "off"; ``nonempty``: text that may not be empty). These are the only
    statement of the range: the flags, ``__post_init__`` and the checks of a saved file or a
    study table all read them.

    ``flag``: its command-line flag (default ``--field-name``; False: none, and a bad value is
    named by ``named`` (``the first episode``), else by the field). ``formerly``: the field's
    name in files saved before it was renamed (read as this field; its old flag is refused with
    a sentence naming the new one).
    ``absent``: the value a saved file that lacks the field ran with (a field added later whose
    default differs from the old behaviour); without it, the default. ``cli``: argparse
    keywords of its flag (``nargs``, ``action``, ``metavar``, ``type``) where the field's type
    does not say them. A list default is copied for each instance."""
    meta: dict[str, Any] = {"help": help, "cli": cli}
    meta.update(minimum=minimum, above=above, maximum=maximum, below=below)
    if also:
        meta["also"] = tuple(also)
    if nonempty:
        meta["nonempty"] = True
    if flag is not None:
        meta["flag"] = flag
    if named is not None:
        meta["named"] = named
    if formerly is not None:
        meta["formerly"] = formerly
    if absent is not MISSING:
        meta["absent"] = absent
    if isinstance(default, list):
        return dataclasses.field(default_factory=lambda: list(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def nested(
    kinds: Mapping[str, Settings],
    default: str,
    help: str,
    *,
    shared: tuple[str, ...] = (),
    hide: tuple[str, ...] = (),
    flag: str | None = None,
):
    """A setting that is itself a group of settings, one of several ``kinds`` (name -> that
    kind's default instance, e.g. ``{"a2c": A2CConfig(learning_rate=1e-4), "trpo":
    TRPOConfig()}``), annotated as their union (``A2CConfig | TRPOConfig``).

    Its flag (``--generator a2c|trpo``) picks the kind; the chosen kind's own fields are flags
    too, under their own names (a flag of another kind is refused). ``shared``: fields of the
    kinds that the enclosing group's fields of the same name set (GAIL's ``num_envs`` is its
    generator's), never flags of their own; ``hide``: fields of the kinds kept at the kind's
    default here, without a flag. Saved, it is ``{"kind": NAME, ...its fields}``."""
    meta = {"help": help, "kinds": dict(kinds), "shared": tuple(shared), "cli": {}}
    meta["hide"] = tuple(hide)
    if flag is not None:
        meta["flag"] = flag
    return dataclasses.field(default=kinds[default], metadata=meta)


class SettingError(InvadersError):
    """A value refused by its declaration: ``name`` (the field, dotted inside a nested group)
    and ``tail`` (``must be at least 1, not 0``), so that a reader of a file can name the
    value its own way; the message names it by its flag."""

    def __init__(self, named: str, name: str, tail: str):
        super().__init__(f"{named} {tail}")
        self.name, self.tail = name, tail


def flag_name(f: dataclasses.Field) -> str | None:
    """The command-line flag of a field: ``--num-envs``, unless it declares another, or None
    for a field without one."""
    flag = f.metadata.get("flag", f.metadata.get("cli", {}).get("flag"))
    if flag is False:
        return None
    return flag or "--" + f.name.replace("_", "-")


def _named(f: dataclasses.Field) -> str:
    return flag_name(f) or f.name


def check_value(f: dataclasses.Field, kind: Any, value: Any) -> str | None:
    """What is wrong with ``value`` for field ``f`` (of type ``kind``), as the end of a
    sentence (``must be at least 1, not 0``), or None if it has the type and lies in the
    range ``f`` declares."""
    meta = f.metadata
    if not _has_type(value, kind):
        return f"must be {_type_name(kind)}, not {value!r:.80}"
    if isinstance(value, float) and not math.isfinite(value):
        return f"must be a finite number, not {value}"
    if meta.get("nonempty") and isinstance(value, str) and not value:
        return "must not be empty"
    if not isinstance(value, int | float) or isinstance(value, bool):
        return None
    if value in meta.get("also", ()):
        return None
    lo, hi, above, below = (meta.get(k) for k in ("minimum", "maximum", "above", "below"))
    besides = "".join(f"{_number(v)} or " for v in meta.get("also", ()))
    for bound, words, outside in (
        (lo, "at least", lambda b: value < b),
        (hi, "at most", lambda b: value > b),
        (above, "above", lambda b: value <= b),
        (below, "below", lambda b: value >= b),
    ):
        if bound is not None and outside(bound):
            return f"must be {besides}{words} {_number(bound)}, not {_number(value)}"
    return None


def _number(value: float) -> str:
    """A bound or a value as a sentence writes it: ``1``, ``0.5``, ``2160000``, ``1e-08``."""
    if isinstance(value, int):
        return str(value) if abs(value) < 10**16 else f"{value:g}"
    if value.is_integer() and abs(value) < 1e16:
        return str(int(value))
    return f"{value:g}"


def check_field(f: dataclasses.Field, kind: Any, value: Any, what: str) -> None:
    """Refuse ``value`` for field ``f`` unless :func:`check_value` passes it; ``what`` names it
    in the sentence (a flag, or a file's field)."""
    tail = check_value(f, kind, value)
    if tail is not None:
        raise SettingError(what, f.name, tail)


def check_number(
    value: Any, what: str, *, minimum=None, maximum=None, above=None, below=None, kind=int
) -> Any:
    """A lone setting that is not a field of a group (``--workers``, ``--episodes`` of a
    function's argument): checked by the same rule and sentence. Returns ``value``."""
    f = dataclasses.field(
        metadata={"minimum": minimum, "maximum": maximum, "above": above, "below": below}
    )
    f.name = what
    check_field(f, kind, value, what)
    return value


def _has_type(value: Any, kind: Any) -> bool:
    origin = typing.get_origin(kind)
    if origin is Literal:
        return any(value == a and type(value) is type(a) for a in typing.get_args(kind))
    if origin in (list, tuple):
        item = typing.get_args(kind)[0]
        return isinstance(value, origin) and all(_has_type(v, item) for v in value)
    if origin in (typing.Union, types.UnionType):
        return any(_has_type(value, k) for k in typing.get_args(kind))
    if kind is type(None):
        return value is None
    if kind is bool:
        return isinstance(value, bool)
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if kind is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    return isinstance(value, kind)


def _type_name(kind: Any) -> str:
    if typing.get_origin(kind) is Literal:
        return " or ".join(repr(a) for a in typing.get_args(kind))
    names = {int: "a whole number", float: "a number", bool: "true or false", str: "text"}
    if typing.get_origin(kind) in (list, tuple):
        return f"a list of {_type_name(typing.get_args(kind)[0]).removeprefix('a ')}s"
    args = [a for a in typing.get_args(kind) if a is not type(None)] or [kind]
    if len(args) > 1:
        return " or ".join(_type_name(a) for a in args)
    if typing.get_origin(args[0]) in (list, tuple):
        return _type_name(args[0])
    return names.get(args[0], getattr(args[0], "__name__", str(kind)))


def check_fields(cls: type, **values: Any) -> None:
    """Check ``values`` against the declarations of ``cls``'s fields of those names, each named
    by its flag: for an object that carries settings of a group without being one (a built
    :class:`models.policy.HybridPolicy` carries its spec's lambda and temperature)."""
    fields = {f.name: f for f in _fields(cls)}
    for name, value in values.items():
        f = fields[name]
        check_field(f, _hints(cls)[name], value, flag_name(f) or f.metadata.get("named") or name)


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _fields(cls: type) -> tuple[dataclasses.Field, ...]:
    return dataclasses.fields(cls)


def _kind_name(f: dataclasses.Field, value: Any) -> str:
    return next(k for k, v in f.metadata["kinds"].items() if type(v) is type(value))


class Settings:
    """A frozen dataclass of declared settings (derive, decorate with
    ``@dataclass(frozen=True)``). ``__post_init__`` checks every field against its declaration,
    then :meth:`check`, the group's checks across fields (override it); nothing else checks."""

    #: how a field without a flag is named in a refusal: this, then the field's name
    unflagged: ClassVar[str] = ""

    def __post_init__(self) -> None:
        hints = _hints(type(self))
        for f in _fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if "kinds" in f.metadata:
                kinds = f.metadata["kinds"]
                if isinstance(value, str) and value in kinds:  # a kind by name: its defaults
                    value = kinds[value]
                    object.__setattr__(self, f.name, value)
                if not any(type(value) is type(k) for k in kinds.values()):
                    raise SettingError(
                        _named(f), f.name, f"must be one of {', '.join(kinds)}, not {value!r:.80}"
                    )
                shared = {k: getattr(self, k) for k in f.metadata["shared"]}
                shared = {k: v for k, v in shared.items() if hasattr(value, k)}
                if any(getattr(value, k) != v for k, v in shared.items()):
                    object.__setattr__(self, f.name, dataclasses.replace(value, **shared))
                continue
            named = flag_name(f) or f.metadata.get("named") or self.unflagged + f.name
            check_field(f, hints[f.name], value, named)
        self.check()

    def check(self) -> None:
        """Checks across fields (one sentence each); the fields themselves are checked."""

    def replace(self, **changes: Any) -> Any:
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]

    def to_saved(self) -> dict[str, Any]:
        """The fields as a JSON object (``config.json``, a manifest); a nested group as
        ``{"kind": NAME, ...}``. :meth:`from_saved` reads it back."""
        out: dict[str, Any] = {}
        for f in _fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if "kinds" in f.metadata:
                value = {"kind": _kind_name(f, value), **value.to_saved()}
            elif isinstance(value, tuple):
                value = list(value)
            out[f.name] = value
        return out

    # -- where a group comes from --------------------------------------------------------------
    @classmethod
    def from_flags(cls, args: argparse.Namespace, base: Settings | None = None) -> Any:
        """The group from the flags :func:`add_flags` added that ``args`` holds (a flag not
        given keeps ``base``'s value, else the default)."""
        values = {f.name: getattr(base, f.name) for f in _fields(cls)} if base else {}
        for f in _fields(cls):
            if "kinds" in f.metadata:
                values[f.name] = _nested_from_flags(f, args, values.get(f.name))
            elif hasattr(args, f.name):
                values[f.name] = getattr(args, f.name)
        return cls(**values)

    @classmethod
    def from_saved(cls, saved: Any, where: Any, prefix: str = "") -> Any:
        """The group from a saved object (a ``config.json``'s ``config``, a manifest's
        arguments, a recording's env config), each value checked against its declaration,
        named by ``where`` and the field (``runs/x/config.json: num_envs must be ...``).

        A field saved under its former name (``formerly``) is read as the field; a field the
        file lacks takes the value such files ran with (``absent``), else the default; a field
        this version does not know is refused."""
        if not isinstance(saved, dict):
            raise InvadersError(f"{where}: {prefix.rstrip('.') or 'config'!r} is not a JSON object")
        fields = _fields(cls)
        renamed = {f.metadata["formerly"]: f.name for f in fields if "formerly" in f.metadata}
        saved = {renamed.get(k, k): v for k, v in saved.items()}
        values: dict[str, Any] = {}
        for f in fields:
            if "kinds" in f.metadata:
                names = {g.name for g in fields}
                saved, values[f.name] = _nested_from_saved(f, saved, where, prefix, names)
        unknown = sorted(set(saved) - {f.name for f in fields})
        if unknown:
            what = f"{where} has settings" + (f" in {prefix.rstrip('.')}" if prefix else "")
            raise InvadersError(f"{what} this version does not know: {', '.join(unknown)}")
        hints = _hints(cls)
        for f in fields:
            if "kinds" in f.metadata:
                continue
            if f.name in saved:
                values[f.name] = _from_json(saved[f.name], hints[f.name])
            elif "absent" in f.metadata:
                values[f.name] = f.metadata["absent"]
            else:
                continue
            check_field(f, hints[f.name], values[f.name], f"{where}: {prefix}{f.name}")
        return _build(cls, values, where, lambda name, tail: f"{where}: {prefix}{name} {tail}")

    @classmethod
    def from_table(
        cls,
        table: Any,
        where: str,
        prefix: str = "",
        keys: Mapping[str, str] | None = None,
        base: Settings | None = None,
        only: Iterable[str] | None = None,
    ) -> Any:
        """The group from a table of a TOML file (a study file's ``[play]``): ``keys`` maps a
        table key to its field where they differ (``sticky`` -> ``repeat_action_probability``),
        ``only`` limits the fields a table may set; an unknown key is refused. A bad value is
        named ``where: prefix key`` (``study.toml: play.games must be ...``)."""
        if not isinstance(table, dict):
            raise InvadersError(f"{where}: {prefix.rstrip('.')} must be a table")
        keys = dict(keys or {})
        allowed = set(only) if only is not None else {f.name for f in _fields(cls)}
        by_field = {keys.get(k, k): k for k in table}
        key_of = {v: k for k, v in keys.items()}
        known = sorted(key_of.get(name, name) for name in allowed)
        unknown = sorted(k for k in table if keys.get(k, k) not in allowed)
        if unknown:
            raise InvadersError(
                f"{where}: [{prefix.rstrip('.')}] has keys this version does not know: "
                f"{', '.join(unknown)} (known: {', '.join(known)})"
            )
        values = {f.name: getattr(base, f.name) for f in _fields(cls)} if base else {}
        hints = _hints(cls)
        for f in _fields(cls):
            if f.name in by_field:
                values[f.name] = table[by_field[f.name]]
                named = f"{where}: {prefix}{by_field[f.name]}"
                check_field(f, hints[f.name], values[f.name], named)
        return _build(
            cls,
            values,
            where,
            lambda name, tail: f"{where}: {prefix}{by_field.get(name, name)} {tail}",
        )


def _from_json(value: Any, kind: Any) -> Any:
    """A JSON list where the field holds a tuple, as the tuple (JSON has no tuples)."""
    kinds = (
        typing.get_args(kind)
        if typing.get_origin(kind) in (typing.Union, types.UnionType)
        else (kind,)
    )
    if isinstance(value, list) and any(typing.get_origin(k) is tuple for k in kinds):
        return tuple(value)
    return value


def _build(cls: type, values: dict[str, Any], where: Any, named) -> Any:
    """``cls(**values)``, a refusal of its own checks named as the caller names its values
    (``named(field, tail)``), one of its checks across fields prefixed by ``where``."""
    try:
        return cls(**values)
    except SettingError as exc:
        raise InvadersError(named(exc.name, exc.tail)) from None
    except InvadersError as exc:
        raise InvadersError(f"{where}: {exc}") from None
    except TypeError as exc:
        raise InvadersError(f"{where} holds invalid settings ({exc})") from None


def _nested_from_flags(f: dataclasses.Field, args: argparse.Namespace, current: Any) -> Any:
    kinds = f.metadata["kinds"]
    kind = getattr(args, f.name, None)
    if kind is None:
        kind = _kind_name(f, current) if current is not None else _kind_name(f, f.default)
    value = current if current is not None and _kind_name(f, current) == kind else kinds[kind]
    own = {g.name for g in _fields(type(value))}
    for other_kind, other in kinds.items():
        for g in _fields(type(other)):
            dest = f"{f.name}.{g.name}"
            if hasattr(args, dest) and g.name not in own:
                raise InvadersError(
                    f"{flag_name(g)} is a setting of the {other_kind} {f.name}, not of the "
                    f"{kind} one; give {_named(f)} {other_kind} with it"
                )
    given = {
        g.name: getattr(args, f"{f.name}.{g.name}")
        for g in _fields(type(value))
        if hasattr(args, f"{f.name}.{g.name}")
    }
    return dataclasses.replace(value, **given)


def _nested_from_saved(
    f: dataclasses.Field, saved: dict, where: Any, prefix: str, parent: set[str]
) -> tuple[dict, Any]:
    """The nested group of field ``f`` from ``saved``, and ``saved`` without it. A file from
    before the group was nested holds the kind's name in the field and its settings beside the
    enclosing group's: those of the chosen kind are read as its own, those of another kind are
    checked and dropped (such files stored every kind's), and a ``None`` (the old "the kind's
    default") is dropped too."""
    kinds = f.metadata["kinds"]
    value = saved.get(f.name, MISSING)
    rest = {k: v for k, v in saved.items() if k != f.name}
    if isinstance(value, dict):
        body = dict(value)
        kind = body.pop("kind", None)
        if kind is None:  # a group saved without its kind: the one kind whose fields it has
            fits = [k for k, v in kinds.items() if set(body) <= {g.name for g in _fields(type(v))}]
            kind = fits[0] if len(fits) == 1 else None
        if kind not in kinds:
            raise InvadersError(
                f"{where}: {prefix}{f.name}.kind must be one of {', '.join(kinds)}, not {kind!r}"
            )
    elif value is MISSING or isinstance(value, str):
        kind = _kind_name(f, f.default) if value is MISSING else value
        if kind not in kinds:
            raise InvadersError(
                f"{where}: {prefix}{f.name} must be one of {', '.join(kinds)}, not {kind!r:.80}"
            )
        # the old layout: the kind's settings among the enclosing group's
        body = {}
        for other_kind, other in kinds.items():
            for g in _fields(type(other)):
                if g.name in rest and g.name not in parent and g.name not in f.metadata["shared"]:
                    v = rest[g.name]
                    if v is None and type(None) not in typing.get_args(_hints(type(other))[g.name]):
                        continue  # "the generator's default"
                    check_field(g, _hints(type(other))[g.name], v, f"{where}: {prefix}{g.name}")
                    if other_kind == kind:
                        body[g.name] = v
        for other in kinds.values():
            for g in _fields(type(other)):
                if g.name not in parent and g.name not in f.metadata["shared"]:
                    rest.pop(g.name, None)
    else:
        raise InvadersError(
            f"{where}: {prefix}{f.name} must be one of {', '.join(kinds)}, not {value!r:.80}"
        )
    cls = type(kinds[kind])
    defaults = kinds[kind].to_saved()
    merged = {k: v for k, v in defaults.items() if k not in body and k not in f.metadata["shared"]}
    merged = {k: v for k, v in merged.items() if k not in _absent_fields(cls)}
    built = cls.from_saved({**merged, **body}, where, f"{prefix}{f.name}.")
    return rest, built


def _absent_fields(cls: type) -> set[str]:
    return {g.name for g in _fields(cls) if "absent" in g.metadata}


def differences(a: Settings, b: Settings, skip: Iterable[str] = ()) -> list[str]:
    """The flags (or, without one, the names) of the fields whose values differ between two
    groups of one class, ``skip`` left out; inside a nested group of the same kind, its
    fields', else the flag that chooses the kind."""
    out = []
    for f in _fields(type(a)):
        if f.name in skip:
            continue
        x, y = getattr(a, f.name), getattr(b, f.name)
        if x == y:
            continue
        if "kinds" in f.metadata and type(x) is type(y):
            out += differences(x, y, f.metadata["shared"])
        else:
            out.append(_named(f))
    return out


# -- flags --------------------------------------------------------------------------------------
class _Renamed(argparse.Action):
    """A flag that was renamed: refused in one sentence that names the new one."""

    def __init__(self, option_strings, dest, new_flag: str = "", **kw):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kw)
        self.new_flag = new_flag

    def __call__(self, parser, namespace, values, option_string=None):
        raise InvadersError(f"{option_string} is now {self.new_flag}; give that instead")


def add_flags(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    cls: type,
    title: str | None = "hyperparameters",
    *,
    only: Iterable[str] | None = None,
    suppress: bool = True,
    defaults: Settings | None = None,
) -> None:
    """One flag per field of a :class:`Settings` group (``only``: these fields): its type,
    help and default; ``--x/--no-x`` for booleans, the choices of a ``Literal``, several values
    for a list, and whatever the field's ``cli`` keywords say (see :func:`option`). A nested
    group's flag chooses its kind, and each kind's fields are flags too. With ``suppress``
    (the default), an unset flag stays out of the namespace, so ``--resume`` can tell what was
    given and :meth:`Settings.from_flags` keeps the default."""
    g = parser.add_argument_group(title) if title is not None else parser
    base = defaults
    hints = _hints(cls)
    chosen = set(only) if only is not None else None
    for f in _fields(cls):
        if chosen is not None and f.name not in chosen:
            continue
        flag = flag_name(f)
        if flag is None:
            continue
        if "kinds" in f.metadata:
            _add_nested_flags(g, f)
            continue
        default = getattr(base, f.name) if base is not None else _default(f)
        kw = _flag_keywords(f, hints[f.name], default, suppress)
        g.add_argument(flag, **kw)
        if "formerly" in f.metadata:
            old = "--" + f.metadata["formerly"].replace("_", "-")
            g.add_argument(old, action=_Renamed, new_flag=flag, help=argparse.SUPPRESS)


def _default(f: dataclasses.Field) -> Any:
    return f.default if f.default is not MISSING else f.default_factory()  # type: ignore[misc]


def _shown(value: Any) -> str:
    return f"{value:,}" if type(value) is int else str(value)


def _flag_keywords(f: dataclasses.Field, kind: Any, default: Any, suppress: bool) -> dict:
    hidden = default is None or default == [] or default is False
    kw: dict[str, Any] = {
        "dest": f.name,
        "default": argparse.SUPPRESS if suppress else default,
        "help": f.metadata["help"] + ("" if hidden else f" (default {_shown(default)})"),
    }
    optional = typing.get_origin(kind) in (typing.Union, types.UnionType)
    base = next(a for a in typing.get_args(kind) if a is not type(None)) if optional else kind
    if kind is bool:
        kw["action"] = argparse.BooleanOptionalAction
    elif typing.get_origin(kind) is Literal:
        kw["choices"] = typing.get_args(kind)
    elif typing.get_origin(base) in (list, tuple):
        item = typing.get_args(base)[0]
        kw.update(type=item, nargs="+")
    else:
        kw["type"] = base
        kw["metavar"] = "N" if base is int else "X"
    kw.update({k: v for k, v in f.metadata.get("cli", {}).items() if k != "flag"})
    if kw.get("action") in ("append", "store_true"):
        kw.pop("nargs", None)
    if kw.get("action") == "store_true":
        kw.pop("type", None)
        kw.pop("metavar", None)
        if not suppress:
            kw["default"] = False
    return kw


def _add_nested_flags(g, f: dataclasses.Field) -> None:
    """``--generator KIND`` and each kind's fields, one flag per name (a name two kinds share,
    such as ``gamma``, is one flag whose help gives each kind's default)."""
    kinds = f.metadata["kinds"]
    default_kind = _kind_name(f, f.default)
    g.add_argument(
        flag_name(f),
        dest=f.name,
        choices=tuple(kinds),
        default=argparse.SUPPRESS,
        help=f"{f.metadata['help']} (default {default_kind})",
    )
    by_name: dict[str, list[tuple[str, dataclasses.Field, Any]]] = {}
    for kind, instance in kinds.items():
        for h in _fields(type(instance)):
            if h.name in f.metadata["shared"] + f.metadata["hide"] or flag_name(h) is None:
                continue
            by_name.setdefault(h.name, []).append((kind, h, instance))
    for name, entries in by_name.items():
        kind, h, instance = entries[0]
        hint = _hints(type(instance))[name]
        kw = _flag_keywords(h, hint, None, True)
        which = " and ".join(k for k, _, _ in entries)
        defaults = "; ".join(f"{k}: {_shown(getattr(i, name))}" for k, _, i in entries)
        kw["help"] = f"{which} {f.name}: {h.metadata['help']} (default {defaults})"
        kw["dest"] = f"{f.name}.{name}"
        g.add_argument(flag_name(h), **kw)
