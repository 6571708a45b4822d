"""Excitations: references built from segments, and the soft-limit check every one passes.

Every excitation starts with a hold at its first level for at least the gateway's arming blend
(the gateway joins the reference from the measured position at rest over ``blend_s``), so the
excitation proper always begins from rest at a known position.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass

from eha_hil.config import ConfigError
from eha_hil.control.references import Reference, RefSample, StepSequence
from eha_hil.gateway.config import GatewayConfig


class Schedule(Reference):
    """Segments one after the other: ``(duration, reference)``, each in its own local time.

    Between segments the position is continuous by construction of the segments (each starts
    where the last one ended); derivatives may jump (a sine starting at phase zero).
    """

    def __init__(self, segments: Sequence[tuple[float, Reference]]):
        if not segments:
            raise ValueError("a schedule needs at least one segment")
        self.segments = list(segments)
        self.starts = []
        t = 0.0
        for duration, _ in self.segments:
            self.starts.append(t)
            t += duration
        self.duration = t

    def sample(self, t: float) -> RefSample:
        i = max(0, bisect.bisect_right(self.starts, t) - 1)
        start, (duration, ref) = self.starts[i], self.segments[i]
        return ref.sample(min(t - start, duration) if i == len(self.segments) - 1
                          else t - start)


@dataclass(frozen=True)
class Hold(Reference):
    x: float
    duration: float = 0.0

    def sample(self, t: float) -> RefSample:
        return RefSample(self.x, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class SineBurst(Reference):
    """``centre + amplitude*sin(omega*t)``: a whole number of periods ends where it began."""

    centre: float
    amplitude: float
    omega: float

    def sample(self, t: float) -> RefSample:
        a, w = self.amplitude, self.omega
        s, c = math.sin(w * t), math.cos(w * t)
        return RefSample(self.centre + a * s, a * w * c, -a * w * w * s, -a * w**3 * c)


@dataclass(frozen=True)
class Multisine(Reference):
    """``centre + sum_j a_j sin(omega_j t + phi_j)``, periodic in ``period`` (lines j/period)."""

    centre: float
    lines: tuple[tuple[float, float, float], ...]     # (omega, amplitude, phase)
    period: float

    def sample(self, t: float) -> RefSample:
        x, dx, ddx, dddx = self.centre, 0.0, 0.0, 0.0
        for w, a, phi in self.lines:
            s, c = math.sin(w * t + phi), math.cos(w * t + phi)
            x += a * s
            dx += a * w * c
            ddx -= a * w * w * s
            dddx -= a * w**3 * c
        return RefSample(x, dx, ddx, dddx)

    def peak(self) -> float:
        """Largest excursion from the centre over one period (sampled finely)."""
        n = 4000
        return max(abs(self.sample(self.period * i / n).x - self.centre) for i in range(n))


def require_inside(cfg: GatewayConfig, lo: float, hi: float, option: str) -> None:
    """Refuse an excitation that would reach beyond the soft limits less their brake zones.

    The gateway joins the excitation from the measured position (inside the soft limits, or it
    would not arm) along a monotonic blend, so the path stays between that position and the
    excitation: inside the limits if the excitation is.
    """
    s = cfg.safety
    s_lo, s_hi = s.soft_limits_m[0] + s.brake_zone_m, s.soft_limits_m[1] - s.brake_zone_m
    if lo < s_lo - 1e-12 or hi > s_hi + 1e-12:
        raise ConfigError(option, f"the excitation spans [{lo * 1e3:+.3f}, {hi * 1e3:+.3f}] mm, "
                                  f"beyond the soft limits less the brake zone "
                                  f"[{s_lo * 1e3:+.3f}, {s_hi * 1e3:+.3f}] mm")


def require_after_blend(cfg: GatewayConfig, t: float, option: str) -> None:
    if t < cfg.arming.blend_s:
        raise ConfigError(option, f"the excitation starts at {t:g} s, inside the arming blend "
                                  f"(arming.blend_s = {cfg.arming.blend_s:g} s)")


# -- step sequences ----------------------------------------------------------------------------
DEFAULT_STEPS = "1:+10,4:-10,7:0"
STEP_HOLD_S = 3.0        # after the last step


def parse_steps(text: str) -> list[tuple[float, float]]:
    """``"T:TARGET_MM,..."`` as [(t [s], target [m])], times strictly increasing."""
    out = []
    for item in text.split(","):
        item = item.strip()
        t_text, sep, mm_text = item.partition(":")
        try:
            if not sep:
                raise ValueError
            t, mm = float(t_text), float(mm_text)
        except ValueError:
            raise ConfigError("--steps", f"{item!r} is not T:TARGET_MM (e.g. 1:+10)") from None
        if not (math.isfinite(t) and math.isfinite(mm)) or t <= 0:
            raise ConfigError("--steps", f"{item!r}: time must be > 0 and both finite")
        if out and t <= out[-1][0]:
            raise ConfigError("--steps", f"step times must increase: {t:g} after {out[-1][0]:g}")
        out.append((t, mm * 1e-3))
    return out


def step_reference(cfg: GatewayConfig, steps: list[tuple[float, float]], start: float = 0.0,
                   jerk_limited: bool = False, hold_s: float = STEP_HOLD_S) -> StepSequence:
    """The step sequence from ``start`` (held from t = 0), refused beyond the soft limits."""
    require_after_blend(cfg, steps[0][0], "--steps")
    levels = [start] + [x for _, x in steps]
    require_inside(cfg, min(levels), max(levels), "--steps")
    try:
        return StepSequence([(0.0, start)] + steps, duration=steps[-1][0] + hold_s,
                            jerk_limits=cfg.jerk_limits if jerk_limited else None)
    except ValueError as err:
        raise ConfigError("--steps", str(err)) from None


# -- stepped sine -------------------------------------------------------------------------------
@dataclass(frozen=True)
class SweepPlan:
    """The stepped sine: frequency ``i`` occupies ``[t_start[i], t_start[i] + settle + measure)``
    of the schedule; the fundamental is measured over ``[t_measure[i], t_end[i])``."""

    freqs: tuple[float, ...]
    amplitudes: tuple[float, ...]
    t_measure: tuple[float, ...]
    t_end: tuple[float, ...]
    reference: Schedule
    centre: float


def sweep_plan(cfg: GatewayConfig, f_from: float, f_to: float, points: int, amplitude: float,
               centre: float = 0.0, max_accel: float = 3.0, settle_s: float = 0.3,
               measure_s: float = 0.6, settle_periods: int = 1, measure_periods: int = 2,
               lead_s: float | None = None) -> SweepPlan:
    """Log-spaced frequencies; each settles, then is measured over whole periods.

    The amplitude at ``f`` is ``min(amplitude, max_accel/(2 pi f)^2)``: constant at low
    frequencies, constant peak acceleration above the corner, so the chamber pressures swing
    by a bounded amount (an EHA's check valves make larger swings nonlinear).
    """
    if not (0 < f_from < f_to) or not (math.isfinite(f_from) and math.isfinite(f_to)):
        raise ConfigError("--from", f"need 0 < --from < --to, got {f_from:g}, {f_to:g}")
    nyquist = 0.5 * cfg.timing.rate_hz
    if f_to > 0.25 * nyquist:
        raise ConfigError("--to", f"{f_to:g} Hz is beyond a quarter of the loop's Nyquist "
                                  f"frequency ({nyquist:g} Hz)")
    if points < 2:
        raise ConfigError("--points", f"need at least 2 frequencies, got {points}")
    if not amplitude > 0:
        raise ConfigError("--amplitude-mm", f"must be > 0, got {amplitude * 1e3:g}")
    if not max_accel > 0:
        raise ConfigError("--max-accel", f"must be > 0, got {max_accel:g}")
    require_inside(cfg, centre - amplitude, centre + amplitude, "--amplitude-mm")
    lead = cfg.arming.blend_s + 0.1 if lead_s is None else lead_s
    freqs = [f_from * (f_to / f_from) ** (i / (points - 1)) for i in range(points)]
    segments: list[tuple[float, Reference]] = [(lead, Hold(centre))]
    t = lead
    amps, t_meas, t_end = [], [], []
    for f in freqs:
        w = 2 * math.pi * f
        a = min(amplitude, max_accel / (w * w))
        n_settle = max(settle_periods, math.ceil(settle_s * f))
        n_measure = max(measure_periods, math.ceil(measure_s * f))
        period = 1.0 / f
        segments.append(((n_settle + n_measure) * period, SineBurst(centre, a, w)))
        amps.append(a)
        t_meas.append(t + n_settle * period)
        t += (n_settle + n_measure) * period
        t_end.append(t)
    segments.append((0.3, Hold(centre)))
    return SweepPlan(tuple(freqs), tuple(amps), tuple(t_meas), tuple(t_end), Schedule(segments),
                     centre)


# -- smooth building blocks (identification) -----------------------------------------------------
def smoothstep(u: float) -> tuple[float, float, float, float]:
    """The C3 smoothstep ``S(u)`` of :class:`~eha_hil.control.references.Blended` and its
    first three derivatives in ``u`` (clamped outside [0, 1])."""
    if u <= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    if u >= 1.0:
        return 1.0, 0.0, 0.0, 0.0
    return (u**4 * (35 - 84 * u + 70 * u * u - 20 * u**3),
            140 * u**3 * (1 - u) ** 3,
            420 * u**2 * (1 - u) ** 2 * (1 - 2 * u),
            840 * u * (1 - u) * (1 - 5 * u + 5 * u * u))


def _smoothstep_integral(u: float) -> float:
    """``int_0^u S``: 7u^5 - 14u^6 + 10u^7 - 2.5u^8 (0.5 at u = 1)."""
    u = min(max(u, 0.0), 1.0)
    return u**5 * (7 - 14 * u + 10 * u * u - 2.5 * u**3)


@dataclass(frozen=True)
class Glide(Reference):
    """From rest at ``start``: speed up to ``speed`` over ``ramp_s`` (smoothstep in velocity),
    cruise for ``cruise_s``, slow down to rest over ``ramp_s``. Travel:
    ``speed*(ramp_s + cruise_s)``."""

    start: float
    speed: float
    ramp_s: float
    cruise_s: float

    @property
    def duration(self) -> float:
        return 2 * self.ramp_s + self.cruise_s

    @property
    def travel(self) -> float:
        return self.speed * (self.ramp_s + self.cruise_s)

    def cruising(self, t: float) -> bool:
        return self.ramp_s <= t <= self.ramp_s + self.cruise_s

    def sample(self, t: float) -> RefSample:
        v, T = self.speed, self.ramp_s
        t = min(max(t, 0.0), self.duration)
        if t < T:
            s, s1, s2, _ = smoothstep(t / T)
            return RefSample(self.start + v * T * _smoothstep_integral(t / T), v * s,
                             v * s1 / T, v * s2 / T**2)
        if t <= T + self.cruise_s:
            return RefSample(self.start + v * (0.5 * T + t - T), v, 0.0, 0.0)
        tau = t - T - self.cruise_s
        u = tau / T
        s, s1, s2, _ = smoothstep(u)
        x = self.start + v * (0.5 * T + self.cruise_s) + v * T * (u - _smoothstep_integral(u))
        return RefSample(x, v * (1 - s), -v * s1 / T, -v * s2 / T**2)


@dataclass(frozen=True)
class Windowed(Reference):
    """``inner`` (about zero) faded in over ``fade_s`` from t = 0 and out over the last
    ``fade_s`` before ``duration``: zero and at rest at both ends."""

    inner: Reference
    fade_s: float
    duration: float

    def _window(self, t: float) -> tuple[float, float, float, float]:
        T = self.fade_s
        if t < T:
            s = smoothstep(t / T)
            return s[0], s[1] / T, s[2] / T**2, s[3] / T**3
        if t > self.duration - T:
            s = smoothstep((self.duration - t) / T)
            return s[0], -s[1] / T, s[2] / T**2, -s[3] / T**3
        return 1.0, 0.0, 0.0, 0.0

    def sample(self, t: float) -> RefSample:
        if t <= 0.0 or t >= self.duration:
            return RefSample(0.0, 0.0, 0.0, 0.0)
        w0, w1, w2, w3 = self._window(t)
        m0, m1, m2, m3 = self.inner.sample(t)
        return RefSample(w0 * m0, w1 * m0 + w0 * m1, w2 * m0 + 2 * w1 * m1 + w0 * m2,
                         w3 * m0 + 3 * w2 * m1 + 3 * w1 * m2 + w0 * m3)


@dataclass(frozen=True)
class Sum(Reference):
    parts: tuple[Reference, ...]
    duration: float

    def sample(self, t: float) -> RefSample:
        x = dx = ddx = dddx = 0.0
        for p in self.parts:
            r = p.sample(t)
            x, dx, ddx, dddx = x + r.x, dx + r.dx, ddx + r.ddx, dddx + r.dddx
        return RefSample(x, dx, ddx, dddx)
