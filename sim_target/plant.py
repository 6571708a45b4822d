"""Single-rod electro-hydrostatic actuator: paper eq. 1, and a realistic variant of it.

States ``(xp, xv, PA, PB, wm)``: piston position [m] and velocity [m/s], chamber pressures [Pa],
and the motor speed [rad/s] actually turning the pump (equal to the command in the ``paper``
fidelity, the output of the drive's speed loop in the ``realistic`` one). Equations and symbols
follow docs/control-design.md (section 2), which also gives the values the paper leaves open.

The parameters (:class:`~eha_hil.model.PlantConfig`) and the linearisation are the
gateway's nominal model, :mod:`eha_hil.model`; this module adds the nonlinear integration.
Integration is classical RK4 at a fixed step, the motor-speed command held over the step. Everything
here is pure: a state goes in, a new state comes out, no clock and no randomness (the encoder noise
lives in :mod:`sim_target.encoder`).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np

# The parameters and the nominal model live on the gateway side; the simulator builds on them
# (and re-exports them: ``from sim_target.plant import PlantConfig`` keeps working).
from eha_hil.model import FIDELITIES, PlantConfig, friction, linearise
from sim_target import compiled as compiled_kernels

__all__ = ["FIDELITIES", "PlantConfig", "friction", "linearise", "PlantState",
           "PlantDiagnostics", "EHAPlant", "load_kernel"]

# RK4 is stable on a real decay rate for h*rate < 2.785; keep a margin below it.
RK4_SAFE_STEP = 2.5


class PlantState(NamedTuple):
    xp: float
    xv: float
    PA: float
    PB: float
    wm: float


class PlantDiagnostics(NamedTuple):
    """Internal quantities at one state, for validation and plots (not used by the controller)."""

    accel: float        # d xv/dt [m/s^2]
    jerk: float         # d^2 xv/dt^2 [m/s^3]
    disturbance: float  # lumped d = jerk - g0*w_cmd of the control-oriented model [m/s^3]
    friction: float     # Ff(xv) [N]
    stop_force: float   # end-stop force [N]
    q_pump: float       # Dp*wm [m^3/s], into A
    q_leak: float       # Cp*(PA - PB) [m^3/s], A to B
    q_cv_a: float       # accumulator into A [m^3/s]
    q_cv_b: float       # accumulator into B [m^3/s]
    q_relief_a: float   # out of A [m^3/s]
    q_relief_b: float   # out of B [m^3/s]
    VA: float
    VB: float
    dPA: float
    dPB: float


class EHAPlant:
    """The EHA of one :class:`PlantConfig`; pure functions of a :class:`PlantState`."""

    def __init__(self, config: PlantConfig, compiled: bool | None = None):
        """``compiled``: the numba kernels (:mod:`sim_target.compiled`); default where numba is
        installed. False: the pure-Python ones, the reference."""
        self.config = config
        self.realistic = config.fidelity == "realistic"
        self.h_max = 1.0 / config.step_hz
        self._derivative = self._derivative_realistic if self.realistic else self._derivative_paper
        self.compiled = compiled_kernels.available() if compiled is None else compiled
        make = _realistic_kernel if self.realistic else _paper_kernel
        self._kernel = make(config, self.compiled)

    # -- states -------------------------------------------------------------------------------
    def initial_state(self) -> PlantState:
        """At rest at ``xp0`` with the chamber pressures in force balance
        (docs/control-design.md)."""
        c = self.config
        pa = (c.FL + c.SB * c.PB0 + c.k * c.xp0) / c.SA
        return PlantState(c.xp0, 0.0, pa, c.PB0, 0.0)

    def holding_command(self, state: PlantState) -> float:
        """Motor speed that keeps a resting piston at rest: it replaces the pump leakage flow."""
        c = self.config
        return c.Cp * (state.PA - state.PB) / c.Dp

    def motor_command(self, w_cmd: float) -> float:
        """The speed the drive aims for: the command within the motor speed limit."""
        if self.realistic:
            lim = self.config.w_max
            return lim if w_cmd > lim else -lim if w_cmd < -lim else w_cmd
        return w_cmd

    # -- dynamics -----------------------------------------------------------------------------
    def derivative(self, state: PlantState, w_cmd: float, load: float | None = None) -> tuple:
        """d(state)/dt under motor-speed command ``w_cmd`` and load force ``load`` [N]."""
        fl = self.config.FL if load is None else load
        return self._derivative(*state, self.motor_command(w_cmd), fl)

    def _derivative_paper(self, xp, xv, pa, pb, wm, w, fl):
        c = self.config
        va = c.VA0 + c.SA * xp
        vb = c.VB0 - c.SB * xp
        acc = (-c.k * xp - c.b * xv + c.SA * pa - c.SB * pb - fl - friction(c, xv)) / c.m
        q = c.Dp * w
        leak = c.Cp * (pa - pb)
        dpa = c.beta / va * (q - c.SA * xv - leak)
        dpb = c.beta / vb * (-q + c.SB * xv + leak)
        return xv, acc, dpa, dpb, 0.0

    def _derivative_realistic(self, xp, xv, pa, pb, wm, w, fl):
        c = self.config
        va = c.VA0 + c.SA * xp
        vb = c.VB0 - c.SB * xp
        fs = self._stop_force(xp, xv)
        acc = (-c.k * xp - c.b * xv + c.SA * pa - c.SB * pb - fl - friction(c, xv) + fs) / c.m
        if c.tau_w > 0.0:
            dwm = (w - wm) / c.tau_w
        else:
            wm, dwm = w, 0.0
        q = c.Dp * wm
        leak = c.Cp * (pa - pb)
        qa_cv, qb_cv = self._check_valve_flows(pa, pb)
        ra = c.K_relief * (pa - c.P_relief) if pa > c.P_relief else 0.0
        rb = c.K_relief * (pb - c.P_relief) if pb > c.P_relief else 0.0
        dpa = c.beta / va * (q - c.SA * xv - leak + qa_cv - ra)
        dpb = c.beta / vb * (-q + c.SB * xv + leak + qb_cv - rb)
        # No chamber falls below vacuum: the oil cavitates rather than pulling a tension.
        if pa <= 0.0 and dpa < 0.0:
            dpa = 0.0
        if pb <= 0.0 and dpb < 0.0:
            dpb = 0.0
        return xv, acc, dpa, dpb, dwm

    def _stop_force(self, xp: float, xv: float) -> float:
        """End stops push the piston back; the min/max keeps them from pulling it on rebound."""
        c = self.config
        if xp > c.xp_lim:
            return min(0.0, -c.stop_k * (xp - c.xp_lim) - c.stop_c * xv)
        if xp < -c.xp_lim:
            return max(0.0, -c.stop_k * (xp + c.xp_lim) - c.stop_c * xv)
        return 0.0

    def _check_valve_flows(self, pa: float, pb: float) -> tuple[float, float]:
        """Pilot-operated check valves join the lower-pressure chamber to the accumulator.

        The change-over is smoothed over ``cv_band`` so that the right-hand side stays continuous.
        """
        c = self.config
        share_a = 0.5 * (1.0 - math.tanh((pa - pb) / c.cv_band))
        return c.Kcv * share_a * (c.Pc - pa), c.Kcv * (1.0 - share_a) * (c.Pc - pb)

    def step(self, state: PlantState, w_cmd: float, h: float, load: float | None = None
             ) -> PlantState:
        """Advance by ``h`` with the command held: one RK4 step, more where the oil is stiff.

        The check and relief valves make the chamber pressure relax at beta*K/V, tens of
        thousands per second in a small chamber; RK4 is stable only for h*rate below 2.78. The
        step is split where that bound would be passed, so the count depends on the state alone
        and the integration stays deterministic. (:meth:`step_reference` in plain terms.)
        """
        fl = self.config.FL if load is None else load
        return PlantState(*self._kernel(fl, h, 1, *state, w_cmd))

    def step_reference(self, state: PlantState, w_cmd: float, h: float,
                       load: float | None = None) -> PlantState:
        """:meth:`step` written as the equations read: the readable definition that the
        compiled kernels (:func:`_realistic_kernel`, :func:`_paper_kernel`) must equal bit for
        bit (tests/test_plant.py)."""
        fl = self.config.FL if load is None else load
        w = self.motor_command(w_cmd)
        n = self._stiff_substeps(state, h) if self.realistic else 1
        if n == 1:
            return self._rk4(state, w, h, fl)
        h_sub = h / n
        for _ in range(n):
            state = self._rk4(state, w, h_sub, fl)
        return state

    def _stiff_substeps(self, state: PlantState, h: float) -> int:
        c = self.config
        v_small = min(c.VA0 + c.SA * state.xp, c.VB0 - c.SB * state.xp)
        if v_small <= 0.0:
            return 1  # the piston left the cylinder: the caller stops on the stroke limit
        conductance = c.Kcv
        if max(state.PA, state.PB) > 0.9 * c.P_relief:
            conductance += c.K_relief
        rate = c.beta * conductance / v_small
        return max(1, math.ceil(h * rate / RK4_SAFE_STEP))

    def _rk4(self, state: PlantState, w: float, h: float, fl: float) -> PlantState:
        f = self._derivative
        x0, v0, a0, b0, m0 = state
        k1 = f(x0, v0, a0, b0, m0, w, fl)
        hh = 0.5 * h
        k2 = f(x0 + hh * k1[0], v0 + hh * k1[1], a0 + hh * k1[2], b0 + hh * k1[3],
               m0 + hh * k1[4], w, fl)
        k3 = f(x0 + hh * k2[0], v0 + hh * k2[1], a0 + hh * k2[2], b0 + hh * k2[3],
               m0 + hh * k2[4], w, fl)
        k4 = f(x0 + h * k3[0], v0 + h * k3[1], a0 + h * k3[2], b0 + h * k3[3],
               m0 + h * k3[4], w, fl)
        h6 = h / 6.0
        x = x0 + h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0])
        v = v0 + h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1])
        pa = a0 + h6 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2])
        pb = b0 + h6 * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3])
        if not self.realistic:
            return PlantState(x, v, pa, pb, w)
        wm = m0 + h6 * (k1[4] + 2.0 * (k2[4] + k3[4]) + k4[4]) if self.config.tau_w > 0 else w
        return PlantState(x, v, pa if pa > 0.0 else 0.0, pb if pb > 0.0 else 0.0, wm)

    def advance(self, state: PlantState, w_cmd: float, duration: float,
                load: float | None = None) -> PlantState:
        """Integrate over ``duration`` in equal RK4 steps no longer than ``1/step_hz``."""
        if duration <= 0.0:
            return state
        n = self._steps(duration)
        fl = self.config.FL if load is None else load
        return PlantState(*self._kernel(fl, duration / n, n, *state, w_cmd))

    def advancer(self, duration: float, load: float | None = None):
        """:meth:`advance` by one fixed ``duration`` (> 0) on plain floats, for a loop that
        advances by the same time every period: ``f(xp, xv, PA, PB, wm, w_cmd)`` returns the
        new state as a tuple, with no per-call step count or state object."""
        n = self._steps(duration)
        return functools.partial(self._kernel, self.config.FL if load is None else load,
                                 duration / n, n)

    def _steps(self, duration: float) -> int:
        return max(1, math.ceil(duration / self.h_max - 1e-9))

    # -- validation ---------------------------------------------------------------------------
    def diagnostics(self, state: PlantState, w_cmd: float, load: float | None = None,
                    g0: float | None = None) -> PlantDiagnostics:
        """Forces, flows and the true lumped disturbance at one state (analytic jerk).

        The disturbance is relative to ``g0``, the input gain the controller assumes (default:
        this plant's own, which differs from the controller's when beta is off-nominal).
        """
        c = self.config
        g0 = c.g0 if g0 is None else g0
        fl = c.FL if load is None else load
        w = self.motor_command(w_cmd)
        xp, xv, pa, pb, wm = state
        dx, acc, dpa, dpb, _ = self._derivative(xp, xv, pa, pb, wm, w, fl)
        w_pump = wm if (self.realistic and c.tau_w > 0) else w
        va = c.VA0 + c.SA * xp
        vb = c.VB0 - c.SB * xp
        ff = friction(c, xv)
        # d Ff/dv of friction(): the Coulomb-Stribeck level times the slope of the smoothed
        # sign, the Stribeck decay times the sign, the viscous part.
        u = xv / c.v0
        th = math.tanh(xv / c.v_sign)
        stribeck = c.a1 * math.exp(-u * u)
        dff_dv = ((c.a0 + stribeck) * (1.0 - th * th) / c.v_sign
                  - 2.0 * u / c.v0 * stribeck * th + c.a2)
        fs = self._stop_force(xp, xv) if self.realistic else 0.0
        dfs = (-c.stop_k * xv - c.stop_c * acc) if fs != 0.0 else 0.0
        jerk = (-c.k * xv - c.b * acc + c.SA * dpa - c.SB * dpb - dff_dv * acc + dfs) / c.m
        if self.realistic:
            qa_cv, qb_cv = self._check_valve_flows(pa, pb)
            ra = c.K_relief * max(0.0, pa - c.P_relief)
            rb = c.K_relief * max(0.0, pb - c.P_relief)
        else:
            qa_cv = qb_cv = ra = rb = 0.0
        return PlantDiagnostics(
            accel=acc, jerk=jerk, disturbance=jerk - g0 * w_cmd,
            friction=ff, stop_force=fs, q_pump=c.Dp * w_pump, q_leak=c.Cp * (pa - pb),
            q_cv_a=qa_cv, q_cv_b=qb_cv, q_relief_a=ra, q_relief_b=rb, VA=va, VB=vb,
            dPA=dpa, dPB=dpb)

    def truth(self, xp: np.ndarray, xv: np.ndarray, pa: np.ndarray, pb: np.ndarray,
              wm: np.ndarray, w_cmd: np.ndarray, g0: float | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
        """``diagnostics().accel`` and ``.disturbance`` over a whole record at once (numpy).

        The same equations as :meth:`diagnostics` with the branches as ``np.where``: a run that
        records the truth evaluates it after the loop, not once per period of a 100 kHz loop
        (tests/test_plant.py compares the two at random states).
        """
        c = self.config
        g0 = c.g0 if g0 is None else g0
        xp, xv, pa, pb, wm, w_cmd = (np.asarray(a, dtype=float)
                                     for a in (xp, xv, pa, pb, wm, w_cmd))
        w = np.clip(w_cmd, -c.w_max, c.w_max) if self.realistic else w_cmd
        u = xv / c.v0
        th = np.tanh(xv / c.v_sign)
        stribeck = c.a1 * np.exp(-u * u)
        ff = (c.a0 + stribeck) * th + c.a2 * xv
        dff_dv = ((c.a0 + stribeck) * (1.0 - th * th) / c.v_sign
                  - 2.0 * u / c.v0 * stribeck * th + c.a2)
        va = c.VA0 + c.SA * xp
        vb = c.VB0 - c.SB * xp
        leak = c.Cp * (pa - pb)
        if self.realistic:
            fs = np.where(xp > c.xp_lim,
                          np.minimum(0.0, -c.stop_k * (xp - c.xp_lim) - c.stop_c * xv),
                          np.where(xp < -c.xp_lim,
                                   np.maximum(0.0, -c.stop_k * (xp + c.xp_lim) - c.stop_c * xv),
                                   0.0))
            q = c.Dp * (wm if c.tau_w > 0.0 else w)
            share_a = 0.5 * (1.0 - np.tanh((pa - pb) / c.cv_band))
            qa_cv = c.Kcv * share_a * (c.Pc - pa)
            qb_cv = c.Kcv * (1.0 - share_a) * (c.Pc - pb)
            ra = np.where(pa > c.P_relief, c.K_relief * (pa - c.P_relief), 0.0)
            rb = np.where(pb > c.P_relief, c.K_relief * (pb - c.P_relief), 0.0)
        else:
            fs = np.zeros_like(xp)
            q = c.Dp * w
            qa_cv = qb_cv = ra = rb = 0.0
        acc = (-c.k * xp - c.b * xv + c.SA * pa - c.SB * pb - c.FL - ff + fs) / c.m
        dpa = c.beta / va * (q - c.SA * xv - leak + qa_cv - ra)
        dpb = c.beta / vb * (-q + c.SB * xv + leak + qb_cv - rb)
        if self.realistic:
            dpa = np.where((pa <= 0.0) & (dpa < 0.0), 0.0, dpa)
            dpb = np.where((pb <= 0.0) & (dpb < 0.0), 0.0, dpb)
        dfs = np.where(fs != 0.0, -c.stop_k * xv - c.stop_c * acc, 0.0)
        jerk = (-c.k * xv - c.b * acc + c.SA * dpa - c.SB * dpb - dff_dv * acc + dfs) / c.m
        return acc, jerk - g0 * w_cmd

    def linearise(self, xp: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Eq. 1 linearised about rest at ``xp``: :func:`eha_hil.model.linearise`."""
        return linearise(self.config, xp)



