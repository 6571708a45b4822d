"""The gateway cycle's figures: lock-step, in the real-time demo, its pieces alone, and the
offline simulation's speed."""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable

import numpy as np

from eha_hil.gateway.config import GatewayConfig


def _cycle_us(compute: np.ndarray) -> dict:
    """A cycle's figures: p50, p99 (us) and n; no max, which one host stall decides."""
    out = us_percentiles(compute)
    del out["max"]
    return out


def us_percentiles(x: np.ndarray, percentiles=(50, 99)) -> dict:
    x = np.asarray(x) * 1e6
    return {**{f"p{q}": float(np.percentile(x, q)) for q in percentiles},
            "max": float(np.max(x)), "n": int(x.size)}


# -- the gateway cycle -------------------------------------------------------------------------
def lockstep(gw_cfg: GatewayConfig, duration: float) -> dict:
    from eha_hil.runs.lockstep import run_lockstep
    from sim_target.node import DriveConfig
    from sim_target.plant import PlantConfig, load_kernel

    # numba's one-off start in a process is not the speed of a run: paid before the clock
    # starts, as the imports are
    load_kernel(PlantConfig.preset("realistic"))
    r = run_lockstep(gw_cfg, PlantConfig.preset("realistic"),
                     DriveConfig(period_s=gw_cfg.timing.period), duration)
    s = r.summary()
    return {"cycle_us": _cycle_us(r.rows["compute"]),
            "lockstep_x_realtime": duration / r.wall_time_s,
            "lockstep_rms_error_m": s["rms_error_m"], "lockstep_faults": len(s["fault_events"])}


def realtime_cycle(gw_cfg: GatewayConfig, duration: float) -> dict:
    """The same cycle in real time: the demo as ``eha-hil demo`` runs it (the drive in a
    process of its own over the socket-pair bus, both on their own clocks, SCHED_FIFO where
    granted), its cycles up to a fault timed as the lock-step ones are. In lock-step each cycle
    follows the drive's work in the same process; here it follows a sleep, its frames come
    through the socket-pair bus, and the drive's process shares its core (what each costs:
    docs/performance.md). A demo that cannot run gives null and the reason: the
    other figures stand without it."""
    from eha_hil.runs.realtime_demo import run_realtime_demo
    from sim_target.node import DriveConfig
    from sim_target.plant import PlantConfig

    try:
        r = run_realtime_demo(gw_cfg, PlantConfig.preset("realistic"),
                              DriveConfig(period_s=gw_cfg.timing.period), duration,
                              spin_s=gw_cfg.timing.spin_s)
    except Exception as err:    # noqa: BLE001 (any failure of the demo: reported, not raised)
        return {"cycle_us_realtime": None, "realtime_faults": None,
                "realtime_missed_cycles": None, "realtime_gateway_priority": None,
                "realtime_error": f"{err}"}
    s = r.summary()
    compute = r.rows["compute"]
    if r.gateway.fault_events:    # a faulted gateway's cycles no longer control
        compute = compute[r.rows["t"] < r.gateway.fault_events[0].t]
    return {"cycle_us_realtime": _cycle_us(compute) if compute.size else None,
            "realtime_faults": len(s["fault_events"]),
            "realtime_missed_cycles": s["missed_cycles"],
            "realtime_gateway_priority": s["timing"]["gateway_priority"], "realtime_error": None}


