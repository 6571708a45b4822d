"""The PM QoS CPU latency request (eha_hil.timing.cpu_latency): held while a run lasts, read
back from the kernel, given back after; refused requests reported, or a refusal to start where
required."""

import errno
import json
import logging
import os
import threading
import uuid

import pytest

from eha_hil.bus.io import BusConfig
from eha_hil.cli import main
from eha_hil.config import ConfigError
from eha_hil.gateway.config import GatewayConfig
from eha_hil.runs.live import run_gateway
from eha_hil.timing import cpu_latency
from eha_hil.timing.config import TimingConfig
from eha_hil.timing.cpu_latency import (
    DEVICE,
    MAX_US,
    NO_REQUEST,
    cpu_latency_request,
    held,
    in_force_us,
)

UNUSUAL_US = 777        # a value no other process on the machine is likely to hold


def _device_writable() -> bool:
    return os.path.exists(DEVICE) and os.access(DEVICE, os.W_OK)


needs_device = pytest.mark.skipif(
    not _device_writable(),
    reason=f"{DEVICE} missing or not writable here (needs root, or a group with write access)")


def _open_on_device() -> int:
    """How many of this process's file descriptors are open on the device."""
    n = 0
    for fd in os.listdir("/proc/self/fd"):
        try:
            n += os.readlink(f"/proc/self/fd/{fd}") == DEVICE
        except OSError:
            pass
    return n


@needs_device
def test_the_request_is_in_force_while_held_and_gone_after():
    before = in_force_us()
    assert before is not None and _open_on_device() == 0
    with held(UNUSUAL_US) as grant:
        assert grant.granted and grant.requested_us == UNUSUAL_US and not grant.refused
        # the kernel's value is the lowest request of any process: ours, or a lower one
        assert grant.in_force_us == in_force_us() <= UNUSUAL_US
        if before > UNUSUAL_US:
            assert grant.in_force_us == UNUSUAL_US
        assert _open_on_device() == 1
    assert _open_on_device() == 0            # released with the file
    assert in_force_us() != UNUSUAL_US


def test_no_request_opens_nothing_for_writing(monkeypatch):
    flags = []
    real_open = cpu_latency._open

    def spy(path, f):
        flags.append(f)
        return real_open(path, f)

    monkeypatch.setattr(cpu_latency, "_open", spy)
    with held(NO_REQUEST) as grant:
        assert grant.requested_us is None and not grant.granted
    assert all(f & os.O_ACCMODE == os.O_RDONLY for f in flags)


def _deny(path, flags):
    if flags & os.O_ACCMODE != os.O_RDONLY:
        raise PermissionError(errno.EACCES, "Permission denied")
    return os.open(path, flags)


def test_a_refused_request_says_why_and_the_loop_runs_without(monkeypatch, caplog):
    monkeypatch.setattr(cpu_latency, "_open", _deny)
    with caplog.at_level(logging.WARNING, logger="eha_hil"):
        with cpu_latency_request(0, "auto") as grant:
            assert not grant.granted and grant.requested_us == 0
    assert "EACCES" in grant.refused and "udev" in grant.refused
    assert "CPU latency for the loop: 0 us not granted" in caplog.text
    assert "runs without it" in caplog.text


def test_a_missing_device_is_named(tmp_path):
    path = str(tmp_path / "cpu_dma_latency")
    with held(0, path) as grant:
        assert not grant.granted and grant.in_force_us is None
    assert grant.refused.startswith(f"{path}: ENOENT") and "BindPaths=" in grant.refused


def test_required_refuses_to_start_naming_the_key(monkeypatch):
    monkeypatch.setattr(cpu_latency, "_open", _deny)
    with pytest.raises(ConfigError) as err:
        with cpu_latency_request(0, "required"):
            pytest.fail("the block must not run")
    assert err.value.field == "timing.cpu_latency_us"
    assert "EACCES" in err.value.reason and f"cpu_latency_us = {NO_REQUEST}" in err.value.reason
    with cpu_latency_request(NO_REQUEST, "required") as grant:     # asked for nothing: runs
        assert grant.requested_us is None


@pytest.mark.parametrize("value", [-2, 1.5, True, MAX_US + 1, "off"])
def test_a_bad_setting_is_refused_by_its_key(tmp_path, capsys, value):
    cfg = tmp_path / "gateway.toml"
    cfg.write_text(f"[timing]\ncpu_latency_us = {json.dumps(value)}\n")
    assert main(["check-config", str(cfg)]) != 0
    out = capsys.readouterr()
    assert "timing.cpu_latency_us" in out.out + out.err
    assert main(["run", "--config", str(cfg), "--interface", "virtual", "--channel",
                 f"eha-{uuid.uuid4().hex}", "--duration", "0.1"]) == 2
    err = capsys.readouterr().err
    assert "timing.cpu_latency_us" in err and "Traceback" not in err


def test_the_setting_takes_no_request_and_microseconds():
    assert TimingConfig().cpu_latency_us == 0           # run and the service ask for 0
    assert TimingConfig(cpu_latency_us=NO_REQUEST).cpu_latency_us == NO_REQUEST
    assert TimingConfig(cpu_latency_us=MAX_US).cpu_latency_us == MAX_US


def _run(gw: GatewayConfig, seen: list) -> dict:
    def after_cycle(gateway):
        if not seen:
            seen.append(in_force_us())

    bus = BusConfig(interface="virtual", channel=f"eha-{uuid.uuid4().hex}")
    return run_gateway(gw, bus, 0.05, threading.Event(), after_cycle=after_cycle).summary()


@needs_device
def test_run_holds_the_request_while_its_loop_runs():
    seen = []
    s = _run(GatewayConfig(), seen)
    assert seen == [0]                                  # in force in the loop's cycles
    assert s["cpu_latency"] == {"requested_us": 0, "granted": True, "in_force_us": 0,
                                "refused": None}
    assert _open_on_device() == 0                       # given back when the run ends


def test_run_reports_a_refused_request_and_runs(monkeypatch):
    monkeypatch.setattr(cpu_latency, "_open", _deny)
    s = _run(GatewayConfig(), [])
    assert s["cpu_latency"]["granted"] is False and "EACCES" in s["cpu_latency"]["refused"]
    assert s["cycles"] > 0


def test_check_config_tries_a_required_request(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(cpu_latency, "_open", _deny)
    cfg = tmp_path / "gateway.toml"
    cfg.write_text('[timing]\nrealtime = "required"\nlock_memory = false\n')
    assert main(["check-config", str(cfg)]) != 0
    out = capsys.readouterr()
    assert "timing.cpu_latency_us" in out.out + out.err and "EACCES" in out.out + out.err
