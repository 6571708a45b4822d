"""Desired positions x1d(t) with their first three derivatives, as the backstepping law needs.

Every reference is a pure function of time: ``sample(t) -> (x1d, dx1d, d2x1d, d3x1d)``. Step-type
references also list their :class:`StepSegment` so that the metrics can be taken per step.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import ruckig


class RefSample(NamedTuple):
    x: float
    dx: float
    ddx: float
    dddx: float


ZERO_REF = RefSample(0.0, 0.0, 0.0, 0.0)
_new_tuple = tuple.__new__


class StepSegment(NamedTuple):
    t_start: float
    t_end: float          # start of the next step, or the end of the run
    start: float          # level before the step [m]
    target: float         # level after the step [m]


class Reference:
    """Base: a desired position profile."""

    duration: float = 10.0

    def sample(self, t: float) -> RefSample:
        raise NotImplementedError

    def position(self, t: float) -> float:
        """``sample(t).x`` (the gateway's every cycle, for the instant its sample was taken:
        the cheap profiles override it)."""
        return self.sample(t).x

    def steps(self, t_final: float | None = None) -> list[StepSegment]:
        return []

    def offset_by(self, x0: float) -> "Reference":
        return Shifted(self, x0)


@dataclass(frozen=True)
class Shifted(Reference):
    """A reference moved by a constant offset (a run starting away from mid-stroke)."""

    inner: Reference
    shift: float

    def sample(self, t: float) -> RefSample:
        r = self.inner.sample(t)
        return RefSample(r.x + self.shift, r.dx, r.ddx, r.dddx)

    def position(self, t: float) -> float:
        return self.inner.position(t) + self.shift

    def steps(self, t_final: float | None = None) -> list[StepSegment]:
        return [s._replace(start=s.start + self.shift, target=s.target + self.shift)
                for s in self.inner.steps(t_final)]


@dataclass(frozen=True)
class Blended(Reference):
    """``inner`` joined from rest at ``start``: ``r = start + S(t/T)*(inner(t) - start)``.

    ``S = 35u^4 - 84u^5 + 70u^6 - 20u^7`` rises from 0 to 1 with its first three derivatives zero
    at both ends, so the reference leaves the measured position at rest and meets ``inner`` with
    position, velocity, acceleration and jerk continuous: arming makes no jump in the command.
    """

    inner: Reference
    start: float
    duration_s: float

    def position(self, t: float) -> float:
        if t >= self.duration_s:
            return self.inner.position(t)
        return self.sample(t).x

    def sample(self, t: float) -> RefSample:
        if t >= self.duration_s:
            return self.inner.sample(t)
        if t <= 0.0:
            return RefSample(self.start, 0.0, 0.0, 0.0)
        T = self.duration_s
        u = t / T
        s0 = u**4 * (35 - 84 * u + 70 * u * u - 20 * u**3)
        s1 = 140 * u**3 * (1 - u) ** 3 / T
        s2 = 420 * u**2 * (1 - u) ** 2 * (1 - 2 * u) / T**2
        s3 = 840 * u * (1 - u) * (1 - 5 * u + 5 * u * u) / T**3
        r = self.inner.sample(t)
        gap = r.x - self.start
        return RefSample(self.start + s0 * gap,
                         s1 * gap + s0 * r.dx,
                         s2 * gap + 2 * s1 * r.dx + s0 * r.ddx,
                         s3 * gap + 3 * s2 * r.dx + 3 * s1 * r.ddx + s0 * r.dddx)

    def steps(self, t_final: float | None = None) -> list[StepSegment]:
        return self.inner.steps(t_final)


@dataclass(frozen=True)
class Sine(Reference):
    """``amplitude * sin(omega * t)``; the paper's Fig. 3 is 0.015 m at 0.5*pi rad/s."""

    amplitude: float = 0.015
    omega: float = 0.5 * math.pi
    duration: float = 10.0

    def position(self, t: float) -> float:
        return self.amplitude * math.sin(self.omega * t)

    def sample(self, t: float) -> RefSample:
        a, w = self.amplitude, self.omega
        wt = w * t
        s, c = math.sin(wt), math.cos(wt)
        # (made by tuple.__new__: the NamedTuple's own __new__ costs a Python call a cycle)
        return _new_tuple(RefSample, (a * s, a * w * c, -a * w * w * s, -a * w**3 * c))


@dataclass(frozen=True)
class JerkLimits:
    """Kinematic limits of a jerk-limited (seven-segment, time-optimal) step."""

    # A 10 mm move in 0.22 s: slow enough in acceleration that the disturbance the oil stiffness
    # makes of the velocity (about -omega_h^2 * v) changes within the observer's reach.
    v_max: float = 0.10    # m/s
    a_max: float = 1.0     # m/s^2
    j_max: float = 50.0    # m/s^3

    def __post_init__(self) -> None:
        for name in ("v_max", "a_max", "j_max"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"jerk limit {name} must be a finite number > 0, got {value}")