def load_kernel(config: PlantConfig) -> None:
    """Make the kernel of ``config``'s plant now: where numba is installed, its first plant in a
    process takes about 0.2 s (numba's start, the kernel from its cache), every later one
    nothing. A clock that starts after this call does not count that time: a drive's first
    tick, a benchmark's run."""
    EHAPlant(config)


# -- compiled kernels --------------------------------------------------------------------------
# The integration is most of the time of a simulation or a lock-step run, and in CPython most of
# that is calls. The kernels are step() repeated as one function made at plant construction:
# every parameter a constant of its namespace, the derivative written out in each RK4 stage, no
# state tuple between steps. The stage below is _derivative_* with the same operations in the
# same order, and the loop is motor_command, _stiff_substeps and _rk4, so the numbers are the
# same to the last bit (tests/test_plant.py compares them with step_reference). A change to the
# model goes into the readable methods first, then here. The same text is compiled by numba
# where it is installed (sim_target/compiled.py).
_REALISTIC_STAGE = """
            va = VA0 + SA * {x}
            vb = VB0 - SB * {x}
            if {x} > xp_lim:
                fs = min(0.0, -stop_k * ({x} - xp_lim) - stop_c * {v})
            elif {x} < -xp_lim:
                fs = max(0.0, -stop_k * ({x} + xp_lim) - stop_c * {v})
            else:
                fs = 0.0
            u = {v} / v0
            ff = (a0 + a1 * exp(-u * u)) * tanh({v} / v_sign) + a2 * {v}
            dv{k} = (nk * {x} - b * {v} + SA * {pa} - SB * {pb} - fl - ff + fs) / m
            {motor}
            leak = Cp * ({pa} - {pb})
            share_a = 0.5 * (1.0 - tanh(({pa} - {pb}) / cv_band))
            qa_cv = Kcv * share_a * (Pc - {pa})
            qb_cv = Kcv * (1.0 - share_a) * (Pc - {pb})
            ra = K_relief * ({pa} - P_relief) if {pa} > P_relief else 0.0
            rb = K_relief * ({pb} - P_relief) if {pb} > P_relief else 0.0
            da{k} = beta / va * (q - SA * {v} - leak + qa_cv - ra)
            db{k} = beta / vb * (-q + SB * {v} + leak + qb_cv - rb)
            if {pa} <= 0.0 and da{k} < 0.0:
                da{k} = 0.0
            if {pb} <= 0.0 and db{k} < 0.0:
                db{k} = 0.0
"""
_LAGGED_MOTOR = "dw{k} = (w - {wm}) / tau_w; q = Dp * {wm}"
_IDEAL_MOTOR = "dw{k} = 0.0; q = Dp * w"

