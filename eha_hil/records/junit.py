"""JUnit XML of a command's checks, for CI (``scorecard --junit FILE``, ``demo --junit FILE``).

One ``<testsuite>`` (its name, ``tests``, ``failures``, ``errors``, ``skipped`` and ``time``)
with one ``<testcase>`` per check: passing ones empty, a failing one with
``<failure message=...>`` (the message says what was measured against what), a check that does
not apply to the run with ``<skipped message=...>``. ``<properties>`` carry figures the run
reports without judging them. Standard library only (xml.etree.ElementTree).
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Check:
    """One testcase: ``failure`` (the message) if it failed, ``skipped`` (why) if it did not
    apply, neither if it passed."""

    classname: str
    name: str
    failure: str | None = None
    skipped: str | None = None


def suite_element(name: str, checks: list[Check], time_s: float | None = None,
                  properties: dict | None = None) -> ET.Element:
    failures = sum(c.failure is not None for c in checks)
    skipped = sum(c.skipped is not None and c.failure is None for c in checks)
    suite = ET.Element("testsuite", {
        "name": name, "tests": str(len(checks)), "failures": str(failures), "errors": "0",
        "skipped": str(skipped), "time": f"{time_s or 0.0:.3f}"})
    if properties:
        props = ET.SubElement(suite, "properties")
        for key, value in properties.items():
            ET.SubElement(props, "property", {"name": key, "value": _text(value)})
    for c in checks:
        case = ET.SubElement(suite, "testcase", {"classname": c.classname, "name": c.name,
                                                 "time": "0"})
        if c.failure is not None:
            ET.SubElement(case, "failure", {"message": c.failure, "type": "failure"}
                          ).text = c.failure
        elif c.skipped is not None:
            ET.SubElement(case, "skipped", {"message": c.skipped})
    return suite


def write_junit(path: str | Path, name: str, checks: list[Check], time_s: float | None = None,
                properties: dict | None = None) -> None:
    """The suite to ``path``, whole or not at all: written beside it, flushed, synced and
    closed on every path out, then moved over it."""
    tree = ET.ElementTree(suite_element(name, checks, time_s, properties))
    ET.indent(tree)
    path = Path(path)
    partial = path.with_name(f".{path.name}.partial")
    try:
        with open(partial, "wb") as fh:
            tree.write(fh, encoding="utf-8", xml_declaration=True)
            fh.write(b"\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)


def _text(value) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list | tuple):
        return ",".join(map(_text, value))
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)