class _JerkLimitedMove:
    """One rest-to-rest move computed by Ruckig; jerk read from its piecewise-constant profile."""

    def __init__(self, start: float, target: float, limits: JerkLimits):
        inp = ruckig.InputParameter(1)
        inp.current_position = [start]
        inp.target_position = [target]
        inp.max_velocity = [limits.v_max]
        inp.max_acceleration = [limits.a_max]
        inp.max_jerk = [limits.j_max]
        self.trajectory = ruckig.Trajectory(1)
        result = ruckig.Ruckig(1).calculate(inp, self.trajectory)
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            raise ValueError(f"no jerk-limited move from {start} to {target}: {result}")
        self.duration = self.trajectory.duration
        profile = self.trajectory.profiles[0][0]
        self._jerk = list(profile.j)
        self._t_ends = []
        acc = 0.0
        for dt in profile.t:
            acc += dt
            self._t_ends.append(acc)
        self.target = target

    def sample(self, tau: float) -> RefSample:
        if tau >= self.duration:
            return RefSample(self.target, 0.0, 0.0, 0.0)
        (p,), (v,), (a,) = self.trajectory.at_time(tau)
        seg = min(bisect.bisect_right(self._t_ends, tau), len(self._jerk) - 1)
        return RefSample(p, v, a, self._jerk[seg])


class StepSequence(Reference):
    """Levels switched at given times; optionally each switch as a jerk-limited move.

    ``levels`` is a sequence of ``(t, x)``: the reference is ``x`` from ``t`` on. A plain step has
    zero derivatives (the jump itself is not differentiable and is left to the feedback).
    """

    def __init__(self, levels: Sequence[tuple[float, float]], duration: float = 10.0,
                 jerk_limits: JerkLimits | None = None):
        if not levels:
            raise ValueError("a step sequence needs at least one level")
        times = [t for t, _ in levels]
        if any(b <= a for a, b in zip(times, times[1:])):
            raise ValueError(f"step times must increase strictly, got {times}")
        self.levels = [(float(t), float(x)) for t, x in levels]
        self.duration = duration
        self.jerk_limits = jerk_limits
        self._times = times
        self._moves: list[_JerkLimitedMove | None] = [None]
        for i in range(1, len(self.levels)):
            if jerk_limits is None:
                self._moves.append(None)
                continue
            move = _JerkLimitedMove(self.levels[i - 1][1], self.levels[i][1], jerk_limits)
            t_next = self._times[i + 1] if i + 1 < len(self._times) else math.inf
            if self._times[i] + move.duration > t_next:
                raise ValueError(f"jerk-limited move at t = {self._times[i]} s takes "
                                 f"{move.duration:.3f} s, longer than the gap to the next step")
            self._moves.append(move)

    def sample(self, t: float) -> RefSample:
        i = bisect.bisect_right(self._times, t) - 1
        if i < 0:
            return RefSample(self.levels[0][1], 0.0, 0.0, 0.0)
        move = self._moves[i]
        if move is None:
            return RefSample(self.levels[i][1], 0.0, 0.0, 0.0)
        return move.sample(t - self._times[i])

    def steps(self, t_final: float | None = None) -> list[StepSegment]:
        end = self.duration if t_final is None else t_final
        out = []
        for i in range(1, len(self.levels)):
            t_end = self._times[i + 1] if i + 1 < len(self._times) else end
            out.append(StepSegment(self._times[i], t_end, self.levels[i - 1][1],
                                   self.levels[i][1]))
        return out


class RampHold(Reference):
    """Piecewise-linear waypoints ``(t, x)``: ramps between them, holds where two levels agree."""

    def __init__(self, points: Sequence[tuple[float, float]], duration: float | None = None):
        if len(points) < 2:
            raise ValueError("a ramp/hold profile needs at least two waypoints")
        times = [t for t, _ in points]
        if any(b <= a for a, b in zip(times, times[1:])):
            raise ValueError(f"waypoint times must increase strictly, got {times}")
        self.points = [(float(t), float(x)) for t, x in points]
        self._times = times
        self.duration = duration if duration is not None else times[-1]

    def sample(self, t: float) -> RefSample:
        pts = self.points
        if t <= pts[0][0]:
            return RefSample(pts[0][1], 0.0, 0.0, 0.0)
        if t >= pts[-1][0]:
            return RefSample(pts[-1][1], 0.0, 0.0, 0.0)
        i = bisect.bisect_right(self._times, t) - 1
        (t0, x0), (t1, x1) = pts[i], pts[i + 1]
        slope = (x1 - x0) / (t1 - t0)
        return RefSample(x0 + slope * (t - t0), slope, 0.0, 0.0)


SCENARIOS = ("sine", "step", "hold")
STEP_LEVELS = ((0.0, 0.0), (1.0, 0.010), (4.0, -0.010), (7.0, 0.0))


def scenario_reference(name: str, *, jerk_limited: bool = False,
                       jerk_limits: JerkLimits | None = None, duration: float = 10.0
                       ) -> Reference:
    """The scenarios of docs/control-design.md section 4, ``sine`` (paper Fig. 3) and the ``step``
    sequence, and ``hold``: rest at the start position (what shows hunting at standstill)."""
    if name == "sine":
        return Sine(duration=duration)
    if name == "step":
        limits = (jerk_limits or JerkLimits()) if jerk_limited else None
        return StepSequence(STEP_LEVELS, duration=duration, jerk_limits=limits)
    if name == "hold":
        return StepSequence(STEP_LEVELS[:1], duration=duration)
    raise ValueError(f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)}")
