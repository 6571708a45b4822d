"""The configuration reference, generated from the configuration's own definitions.

Every key of the file of ``eha-hil run`` is a dataclass field declared with
:func:`eha_hil.config.setting` (default, help, range or choices); the tables are
:data:`eha_hil.settings.TABLES`. From them this module writes

- ``docs/configuration.md``: one section per table, one row per key (key, type, default,
  range or choices, help), after a short account of how the file is read and refused;
- ``tools/gateway.toml``: the example configuration, every key at its default with its help
  as a comment (keys with no default a file can spell, and [plant] keys other than
  ``fidelity``, commented out), and :data:`EXAMPLE` the values it deliberately sets otherwise.

A key without help is refused by name (:class:`MissingHelp`): the reference cannot be written
without it. tests/test_config_reference.py fails when the files on disk differ from what this
module writes, and holds every declared range against the check that enforces it.

    python -m eha_hil.config_reference --write   # rewrite both files
    python -m eha_hil.config_reference --check   # exit 1 with a diff when either differs
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import json
import math
import sys
import textwrap
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from eha_hil.config import Setting, setting_of
from eha_hil.model import FIDELITIES, PlantConfig
from eha_hil.settings import RUN_KEYS, TABLES, RunSettings

ROOT = Path(__file__).resolve().parents[1]
DOCS = Path("docs/configuration.md")
EXAMPLE_FILE = Path("tools/gateway.toml")
COMMAND = "python -m eha_hil.config_reference --write"

#: What the example sets otherwise than the default, deliberately, and why.
EXAMPLE: dict[str, tuple[Any, str]] = {
    "bus.interface": ("socketcan", ('the example is a real bus; the default "virtual" is '
                                    "python-can's in-process bus, for tests and the simulator")),
    "bus.channel": ("can0", 'the SocketCAN adapter; the default is "eha0"'),
}

#: Tables whose defaults come from a preset one of their keys picks: the selector, the presets
#: by name. The example writes the other keys commented out (set, they override the preset).
PRESET_TABLES = {"plant": ("fidelity",
                           {f: (lambda f=f: PlantConfig.preset(f)) for f in FIDELITIES})}


class MissingHelp(ValueError):
    """A key of the configuration file is declared without a help text."""


@dataclasses.dataclass(frozen=True)
class Key:
    table: str                # "timing", "gateway.jerk_limits"
    name: str
    type: str
    default: Any
    setting: Setting

    @property
    def dotted(self) -> str:
        return f"{self.table}.{self.name}"

    @property
    def is_table(self) -> bool:
        return self.type == "table"


@dataclasses.dataclass(frozen=True)
class Table:
    name: str
    help: str
    keys: tuple[Key, ...]


# -- what the code declares ------------------------------------------------------------------
def type_name(annotation: Any) -> str:
    """The TOML type of a field's annotation, in words."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        return " or ".join(type_name(a) for a in args)
    if origin is tuple:
        args = typing.get_args(annotation)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"array of {type_name(args[0])}s"
        return f"array of {len(args)} {type_name(args[0])}s"
    if origin is dict or annotation is dict or dataclasses.is_dataclass(annotation):
        return "table"
    names = {float: "number", int: "integer", str: "string", bool: "boolean"}
    if annotation not in names:
        raise TypeError(f"no TOML type for {annotation!r}")
    return names[annotation]


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def table_keys(cls: type, table: str, *, names: tuple[str, ...] | None = None,
               borrowed: Mapping[str, Setting] | None = None) -> tuple[list[Key], list[Table]]:
    """The keys of ``cls`` read from ``table`` (those in ``names``, if given), and the nested
    tables below it; the help of a class that declares none may come from ``borrowed``."""
    hints = typing.get_type_hints(cls)
    table_classes = {c for c, _ in TABLES.values()}
    fields = [f for f in dataclasses.fields(cls) if f.init]
    if borrowed is not None:
        stale = set(borrowed) - {f.name for f in fields}
        if stale:
            raise MissingHelp(f"{table}: help given for no such key: {', '.join(sorted(stale))}")
    keys: list[Key] = []
    nested: list[Table] = []
    for f in fields:
        if names is not None and f.name not in names:
            continue
        annotation = hints[f.name]
        if annotation in table_classes:
            continue          # a table of its own ([timing], ...), not a key of this one
        described = setting_of(f) or (borrowed or {}).get(f.name)
        if described is None:
            raise MissingHelp(f"{table}.{f.name}: no help text; declare the field with "
                              f"eha_hil.config.setting(default, help=...) in "
                              f"{cls.__module__}.{cls.__qualname__}, then run {COMMAND}")
        if dataclasses.is_dataclass(annotation):
            inner, deeper = table_keys(annotation, f"{table}.{f.name}", borrowed=described.keys)
            nested += [Table(f"{table}.{f.name}", described.help, tuple(inner)), *deeper]
            continue
        if _default(f) is None and described.file_default is None and described.example is None:
            raise MissingHelp(f"{table}.{f.name}: a default of None needs file_default= or "
                              f"example= for the example file")
        keys.append(Key(table, f.name, type_name(annotation), _default(f), described))
    return keys, nested