_REALISTIC_LOOP = """
def kernel(fl, h, steps, x, v, pa, pb, wm, w):
    w = w_max if w > w_max else -w_max if w < -w_max else w
    for _ in range(steps):
        v_small = min(VA0 + SA * x, VB0 - SB * x)
        if v_small <= 0.0:
            n = 1
        else:
            conductance = Kcv
            if max(pa, pb) > relief_check:
                conductance += K_relief
            n = max(1, ceil(h * (beta * conductance / v_small) / RK4_SAFE_STEP))
        hs = h if n == 1 else h / n
        hh = 0.5 * hs
        h6 = hs / 6.0
        for _ in range(n):
{stage1}
            x2 = x + hh * v; v2 = v + hh * dv1; pa2 = pa + hh * da1; pb2 = pb + hh * db1
            wm2 = wm + hh * dw1
{stage2}
            x3 = x + hh * v2; v3 = v + hh * dv2; pa3 = pa + hh * da2; pb3 = pb + hh * db2
            wm3 = wm + hh * dw2
{stage3}
            x4 = x + hs * v3; v4 = v + hs * dv3; pa4 = pa + hs * da3; pb4 = pb + hs * db3
            wm4 = wm + hs * dw3
{stage4}
            x = x + h6 * (v + 2.0 * (v2 + v3) + v4)
            v = v + h6 * (dv1 + 2.0 * (dv2 + dv3) + dv4)
            pa = pa + h6 * (da1 + 2.0 * (da2 + da3) + da4)
            pb = pb + h6 * (db1 + 2.0 * (db2 + db3) + db4)
            wm = {wm_update}
            pa = pa if pa > 0.0 else 0.0
            pb = pb if pb > 0.0 else 0.0
    return x, v, pa, pb, wm
"""

