"""The JSON schemas of the commands' ``--json`` output, one per command.

``<command>.json`` here is a JSON Schema (draft 2020-12) whose ``$id`` is
``eha-hil/<command>/<major>``, the value of the output's own top-level ``schema`` key. Objects
with fixed keys list them all (``additionalProperties: false``), so that a key renamed, added or
removed without its schema fails the tests; maps keyed by data (frame names, corners, cases)
give the schema of their values. A change that a reader of the old output cannot take raises
the major.

    from eha_hil.schemas import schema_for, validate
    validate("simulate", payload)     # jsonschema.ValidationError where it does not conform

``validate`` needs ``jsonschema`` (in the ``test`` extra); ``schema_for`` needs nothing.
"""

from __future__ import annotations

import json
import math
from functools import cache
from importlib import resources
from typing import Any

MAJOR = 1
DIALECT = "https://json-schema.org/draft/2020-12/schema"


def schema_id(command: str, major: int = MAJOR) -> str:
    """The value of an output's ``schema`` key, and its schema's ``$id``."""
    return f"eha-hil/{command}/{major}"


def commands() -> tuple[str, ...]:
    """Every command with a schema here, sorted."""
    return tuple(sorted(p.name.removesuffix(".json") for p in resources.files(__name__).iterdir()
                        if p.name.endswith(".json")))


@cache
def _text(command: str) -> str:
    try:
        return resources.files(__name__).joinpath(f"{command}.json").read_text(encoding="utf-8")
    except FileNotFoundError:
        raise KeyError(f"no schema for {command!r}; known: {', '.join(commands())}") from None


def schema_for(command: str) -> dict:
    """The schema of ``eha-hil <command> --json`` (a fresh copy)."""
    return json.loads(_text(command))


def validate(command: str, payload: dict) -> None:
    """Check ``payload`` (a command's output, as printed or as its builder returns it: tuples,
    numpy scalars and non-finite floats are taken as the CLI prints them) against its schema;
    raises ``jsonschema.ValidationError`` naming the first key that does not conform."""
    try:
        import jsonschema
    except ImportError:
        raise ImportError("eha_hil.schemas.validate needs the jsonschema package: "
                          "pip install 'jsonschema>=4.18' (it is in eha-hil's test extra)"
                          ) from None
    jsonschema.Draft202012Validator(schema_for(command)).validate(_as_printed(payload))


def _as_printed(x: Any) -> Any:
    """What ``eha_hil.cli.common.print_json`` writes of ``x``."""
    if isinstance(x, dict):
        return {k: _as_printed(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_as_printed(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if hasattr(x, "item") and callable(x.item):
        return _as_printed(x.item())
    return x
