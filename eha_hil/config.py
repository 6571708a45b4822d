"""Typed configuration: dataclasses filled from TOML tables, refusing bad values by name.

Every configuration object of eha-hil is a frozen dataclass whose ``__post_init__`` validates its
fields with the helpers below. A bad value raises :class:`ConfigError` naming the dotted field and
the reason, so that a service refuses to start with a message an operator can act on.

Each field that is a key of a configuration file is declared with :func:`setting`: its default,
a help text and, where its check has one, the range or the choices it accepts. The check stays in
``__post_init__``; docs/configuration.md and tools/gateway.toml are generated from these
declarations (``python -m eha_hil.config_reference``), and tests/test_config_reference.py holds
each declared range against the check.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type or out of range."""

    def __init__(self, field: str, reason: str):
        self.field = field
        self.reason = reason
        super().__init__(f"{field}: {reason}")

    def __reduce__(self):
        # rebuilt from both arguments where it crosses processes (a pool's worker)
        return type(self), (self.field, self.reason)


def require_positive(field: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(field, f"must be a finite number > 0, got {value!r}")


def require_non_negative(field: str, value: float, *, allow_inf: bool = False) -> None:
    ok = value >= 0 and (allow_inf or math.isfinite(value)) and not math.isnan(value)
    if not ok:
        bound = "a number >= 0 (inf allowed)" if allow_inf else "a finite number >= 0"
        raise ConfigError(field, f"must be {bound}, got {value!r}")


def require_finite(field: str, value: float) -> None:
    if not math.isfinite(value):
        raise ConfigError(field, f"must be a finite number, got {value!r}")


def require_choice(field: str, value: str, choices: Iterable[str]) -> None:
    choices = tuple(choices)
    if value not in choices:
        raise ConfigError(field, f"must be one of {', '.join(choices)}; got {value!r}")


@dataclasses.dataclass(frozen=True)
class Range:
    """The numbers a setting accepts, as its check decides: ``lo`` to ``hi``, each end open or
    closed, and ``also`` the values accepted besides (``-1`` for "no request", ``"auto"``).
    An end at ``-inf``/``inf`` is no bound: closed if an infinite value itself is accepted."""

    lo: float = -math.inf
    hi: float = math.inf
    lo_open: bool = False
    hi_open: bool = False
    also: tuple[Any, ...] = ()

    def __str__(self) -> str:
        lo, hi = self.lo, self.hi
        if math.isfinite(lo) and math.isfinite(hi):
            if isinstance(lo, int) and isinstance(hi, int) and not (self.lo_open or self.hi_open):
                text = f"{lo}..{hi}"
            else:
                text = (f"{'(' if self.lo_open else '['}{_num(lo)}, {_num(hi)}"
                        f"{')' if self.hi_open else ']'}")
        elif math.isfinite(lo):
            text = f"{'>' if self.lo_open else '>='} {_num(lo)}"
        elif math.isfinite(hi):
            text = f"{'<' if self.hi_open else '<='} {_num(hi)}"
        else:
            text = "finite" if self.lo_open and self.hi_open else "any number"
        if not self.hi_open and hi == math.inf:
            text += " (inf allowed)"
        if self.also:
            text += "".join(f", or {_literal(v)}" for v in self.also)
        return text


def between(lo: float, hi: float) -> Range:
    """``lo <= value <= hi``."""
    return Range(lo, hi)


def at_least(lo: float, *, inf: bool = False) -> Range:
    """``value >= lo``, finite unless ``inf``."""
    return Range(lo, math.inf, hi_open=not inf)


def above(lo: float, *, inf: bool = False) -> Range:
    """``value > lo``, finite unless ``inf``."""
    return Range(lo, math.inf, lo_open=True, hi_open=not inf)


FINITE = Range(-math.inf, math.inf, lo_open=True, hi_open=True)


def _num(x: float) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


def _literal(v: Any) -> str:
    return f'"{v}"' if isinstance(v, str) else _num(v) if isinstance(v, int | float) else repr(v)


@dataclasses.dataclass(frozen=True)
class Setting:
    """What a key of a configuration file is for: the metadata :func:`setting` attaches."""

    help: str
    range: Range | None = None
    choices: tuple[str, ...] | None = None
    note: str | None = None         # what only other keys decide ("< 1/rate_hz"), in words
    # A default of None has no TOML spelling: ``file_default`` is the value that means the same
    # in a file (duration_s = 0), else ``default_doc`` says it in words and an example shows
    # the key commented out with ``example``.
    file_default: Any = None
    default_doc: str | None = None
    example: Any = None
    keys: Mapping[str, Setting] | None = None   # a nested table whose class has no help


def describe(help: str, *, range: Range | tuple[float, float] | None = None,
             choices: Iterable[str] | None = None, note: str | None = None,
             file_default: Any = None, default_doc: str | None = None, example: Any = None,
             keys: Mapping[str, Setting] | None = None) -> Setting:
    """The description of one key (see :func:`setting`)."""
    if not (isinstance(help, str) and help.strip()):
        raise ValueError("a setting needs a help text")
    if isinstance(range, tuple):
        range = between(*range)
    return Setting(" ".join(help.split()), range, None if choices is None else tuple(choices),
                   note, file_default, default_doc, example, keys)


def setting(default: Any = dataclasses.MISSING, *, factory: Any = dataclasses.MISSING,
            help: str, **described: Any) -> Any:
    """A dataclass field that is a key of a configuration file: ``default`` (or ``factory``)
    as with :func:`dataclasses.field`, ``help`` and, as its check in ``__post_init__`` has them,
    ``range=(lo, hi)`` (inclusive; :func:`at_least`, :func:`above`, :class:`Range` for other
    ends) or ``choices=``. They describe the check; they do not replace it."""
    metadata = {"setting": describe(help, **described)}
    if factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=factory, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def setting_of(f: dataclasses.Field) -> Setting | None:
    """The :class:`Setting` of a dataclass field, or None if it was declared without one."""
    return f.metadata.get("setting")


_KINDS = {float: "a number", int: "an integer", str: "a string", bool: "true or false"}


def _coerce(field: str, value: Any, annotation: Any) -> Any:
    """Check a TOML value against a dataclass field annotation (float, int, str, bool, tuples)."""
    origin = typing.get_origin(annotation)
    if origin is typing.Union or origin is getattr(__import__("types"), "UnionType", None):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if value is None:
            return None
        # a choice of types (``float | str``: a number or a word): the first that takes it;
        # what the value means is the dataclass's own check
        if len(args) == 1:
            return _coerce(field, value, args[0])
        for arg in args:
            try:
                return _coerce(field, value, arg)
            except ConfigError:
                pass
        kinds = " or ".join(_KINDS.get(a, getattr(a, "__name__", str(a))) for a in args)
        raise ConfigError(field, f"must be {kinds}, got {type(value).__name__} {value!r}")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(field, f"must be a list, got {type(value).__name__}")
        item_type = typing.get_args(annotation)[0]
        return tuple(_coerce(f"{field}[{i}]", v, item_type) for i, v in enumerate(value))
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(field, f"must be a number, got {type(value).__name__} {value!r}")
        return float(value)
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(field, f"must be an integer, got {type(value).__name__} {value!r}")
        return value
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(field, f"must be true or false, got {value!r}")
        return value
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(field, f"must be a string, got {type(value).__name__} {value!r}")
        return value
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, Mapping):
            raise ConfigError(field, f"must be a table, got {type(value).__name__}")
        return from_mapping(annotation, value, prefix=field)
    return value