def reference() -> list[Table]:
    """Every table of the configuration file, in order, with every key."""
    out = []
    for name, (cls, help_text) in TABLES.items():
        keys, nested = table_keys(cls, name)
        if name == "gateway":
            keys += table_keys(RunSettings, name, names=RUN_KEYS)[0]
        out += [Table(name, help_text, tuple(keys)), *nested]
    return out


def all_keys() -> list[Key]:
    return [k for t in reference() for k in t.keys]


# -- rendering -------------------------------------------------------------------------------
def toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML literal for {v!r}")


def _preset_values(key: Key) -> dict[str, Any]:
    """The default of ``key`` in each preset of its table that differs from the default."""
    if key.table not in PRESET_TABLES:
        return {}
    selector, presets = PRESET_TABLES[key.table]
    if key.name == selector:
        return {}
    values = {name: getattr(make(), key.name) for name, make in presets.items()}
    return {name: v for name, v in values.items() if v != key.default}


def default_text(key: Key) -> str:
    s = key.setting
    if key.is_table:
        return "empty" if not key.default else f"`{key.default!r}`"
    if s.file_default is not None:
        return f"`{toml_value(s.file_default)}`"
    if key.default is None:
        return s.default_doc or "none"
    text = f"`{toml_value(key.default)}`"
    presets = _preset_values(key)
    if presets:
        text += " (" + ", ".join(f"{name}: `{toml_value(v)}`" for name, v in presets.items()) + ")"
    return text


def accepted_text(key: Key, *, markdown: bool = True) -> str:
    """The range or choices of a key, and what other keys decide, in words."""
    s = key.setting
    quote = (lambda t: f"`{t}`") if markdown else (lambda t: t)
    parts = []
    if s.choices is not None:
        parts.append(", ".join(quote(c) for c in s.choices))
    if s.range is not None:
        parts.append(str(s.range))
    if s.note:
        parts.append(s.note)
    return "; ".join(parts)


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


INTRO = """\
# Configuration reference

<!-- Generated by `{command}` from the definitions in code
     (eha_hil.config.setting on each field; the tables are eha_hil.settings.TABLES).
     Do not edit: tests/test_config_reference.py fails when this file differs from them. -->

`eha-hil run --config FILE` reads one TOML file (so do `demo`, `sim`, `monitor`, `log`,
`reset`, `commission` and `bench` with `--config`). Its tables are listed below; every key is
optional and takes its default when left out. `tools/gateway.toml` is a complete example,
every key at its default.

How the file is refused:

- an unknown table or key is refused, so that a typo never falls back to a default unnoticed;
- a value of the wrong type, out of its range or not one of its choices is refused, naming
  the dotted key and the reason (`timing.rate_hz: must be a finite number > 0, got -5.0`);
  `run` exits 2 before it opens the bus;
- `eha-hil check-config FILE` checks everything `run` would and lists every problem, one line
  each with its dotted key; then the DBC, the stability check for the configured rate and
  timing and, with `realtime = "required"`, whether it is granted. Exit 0: fine, 2: refused,
  3: refused by the stability check. The service runs it as `ExecStartPre=`.

Command-line options (`--interface`, `--channel`, `--bitrate`, `--duration`, `--log`) override
the file's values.

Types: *number* is a TOML float or integer. Ranges: `[a, b]` includes both ends, `(a, b]`
excludes `a`, `a..b` are integers; `> 0` and `>= 0` are finite unless "inf allowed" is said.
Where a range is given, `nan` is refused. What a key's value may be against other keys is said
in words after its range; such a refusal names the key said there.
"""


