"""Offline closed loop: the controller sampled at the loop rate, the plant integrated between.

Timing of one period k (``t_k = k*Ts``): the encoder is read at ``t_k``, the controller computes
``u[k]`` from it, and ``u[k]`` reaches the plant at ``t_k + delay`` (transport delay: compute time
plus the bus), where it is held until the next command arrives. The plant is integrated exactly
piecewise: a period is split at the instant the held command changes.

No clock, no bus: this is the reference against which the CAN loop is measured.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from eha_hil.config import ConfigError, require_non_negative, require_positive
from eha_hil.control.factory import (
    CONTROLLERS,
    check_loop,
    make_controller,
    require_stable,
)
from eha_hil.control.gains import GainPreset, preset_for
from eha_hil.control.limits import CommandLimits
from eha_hil.control.margins import Margins, loop_margins, loop_plants
from eha_hil.control.references import (
    SCENARIOS,
    JerkLimits,
    Reference,
    scenario_reference,
)
from eha_hil.control.stability import StabilityReport, hydraulic_plant
from eha_hil.records.metrics import (
    StepMetrics,
    command_hf_rms,
    position_peak_to_peak,
    rms,
    step_metrics,
    tracking_window,
)
from eha_hil.schemas import schema_id
from sim_target.encoder import Encoder
from sim_target.plant import EHAPlant, PlantConfig

DIVERGED_STROKE_FACTOR = 1.5   # |xp| beyond 1.5 x the stroke: the loop has run away


@dataclass(frozen=True)
class SimulationConfig:
    controller: str = "eso"
    scenario: str = "sine"
    rate_hz: float = 1000.0
    duration: float = 10.0
    gains: str = "auto"
    delay: float = 0.0                 # true transport delay [s]
    model_delay: float | None = None   # delay the observer assumes (default: the true one)
    plant: PlantConfig = field(default_factory=PlantConfig)
    nominal_beta: float = 1.8e9        # what the controller's g0 is computed with
    limits: CommandLimits = field(default_factory=CommandLimits)
    jerk_limited: bool = False
    jerk_limits: JerkLimits = field(default_factory=JerkLimits)
    seed: int = 0
    check: bool = True
    record_truth: bool = False         # true acceleration and lumped disturbance (plots, figures)
    # the controller starts with the plant's holding command in force, as the plant does
    # (False: with 0, as the gateway starts and the paper reproduction keeps)
    start_at_holding_command: bool = True

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ConfigError("controller", f"must be one of {', '.join(CONTROLLERS)}, "
                                            f"got {self.controller!r}")
        if self.scenario not in SCENARIOS:
            raise ConfigError("scenario", f"must be one of {', '.join(SCENARIOS)}, "
                                          f"got {self.scenario!r}")
        require_positive("rate_hz", self.rate_hz)
        require_positive("duration", self.duration)
        require_non_negative("delay", self.delay)
        if self.model_delay is not None:
            require_non_negative("model_delay", self.model_delay)
        require_positive("nominal_beta", self.nominal_beta)
        try:
            preset_for(self.gains, self.rate_hz)
        except ValueError as err:
            raise ConfigError("gains", str(err)) from None
        if self.plant.step_hz < self.rate_hz:
            raise ConfigError("plant.step_hz", f"plant integration rate {self.plant.step_hz:g} Hz "
                                               f"is below the loop rate {self.rate_hz:g} Hz")

    @property
    def g0(self) -> float:
        """The controller's input gain: plant geometry with the nominal bulk modulus."""
        return dataclasses.replace(self.plant, beta=self.nominal_beta).g0

    @property
    def preset(self) -> GainPreset:
        return preset_for(self.gains, self.rate_hz)

    def reference(self) -> Reference:
        ref = scenario_reference(self.scenario, jerk_limited=self.jerk_limited,
                                 jerk_limits=self.jerk_limits, duration=self.duration)
        return ref.offset_by(self.plant.xp0) if self.plant.xp0 else ref

    def stability(self) -> StabilityReport:
        """The check on the nominal plant (chain, and eq. 1 linearised at nominal beta)."""
        nominal = EHAPlant(dataclasses.replace(self.plant, beta=self.nominal_beta))
        hydraulic = hydraulic_plant(*nominal.linearise(self.plant.xp0))
        fn = require_stable if self.check else check_loop
        return fn(self.controller, self.preset, self.rate_hz, self.g0, self.delay, self.limits,
                  hydraulic, self.model_delay)


    def margins(self) -> Margins:
        """Ms and Mt of the loop on the simulated plant, linearised (its true bulk modulus,
        the loop's true delay; eha_hil.control.margins)."""
        model_delay = self.delay if self.model_delay is None else self.model_delay
        controller = make_controller(self.controller, self.preset, self.rate_hz, self.g0,
                                     self.limits, model_delay)
        return loop_margins(controller, loop_plants(self.plant), self.delay)


