"""The pressure witness: the drive's chamber pressures decide a frozen reading.

The supervisor's model cannot tell in time whether a reading that stays within one count
belongs to a piston that really stopped or to an encoder that froze on a moving one (the model
check's "Stuck readings": holding the reading takes a force growing about as fast as the design's
disturbance bound lets the filter follow). The oil can tell. The pump displaces ``Dp`` per
radian from B into A; where the piston does not take that volume, the chamber compresses it:

    SA*dx = Dp*dtheta - Cp*(PA - PB)*dt - (VA/beta)*dPA      (chamber A; B alike, with SB)

so between two status frames the chamber's *compression* ``C = VA*dPA/(beta*SA)`` (in metres of
piston travel, on the nominal ``beta``) and the pump's *displacement* ``D = (Dp*dtheta -
leak*dt)/SA`` say how far the piston moved: ``D - C``. A held piston compresses (or, with the
pump drawing from the chamber, expands) all of ``D``; a frozen reading on a freely moving piston
shows little of it (the pressure plateaus once the piston takes up the flow). With ``theta``
integrated exactly over the commands sent, through the drive's speed loop, from the motor speed
the earlier status frame reports, ``D - C`` follows the true piston to a few micrometres on the
nominal plant (on the sine at 4 s: 0.102 mm against the true 0.107 mm, 6 ms after the freeze).

Bound
-----
Nothing is tuned; the terms are the design's numbers:

- the reading stays within one count ``q_x`` of where it froze: the true piston may have moved by
  the reading's own quantum either side and one more, ``3*q_x``, plus ``2*k_sigma*sigma_n`` of
  encoder noise: ``x_m`` (23 um), which the chamber's compression does not see;
- the bulk modulus is known to ``bulk_modulus_tolerance`` (the robustness range of the design,
  x0.5 to x1.5): a piston held to ``x_m`` in oil of ``s*beta`` shows ``C = s*(D - x)``, so in the
  direction of ``D``: ``C >= (1 - tol)*(|D| - x_m)`` (``(1 + tol)*(|D| - x_m)`` below ``x_m``);
- the pressure signal's resolution ``q_p`` (20 kPa on ``EHA_DRIVE_STATUS``): two readings, each
  within half a step, make ``dP`` known to ``q_p``: ``V*q_p/(beta*A)`` in C, with the chamber's
  volume at the frozen reading (1.7 um in chamber A at mid-stroke, 0.6 to 2.8 um over the
  stroke);
- the drive's speed loop against the nominal one: where the model's speed at a period's second
  frame differs from the speed the drive reports by ``dw``, the angle is off by at most ``dw*h``
  over the period ``h`` (exactly that for a lag of ``tau_w`` behind a speed source, over
  ``tau_w``), summed over the span's periods (each integrated from the speed its first frame
  reports);
- the instant a status frame was taken is known to ``dt`` (its bus timestamp: exact in lock-step
  and on a shared clock; one frame's wire time from receive timestamps, ``age_source =
  "receive"``): a period's ends shift the pump angle by ``dt*(|w_first| + |w_last|)``, summed
  over the span's periods (its inner frames counted twice).

Over several periods, one oil. The piston's position at each frame of the frozen reading is
``x_k = D_k - C_k/s`` (``D_k``, ``C_k`` from the span's first frame), the same ``s`` at every
frame: the oil does not change within a few milliseconds, only which oil it is is unknown. A held
piston keeps every ``x_k`` within the window ``x_m`` of the frozen reading (the window, not a
per-period allowance: the reading stays within one count of where it froze), so
``range_k(s*D_k - C_k) <= s*x_m`` for some ``s`` in ``1 -+ tol``. The statistic is the least
shortfall over ``s`` (convex, piecewise linear in ``s``: its corners where two frames' lines
cross) over the last three terms, the pump angle's in the stiffest oil admitted (``(1 + tol)``
times it): > 1 trips; <= 0, the oil showed the piston held. Over one period it is the shortfall
of ``C`` against the floor above. Each period alone cannot tell a pump sped up against the
piston's inertia (the pressure rising while the piston follows) from a held piston in soft oil;
the frames together can: on the sine at 4 s the first period's 23.9 um without compression put
the piston at the window's edge, the next two compressed 94.0 of the 164.4 um the pump
displaced, which leaves the window in every oil admitted (statistic 1.26, 3 ms after the
freeze; each pair of the frames alone fits a held piston).

The span is up to ``span`` periods (``[safety] witness_span_periods``, 4): the evidence grows
with the span (the displacement by the pump's ``w*Dp/S`` a period, the window and the quantum
stay), its error terms a period at a time; four periods hold the sine's 23 mm/s freeze (it needs
three) and the slowest moves' (turning points) several times the window, while the one oil
needs to hold for 4 ms only. Its frames came a period apart, to a tenth of it, their alive
counters one apart (a lost, late or replayed status frame restarts it), each with the same
chamber deciding. A replay whose counter happens to pass the receiver's E2E window arrives in
the period of a genuine frame: two frames in one period are neither evidence nor a start, and
the genuine frame after it is rejected as a repeat, which takes every frame not yet decided
with it (:meth:`eha_hil.safety.supervisor.Supervisor.rejected`; a rejected frame of another message
leaves the witness alone).

Where it does not decide
------------------------
The chamber is the higher one, by more than ``5*cv_band`` at every frame of the span: the lower
chamber is joined to the charge accumulator by its pilot-operated check valve, which takes the
flow (at ``5*cv_band`` the higher one's share is below 1e-4). Nor above ``0.9*P_relief``: there the
relief valve takes it, and a piston held that hard is a mechanical overload, not a lie
(:meth:`PressureWitness.held`). Nor on pressures below vacuum or at the signal's range (the
paper's plant has neither cavitation nor valves).

Cost: one closed-form speed-loop step per command span between two status frames and a few
dozen float operations, once per status frame, and only while the reading is frozen (a frame
taken while it moves only marks its instant, :meth:`PressureWitness.moving`); the fit over the
span's frames is two ends unless they show motion: the status frame and the witness add
3.5 us and 2.6 us to the cycle (docs/performance.md).

Measured (1 ms status, realistic plant, ``tests/test_safety_witness.py``,
``tools/dev/supervisor_margin.py``): the stuck reading on the sine at 4 s is decided 3 ms after it
froze (0.21 mm of true travel to the motor's standstill; 8 ms and 0.49 mm over one period),
during a step's motion in 1 ms.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from typing import NamedTuple

from eha_hil.control.commands import CommandSchedule
from eha_hil.model import PlantConfig

PRESSURE_RESOLUTION_PA = 20e3     # EHA_DRIVE_STATUS PressureA/B: 20 kPa per bit ...
PRESSURE_LIMIT_PA = 40.9e6        # ... saturated at +-40.96 MPa
CHECK_VALVE_BANDS = 5.0           # delivering chamber above the other by this many cv_band
RELIEF_FRACTION = 0.9             # the relief valve takes flow from here on


class WitnessBound(NamedTuple):
    """The terms of the witness's decision (module docstring), in metres of piston travel."""

    tolerance: float        # bulk modulus known to +-tolerance
    motion: float           # x_m: what the piston may move while the reading stays frozen
    quantum_a: float        # pressure resolution in C, chamber A delivering (at the bound's y)
    quantum_b: float        # ... chamber B delivering