def markdown() -> str:
    out = [INTRO.format(command=COMMAND)]
    for table in reference():
        out += [f"## [{table.name}]", "", table.help, "",
                "| Key | Type | Default | Range / choices | Description |",
                "|-----|------|---------|-----------------|-------------|"]
        for k in table.keys:
            out.append(f"| `{k.name}` | {k.type} | {_cell(default_text(k))} | "
                       f"{_cell(accepted_text(k))} | {_cell(k.setting.help)} |")
        out.append("")
    n = len(all_keys())
    out.append(f"{n} keys in {len(reference())} tables.")
    return "\n".join(out) + "\n"


def _comment(text: str, indent: str = "# ") -> list[str]:
    return textwrap.wrap(text, 99, initial_indent=indent, subsequent_indent=indent,
                         break_long_words=False, break_on_hyphens=False)


def example_toml() -> str:
    out = [*_comment("eha-hil gateway settings: `eha-hil run --config FILE`; `eha-hil "
                     "check-config FILE` checks a file as run would. An unknown key or a bad "
                     "value refuses to start, naming the key and the reason."),
           *_comment(f"Generated by `{COMMAND}` from the definitions in code: every key at "
                     "its default, with its help; docs/configuration.md is the reference. Copy "
                     "it to change it."),
           *_comment("Commented out: keys whose default a file cannot spell (with an example "
                     "value), and the [plant] keys other than fidelity: they come from the "
                     "preset fidelity picks, and each one set overrides it."),
           "# Not at the default, deliberately:"]
    for dotted, (value, why) in EXAMPLE.items():
        out += _comment(f"{dotted} = {toml_value(value)}: {why}.", "#   ")
    for table in reference():
        out += ["", f"[{table.name}]", *_comment(table.help)]
        subtables = [k for k in table.keys if k.is_table]
        for k in [k for k in table.keys if not k.is_table] + subtables:
            s = k.setting
            out.append("")
            out += _comment(s.help)
            accepted = accepted_text(k, markdown=False)
            if accepted:
                out += _comment(f"Accepted: {accepted}.")
            if k.is_table:
                out.append(f"# [{k.dotted}]")
                continue
            value, commented = k.default, False
            if k.dotted in EXAMPLE:
                value = EXAMPLE[k.dotted][0]
                out.append(f"# Default: {toml_value(k.default)}; this example: see the top.")
            elif k.default is None and s.file_default is not None:
                value = s.file_default
            elif k.default is None:
                value, commented = s.example, True
                out.append(f"# Default: {s.default_doc or 'none'}.")
            elif k.table in PRESET_TABLES and k.name != PRESET_TABLES[k.table][0]:
                commented = True
                presets = _preset_values(k)
                if presets:
                    out.append("# (the realistic preset's; " + ", ".join(
                        f"{name}: {toml_value(v)}" for name, v in presets.items()) + ")")
            out.append(f"{'# ' if commented else ''}{k.name} = {toml_value(value)}")
    return "\n".join(out) + "\n"


def generated() -> dict[Path, str]:
    """Each generated file (relative to the repository) and its text."""
    return {DOCS: markdown(), EXAMPLE_FILE: example_toml()}


def differences(root: Path = ROOT) -> list[str]:
    """A unified diff for every generated file that differs on disk; empty when all agree."""
    out = []
    for rel, text in generated().items():
        path = root / rel
        on_disk = path.read_text() if path.exists() else ""
        if on_disk != text:
            diff = difflib.unified_diff(on_disk.splitlines(keepends=True),
                                        text.splitlines(keepends=True),
                                        f"{rel} (on disk)", f"{rel} (from the code)")
            out.append("".join(diff) or f"{rel}: missing\n")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m eha_hil.config_reference",
                                description=__doc__.split("\n\n")[0])
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--write", action="store_true", help=f"rewrite {DOCS} and {EXAMPLE_FILE}")
    mode.add_argument("--check", action="store_true",
                      help="exit 1 with a diff when either differs from the code")
    p.add_argument("--root", type=Path, default=ROOT, help="the repository (default: %(default)s)")
    args = p.parse_args(argv)
    try:
        files = generated()
    except MissingHelp as err:
        print(f"config_reference: {err}", file=sys.stderr)
        return 2
    if args.write:
        for rel, text in files.items():
            (args.root / rel).parent.mkdir(parents=True, exist_ok=True)
            (args.root / rel).write_text(text)
            print(f"wrote {rel}")
        return 0
    diffs = differences(args.root)
    for d in diffs:
        sys.stdout.write(d)
    if diffs:
        print(f"config_reference: out of date; run {COMMAND}", file=sys.stderr)
        return 1
    print(f"{DOCS} and {EXAMPLE_FILE} agree with the code")
    return 0


if __name__ == "__main__":
    sys.exit(main())