@dataclass
class SimulationResult:
    config: SimulationConfig
    stability: StabilityReport
    t: np.ndarray
    ref: np.ndarray            # x1d at each sample
    y: np.ndarray              # measured position
    xp: np.ndarray             # true position
    xv: np.ndarray             # true velocity
    pa: np.ndarray
    pb: np.ndarray
    command: np.ndarray        # limited command sent at each sample
    unlimited: np.ndarray      # controller output before the limits
    xhat: np.ndarray | None    # (n, 4) observer estimates, ESO only
    kd: np.ndarray | None
    accel: np.ndarray | None        # true acceleration (record_truth)
    disturbance: np.ndarray | None  # true lumped disturbance (record_truth)
    diverged_at: float | None
    wall_time_s: float = 0.0

    @property
    def error(self) -> np.ndarray:
        return self.xp - self.ref

    def tracking(self) -> tuple[float, float]:
        if self.diverged_at is not None:
            return math.inf, math.inf
        e = self.error[tracking_window(self.t, self.config.scenario)]
        if e.size == 0:   # a sine run no longer than the skipped start-up
            return math.nan, math.nan
        return rms(e), float(np.max(np.abs(e)))

    def steps(self) -> list[StepMetrics]:
        if self.diverged_at is not None:
            return []
        t_final = float(self.t[-1]) + 1.0 / self.config.rate_hz
        return [step_metrics(self.t, self.xp, seg._replace(t_end=min(seg.t_end, t_final)))
                for seg in self.config.reference().steps(t_final) if seg.t_start < t_final]

    def summary(self) -> dict:
        """The JSON contract of ``eha-hil simulate --json`` (keep its keys stable)."""
        cfg = self.config
        rms_e, max_e = self.tracking()
        out = {
            "schema": schema_id("simulate"),
            "controller": cfg.controller,
            "scenario": cfg.scenario,
            "rate_hz": cfg.rate_hz,
            "plant": cfg.plant.fidelity,
            "gains": cfg.preset.name,
            "stable": self.stability.stable,
            "spectral_radius": self.stability.spectral_radius,
            "diverged": self.diverged_at is not None,
            "diverged_at_s": self.diverged_at,
            "rms_error_m": _finite_or_none(rms_e),
            "max_error_m": _finite_or_none(max_e),
            "max_abs_command_rad_s": float(np.max(np.abs(self.command))) if self.command.size
            else None,
            "command_hf_rms_rad_s": None if self.diverged_at is not None else _finite_or_none(
                command_hf_rms(self.t, self.command, cfg.rate_hz)),
            "duration_s": cfg.duration,
            "delay_s": cfg.delay,
            "margins": cfg.margins().as_dict(),
            "wall_time_s": self.wall_time_s,
        }
        if cfg.scenario == "step":
            out["steps"] = [s.as_dict() for s in self.steps()]
        if cfg.scenario == "hold":
            out["position_pp_m"] = None if self.diverged_at is not None else _finite_or_none(
                position_peak_to_peak(self.t, self.xp))
        return out


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


