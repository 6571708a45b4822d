"""The real-time demo tells a drive stall from a fault: its drive measures its own lateness."""

import time

import numpy as np
import pytest

from eha_hil.gateway.config import GatewayConfig
from eha_hil.gateway.cycle import FaultEvent
from eha_hil.runs.realtime_demo import (
    DriveLateness,
    Stall,
    fault_cause,
    run_realtime_demo,
    samples_after_deadline,
)
from eha_hil.safety.config import SafetyConfig
from eha_hil.safety.states import FaultCode, GatewayState
from sim_target.node import DriveConfig, DriveNode
from sim_target.plant import PlantConfig

TS = 1e-3


def test_samples_taken_after_the_deadline_are_counted_while_running_only():
    """Ages of a late-waking gateway: negative while RUNNING count, in two stretches (cycles
    within 10 periods belong together); a negative age while arming does not count."""
    n = 200
    running, arming = int(GatewayState.RUNNING), int(GatewayState.ARMING)
    rows = {"t": np.arange(n) * TS, "age": np.full(n, 5e-4),
            "state": np.full(n, running, dtype=np.int8)}
    rows["state"][:20] = arming
    rows["age"][[5, 50, 53, 58, 150]] = -5e-4
    rows["age"][[60, 61]] = np.nan     # no sample these cycles
    got = samples_after_deadline(rows)
    assert got["cycles"] == 4
    assert got["longest_stretch_s"] == pytest.approx(8 * TS)
    rows["age"][:] = 5e-4
    assert samples_after_deadline(rows) == {"cycles": 0, "longest_stretch_s": 0.0}


def test_lateness_counts_from_the_first_deadline_missed():
    lat = DriveLateness(TS, 16)
    lat.tick(10.000, 10.0001)          # on time
    lat.tick(10.001, 10.0012)
    lat.tick(10.006, 10.0066)          # woke 4.6 ms after its deadline 10.002 (skipped 4)
    lat.tick(10.007, 10.0071)
    assert [round(s.late_s * 1e3, 1) for s in lat.stalls] == [4.6]
    assert lat.stalls[0].due == pytest.approx(10.002)
    s = lat.summary()
    assert s["ticks"] == 4 and s["stalls"] == 1
    assert s["longest_stall_s"] == pytest.approx(4.6e-3)
    assert s["lateness_max_s"] == pytest.approx(4.6e-3)


def test_a_timeout_that_a_drive_stall_covers_is_named_as_such():
    stall = [Stall(due=20.002, ran=20.0066)]
    timeout = FaultEvent(FaultCode.ENCODER_TIMEOUT, 20.006, "no valid encoder sample for 4 periods")
    assert fault_cause(timeout, stall, TS, 3, 0.2) == "simulated drive not scheduled for 4.6 ms"
    # the same timeout with the drive on time (samples lost on the way): not the host
    assert fault_cause(timeout, [], TS, 3, 0.2) == "the simulated drive ran on time"
    # a stall long before the fault, or one shorter than the timeout, explains nothing
    assert fault_cause(timeout, [Stall(10.0, 10.01)], TS, 3, 0.2).endswith("on time")
    assert fault_cause(timeout, [Stall(20.004, 20.0055)], TS, 3, 0.2).endswith("on time")
    loop = FaultEvent(FaultCode.ENCODER_TIMEOUT, 20.0, "the loop stalled for 26 periods")
    assert fault_cause(loop, stall, TS, 3, 0.2).startswith("gateway loop not scheduled")
    tracking = FaultEvent(FaultCode.TRACKING_ERROR, 20.1, "position outside the tracking band")
    assert fault_cause(tracking, stall, TS, 3, 0.2).startswith(
        "host load: the simulated drive was not scheduled for up to 4.6 ms")


def _stalled_once(at_s: float, for_s: float):
    """DriveNode.advance_to that sleeps ``for_s`` once, ``at_s`` into the run: the drive's
    thread not running, as the host's scheduler does it."""
    original = DriveNode.advance_to
    state = {}

    def advance_to(self, t_end):
        state.setdefault("t0", t_end)
        if "done" not in state and t_end - state["t0"] >= at_s:
            state["done"] = True
            time.sleep(for_s)
        return original(self, t_end)

    return advance_to


def _sample_faults(s: dict) -> list[dict]:
    return [e for e in s["fault_events"] if e["code"] in ("ENCODER_TIMEOUT", "E2E_COUNTER")]


def _host_in_the_way(s: dict) -> bool:
    """The gateway's own loop was held up too (a loaded test run): its stall latched first and
    was named, or it was late over the drive's stall, so that the silence never showed (no
    sample fault, and deadlines missed). Either leaves the drive's stall nothing to name."""
    named = any(e.get("cause", "").startswith("gateway loop not scheduled")
                for e in s["fault_events"])
    return named or (not _sample_faults(s) and s["missed_cycles"] > 0)