def pressure_quantum(plant: PlantConfig, volume: float, area: float,
                     pressure_resolution: float = PRESSURE_RESOLUTION_PA) -> float:
    """The status frame's pressure step as piston travel in a chamber of ``volume`` behind
    ``area``: ``V*q_p/(beta*A)``."""
    return volume * pressure_resolution / (plant.beta * area)


def witness_bound(plant: PlantConfig, *, count: float, noise: float, k_sigma: float,
                  tolerance: float, pressure_resolution: float = PRESSURE_RESOLUTION_PA,
                  y: float = 0.0) -> WitnessBound:
    """The bound's terms at position ``y`` (the chamber volumes); the witness itself takes the
    pressure quantum at the frozen reading's position."""
    return WitnessBound(tolerance, 3.0 * count + 2.0 * k_sigma * noise,
                        pressure_quantum(plant, plant.VA0 + plant.SA * y, plant.SA,
                                         pressure_resolution),
                        pressure_quantum(plant, plant.VB0 - plant.SB * y, plant.SB,
                                         pressure_resolution))


class Frame(NamedTuple):
    t: float
    counter: int            # the frame's E2E alive counter
    pa: float
    pb: float
    wm: float
    pumped: float           # pump volume into A less the leakage A to B, since the span began
    slack: float            # the pump angle's uncertainty (speed loop, instants), since then