def simulate(cfg: SimulationConfig, progress: Callable[[float], None] | None = None,
             reference: Reference | None = None,
             load_steps: Sequence[tuple[float, float]] = ()) -> SimulationResult:
    """Run one closed loop; raises UnstableLoopError first if the check refuses it.

    ``progress`` is called with the completed fraction about a hundred times per run.
    ``reference`` replaces the scenario's (the scorecard's stepped sines and steps);
    ``load_steps``: ``(t, newtons)``, the load force is ``newtons`` from ``t`` on (the plant's
    ``FL`` before the first).
    """

    stability = cfg.stability()
    wall0 = time.perf_counter()
    plant = EHAPlant(cfg.plant)
    encoder = Encoder(cfg.plant.encoder_resolution, cfg.plant.encoder_noise, cfg.seed)
    reference = cfg.reference() if reference is None else reference
    loads = sorted((float(t), float(f)) for t, f in load_steps)
    model_delay = cfg.delay if cfg.model_delay is None else cfg.model_delay
    controller = make_controller(cfg.controller, cfg.preset, cfg.rate_hz, cfg.g0, cfg.limits,
                                 model_delay)
    ts = 1.0 / cfg.rate_hz
    n = int(round(cfg.duration * cfg.rate_hz))
    whole = int(math.floor(cfg.delay / ts + 1e-12))
    frac_ts = cfg.delay - whole * ts
    if frac_ts < 1e-12 * ts:
        frac_ts = 0.0

    rec = {k: np.zeros(n) for k in ("t", "ref", "y", "xp", "xv", "pa", "pb", "u", "w")}
    # the estimates by column (one row assigned from a tuple costs as much as four floats)
    xhat_cols = [np.zeros(n) for _ in range(4)] if controller.name == "eso" else None
    kd_rec = np.zeros(n) if controller.name == "eso" else None
    # the truth (acceleration, disturbance) is evaluated over the whole record after the loop,
    # from the state and the command held at each sample
    wm_rec = np.zeros(n) if cfg.record_truth else None
    truth_w_rec = np.zeros(n) if cfg.record_truth else None
    progress_every = max(1, n // 100)
    t_rec, ref_rec, y_rec, xp_rec, xv_rec = rec["t"], rec["ref"], rec["y"], rec["xp"], rec["xv"]
    pa_rec, pb_rec, u_rec, w_rec = rec["pa"], rec["pb"], rec["u"], rec["w"]

    state = plant.initial_state()
    u_hold = plant.holding_command(state)
    # The plant starts at rest with the holding command in force (commands below): so does
    # the controller, else its first command drops the leakage flow (4.5 rad/s on the realistic
    # plant): a step that starts the hunting.
    controller.reset(encoder.read(state.xp), u_hold if cfg.start_at_holding_command else 0.0)
    # The loop keeps the state as plain floats and advances it by the period's two fixed spans.
    xp, xv, pa, pb, wm = state
    advance_early = plant.advancer(frac_ts) if frac_ts > 0.0 else None
    advance_late = plant.advancer(ts - frac_ts)
    # the period in which the next load step falls (it acts from that period's start)
    next_load_k = int(math.ceil(loads[0][0] / ts - 1e-9)) if loads else n
    read, sample, step = encoder.read, reference.sample, controller.step
    isfinite = math.isfinite
    # commands[j] is u[k-j]; the plant sees u[k-whole-1] early in a period, u[k-whole] late.
    commands: deque[float] = deque([u_hold] * (whole + 2), maxlen=whole + 2)
    stroke = DIVERGED_STROKE_FACTOR * cfg.plant.xp_lim
    g0 = cfg.g0
    diverged_at = None
    # A run that diverges (with --no-check) overflows on its way out; it is detected below.
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(n):
            t = k * ts
            if k >= next_load_k:
                load = loads.pop(0)[1]
                advance_early = plant.advancer(frac_ts, load) if frac_ts > 0.0 else None
                advance_late = plant.advancer(ts - frac_ts, load)
                next_load_k = int(math.ceil(loads[0][0] / ts - 1e-9)) if loads else n
            y = read(xp)
            ref = sample(t)
            u = step(y, ref)
            commands.appendleft(u)
            early, late = commands[whole + 1], commands[whole]
            t_rec[k], ref_rec[k], y_rec[k] = t, ref.x, y
            xp_rec[k], xv_rec[k], pa_rec[k], pb_rec[k] = xp, xv, pa, pb
            u_rec[k] = u
            if xhat_cols is not None:
                xhat_cols[0][k], xhat_cols[1][k], xhat_cols[2][k], xhat_cols[3][k] = \
                    controller.estimates()
                kd_rec[k] = controller.kd
                w_rec[k] = controller.unlimited_command
            else:
                w_rec[k] = u
            if wm_rec is not None:
                wm_rec[k], truth_w_rec[k] = wm, early if frac_ts > 0 else late
            if progress is not None and k % progress_every == 0:
                progress(k / n)
            if advance_early is not None:
                xp, xv, pa, pb, wm = advance_early(xp, xv, pa, pb, wm, early)
            xp, xv, pa, pb, wm = advance_late(xp, xv, pa, pb, wm, late)
            if not (abs(xp) < stroke and isfinite(pa) and isfinite(pb) and isfinite(u)):
                diverged_at = t + ts
                n = k + 1
                break

    if progress is not None:
        progress(1.0)

    def cut(a):
        return None if a is None else a[:n]

    xhat_rec = None if xhat_cols is None else np.column_stack(xhat_cols)

    accel_rec = dist_rec = None
    if wm_rec is not None:
        with np.errstate(over="ignore", invalid="ignore"):
            accel_rec, dist_rec = plant.truth(cut(xp_rec), cut(xv_rec), cut(pa_rec), cut(pb_rec),
                                              cut(wm_rec), cut(truth_w_rec), g0=g0)

    return SimulationResult(
        cfg, stability, cut(t_rec), cut(ref_rec), cut(y_rec), cut(xp_rec), cut(xv_rec),
        cut(pa_rec), cut(pb_rec), cut(u_rec), cut(w_rec), cut(xhat_rec), cut(kd_rec),
        cut(accel_rec), cut(dist_rec), diverged_at, time.perf_counter() - wall0)