def _assert_the_drive_stall_is_named(s: dict) -> None:
    """A drive stopped for 12 ms, with a 3-period encoder timeout: the first sample fault
    (timeout, or the sample sequence after it) names the drive's stall, beyond the timeout (the
    12 ms, or a stall the host made before it on a busy machine); the drive's own figures saw
    it; the motor was commanded to stop from the cycle the fault was detected. A gateway on
    time that latched nothing has missed the drive's silence: that fails here."""
    if _host_in_the_way(s):
        # the host held the gateway up in every attempt: what is owed then is a safe stop
        assert not s["fault_events"] or s["max_abs_command_after_fault_rad_s"] == 0.0, s
        return
    sample_faults = _sample_faults(s)
    assert sample_faults, (s["fault_events"], s["missed_cycles"])
    assert sample_faults[0]["cause"].startswith("simulated drive not scheduled for ")
    assert float(sample_faults[0]["cause"].split()[-2]) >= 3.0
    own = s["drive"]["own_timing"]
    assert own["stalls"] >= 1 and own["longest_stall_s"] >= 0.011
    assert s["max_abs_command_after_fault_rad_s"] == 0.0


def test_a_stalled_drive_is_reported_as_the_cause_of_its_timeout(monkeypatch):
    gw = GatewayConfig(safety=SafetyConfig(encoder_timeout_periods=3))
    # The gateway's own loop held up by the host leaves the drive's stall nothing to name:
    # try again then, at most three times.
    original = DriveNode.advance_to
    for _attempt in range(3):
        monkeypatch.setattr(DriveNode, "advance_to", original)     # one stall per attempt
        monkeypatch.setattr(DriveNode, "advance_to", _stalled_once(1.0, 0.012))
        r = run_realtime_demo(gw, PlantConfig.preset("realistic"), DriveConfig(watchdog_s=0.5),
                              1.5, drive_in="thread")
        s = r.summary()
        if not _host_in_the_way(s):
            break
    _assert_the_drive_stall_is_named(s)


def test_a_plant_slow_to_make_once_does_not_put_the_drive_behind(monkeypatch):
    """numba's first plant in a process takes 0.2 s: made after the drive's clock started, it
    put the drive 0.2 s behind at its first tick, a burst of 200 stale samples and an
    E2E_COUNTER fault at every demo start. Here the first plant made sleeps 0.25 s."""
    import sim_target.node
    import sim_target.plant

    real = sim_target.plant.EHAPlant
    made = []

    class SlowOnce(real):
        def __init__(self, *args, **kwargs):
            if not made:
                time.sleep(0.25)
            made.append(1)
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(sim_target.plant, "EHAPlant", SlowOnce)
    monkeypatch.setattr(sim_target.node, "EHAPlant", SlowOnce)
    r = run_realtime_demo(GatewayConfig(), PlantConfig.preset("realistic"), DriveConfig(), 0.6,
                          drive_in="thread")
    s = r.summary()
    stale = s["frames"]["gateway_rx"]["rejected"].get("EHA_ENCODER:sample_stale", 0)
    assert stale < 100, s["frames"]
    assert not [e for e in s["fault_events"] if e["code"] == "E2E_COUNTER"], s["fault_events"]


def _children() -> list[int]:
    import os
    from pathlib import Path
    return [int(p) for f in Path(f"/proc/{os.getpid()}/task").glob("*/children")
            for p in f.read_text().split()]


def test_the_drive_process_stopped_by_the_host_is_named_as_the_cause(tmp_path):
    """The drive in its own process (the default), stopped for 12 ms as a host stalls it
    (SIGSTOP, SIGCONT): the gateway's timeout names the drive's stall; the motor was commanded
    to stop; the summary carries the drive's own figures from the other process, and the
    frame log has both ends' frames."""
    import os
    import signal
    import threading

    state = {"k": 0}

    def stall(pid):
        os.kill(pid, signal.SIGSTOP)
        time.sleep(0.012)
        os.kill(pid, signal.SIGCONT)

    def after_cycle(gateway):
        state["k"] += 1
        if state["k"] == 1000:    # from another thread: the gateway's loop runs on
            (pid,) = set(_children()) - state["before"]
            state["stall"] = threading.Thread(target=stall, args=(pid,))
            state["stall"].start()

    log = tmp_path / "run.log"
    gw = GatewayConfig(safety=SafetyConfig(encoder_timeout_periods=3))
    # The gateway's own loop held up by the host (a loaded test run) leaves the drive's stall
    # nothing to name; a loop stall named as such is fault_cause's other branch, tested on its
    # own (test_a_timeout_that_a_drive_stall_covers_is_named_as_such). Try again then, at most
    # three times.
    for _attempt in range(3):
        state.clear()
        state["k"] = 0
        # the children the session already has (a process pool's fork server) are not ours
        state["before"] = set(_children())
        r = run_realtime_demo(gw, PlantConfig.preset("realistic"), DriveConfig(watchdog_s=0.5),
                              1.5, after_cycle=after_cycle, log_path=log)
        if "stall" in state:
            state["stall"].join()
        s = r.summary()
        if not _host_in_the_way(s):
            break
    assert r.extra["drive_in"].startswith("process")
    _assert_the_drive_stall_is_named(s)
    # the drive's own figures, from the other process (1.5 s at 1 kHz, less where starved)
    assert s["drive"]["samples_sent"] > 500 and s["drive"]["rx"]["accepted"]["EHA_SPEED_CMD"] > 300
    if not _host_in_the_way(s):
        assert s["drive"]["samples_sent"] > 1000
        assert s["drive"]["rx"]["accepted"]["EHA_SPEED_CMD"] > 900
    lines = log.read_text().splitlines()
    # EHA_SPEED_CMD (0x100) sent here, EHA_ENCODER (0x120) from the other process
    assert {x.split()[2].split("#")[0] for x in lines} >= {"100", "120"}
    assert not set(_children()) - state["before"]       # the drive's process ended with the run
