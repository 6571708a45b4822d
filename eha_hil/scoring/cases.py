"""The scorecard's cases: each a function of a rig and a corner that returns its rows.

Every case runs the loop on the realistic plant of the corner, the controller exactly as
configured, and reads its figures from the true piston position (the encoder's noise and
quantum are part of the loop, not of the figure). Offline (:func:`eha_hil.simulation.simulate`)
by default; with ``Rig.lockstep`` through the gateway, the CAN frames and the simulated drive in
simulated time (:func:`eha_hil.runs.lockstep.run_lockstep`): the same references from the
moment the gateway armed, a load step set in the drive at its scenario time, the figures from
the drive's own record of the piston. A run the gateway faulted counts as diverged, with the
fault named in the row.

``frf``         stepped sine, reference to position; per frequency the fundamental over whole
                periods after a settling time (:func:`eha_hil.commissioning.frequency.fundamental`)
``steps``       out and back from rest; settling into max(2 % of the step, 5 um)
``load_steps``  the load force steps to +-1 kN (from the corner's own, as the injection
                ``load@T,newtons=F`` sets it), at rest and during the sine; during the sine the
                error is taken against the same run without the step (what the step did, not
                the sine's own tracking error)
``hold``        the reference at rest for 6 s, with and without 2 um of encoder noise
``sine``        15 mm at 0.25 Hz (the ``sine`` scenario), figures after 1 s
``margins``     Ms and Mt of the linearised loop (:mod:`eha_hil.control.margins`)
"""

from __future__ import annotations

import dataclasses
import math
import threading
from dataclasses import dataclass

import numpy as np

from eha_hil.commissioning.excitation import Hold, Schedule, SineBurst
from eha_hil.commissioning.frequency import bandwidth, db, deg, fundamental
from eha_hil.commissioning.session import WatchedReference
from eha_hil.control.factory import make_controller
from eha_hil.control.margins import loop_margins, loop_plants
from eha_hil.control.references import (
    Reference,
    StepSegment,
    StepSequence,
    scenario_reference,
)
from eha_hil.gateway.config import GatewayConfig
from eha_hil.records.metrics import (
    SINE_SKIP_S,
    command_hf_rms,
    position_peak_to_peak,
    rms,
    step_metrics,
)
from eha_hil.runs.lockstep import run_lockstep
from eha_hil.safety.states import GatewayState
from eha_hil.simulation import SimulationConfig, simulate
from sim_target.node import DriveConfig

from .corners import Corner, Rig

FRF_AMPLITUDES_M = (0.05e-3, 0.2e-3, 1e-3)
FRF_BAND_HZ = (1.0, 40.0)
FRF_POINTS = {False: 16, True: 10}
FRF_SETTLE = {False: (1, 0.3), True: (1, 0.2)}     # (periods, s): the larger
FRF_MEASURE = {False: (3, 0.6), True: (2, 0.3)}
STEP_SIZES_M = (0.1e-3, 1e-3, 10e-3, 50e-3)
STEP_AT_S, STEP_HOLD_S = 1.0, 1.0      # out at 1 s, back at 2 s, end at 3 s
SETTLING_FLOOR_M = 5e-6
LOAD_STEP_N = (1000.0, -1000.0)
LOAD_AT_REST_S = 1.5
LOAD_DURING_SINE_S = 2.0               # the sine's zero crossing, at its highest speed
LOAD_RUN_S = 1.5                       # after the step
RECOVERY_BAND_M = 10e-6
HOLD_S = {False: 6.0, True: 3.0}
HOLD_NOISE_M = (0.0, 2e-6)
SINE_S = {False: 10.0, True: 6.0}

CASES = ("frf", "steps", "load_steps", "hold", "sine", "margins")