_PAPER_STAGE = """
        va = VA0 + SA * {x}
        vb = VB0 - SB * {x}
        u = {v} / v0
        ff = (a0 + a1 * exp(-u * u)) * tanh({v} / v_sign) + a2 * {v}
        dv{k} = (nk * {x} - b * {v} + SA * {pa} - SB * {pb} - fl - ff) / m
        q = Dp * w
        leak = Cp * ({pa} - {pb})
        da{k} = beta / va * (q - SA * {v} - leak)
        db{k} = beta / vb * (-q + SB * {v} + leak)
"""

_PAPER_LOOP = """
def kernel(fl, h, steps, x, v, pa, pb, wm, w):
    hh = 0.5 * h
    h6 = h / 6.0
    for _ in range(steps):
{stage1}
        x2 = x + hh * v; v2 = v + hh * dv1; pa2 = pa + hh * da1; pb2 = pb + hh * db1
{stage2}
        x3 = x + hh * v2; v3 = v + hh * dv2; pa3 = pa + hh * da2; pb3 = pb + hh * db2
{stage3}
        x4 = x + h * v3; v4 = v + h * dv3; pa4 = pa + h * da3; pb4 = pb + h * db3
{stage4}
        x = x + h6 * (v + 2.0 * (v2 + v3) + v4)
        v = v + h6 * (dv1 + 2.0 * (dv2 + dv3) + dv4)
        pa = pa + h6 * (da1 + 2.0 * (da2 + da3) + da4)
        pb = pb + h6 * (db1 + 2.0 * (db2 + db3) + db4)
    return x, v, pa, pb, w
"""
# the state a stage is evaluated at: k1 at the start, k2..k4 at the predictions
_STAGE_AT = {1: ("x", "v", "pa", "pb", "wm"), 2: ("x2", "v2", "pa2", "pb2", "wm2"),
             3: ("x3", "v3", "pa3", "pb3", "wm3"), 4: ("x4", "v4", "pa4", "pb4", "wm4")}