# Frame(...) through its generated __new__ is a Python call per status frame;
# tuple.__new__(Frame, values) makes the same without it
_new_tuple = tuple.__new__


class Verdict(NamedTuple):
    statistic: float        # > 1: stuck
    displacement: float     # |D| [m]
    compression: float      # C in the direction of D [m]
    chamber: str            # "A" or "B": the higher one, its check valve shut


class PressureWitness:
    """Status frames in, a verdict on the frozen reading out (module docstring)."""

    def __init__(self, plant: PlantConfig, status_period: float, transport_delay: float, *,
                 count: float, noise: float, k_sigma: float, tolerance: float,
                 time_resolution: float = 0.0, span: int = 1):
        if not (isinstance(span, int) and span >= 1):
            raise ValueError(f"span: a number of status periods >= 1, got {span!r}")
        self.plant = plant
        self.span = span
        self.time_resolution = time_resolution
        self.period = status_period
        self.delay = transport_delay
        self._commands = CommandSchedule()
        self.bound = witness_bound(plant, count=count, noise=noise, k_sigma=k_sigma,
                                   tolerance=tolerance)
        # the span: up to span + 1 frames a period apart, the same chamber deciding
        self._frames: deque[Frame] = deque(maxlen=span + 1)
        # ... and each frame's s*D - C at the two ends of the oils admitted (the fit's lines),
        # from the span's chamber, its area and the volume at the frozen reading
        self._z_lo: deque[float] = deque(maxlen=span + 1)
        self._z_hi: deque[float] = deque(maxlen=span + 1)
        self._chamber, self._y = "", math.nan
        self._area = self._sign = self._to_travel = self._quantum = 0.0
        self._relief = RELIEF_FRACTION * plant.P_relief
        self._separation = CHECK_VALVE_BANDS * plant.cv_band
        # the oil's stiffness over the nominal one, s, as the design admits it
        self._lo, self._hi = 1.0 - tolerance, 1.0 + tolerance
        # per status frame, once: the commands kept, the replay window, the pairing tolerance
        self._two_periods = 2.0 * status_period
        self._half_period = 0.5 * status_period
        self._pairing = 0.1 * status_period
        self._pending = self._commands.pending
        self.peak = 0.0            # largest statistic seen (for the margin)
        self.decided: Verdict | None = None      # the last verdict on the current frozen reading
        self._seen = -math.inf     # the instant of the last status frame, used or not

    def reset(self) -> None:
        self._frames.clear()
        self.decided = None
        self._seen = -math.inf

    def moving(self, t: float) -> None:
        """A status frame taken at ``t`` while the reading moves: no span, no verdict (what
        :meth:`status` does then, without its work)."""
        self._seen = t
        self._frames.clear()
        self.decided = None

    def commit(self, t: float, u: float) -> None:
        """The command sent at deadline ``t``: it acts from ``t + delay``."""
        pending = self._pending
        pending.append((t + self.delay, u))
        if len(pending) > 64:      # no status for a while: keep the recent ones
            self._commands.forget_before(t - 4.0 * self.period)

    def held(self) -> Verdict | None:
        """The last verdict of the current frozen reading if the oil showed the piston held:
        the higher chamber's pressures fit a piston held within the reading's window in an oil
        the design admits, without the error terms (statistic <= 0). A held piston stays held
        when its chamber reaches the relief valves, where the witness no longer decides."""
        v = self.decided
        return v if v is not None and v.statistic <= 0.0 else None

    def status(self, t: float, pa: float, pb: float, wm: float, y: float, frozen_since: float,
               counter: int = -1) -> Verdict | None:
        """The status frame taken at ``t`` (E2E alive ``counter``), the reading held at ``y`` by
        every sample since ``frozen_since`` up to one at or after ``t`` (``inf``: not frozen); a
        verdict on the span from the earliest of the last ``span`` frames of the frozen reading
        if each followed the one before: one period later, its counter one on (a frame replayed
        with a counter that happens to pass the receiver's E2E window pairs with neither), and
        the same chamber the higher one, below the relief valves, at every frame of it."""
        frames = self._frames
        pending, cut = self._pending, t - self._two_periods - self.delay
        if pending and pending[0][0] <= cut:
            self._commands.forget_before(cut)
        seen, self._seen = self._seen, t
        if abs(t - seen) < self._half_period:
            # two status frames in one period: the drive sends one, so one of them is a replay
            # (or a duplicate); neither is evidence, nor a start for the next
            frames.clear()
            self.decided = None
            return None
        if t < frozen_since or not (0.0 <= pa < PRESSURE_LIMIT_PA
                                    and 0.0 <= pb < PRESSURE_LIMIT_PA):
            frames.clear()          # the span starts at the first frame of a frozen reading
            self.decided = None
            return None
        prev = frames[-1] if frames else None
        if prev is not None and (abs(t - prev.t - self.period) > self._pairing
                                 or prev.t < frozen_since
                                 or (counter - prev.counter) & 0x0F != 1):
            frames.clear()          # a frame lost, late, twice or out of turn, or before the freeze
            prev = self.decided = None
        # the chamber that decides: the higher one by the check valves' band, below the relief
        # valves (there a held piston stays held: the last verdict is kept, held())
        if pa - pb > self._separation:
            chamber = "A" if pa < self._relief else ""
        elif pb - pa > self._separation:
            chamber = "B" if pb < self._relief else ""
        else:
            chamber = ""
        if not chamber:
            frames.clear()          # the check or relief valves take the flow: no span across
            return None
        if prev is None or chamber != self._chamber or y != self._y:   # the first frame of a span
            # Only kept: while the reading moves, nearly every frame is a span's first and its
            # last, so the span's constants wait for its second frame.
            frames.clear()
            self._chamber, self._y = chamber, y
            frames.append(_new_tuple(Frame, (t, counter, pa, pb, wm, 0.0, 0.0)))
            return None
        c = self.plant
        if len(frames) == 1:        # the span's second frame: its constants, its first point
            if chamber == "A":
                area, volume, self._sign = c.SA, c.VA0 + c.SA * y, 1.0
            else:
                area, volume, self._sign = c.SB, c.VB0 - c.SB * y, -1.0
            self._area, self._to_travel = area, volume / (c.beta * area)
            self._quantum = pressure_quantum(c, volume, area)
            z = -self._to_travel * (prev.pa if chamber == "A" else prev.pb)
            self._z_lo.clear()
            self._z_hi.clear()
            self._z_lo.append(z)
            self._z_hi.append(z)
        h = t - prev.t
        leak = 0.5 * c.Cp * ((prev.pa - prev.pb) + (pa - pb)) * h
        angle, w_end = self._angle(prev.t, t, prev.wm)
        pumped = prev.pumped + c.Dp * angle - leak
        # a speed loop off the nominal one: the model's speed reached w_end where the drive
        # reports wm; a first-order lag against a speed source leaves the angle off by that
        # difference over the period (exactly, for a period of tau_w); the frames' instants
        # known to time_resolution (each period's ends counted: the inner frames twice)
        slack = prev.slack + h * abs(w_end - wm) + self.time_resolution * (abs(prev.wm)
                                                                           + abs(wm))
        frames.append(_new_tuple(Frame, (t, counter, pa, pb, wm, pumped, slack)))
        first = frames[0]           # the span: up to ``span`` periods back
        # the pump's displacement since the chain began and the chamber's pressure, as piston
        # travel (the fit takes them from any origin)
        to_travel, per_area = self._to_travel, self._sign / self._area
        disp = pumped * per_area
        if chamber == "A":
            comp, comp_first = to_travel * pa, to_travel * first.pa
        else:
            comp, comp_first = to_travel * pb, to_travel * first.pb
        d, compression = disp - first.pumped * per_area, comp - comp_first
        z_lo, z_hi = self._z_lo, self._z_hi
        z_lo.append(self._lo * disp - comp)
        z_hi.append(self._hi * disp - comp)
        # the pump angle's uncertainty counts in the stiffest oil admitted
        error = self._quantum + self._hi * c.Dp * (slack - first.slack) / self._area
        stat = _held_fit(self._lo, self._hi, self.bound.motion, z_lo, z_hi) / error
        verdict = self.decided = Verdict(stat, abs(d), compression if d >= 0.0
                                         else -compression, chamber)
        if stat > self.peak:
            self.peak = stat
        return verdict

    def _angle(self, t0: float, t1: float, w0: float) -> tuple[float, float]:
        """(pump angle, speed at ``t1``) over ``t0 .. t1`` from speed ``w0`` under the commands
        sent, through the nominal speed loop (first order, ``tau_w``; none: a speed source)."""
        tau = self.plant.tau_w
        angle, w = 0.0, w0
        for u, h in self._commands.spans(t0, t1):
            if tau > 0.0:
                e = math.exp(-h / tau)
                angle += u * h + (w - u) * tau * (1.0 - e)
                w = u + (w - u) * e
            else:
                angle, w = angle + u * h, u
        return angle, w