def _finite(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _base(rig: Rig, corner: Corner) -> dict:
    return {"controller": rig.controller, "corner": corner.name}


@dataclass
class Run:
    """What a case reads of one run, on scenario time: the true position and the reference at
    the samples, the commands sent at the deadlines."""

    t: np.ndarray
    ref: np.ndarray
    xp: np.ndarray
    t_command: np.ndarray
    command: np.ndarray
    diverged: bool
    fault: str | None = None

    @property
    def error(self) -> np.ndarray:
        return self.xp - self.ref

    def after(self, t0: float) -> np.ndarray:
        return self.t >= t0


def run_loop(rig: Rig, cfg: SimulationConfig, reference: Reference | None = None,
             load_steps: tuple[tuple[float, float], ...] = ()) -> Run:
    """One run of ``cfg`` (a corner's loop), offline or in lock-step as the rig asks."""
    reference = cfg.reference() if reference is None else reference
    if not rig.lockstep:
        r = simulate(cfg, reference=reference, load_steps=load_steps)
        return Run(r.t, r.ref, r.xp, r.t, r.command, r.diverged_at is not None)
    return _lockstep(rig, cfg, reference, load_steps)


def _lockstep(rig: Rig, cfg: SimulationConfig, reference: Reference,
              load_steps: tuple[tuple[float, float], ...]) -> Run:
    base = rig.gateway or GatewayConfig()
    gw = dataclasses.replace(
        base, controller=cfg.controller, gains=cfg.gains, limits=cfg.limits, plant=rig.plant,
        timing=dataclasses.replace(base.timing, rate_hz=cfg.rate_hz,
                                   transport_delay_s=rig.delay_s))
    watched = WatchedReference(reference)
    ts, end = 1.0 / cfg.rate_hz, threading.Event()
    loads = sorted(load_steps)

    def on_cycle(k: int, gateway, drive) -> None:
        # the scenario time of the cycle about to run: one period on from the last asked for
        now = watched.latest + ts if watched.latest >= 0.0 else -math.inf
        while loads and now >= loads[0][0] - 1e-9:
            drive.load = loads.pop(0)[1]
        if now >= cfg.duration or gateway.state == GatewayState.FAULT:
            end.set()

    result = run_lockstep(gw, cfg.plant, DriveConfig(seed=cfg.seed), cfg.duration + 1.0,
                          transport_delay=cfg.delay, on_cycle=on_cycle, stop=end,
                          reference=watched)
    rows = result.rows
    armed = np.isfinite(rows["t_scn"])
    faults = result.gateway.fault_events
    if not armed.any():
        return Run(*(np.zeros(0),) * 5, True, faults[0].code.name if faults else "NOT_ARMED")
    t_arm = float(rows["t"][armed][0] - rows["t_scn"][armed][0])
    truth = result.drive.record.arrays()
    t = truth["t"] - t_arm
    keep = (t >= 0.0) & (t < cfg.duration)
    t, xp = t[keep], truth["xp"][keep]
    ref = np.array([reference.position(x) for x in t])
    t_cmd = rows["t_scn"][armed]
    return Run(t, ref, xp, t_cmd, rows["command"][armed], bool(faults),
               faults[0].code.name if faults else None)


def frf(rig: Rig, corner: Corner, quick: bool = False) -> list[dict]:
    lo, hi = FRF_BAND_HZ
    n = FRF_POINTS[quick]
    freqs = [lo * (hi / lo) ** (i / (n - 1)) for i in range(n)]
    rows = []
    for amplitude in FRF_AMPLITUDES_M:
        segments, windows, t = [(1.0, Hold(0.0))], [], 1.0
        for f in freqs:
            period = 1.0 / f
            settle = max(FRF_SETTLE[quick][0], math.ceil(FRF_SETTLE[quick][1] * f))
            measure = max(FRF_MEASURE[quick][0], math.ceil(FRF_MEASURE[quick][1] * f))
            segments.append(((settle + measure) * period, SineBurst(0.0, amplitude,
                                                                    2 * math.pi * f)))
            windows.append((t + settle * period, t + (settle + measure) * period))
            t += (settle + measure) * period
        r = run_loop(rig, rig.simulation(corner, duration=t), Schedule(segments))
        points = []
        for f, (t0, t1) in zip(freqs, windows):
            sel = (r.t >= t0) & (r.t < t1)
            if r.diverged or sel.sum() < 8:
                break
            w = 2 * math.pi * f
            y, _ = fundamental(r.t[sel], r.xp[sel], w)
            ref, _ = fundamental(r.t[sel], r.ref[sel], w)
            g = y / ref
            points.append({"f_hz": f, "gain_db": db(g), "phase_deg": deg(g)})
        gains = [p["gain_db"] for p in points]
        bw = bandwidth([p["f_hz"] for p in points], gains)
        rows.append({**_base(rig, corner), "amplitude_m": amplitude, "points": points,
                     "peak_db": max(gains) if gains else None, "bandwidth_hz": bw,
                     # null also when the gain was below -3 dB from the first point on:
                     # that is no bandwidth above the band
                     "bandwidth_above_band": bw is None and len(points) == n
                     and min(gains) >= -3.0,
                     "diverged": r.diverged, "fault": r.fault})
    return rows


def steps(rig: Rig, corner: Corner, quick: bool = False) -> list[dict]:
    rows = []
    for size in STEP_SIZES_M:
        t_back, t_end = STEP_AT_S + STEP_HOLD_S, STEP_AT_S + 2 * STEP_HOLD_S
        ref = StepSequence([(0.0, 0.0), (STEP_AT_S, size), (t_back, 0.0)], duration=t_end)
        r = run_loop(rig, rig.simulation(corner, duration=t_end), ref)
        segments = (("out", StepSegment(STEP_AT_S, t_back, 0.0, size)),
                    ("back", StepSegment(t_back, t_end, size, 0.0)))
        for direction, seg in segments:
            row = {**_base(rig, corner), "size_m": size, "direction": direction,
                   "diverged": r.diverged, "fault": r.fault}
            if not r.diverged:
                m = step_metrics(r.t, r.xp, seg, SETTLING_FLOOR_M)
                row.update(overshoot_pct=m.overshoot_pct, settling_time_s=m.settling_time_s,
                           steady_state_error_m=m.steady_state_error_m)
            else:
                row.update(overshoot_pct=None, settling_time_s=None, steady_state_error_m=None)
            rows.append(row)
    return rows


def _recovery(t: np.ndarray, e: np.ndarray, t_step: float) -> tuple[float, float | None]:
    """(peak |e| after the step, time from the step until |e| stays within the band)."""
    sel = t >= t_step
    ts, es = t[sel], np.abs(e[sel])
    outside = es > RECOVERY_BAND_M
    if outside[-1]:
        return float(es.max()), None
    if not outside.any():
        return float(es.max()), 0.0
    last = int(np.nonzero(outside)[0][-1])
    return float(es.max()), float(ts[last + 1] - t_step)


def load_steps(rig: Rig, corner: Corner, quick: bool = False) -> list[dict]:
    rows = []
    for during, t_step in (("rest", LOAD_AT_REST_S), ("sine", LOAD_DURING_SINE_S)):
        duration = t_step + LOAD_RUN_S
        cfg = rig.simulation(corner, scenario="hold" if during == "rest" else "sine",
                             duration=duration)
        plain = run_loop(rig, cfg) if during == "sine" else None
        for newtons in LOAD_STEP_N:
            r = run_loop(rig, cfg, load_steps=((t_step, newtons),))
            row = {**_base(rig, corner), "newtons": newtons, "during": during,
                   "diverged": r.diverged, "fault": r.fault, "peak_m": None,
                   "recovery_s": None}
            if not r.diverged:
                if plain is None:
                    t, e = r.t, r.error
                else:   # both on the plain run's sample times (lock-step: each from arming)
                    t = plain.t
                    e = np.interp(t, r.t, r.xp) - plain.xp
                row["peak_m"], row["recovery_s"] = _recovery(t, e, t_step)
            rows.append(row)
    return rows


def hold(rig: Rig, corner: Corner, quick: bool = False) -> list[dict]:
    rows, seen = [], set()
    for noise in HOLD_NOISE_M:
        cfg = rig.simulation(corner, scenario="hold", duration=HOLD_S[quick], noise_m=noise)
        if cfg.plant.encoder_noise in seen:     # the corner's own noise is already this row's
            continue
        seen.add(cfg.plant.encoder_noise)
        r = run_loop(rig, cfg)
        ok = not r.diverged
        rows.append({**_base(rig, corner), "noise_m": cfg.plant.encoder_noise,
                     "diverged": not ok, "fault": r.fault,
                     "position_pp_m": _finite(position_peak_to_peak(r.t, r.xp)) if ok else None,
                     "command_hf_rms_rad_s": _finite(command_hf_rms(r.t_command, r.command,
                                                                    rig.rate_hz))
                     if ok else None})
    return rows


def sine(rig: Rig, corner: Corner, quick: bool = False) -> list[dict]:
    cfg = rig.simulation(corner, scenario="sine", duration=SINE_S[quick])
    r = run_loop(rig, cfg, scenario_reference("sine", duration=cfg.duration))
    ok = not r.diverged
    e = r.error[r.after(SINE_SKIP_S)]
    return [{**_base(rig, corner), "diverged": not ok, "fault": r.fault,
             "rms_error_m": _finite(rms(e)) if ok and e.size else None,
             "max_error_m": float(np.max(np.abs(e))) if ok and e.size else None,
             "command_hf_rms_rad_s": _finite(command_hf_rms(r.t_command, r.command,
                                                            rig.rate_hz))
             if ok else None}]


def margins(rig: Rig, corner: Corner, quick: bool = False) -> list[dict]:
    cfg = rig.simulation(corner)
    ctl = make_controller(cfg.controller, cfg.preset, cfg.rate_hz, cfg.g0, cfg.limits,
                          cfg.model_delay)
    m = loop_margins(ctl, loop_plants(cfg.plant), cfg.delay)
    return [{**_base(rig, corner), **m.as_dict()}]


RUNNERS = {"frf": frf, "steps": steps, "load_steps": load_steps, "hold": hold, "sine": sine,
           "margins": margins}


def run_case(case: str, rig: Rig, corner: Corner, quick: bool) -> list[dict]:
    return RUNNERS[case](rig, corner, quick)



