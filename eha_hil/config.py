"""Typed configuration: dataclasses filled from TOML tables, refusing bad values by name.

Every configuration object of eha-hil is a frozen dataclass whose ``__post_init__`` validates its
fields with the helpers below. A bad value raises :class:`ConfigError` naming the dotted field and
the reason, so that a service refuses to start with a message an operator can act on.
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
            errors.append(again if again.field == err.field else err)
    if not errors:
        try:
            from_mapping(cls, values, prefix=prefix, base=base)
        except ConfigError as err:
            errors.append(err)
    return errors
