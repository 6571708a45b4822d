"""The systemd unit and the example configuration in tools/."""

import configparser
import dataclasses
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from eha_hil.settings import RunSettings, load_settings

TOOLS = Path(__file__).resolve().parents[1] / "tools"


def _unit() -> configparser.ConfigParser:
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str
    unit.read(TOOLS / "eha-hil.service")
    return unit


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_unit_verifies_without_a_warning(tmp_path):
    exe = Path(sys.executable).with_name("eha-hil")
    text = (TOOLS / "eha-hil.service").read_text().replace("/opt/eha-hil/bin/eha-hil", str(exe))
    unit = tmp_path / "eha-hil.service"
    unit.write_text(text)
    out = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout == "" and out.stderr == "", out.stderr


def test_service_runs_unprivileged_and_stops_on_sigterm():
    svc = _unit()["Service"]
    assert svc["User"] not in ("", "root") and svc["NoNewPrivileges"] == "yes"
    assert svc["CapabilityBoundingSet"] == "" and svc["AmbientCapabilities"] == ""
    assert svc["KillSignal"] == "SIGTERM" and svc["Restart"] == "no"
    assert "AF_CAN" in svc["RestrictAddressFamilies"]
    assert svc["ExecStart"].split()[1:3] == ["run", "--config"]


def test_example_configuration_is_the_defaults():
    """tools/gateway.toml documents every key with its default: it must stay true."""
    s = load_settings(TOOLS / "gateway.toml")
    d = RunSettings()
    assert s.gateway == d.gateway
    assert dataclasses.replace(s.bus, interface="virtual", channel="eha0") == d.bus
    assert s.axis == 0 and s.duration_s is None


def test_vcan_setup_script_is_valid_bash():
    subprocess.run(["bash", "-n", str(TOOLS / "vcan-setup.sh")], check=True)
