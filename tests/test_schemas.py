"""Machine-readable output: every command's JSON against its schema (eha_hil/schemas), the
schemas themselves, and the JUnit XML of ``demo --junit``.

The commands whose runs other tests already make are checked there, on those runs:
``step-test``, ``sweep`` and ``identify`` in test_commissioning.py (``cli_json``),
``scorecard`` (and its ``--junit``) in test_scorecard.py, ``bench`` in test_bench.py."""

import contextlib
import io
import json
import uuid
import xml.etree.ElementTree as ET
from pathlib import Path

import jsonschema
import pytest

import eha_hil.schemas
from eha_hil.cli import build_parser, main
from eha_hil.records.junit import Check, write_junit
from eha_hil.schemas import DIALECT, commands, schema_for, schema_id, validate
from eha_hil.simulation import SimulationConfig, simulate

SCHEMA_DIR = Path(eha_hil.schemas.__file__).parent
CHECKED_ELSEWHERE = {"step-test", "sweep", "identify", "scorecard", "bench"}


def _cli(*argv: str) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(list(argv))
    return code, out.getvalue()


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """(command, payload) of each run below, the shortest that shows every key; the demo's
    JUnit files beside them."""
    d = tmp_path_factory.mktemp("schemas")
    good = d / "gw.toml"
    good.write_text("[timing]\nrate_hz = 1000.0\n")
    bad = d / "bad.toml"
    bad.write_text("[timing]\nrate_hz = -1.0\n")
    channel = f"eha-{uuid.uuid4().hex[:12]}"
    argvs = {
        "simulate step": ["simulate", "--scenario", "step", "--duration", "1.3", "--json"],
        "simulate hold": ["simulate", "--scenario", "hold", "--duration", "1.2", "--json"],
        "demo lockstep": ["demo", "--lockstep", "--scenario", "step", "--duration", "1.3",
                          "--log", str(d / "r.blf"), "--record", str(d / "r.csv"), "--json",
                          "--junit", str(d / "clean.xml")],
        "demo fault": ["demo", "--lockstep", "--duration", "1.1", "--inject", "silence@1",
                       "--json", "--junit", str(d / "fault.xml")],
        "demo realtime": ["demo", "--duration", "0.5", "--inject", "crc@0.1,n=2", "--inject",
                          "silence@0.3", "--json", "--junit", str(d / "realtime.xml")],
        "run": ["run", "--interface", "virtual", "--channel", channel, "--duration", "0.1",
                "--json"],
        "check-config ok": ["check-config", str(good), "--json"],
        "check-config bad": ["check-config", str(bad), "--json"],
        "log": ["log", "--interface", "virtual", "--channel", channel, "--duration", "0.1",
                "--json", "--quiet"],
        "sim": ["sim", "--interface", "virtual", "--channel", channel, "--duration", "0.1"],
    }
    out = {}
    for label, argv in argvs.items():
        code, text = _cli(*argv)
        assert code == (2 if label == "check-config bad" else 0), (label, text)
        out[label] = (argv[0], json.loads(text))
    out["junit"] = {name: d / f"{name}.xml" for name in ("clean", "fault", "realtime")}
    return out


# -- the schemas ---------------------------------------------------------------------------------
@pytest.mark.parametrize("path", sorted(SCHEMA_DIR.glob("*.json")), ids=lambda p: p.stem)
def test_each_schema_is_valid_and_names_its_command(path):
    doc = json.loads(path.read_text())
    jsonschema.Draft202012Validator.check_schema(doc)
    assert doc["$schema"] == DIALECT
    assert doc["$id"] == doc["properties"]["schema"]["const"] == schema_id(path.stem)
    assert "schema" in doc["required"] and doc["additionalProperties"] is False
    assert schema_for(path.stem) == doc            # as the package ships it


def test_every_command_with_json_has_a_schema():
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    with_json = {name for name, p in sub.choices.items()
                 if any("--json" in a.option_strings for a in p._actions)}
    assert with_json and with_json <= set(commands())


# -- every command's output --------------------------------------------------------------------
def test_every_run_conforms_to_its_schema(runs):
    seen = set()
    for label, run in runs.items():
        if label == "junit":
            continue
        command, payload = run
        assert payload["schema"] == schema_id(command), label
        validate(command, payload)
        seen.add(command)
    assert seen | CHECKED_ELSEWHERE == set(commands()) - {"campaign"}


def test_the_runs_show_the_optional_keys(runs):
    """The schema's optional keys are each checked once: the runs carry them."""
    demo = runs["demo lockstep"][1]
    assert demo["steps"] and {"log", "record", "transport_delay_s"} <= set(demo)
    fault = runs["demo fault"][1]
    assert fault["fault_events"] and fault["injections"][0]["detected_code"]
    rt = runs["demo realtime"][1]
    assert {"drive_in", "cpu_latency"} <= set(rt) and "own_timing" in rt["drive"]
    assert rt["frames"]["gateway_rx"]["rejected"] and rt["fault_events"][0]["cause"]
    assert "position_pp_m" in runs["simulate hold"][1]
    ok, bad = runs["check-config ok"][1], runs["check-config bad"][1]
    assert ok["margins"] and ok["bus_load"] and not bad["ok"] and bad["problems"]