def _median_call_us(fn: Callable[[], object], n: int) -> float:
    """Median over batches of the time of one call."""
    batch = max(1, n // 20)
    times = []
    for _ in range(20):
        t0 = time.perf_counter()
        for _ in range(batch):
            fn()
        times.append((time.perf_counter() - t0) / batch)
    return statistics.median(times) * 1e6


def cycle_parts(gw_cfg: GatewayConfig, n: int) -> dict:
    """The cycle's pieces alone, next to the cantools calls they replace."""
    import math

    import can
    from cantools.autosar import compute_profile2_crc

    from eha_hil.bus.io import BusIO
    from eha_hil.control.factory import make_controller
    from eha_hil.control.gains import preset_for
    from eha_hil.control.references import RefSample
    from eha_hil.protocol import Protocol, load_schema

    proto = Protocol(load_schema())
    cmd, enc = proto.speed_cmd, proto.encoder
    values = {"Enable": 1, "MotorSpeedCmd": 12.345, "GwCycle": 77}
    data = enc.encode({"EncoderStatus": 0, "Position": 0.0123, "SampleTime": 1234,
                       "SampleSeq": 5}, 4)
    data_id = enc.spec.data_ids[4]

    def cantools_encode():
        p = bytearray(cmd.message.encode({**values, "E2E_CRC": 0, "E2E_Counter": 3},
                                         strict=True))
        p[0] = compute_profile2_crc(p, cmd.spec.data_ids[3])
        return p

    def cantools_decode():
        if compute_profile2_crc(data, data_id) == data[0]:
            return enc.message.decode(data, decode_choices=False)

    # the controller as the gateway makes it
    ctl = make_controller(gw_cfg.controller, preset_for(gw_cfg.gains, gw_cfg.timing.rate_hz),
                          gw_cfg.timing.rate_hz, gw_cfg.plant.g0, gw_cfg.command_limits(),
                          gw_cfg.timing.transport_delay_s)
    ctl.reset(0.0, 0.0)
    ts = gw_cfg.timing.period
    state = {"k": 0}

    def control_step():
        k = state["k"] = state["k"] + 1
        t = k * ts
        w = 2 * math.pi * 0.5
        ref = RefSample(0.01 * math.sin(w * t), 0.01 * w * math.cos(w * t),
                        -0.01 * w * w * math.sin(w * t), -0.01 * w ** 3 * math.cos(w * t))
        return ctl.step(0.01 * math.sin(w * (t - ts)), ref, 0.0005)

    channel = f"eha-bench-{os.getpid()}"
    with can.Bus(interface="virtual", channel=channel) as a, \
            can.Bus(interface="virtual", channel=channel) as b:
        frame = cmd.frame(values)

        def send_and_drain():
            a.send(frame)
            while b.recv(0.0) is not None:
                pass

        io_a, io_b = BusIO(a), BusIO(b)

        def send_and_drain_busio():
            io_a.send(frame)
            io_b.drain()

        parts = {
            "crc_table": _median_call_us(lambda: enc.crc(data, 4), n),
            "crc_cantools": _median_call_us(lambda: compute_profile2_crc(data, data_id), n),
            "encode_command": _median_call_us(lambda: cmd.frame(values), n),
            "encode_command_cantools_strict": _median_call_us(cantools_encode, n),
            "decode_encoder": _median_call_us(lambda: enc.decode(data), n),
            "decode_encoder_cantools": _median_call_us(cantools_decode, n),
            "virtual_bus_send_and_drain": _median_call_us(send_and_drain, n),
            "virtual_bus_send_and_drain_busio": _median_call_us(send_and_drain_busio, n),
            f"control_step_{gw_cfg.controller}": _median_call_us(control_step, n),
        }
    return parts


# -- lateness of a 1 kHz loop ------------------------------------------------------------------
def simulate_speed(duration: float) -> dict:
    from eha_hil.simulation import SimulationConfig, simulate
    from sim_target.plant import EHAPlant, PlantConfig

    cfg = SimulationConfig(scenario="sine", rate_hz=1000.0, duration=duration,
                           plant=PlantConfig.preset("realistic"))
    t0 = time.perf_counter()
    r = simulate(cfg)
    wall = time.perf_counter() - t0
    return {"simulate_x_realtime": duration / wall,
            "simulate_case": "sine, 1 kHz ESO, realistic plant at 10 kHz",
            "simulate_rms_error_m": r.summary()["rms_error_m"],
            "plant_kernel": "numba" if EHAPlant(cfg.plant).compiled else "python"}
