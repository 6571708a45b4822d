"""Identification of the numbers the controller and the stability check need, from bus data.

The test (:func:`identification_plan`), run by the configured loop through the gateway:

1. Two glides at constant speed, one each way, with a multisine on top (lines every 2 Hz from
   4 to 40 Hz, amplitudes of constant acceleration, Schroeder phases). The piston never
   reverses in a glide, so friction is a constant force plus a viscous one: the dynamics about
   that motion are linear. Over whole multisine periods of each glide the command-to-position
   response is measured line by line (the indirect estimate, both driven by the reference);
   the two glides' difference is the uncertainty of each line.
2. Glides at three speeds each way without multisine: the force map. ``EHA_DRIVE_STATUS``
   carries both chamber pressures (20 ms); while cruising, ``SA*PA - SB*PB`` is load, spring,
   Coulomb and viscous friction: a linear regression gives them with their standard errors.

The dynamic model fitted (:func:`fit_dynamics`) is the control-oriented one of the ESO,
``x''' = g0*u(t - tau) - 2*zeta*wh*x'' - wh^2*x'`` sampled with the zero-order hold: g0 is the
input gain as the ESO sees it (the high-frequency gain of jerk per rad/s), wh and zeta the
hydraulic mode, tau the delay from a command leaving the gateway to the piston responding
(bus, drive latency and its speed loop together).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from eha_hil.config import ConfigError
from eha_hil.control.factory import check_loop
from eha_hil.control.gains import PRESETS, preset_for
from eha_hil.control.references import Reference
from eha_hil.control.stability import LinearPlant, StabilityReport, hydraulic_plant
from eha_hil.gateway.config import GatewayConfig
from sim_target.plant import EHAPlant, PlantConfig

from .excitation import Glide, Hold, Multisine, Schedule, Sum, Windowed, require_inside

MULTISINE_PERIOD_S = 0.5
MULTISINE_LINES = tuple(range(2, 21))        # x 1/period: 4 .. 40 Hz
SETTLE_PERIODS = 1
MEASURE_PERIODS = 2
FRICTION_SPEEDS = (0.025, 0.05, 0.1)         # m/s; above the Stribeck region of an EHA
FRICTION_CRUISE_S = 0.4
RAMP_S = 0.3
GLIDE_SPEED = 0.03                           # m/s, the glides carrying the multisine
LINE_ACCEL = 0.15                            # m/s^2, each line's acceleration amplitude
# A cruise's first part still carries the end of the ramp's transient.
CRUISE_SKIP_S = 0.1


@dataclass(frozen=True)
class IdentificationPlan:
    reference: Schedule
    lines_hz: tuple[float, ...]
    dynamic_windows: tuple[tuple[float, float], ...]     # multisine measurement windows
    cruises: tuple[tuple[float, float, float], ...]      # (t_from, t_to, speed)
    centre: float


def _move(x: float, target: float, speed: float) -> Glide | None:
    """A glide from ``x`` to ``target`` at up to ``speed`` (slower for a short one)."""
    gap = target - x
    if abs(gap) < 1e-9:
        return None
    cruise = max(0.0, abs(gap) / speed - RAMP_S)
    return Glide(x, math.copysign(abs(gap) / (RAMP_S + cruise), gap), RAMP_S, cruise)


def identification_plan(cfg: GatewayConfig, centre: float = 0.0, speed: float = GLIDE_SPEED,
                        line_accel: float = LINE_ACCEL) -> IdentificationPlan:
    """The test as one reference; refused if any of it would leave the soft limits."""
    if not speed > 0:
        raise ConfigError("--speed", f"must be > 0, got {speed}")
    if not line_accel > 0:
        raise ConfigError("--line-accel", f"must be > 0, got {line_accel}")
    period = MULTISINE_PERIOD_S
    n = len(MULTISINE_LINES)
    lines = tuple((2 * math.pi * j / period, line_accel / (2 * math.pi * j / period) ** 2,
                   -math.pi * k * (k + 1) / n) for k, j in enumerate(MULTISINE_LINES))
    multisine = Multisine(0.0, lines, period)
    cruise = (SETTLE_PERIODS + MEASURE_PERIODS) * period + CRUISE_SKIP_S
    travel = speed * (RAMP_S + cruise)
    start = centre - 0.5 * travel
    lead = cfg.arming.blend_s + 0.1
    # From rest at the centre to the first glide's start at the glide speed: never faster
    # than the test itself (the arming blend alone would rush there).
    segments: list[tuple[float, Reference]] = [(lead, Hold(centre))]
    t = lead
    to_start = _move(centre, start, speed)
    if to_start is not None:
        segments += [(to_start.duration, to_start), (0.2, Hold(start))]
        t += to_start.duration + 0.2
    windows, cruises = [], []
    x = start
    for direction in (1, -1):
        glide = Glide(x, direction * speed, RAMP_S, cruise)
        segments.append((glide.duration, Sum((glide, Windowed(multisine, RAMP_S, glide.duration)),
                                             glide.duration)))
        t_meas = t + RAMP_S + CRUISE_SKIP_S + SETTLE_PERIODS * period
        windows.append((t_meas, t_meas + MEASURE_PERIODS * period))
        t += glide.duration
        x += glide.travel
        segments.append((0.2, Hold(x)))
        t += 0.2
    peak = multisine.peak()
    require_inside(cfg, start - peak, start + travel + peak, "--speed")
    for v in FRICTION_SPEEDS:
        f_travel = v * (RAMP_S + FRICTION_CRUISE_S)
        f_start = centre - 0.5 * f_travel
        require_inside(cfg, f_start, f_start + f_travel, "--speed")
        to_start = _move(x, f_start, speed)
        if to_start is not None:
            segments += [(to_start.duration, to_start), (0.1, Hold(f_start))]
            t += to_start.duration + 0.1
            x = f_start
        for direction in (1, -1):
            glide = Glide(x, direction * v, RAMP_S, FRICTION_CRUISE_S)
            segments += [(glide.duration, glide), (0.1, Hold(x + glide.travel))]
            cruises.append((t + RAMP_S + CRUISE_SKIP_S, t + RAMP_S + FRICTION_CRUISE_S,
                            direction * v))
            t += glide.duration + 0.1
            x += glide.travel
    home = _move(x, centre, speed)
    if home is not None:
        segments.append((home.duration, home))
    segments.append((0.3, Hold(centre)))
    return IdentificationPlan(Schedule(segments),
                              tuple(j / period for j in MULTISINE_LINES), tuple(windows),
                              tuple(cruises), centre)


# -- measurement ---------------------------------------------------------------------------------
def line_amplitudes(t: np.ndarray, x: np.ndarray, lines_hz, window: tuple[float, float]
                    ) -> np.ndarray:
    """Complex amplitudes (``b + j a`` of ``a cos + b sin``) of ``x`` at each line, least
    squares over ``window`` with an offset and a slope (the glide) besides the lines."""
    sel = (t >= window[0]) & (t < window[1])
    tt, xx = t[sel], x[sel]
    cols = [np.ones_like(tt), tt - tt.mean()]
    for f in lines_hz:
        w = 2 * math.pi * f
        cols += [np.cos(w * tt), np.sin(w * tt)]
    coef, *_ = np.linalg.lstsq(np.column_stack(cols), xx, rcond=None)
    return coef[3::2] + 1j * coef[2::2]


@dataclass(frozen=True)
class PlantFRF:
    """Command (at the deadline) to position (at the sample instant), line by line: the mean
    of the glides and its uncertainty (half their difference, relative)."""

    f_hz: np.ndarray
    response: np.ndarray
    spread: np.ndarray

    def as_list(self) -> list[dict]:
        return [{"f_hz": float(f), "gain_db": float(20 * np.log10(abs(p))),
                 "phase_deg": float(np.degrees(np.angle(p))), "spread": float(s)}
                for f, p, s in zip(self.f_hz, self.response, self.spread)]


def measure_plant(samples: tuple[np.ndarray, np.ndarray], commands: tuple[np.ndarray, np.ndarray],
                  plan: IdentificationPlan) -> PlantFRF:
    """``samples``: (sample instants, positions); ``commands``: (deadlines, commands sent)."""
    per_glide = []
    for window in plan.dynamic_windows:
        if np.count_nonzero((samples[0] >= window[0]) & (samples[0] < window[1])) < 100:
            raise ValueError(f"no encoder samples over the multisine window {window[0]:.2f}-"
                             f"{window[1]:.2f} s")
        y = line_amplitudes(*samples, plan.lines_hz, window)
        u = line_amplitudes(*commands, plan.lines_hz, window)
        per_glide.append(y / u)
    a, b = per_glide
    mean = 0.5 * (a + b)
    return PlantFRF(np.array(plan.lines_hz), mean, np.abs(a - b) / (2 * np.abs(mean)))


# -- dynamic model -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Estimate:
    value: float
    std: float          # one standard deviation, same unit

    def as_dict(self) -> dict:
        rel = abs(self.std / self.value) if self.value else None
        return {"value": self.value, "std": self.std, "rel_std": rel}


@dataclass(frozen=True)
class DynamicsFit:
    g0: Estimate                 # 1/s^3 per rad/s
    wh: Estimate                 # rad/s
    zeta: Estimate
    delay_s: Estimate
    rms_db: float                # residual of the fit, magnitude
    rms_deg: float               # and phase

    @property
    def hydraulic_hz(self) -> Estimate:
        return Estimate(self.wh.value / (2 * math.pi), self.wh.std / (2 * math.pi))


def model_plant(g0: float, wh: float, zeta: float) -> LinearPlant:
    """``x''' = g0 u - 2 zeta wh x'' - wh^2 x'`` in the states (x, x', x'')."""
    a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, -wh * wh, -2 * zeta * wh]])
    b = np.array([[0.0], [0.0], [g0]])
    return LinearPlant(a, b, np.array([[1.0, 0.0, 0.0]]), "identified")


def model_response(params: np.ndarray, f_hz: np.ndarray, ts: float) -> np.ndarray:
    """The fitted model's response at ``f_hz`` (params: log g0, log wh, log zeta, delay).

    The same sampled model as ``plant_response(model_plant(...))`` (zero-order hold, delay
    split into whole and fractional periods as :func:`eha_hil.control.discretise.zoh_delayed`
    does), worked in the eigenbasis of the companion matrix, where each mode is a scalar:
    no matrix exponential in the fit's inner loop (hundreds of calls, and a small ``expm``
    costs milliseconds where BLAS threads contend for a shared machine's cores).
    """
    g0, wh, zeta, delay = math.exp(params[0]), math.exp(params[1]), math.exp(params[2]), params[3]
    delay = max(float(delay), 0.0)
    disc = complex(zeta * zeta - 1.0) ** 0.5 * wh
    if abs(disc) < 1e-9 * wh:                    # critically damped: split the double root
        disc = 1e-9 * wh
    lam = np.array([0.0, -zeta * wh + disc, -zeta * wh - disc])
    vander = np.vstack([np.ones(3), lam, lam * lam])            # eigenvectors [1, l, l^2]
    b = np.linalg.solve(vander, np.array([0.0, 0.0, g0]))      # V^-1 B
    c = vander[0]                                               # C V
    whole = int(math.floor(delay / ts + 1e-12))
    frac = delay / ts - whole
    if frac < 1e-12:
        frac = 0.0

    def held(t: float) -> np.ndarray:             # int_0^t e^{l s} ds
        with np.errstate(invalid="ignore", divide="ignore"):
            out = np.where(lam == 0, t, (np.exp(lam * t) - 1.0) / np.where(lam == 0, 1, lam))
        return out

    late = held((1.0 - frac) * ts)
    early = np.exp(lam * (1.0 - frac) * ts) * held(frac * ts)
    z = np.exp(2j * math.pi * np.asarray(f_hz, dtype=float) * ts)[:, None]
    modes = (late * z ** (-whole) + early * z ** (-whole - 1)) / (z - np.exp(lam * ts))
    return (modes * (c * b)).sum(axis=1)


def _residuals(params, frf: PlantFRF, ts: float, weights: np.ndarray) -> np.ndarray:
    ratio = np.log(frf.response / model_response(params, frf.f_hz, ts))
    return np.concatenate([ratio.real * weights, ratio.imag * weights])


def _levy_start(frf: PlantFRF, delay: float) -> np.ndarray | None:
    """Linear least squares of ``1/(P jw) = (wh^2 - w^2 + 2j zeta wh w)/g0`` (delay and hold
    taken off the phase): a start for the nonlinear fit that needs no nominal value."""
    w = 2 * math.pi * frf.f_hz
    q = np.exp(-1j * w * delay) / (frf.response * 1j * w)
    # Re q = p2 - w^2 p1, Im q = w p3 with p1 = 1/g0, p2 = wh^2/g0, p3 = 2 zeta wh/g0
    m = np.column_stack([-w * w, np.ones_like(w)])
    (p1, p2), *_ = np.linalg.lstsq(m, q.real, rcond=None)
    p3 = float(np.sum(w * q.imag) / np.sum(w * w))
    if not (p1 > 0 and p2 > 0 and p3 > 0):
        return None
    wh = math.sqrt(p2 / p1)
    zeta = min(max(p3 / (2 * wh * p1), 1e-3), 5.0)
    return np.array([math.log(1 / p1), math.log(wh), math.log(zeta), delay])


def fit_dynamics(frf: PlantFRF, ts: float) -> DynamicsFit:
    """Weighted least squares on the log of the response (magnitude and phase alike), each
    line weighted by its measured spread; standard errors from the Jacobian."""
    # here, not at the top: scipy.optimize is 0.3 s of every command's start, and only
    # identify fits
    from scipy.optimize import least_squares

    weights = 1.0 / np.maximum(frf.spread, 0.02)
    best = None
    for delay0 in (0.0, 0.5 * ts, ts, 2 * ts):
        start = _levy_start(frf, delay0 + 0.5 * ts)
        if start is None:
            continue
        start[3] = delay0
        fit = least_squares(_residuals, start, args=(frf, ts, weights),
                            bounds=([-np.inf, -np.inf, math.log(1e-3), 0.0],
                                    [np.inf, np.inf, math.log(5.0), 10 * ts]))
        if best is None or fit.cost < best.cost:
            best = fit
    if best is None:
        raise ValueError("the measured response fits no hydraulic model (no resonance seen): "
                         "is the piston moving? (check --speed and the fault events)")
    dof = max(1, best.fun.size - best.x.size)
    s2 = 2 * best.cost / dof
    try:
        cov = np.linalg.inv(best.jac.T @ best.jac) * s2
        std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:
        std = np.full(4, math.inf)
    g0, wh, zeta = (math.exp(v) for v in best.x[:3])
    ratio = np.log(frf.response / model_response(best.x, frf.f_hz, ts))
    return DynamicsFit(Estimate(g0, g0 * std[0]), Estimate(wh, wh * std[1]),
                       Estimate(zeta, zeta * std[2]), Estimate(float(best.x[3]), float(std[3])),
                       float(np.sqrt(np.mean(ratio.real**2)) * 20 / math.log(10)),
                       float(np.degrees(np.sqrt(np.mean(ratio.imag**2)))))


# -- force map -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class FrictionFit:
    coulomb_n: Estimate
    viscous_n_s_m: Estimate
    load_n: Estimate
    spring_n_m: Estimate
    rms_n: float
    points: int


def fit_friction(force: np.ndarray, position: np.ndarray, velocity: np.ndarray) -> FrictionFit:
    """``F = F0 + k x + Fc sgn(v) + c v`` by least squares over cruising samples."""
    if force.size < 6 or np.unique(np.sign(velocity)).size < 2:
        raise ValueError(f"{force.size} cruising pressure samples, not enough both ways for the "
                         f"force map (are EHA_DRIVE_STATUS frames arriving?)")
    basis = np.column_stack([np.ones_like(force), position, np.sign(velocity), velocity])
    coef, *_ = np.linalg.lstsq(basis, force, rcond=None)
    resid = force - basis @ coef
    dof = max(1, force.size - 4)
    s2 = float(resid @ resid) / dof
    std = np.sqrt(np.diag(np.linalg.inv(basis.T @ basis)) * s2)
    f0, k, fc, c = coef
    return FrictionFit(Estimate(float(fc), float(std[2])), Estimate(float(c), float(std[3])),
                       Estimate(float(f0), float(std[0])), Estimate(float(k), float(std[1])),
                       float(np.sqrt(np.mean(resid**2))), int(force.size))


def cruising_force(status: dict[str, np.ndarray], rows: np.ndarray, plan: IdentificationPlan,
                   nominal: PlantConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(piston force, position, velocity) at the pressure frames received while cruising.

    The force is ``SA*PA - SB*PB`` with the configured areas (geometry is known); position and
    velocity from the encoder samples around the frame (a line through +-10 samples)."""
    t_scn = rows["t_scn"]
    reach = 10.5 * float(np.median(np.diff(rows["t"])))
    t_sample = t_scn - rows["age"]
    y = rows["y"]
    force, pos, vel = [], [], []
    for cycle, pa, pb in zip(status["cycle"], status["PA"], status["PB"]):
        if (cycle >= rows.size or not math.isfinite(t_scn[cycle])
                or not (math.isfinite(pa) and math.isfinite(pb))):
            continue
        t = t_scn[cycle]
        if not any(a <= t <= b for a, b, _ in plan.cruises):
            continue
        near = (np.abs(t_sample - t) <= reach) & np.isfinite(y)
        if near.sum() < 5:
            continue
        slope, offset = np.polyfit(t_sample[near] - t, y[near], 1)
        force.append(nominal.SA * pa - nominal.SB * pb)
        pos.append(offset)
        vel.append(slope)
    return np.array(force), np.array(pos), np.array(vel)


# -- the configuration fragment ------------------------------------------------------------------
def effective_plant(nominal: PlantConfig, g0: float, wh: float) -> PlantConfig:
    """The nominal plant with the bulk modulus and the chamber B volume that give the
    identified ``g0`` and hydraulic frequency (geometry, mass and spring kept).

    In eq. 1 both numbers follow from the same oil stiffness, tied by the geometry; what
    unties them on a real EHA is a chamber B held by the charge circuit, which is a soft
    chamber B. So: the ratio of the two sets the share of chamber B, then ``beta`` sets g0
    exactly. A ratio beyond what chamber A alone gives keeps B at 1000 times its volume.
    """
    c = nominal
    sa_va = c.SA / c.VA0
    rho = (wh * wh - c.k / c.m) * c.Dp / g0
    r_max = 1.0 / (1.5 * c.xp_lim)                   # chamber B still a third full at the end
    r = sa_va * (c.SA - rho) / (rho - c.SB) if rho > c.SB else r_max     # SB/VB0
    r = min(max(r, c.SB / (1000 * c.VB0)), r_max)
    beta = g0 * c.m / (c.Dp * (sa_va + r))
    return dataclasses.replace(c, beta=beta, VB0=c.SB / r)


def _verdict(cfg: GatewayConfig) -> tuple[str, StabilityReport]:
    """The preset of the design rule for this rate, checked as the gateway will check it; if
    refused, the first preset that passes (as the refusal message would suggest)."""
    hydraulic = hydraulic_plant(*EHAPlant(cfg.plant).linearise(0.0))
    limits = cfg.command_limits()

    def check(preset_name: str) -> StabilityReport:
        preset = preset_for(preset_name, cfg.timing.rate_hz)
        reports = [check_loop(cfg.controller, preset, cfg.timing.rate_hz, cfg.plant.g0,
                              cfg.timing.transport_delay_s, limits, hydraulic, sample_age=age)
                   for age in cfg.timing.sample_ages()]
        return max(reports, key=lambda r: r.spectral_radius)

    designed = preset_for("auto", cfg.timing.rate_hz).name
    designed = designed if designed in PRESETS else "auto"
    first = check(designed)
    if first.stable:
        return designed, first
    for name, preset in PRESETS.items():
        if preset.eso.observer == "discrete":
            report = check(name)
            if report.stable:
                return name, report
    return designed, first


@dataclass(frozen=True)
class Identification:
    dynamics: DynamicsFit
    friction: FrictionFit | None
    frf: PlantFRF
    plant: PlantConfig               # the nominal plant the fragment writes
    gains: str
    stability: StabilityReport
    rate_hz: float

    def summary(self) -> dict:
        d, f = self.dynamics, self.friction
        out = {
            "g0": d.g0.as_dict(),
            "hydraulic_hz": d.hydraulic_hz.as_dict(),
            "damping": d.zeta.as_dict(),
            "transport_delay_s": d.delay_s.as_dict(),
            "coulomb_n": f.coulomb_n.as_dict() if f else None,
            "viscous_n_s_m": f.viscous_n_s_m.as_dict() if f else None,
            "load_n": f.load_n.as_dict() if f else None,
            "spring_n_m": f.spring_n_m.as_dict() if f else None,
            "fit": {"dynamics_rms_db": d.rms_db, "dynamics_rms_deg": d.rms_deg,
                    "dynamics_lines": int(self.frf.f_hz.size),
                    "friction_rms_n": f.rms_n if f else None,
                    "friction_points": f.points if f else 0},
            "configuration": {
                "gains": self.gains, "stable": self.stability.stable,
                "spectral_radius": self.stability.spectral_radius,
                "plant": {"beta": self.plant.beta, "VB0": self.plant.VB0,
                          "g0": self.plant.g0,
                          "hydraulic_hz": self.plant.hydraulic_natural_frequency() / (2 * math.pi)},
            },
            "plant_frf": self.frf.as_list(),
        }
        return out

    def fragment(self, source: str) -> str:
        """The TOML that ``run --config``, ``demo --config`` and ``simulate --plant-config``
        take: the nominal plant (controller g0, stability-check model) and the gain preset."""
        p, d, s = self.plant, self.dynamics, self.stability
        lines = [
            f"# eha-hil identify: {source}",
            f"# g0 = {d.g0.value:.4g} 1/s^3 per rad/s (+-{d.g0.std:.2g}), hydraulic mode "
            f"{d.hydraulic_hz.value:.4g} Hz (+-{d.hydraulic_hz.std:.2g}), damping "
            f"{d.zeta.value:.3g}, delay command to encoder {d.delay_s.value * 1e3:.3g} ms",
            f"# stability check ({self.rate_hz:g} Hz, gains {self.gains}): {s.summary()}",
            "",
            "[gateway]",
            'controller = "eso"',
            f'gains = "{self.gains}"',
            "",
            "[plant]",
            "# g0 = beta*Dp*(SA/VA0 + SB/VB0)/m and the hydraulic frequency of eq. 1: beta and",
            "# VB0 are the effective values that give the identified ones with this geometry",
            f"beta = {p.beta:.6g}",
            f"VB0 = {p.VB0:.6g}",
        ]
        if self.friction is not None:
            lines += [f"a0 = {p.a0:.6g}          # Coulomb friction [N]",
                      f"a2 = {p.a2:.6g}          # viscous friction on top of b [N s/m]",
                      f"FL = {p.FL:.6g}          # load force [N]",
                      f"k = {p.k:.6g}           # load spring [N/m]"]
        return "\n".join(lines) + "\n"


def identify(samples, commands, status: dict[str, np.ndarray], rows: np.ndarray,
             plan: IdentificationPlan, cfg: GatewayConfig) -> Identification:
    """Everything from one run's bus data (see the module docstring)."""
    frf = measure_plant(samples, commands, plan)
    dynamics = fit_dynamics(frf, cfg.timing.period)
    nominal = cfg.plant
    friction = None
    force, position, velocity = cruising_force(status, rows, plan, nominal)
    if force.size >= 6:
        friction = fit_friction(force, position, velocity)
        nominal = dataclasses.replace(
            nominal, a0=max(0.0, friction.coulomb_n.value),
            a2=max(0.0, friction.viscous_n_s_m.value - nominal.b),
            FL=friction.load_n.value, k=max(0.0, friction.spring_n_m.value))
    plant = effective_plant(nominal, dynamics.g0.value, dynamics.wh.value)
    gains, report = _verdict(dataclasses.replace(cfg, controller="eso", plant=plant))
    return Identification(dynamics, friction, frf, plant, gains, report, cfg.timing.rate_hz)