def _constants(c: PlantConfig) -> dict:
    return {"nk": -c.k, "b": c.b, "m": c.m, "SA": c.SA, "SB": c.SB, "VA0": c.VA0, "VB0": c.VB0,
            "Dp": c.Dp, "Cp": c.Cp, "beta": c.beta, "tau_w": c.tau_w, "a0": c.a0, "a1": c.a1,
            "v0": c.v0, "a2": c.a2, "v_sign": c.v_sign, "Pc": c.Pc, "Kcv": c.Kcv,
            "cv_band": c.cv_band, "P_relief": c.P_relief, "K_relief": c.K_relief,
            "xp_lim": c.xp_lim, "w_max": c.w_max, "stop_k": c.stop_k, "stop_c": c.stop_c,
            "relief_check": 0.9 * c.P_relief, "RK4_SAFE_STEP": RK4_SAFE_STEP,
            "exp": math.exp, "tanh": math.tanh, "ceil": math.ceil}


def _stages(template: str, motor: str = "") -> dict:
    out = {}
    for k, (x, v, pa, pb, wm) in _STAGE_AT.items():
        m = motor.format(k=k, wm=wm)
        out[f"stage{k}"] = template.format(k=k, x=x, v=v, pa=pa, pb=pb, motor=m)
    return out


def _compile(source: str, c: PlantConfig, name: str, compiled: bool):
    if compiled:
        return compiled_kernels.kernel(name.replace(" ", "_"), source, _constants(c))
    namespace = _constants(c)
    exec(compile(source, f"<{name} kernel>", "exec"), namespace)   # noqa: S102 (our own text)
    return namespace["kernel"]


def _realistic_kernel(c: PlantConfig, compiled: bool = False):
    lagged = c.tau_w > 0.0
    source = _REALISTIC_LOOP.format(
        **_stages(_REALISTIC_STAGE, _LAGGED_MOTOR if lagged else _IDEAL_MOTOR),
        wm_update="wm + h6 * (dw1 + 2.0 * (dw2 + dw3) + dw4)" if lagged else "w")
    return _compile(source, c, "realistic plant" + (" lagged" if lagged else " ideal"), compiled)


def _paper_kernel(c: PlantConfig, compiled: bool = False):
    return _compile(_PAPER_LOOP.format(**_stages(_PAPER_STAGE)), c, "paper plant", compiled)