def test_the_builders_dict_is_what_the_cli_prints():
    """What a caller of the builder gets (tuples, numpy scalars) validates as printed."""
    payload = simulate(SimulationConfig(scenario="step", duration=1.3)).summary()
    validate("simulate", payload)
    assert payload["schema"] == "eha-hil/simulate/1"


def test_a_key_added_renamed_or_missing_fails(runs):
    _, payload = runs["demo lockstep"]
    validate("demo", payload)
    bad = [
        {**payload, "extra": 1},                                           # added
        {k: v for k, v in payload.items() if k != "cycles"},               # missing
        {("cycle_count" if k == "cycles" else k): v for k, v in payload.items()},  # renamed
        {**payload, "timing": {**payload["timing"], "lateness_p999_s": 0.0}},   # nested
        {**payload, "cycles": "1300"},                                     # its type
        {**payload, "schema": "eha-hil/demo/2"},                           # another major
    ]
    for doc in bad:
        with pytest.raises(jsonschema.ValidationError):
            validate("demo", doc)
    # maps keyed by data take any key, with values of their schema
    rx = payload["frames"]["gateway_rx"]
    validate("demo", {**payload, "frames": {**payload["frames"], "gateway_rx": {
        **rx, "accepted": {**rx["accepted"], "SOME_FRAME": 3}}}})


def test_validate_without_jsonschema_says_how_to_get_it(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "jsonschema", None)
    with pytest.raises(ImportError, match="pip install 'jsonschema"):
        validate("log", {})
    with pytest.raises(KeyError, match="known: "):
        schema_for("no-such-command")


# -- demo --junit --------------------------------------------------------------------------------
def _cases(path: Path) -> tuple[ET.Element, dict[str, ET.Element]]:
    suite = ET.parse(path).getroot()
    return suite, {c.get("name"): c for c in suite.iter("testcase")}


def test_demo_junit_fails_the_fault_and_passes_the_safe_stop(runs):
    suite, cases = _cases(runs["junit"]["fault"])
    assert suite.tag == "testsuite" and suite.get("name") == "eha-hil demo"
    assert (suite.get("tests"), suite.get("failures"), suite.get("skipped")) == ("4", "1", "0")
    failure = cases["no fault latched"].find("failure")
    assert failure is not None and "ENCODER_TIMEOUT at t = 1.0030 s" in failure.get("message")
    for name in ("final state STOPPED", "motor commanded to zero after the fault",
                 "disabled zero-speed command within a period of the fault"):
        assert list(cases[name]) == [], name                        # passed
    props = {p.get("name"): p.get("value") for p in suite.iter("property")}
    assert props["mode"] == "lockstep" and props["injected"] == "silence@1"


def test_demo_junit_of_a_clean_run_passes(runs):
    suite, cases = _cases(runs["junit"]["clean"])
    assert (suite.get("tests"), suite.get("failures"), suite.get("skipped")) == ("4", "0", "2")
    assert list(cases["no fault latched"]) == [] and list(cases["final state STOPPED"]) == []
    assert cases["motor commanded to zero after the fault"].find("skipped") is not None


def test_demo_junit_in_real_time_judges_the_same(runs):
    suite, cases = _cases(runs["junit"]["realtime"])
    assert set(cases) == set(_cases(runs["junit"]["clean"])[1])
    assert {c.get("classname") for c in cases.values()} == {"demo.realtime"}
    assert "(cause: " in cases["no fault latched"].find("failure").get("message")
    assert list(cases["motor commanded to zero after the fault"]) == []


def test_the_junit_file_is_whole_or_absent(tmp_path, monkeypatch):
    path = tmp_path / "out.xml"
    checks = [Check("x", "a <b> & \"c\""), Check("x", "d", failure="value 3 > limit 2 <ok>"),
              Check("x", "e", skipped="n/a")]
    write_junit(path, "eha-hil test", checks, 1.5, {"list": [1, 2], "flag": True})
    suite, cases = _cases(path)
    assert (suite.get("tests"), suite.get("failures"), suite.get("skipped"),
            suite.get("time")) == ("3", "1", "1", "1.500")
    assert cases["d"].find("failure").get("message") == "value 3 > limit 2 <ok>"
    assert {p.get("name"): p.get("value") for p in suite.iter("property")} == {
        "list": "1,2", "flag": "true"}

    def broken(self, fh, **kw):
        fh.write(b"<testsu")
        raise OSError("disk full")

    monkeypatch.setattr(ET.ElementTree, "write", broken)
    with pytest.raises(OSError):
        write_junit(path, "eha-hil test", checks)
    assert _cases(path)[0].get("tests") == "3"                  # the old file stands
    assert [p.name for p in tmp_path.iterdir()] == ["out.xml"]   # nothing half-written left