def from_mapping(cls: type[T], values: Mapping[str, Any], *, prefix: str = "",
                 base: T | None = None) -> T:
    """Build dataclass ``cls`` from a mapping, on top of ``base`` (or the class defaults).

    Unknown keys are refused (a typo must not silently fall back to a default).
    """
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    dotted = (prefix + ".") if prefix else ""
    for key in values:
        if key not in names:
            raise ConfigError(f"{dotted}{key}", f"unknown key (known: {', '.join(sorted(names))})")
    changes = {}
    for key, raw in values.items():
        field_name = f"{dotted}{key}"
        annotation = hints[key]
        if base is not None and dataclasses.is_dataclass(annotation) and isinstance(raw, Mapping):
            changes[key] = from_mapping(annotation, raw, prefix=field_name, base=getattr(base, key))
        else:
            changes[key] = _coerce(field_name, raw, annotation)
    try:
        if base is not None:
            return dataclasses.replace(base, **changes)
        return cls(**changes)
    except ConfigError as err:
        if prefix and not err.field.startswith(dotted):
            raise ConfigError(f"{dotted}{err.field}", err.reason) from None
        raise


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file, turning syntax errors into a ConfigError naming the file."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(str(path), "file not found") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(str(path), f"not valid TOML: {err}") from None


def table_errors(cls: type, values: Any, *, prefix: str, base: Any = None) -> list[ConfigError]:
    """Every problem of a TOML table for dataclass ``cls``, not just the first (check-config).

    Each key is checked on its own (on top of ``base`` or the defaults), nested tables key by
    key as well; a key refused on its own is tried again together with the keys that passed,
    since a value may be refused only against a default its neighbour changes (a brake zone
    against the default soft limits). When every key passes, the whole table is checked for
    what only the combination decides.
    """
    if not isinstance(values, Mapping):
        return [ConfigError(prefix, f"must be a table, got {type(values).__name__}")]
    hints = typing.get_type_hints(cls)
    dotted = f"{prefix}."
    suspects: dict[str, ConfigError] = {}
    nested: list[ConfigError] = []
    for key, raw in values.items():
        annotation = hints.get(key)
        if dataclasses.is_dataclass(annotation) and isinstance(raw, Mapping):
            errs = table_errors(annotation, raw, prefix=dotted + key,
                                base=getattr(base, key) if base is not None else None)
            if errs:
                nested += errs
                continue
        try:
            from_mapping(cls, {key: raw}, prefix=prefix, base=base)
        except ConfigError as err:
            suspects[key] = err
    passed = {k: v for k, v in values.items() if k not in suspects}
    errors = list(nested)
    for key, err in suspects.items():
        try:
            from_mapping(cls, {**passed, key: values[key]}, prefix=prefix, base=base)
        except ConfigError as again:
            # refused with the keys that passed too: what the combination says, which names
            # the key at fault where a check spans two (a node ID the drive's too)
            errors.append(again)
    if not errors:
        try:
            from_mapping(cls, values, prefix=prefix, base=base)
        except ConfigError as err:
            errors.append(err)
    return errors
