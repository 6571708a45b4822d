"""The configuration reference and the example file are what the code declares, and the ranges
they state are the ones the loader enforces.

docs/configuration.md and tools/gateway.toml are generated (``python -m eha_hil.config_reference
--write``) from each field's :func:`eha_hil.config.setting`; a key added without regenerating,
or without help, fails here. Every declared numeric range is tried at its ends: a value just
outside is refused by the loader naming that dotted key (and by check-config, the same key), an
inclusive end is accepted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from eha_hil import config_reference as ref
from eha_hil.cli import main
from eha_hil.config import ConfigError, setting
from eha_hil.settings import RunSettings, load_settings, settings_errors, settings_from_mapping

ROOT = Path(__file__).resolve().parents[1]
try:
    KEYS, UNDOCUMENTED = ref.all_keys(), None
except ref.MissingHelp as err:      # failed by the first test below, by name
    KEYS, UNDOCUMENTED = [], err
RANGED = [k for k in KEYS if k.setting.range is not None]
CHOSEN = [k for k in KEYS if k.setting.choices is not None]
# what a choice needs of other keys to be accepted, as its key's note says
ODRIVE = ROOT / "examples" / "dbc-drive"
CHOICE_NEEDS = {("gateway.gains", "paper"): {"gateway": {"controller": "pid"}},
                ("drive.profile", "dbc"): {
                    "drive": {"dbc": {"files": [str(ODRIVE / "odrive-cansimple.dbc"),
                                                str(ODRIVE / "linear-encoder.dbc")],
                                      "command": "Set_Input_Vel.Input_Vel",
                                      "command_per_rad_s": 0.159155,
                                      "position": "LinEnc_Position.Position",
                                      "position_m_per_unit": 1e-6}},
                    "timing": {"age_source": "receive"}},
                ("drive.profile", "cia402"): {
                    "drive": {"cia402": {"eds": str(ROOT / "examples" / "cia402"
                                                    / "eha-cia402-drive.eds"),
                                         "velocity_per_rad_s": 651.899,
                                         "position_m_per_unit": 1e-6}},
                    "timing": {"age_source": "receive"}}}


def _doc(dotted: str, value: Any, base: dict | None = None) -> dict:
    """The configuration document setting one dotted key (on top of ``base``)."""
    *tables, name = dotted.split(".")
    doc = {t: dict(v) for t, v in (base or {}).items()}
    inner = doc
    for t in tables:
        inner = inner.setdefault(t, {})
    inner[name] = value
    return doc


def _refused_as(doc: dict) -> tuple[str, list[str]]:
    """The dotted key the loader refuses ``doc`` with, and those check-config names."""
    with pytest.raises(ConfigError) as err:
        settings_from_mapping(doc)
    return err.value.field, [e.field for e in settings_errors(doc)]


def _accepts(doc: dict) -> None:
    settings_from_mapping(doc)
    assert settings_errors(doc) == []


def _typed(key: ref.Key, x: float) -> float | int:
    return int(x) if key.type == "integer" else float(x)


def _outside(key: ref.Key) -> list[float | int]:
    """The values just outside the declared range: beyond each finite end (the end itself if
    open), an infinite end that is open, nan for a number."""
    r, integer = key.setting.range, key.type == "integer"
    out = []
    for end, is_open, away in ((r.lo, r.lo_open, -1), (r.hi, r.hi_open, +1)):
        if math.isinf(end):
            if is_open and not integer:
                out.append(end)
            continue
        if is_open:
            value = end
        elif integer:
            value = end + away
            while value in r.also:
                value += away
        else:
            value = math.nextafter(end, away * math.inf)
        out.append(_typed(key, value))
    if not integer:
        out.append(math.nan)
    return out


def _inclusive_ends(key: ref.Key) -> list[Any]:
    r = key.setting.range
    ends = [_typed(key, end) if math.isfinite(end) else end
            for end, is_open in ((r.lo, r.lo_open), (r.hi, r.hi_open))
            if not is_open and not (math.isinf(end) and key.type == "integer")]
    return ends + list(r.also)


# -- (1) the files are what the code declares -----------------------------------------------
def test_every_key_of_the_file_has_help():
    if UNDOCUMENTED is not None:
        pytest.fail(f"a key without help: {UNDOCUMENTED}", pytrace=False)
    assert KEYS


def test_docs_and_example_are_generated_from_the_code():
    if UNDOCUMENTED is not None:
        pytest.fail(f"no reference can be generated: {UNDOCUMENTED}", pytrace=False)
    diffs = ref.differences(ROOT)
    assert not diffs, (f"docs/configuration.md or tools/gateway.toml differ from the code; run "
                       f"{ref.COMMAND}\n" + "".join(diffs))


def test_a_key_without_help_is_refused_by_name():
    @dataclass(frozen=True)
    class Sample:
        documented: int = setting(1, help="has its help")
        undocumented: float = 2.0

    with pytest.raises(ref.MissingHelp, match=r"^sample\.undocumented: no help text"):
        ref.table_keys(Sample, "sample")
    with pytest.raises(ValueError, match="help"):
        setting(1, help="  ")


def test_every_key_has_help_and_the_reference_lists_each_once():
    dotted = [k.dotted for k in KEYS]
    assert len(dotted) == len(set(dotted))
    assert all(k.setting.help.strip() for k in KEYS)
    doc = (ROOT / ref.DOCS).read_text()
    for table in ref.reference():
        assert f"## [{table.name}]" in doc
    assert f"{len(KEYS)} keys in" in doc


@pytest.mark.parametrize("key", KEYS, ids=lambda k: k.dotted)
def test_every_documented_key_is_read_by_the_loader(key):
    """Each key at its default (or its example value) is a key the loader knows."""
    s = key.setting
    value = (key.default if key.default is not None else
             s.file_default if s.file_default is not None else s.example)
    doc = _doc(key.dotted, list(value) if isinstance(value, tuple) else value)
    _accepts(doc)
    with pytest.raises(ConfigError, match="unknown key"):
        settings_from_mapping(_doc(f"{key.table}.{key.name}_no_such", 1))


def test_check_writes_a_diff_and_fails_when_a_file_differs(tmp_path, capsys):
    assert ref.main(["--check"]) == 0
    for rel, text in ref.generated().items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    assert ref.main(["--check", "--root", str(tmp_path)]) == 0
    (tmp_path / ref.DOCS).write_text(ref.generated()[ref.DOCS].replace("| `rate_hz` |", "| `x` |"))
    capsys.readouterr()
    assert ref.main(["--check", "--root", str(tmp_path)]) == 1
    out = capsys.readouterr()
    assert "-| `x` |" in out.out and "+| `rate_hz` |" in out.out
    assert ref.COMMAND in out.err


# -- (2) the documented ranges are the loader's ---------------------------------------------
def test_ranges_are_declared_where_the_loader_checks_one():
    assert len(RANGED) >= 60 and len(CHOSEN) >= 7


@pytest.mark.parametrize("key", RANGED, ids=lambda k: k.dotted)
def test_just_outside_the_range_is_refused_naming_the_key(key):
    for value in _outside(key):
        field, listed = _refused_as(_doc(key.dotted, value))
        assert field == key.dotted, f"{key.dotted} = {value!r} refused as {field}"
        assert listed == [key.dotted], f"check-config: {key.dotted} = {value!r}: {listed}"


@pytest.mark.parametrize("key", RANGED, ids=lambda k: k.dotted)
def test_the_inclusive_ends_of_the_range_are_accepted(key):
    for value in _inclusive_ends(key):
        _accepts(_doc(key.dotted, value))


@pytest.mark.parametrize("key", CHOSEN, ids=lambda k: k.dotted)
def test_every_choice_is_accepted_and_nothing_else(key):
    for choice in key.setting.choices:
        _accepts(_doc(key.dotted, choice, CHOICE_NEEDS.get((key.dotted, choice))))
    field, listed = _refused_as(_doc(key.dotted, "no-such-choice"))
    assert field == key.dotted and listed == [key.dotted]


def test_the_range_helpers_say_what_they_accept():
    from eha_hil.config import FINITE, Range, above, at_least, between
    assert str(between(1, 99)) == "1..99"
    assert str(between(0.01, 0.1)) == "[0.01, 0.1]"
    assert str(Range(0, 10_000, lo_open=True)) == "(0, 10000]"
    assert str(above(0)) == "> 0" and str(above(0, inf=True)) == "> 0 (inf allowed)"
    assert str(at_least(0)) == ">= 0" and str(FINITE) == "finite"
    assert str(Range(0, 5, also=(-1,))) == "0..5, or -1"


# -- (3) the example is a configuration check-config accepts --------------------------------
def test_the_example_loads_at_the_defaults_but_what_it_says_it_sets(capsys):
    example = load_settings(ROOT / ref.EXAMPLE_FILE)
    deliberate: dict = {}
    for dotted, (value, _why) in ref.EXAMPLE.items():
        deliberate = _doc(dotted, value, deliberate)
    assert example == settings_from_mapping(deliberate)
    assert example != RunSettings()
    assert main(["check-config", str(ROOT / ref.EXAMPLE_FILE)]) == 0
    assert "ok" in capsys.readouterr().out