def _held_fit(lo: float, hi: float, motion: float, z_lo: Sequence[float],
              z_hi: Sequence[float]) -> float:
    """How far the frames are from a held piston: the least, over the oil's stiffness ``s`` in
    ``lo .. hi``, of ``range_k(s*D_k - C_k) - s*motion`` (module docstring, "Bound"), given each
    frame's ``s*D_k - C_k`` at ``lo`` (``z_lo``) and at ``hi`` (``z_hi``).

    A held piston in oil ``s`` times the nominal one shows ``C_k = s*(D_k - x_k)`` with every
    ``x_k`` in a window of ``motion``: the spread of ``s*D_k - C_k = s*x_k`` is at most
    ``s*motion``. The function of ``s`` is convex and piecewise linear, its corners where two
    frames' lines cross: exact where it is above 0 (a frozen reading's evidence of motion); at
    or below 0 (the common case, a piston held) it is the lower of the two ends."""
    least = min(max(z_lo) - min(z_lo) - lo * motion, max(z_hi) - min(z_hi) - hi * motion)
    if least <= 0.0:
        return least
    width = hi - lo
    disp = [(b - a) / width for a, b in zip(z_lo, z_hi)]
    comp = [lo * d - a for d, a in zip(disp, z_lo)]
    n = len(disp)
    for i in range(n - 1):
        ai, ci = disp[i], comp[i]
        for j in range(i + 1, n):
            da = disp[j] - ai
            if da != 0.0:
                s = (comp[j] - ci) / da
                if lo < s < hi:
                    z = [s * a - b for a, b in zip(disp, comp)]
                    value = max(z) - min(z) - s * motion
                    if value < least:
                        least = value
    return least
