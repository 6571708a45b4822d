"""The nominal plant model the gateway knows: parameters, input gain, linearisation.

The product side of the EHA model: :class:`PlantConfig` holds every parameter (SI units), ``g0``
is the input gain of the control-oriented chain the observer and the supervisor use, and
:func:`linearise` is paper eq. 1 about rest, the model of the stability check. The simulated
drive (:mod:`sim_target.plant`) builds its nonlinear integration on top of this module, never
the other way round: the gateway does not depend on its simulator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from eha_hil.config import (
    FINITE,
    ConfigError,
    above,
    at_least,
    from_mapping,
    require_choice,
    require_finite,
    require_non_negative,
    require_positive,
    setting,
)

FIDELITIES = ("paper", "realistic")


@dataclass(frozen=True)
class PlantConfig:
    """Every parameter of the simulated EHA (SI units). Defaults: docs/control-design.md,
    ``realistic``."""

    fidelity: str = setting(
        "realistic", help="The base preset the other keys override: paper (eq. 1 of the paper: an "
                          "ideal speed source and encoder) or realistic (docs/control-design.md: "
                          "check and relief valves, the drive's speed loop, end stops, an encoder "
                          "quantum).",
        choices=FIDELITIES)
    k: float = setting(4000.0, help="Load spring [N/m] (paper Table 1).", range=at_least(0))
    b: float = setting(100.0, help="Viscous damping [N s/m] (paper Table 1).", range=at_least(0))
    m: float = setting(80.0, help="Moving mass [kg] (paper Table 1).", range=above(0))
    SA: float = setting(
        7.94226e-5, help="Piston area, chamber A [m^2] (paper Table 1).",
        range=above(0))
    SB: float = setting(
        5.43251e-5, help="Annulus area, chamber B [m^2] (paper Table 1).",
        range=above(0))
    Dp: float = setting(
        8.43521e-8, help="Pump displacement [m^3/rad] (paper Table 1).",
        range=above(0))
    Cp: float = setting(2e-13, help="Pump leakage [m^5/(N s)] (paper Table 1).", range=at_least(0))
    beta: float = setting(
        1.8e9, help="Bulk modulus [Pa] (paper Table 1): the true one of a simulated plant; the "
                    "controller knows only the nominal one (this table, for eha-hil run).",
        range=above(0))
    xp_lim: float = setting(
        0.10, help="The stroke is -xp_lim .. +xp_lim [m] (docs/control-design.md).",
        range=above(0))
    VA0: float = setting(
        1.2e-5, help="Chamber A volume at xp = 0 [m^3] (docs/control-design.md).",
        range=above(0),
        note="VA0 - SA*xp_lim > 0: the chamber does not empty inside the stroke")
    VB0: float = setting(
        8.5e-6, help="Chamber B volume at xp = 0 [m^3] (docs/control-design.md).",
        range=above(0),
        note="VB0 - SB*xp_lim > 0: the chamber does not empty inside the stroke")
    FL: float = setting(
        200.0, help="Load force, opposing positive motion [N] (docs/control-design.md).",
        range=FINITE)
    a0: float = setting(
        30.0, help="Coulomb friction [N] (docs/control-design.md).",
        range=at_least(0))
    a1: float = setting(
        20.0, help="Stribeck excess [N] (docs/control-design.md).",
        range=at_least(0))
    v0: float = setting(
        0.01, help="Stribeck velocity [m/s] (docs/control-design.md).",
        range=above(0))
    a2: float = setting(
        50.0, help="Viscous friction on top of b [N s/m] (docs/control-design.md).",
        range=at_least(0))
    v_sign: float = setting(
        1e-4, help="sgn(v) is smoothed as tanh(v / v_sign) [m/s]: a numerical device, not damping.",
        range=above(0))
    xp0: float = setting(
        0.0, help="Initial position [m].",
        range=FINITE, note="inside the stroke: |xp0| < xp_lim")
    PB0: float = setting(
        2.0e6, help="Initial chamber B pressure [Pa]; PA follows from the force balance.",
        range=at_least(0))
    Pc: float = setting(
        1.0e6, help="(realistic fidelity) Charge accumulator pressure [Pa].",
        range=above(0))
    Kcv: float = setting(
        1e-10, help="(realistic fidelity) Check-valve conductance to the accumulator [m^3/(s Pa)].",
        range=at_least(0))
    cv_band: float = setting(
        1e5, help="(realistic fidelity) Pressure difference over which the check valves change "
                  "over [Pa].",
        range=at_least(0))
    P_relief: float = setting(
        25e6, help="(realistic fidelity) Relief-valve cracking pressure, both chambers [Pa]; also "
                   "the pressure the supervisor's plausibility reach lets the oil release from.",
        range=above(0),
        note="> Pc with fidelity = \"realistic\"")
    K_relief: float = setting(
        1e-10, help="(realistic fidelity) Relief-valve conductance above cracking [m^3/(s Pa)].",
        range=at_least(0))
    w_max: float = setting(
        300.0, help="(realistic fidelity) Motor speed limit [rad/s].",
        range=at_least(0, inf=True))
    tau_w: float = setting(
        1e-3, help="(realistic fidelity) Drive speed-loop time constant [s] (0: an ideal speed "
                   "source).",
        range=at_least(0))
    stop_k: float = setting(
        1e7, help="(realistic fidelity) End-stop stiffness [N/m].",
        range=at_least(0))
    stop_c: float = setting(
        1e4, help="(realistic fidelity) End-stop damping [N s/m].",
        range=at_least(0))
    encoder_resolution: float = setting(
        1e-6, help="Position quantum of the encoder [m] (0: none).",
        range=at_least(0))
    encoder_noise: float = setting(
        0.0, help="Gaussian encoder noise, standard deviation [m].",
        range=at_least(0))
    step_hz: float = setting(
        10_000.0, help="RK4 integration rate of the simulated plant [Hz].",
        range=above(0))

    def __post_init__(self) -> None:
        require_choice("fidelity", self.fidelity, FIDELITIES)
        for name in ("m", "SA", "SB", "Dp", "beta", "xp_lim", "VA0", "VB0", "v0", "v_sign",
                     "Pc", "P_relief", "step_hz"):
            require_positive(name, getattr(self, name))
        for name in ("k", "b", "Cp", "a0", "a1", "a2", "Kcv", "cv_band", "K_relief", "tau_w",
                     "stop_k", "stop_c", "encoder_resolution", "encoder_noise", "PB0"):
            require_non_negative(name, getattr(self, name))
        require_non_negative("w_max", self.w_max, allow_inf=True)
        require_finite("FL", self.FL)
        require_finite("xp0", self.xp0)
        if self.VA0 - self.SA * self.xp_lim <= 0:
            raise ConfigError("VA0", f"chamber A empties inside the stroke: VA0 - SA*xp_lim = "
                                     f"{self.VA0 - self.SA * self.xp_lim:.3g} m^3 <= 0")
        if self.VB0 - self.SB * self.xp_lim <= 0:
            raise ConfigError("VB0", f"chamber B empties inside the stroke: VB0 - SB*xp_lim = "
                                     f"{self.VB0 - self.SB * self.xp_lim:.3g} m^3 <= 0")
        if abs(self.xp0) >= self.xp_lim:
            raise ConfigError("xp0", f"initial position {self.xp0} m lies outside the stroke "
                                     f"+-{self.xp_lim} m")
        if self.fidelity == "realistic" and self.P_relief <= self.Pc:
            raise ConfigError("P_relief", f"relief pressure {self.P_relief:g} Pa must exceed the "
                                          f"charge pressure Pc = {self.Pc:g} Pa")

    @classmethod
    def preset(cls, fidelity: str = "realistic", **overrides: Any) -> "PlantConfig":
        """The defaults of docs/control-design.md for one fidelity; ``paper`` has an ideal
        encoder."""
        require_choice("fidelity", fidelity, FIDELITIES)
        base = {"fidelity": fidelity}
        if fidelity == "paper":
            base["encoder_resolution"] = 0.0
        base.update(overrides)
        return cls(**base)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], prefix: str = "plant") -> "PlantConfig":
        """From a TOML table: ``fidelity`` picks the base preset, other keys override it."""
        fidelity = values.get("fidelity", "realistic")
        try:
            base = cls.preset(fidelity)
        except ConfigError as err:
            raise ConfigError(f"{prefix}.{err.field}", err.reason) from None
        return from_mapping(cls, values, prefix=prefix, base=base)

    @property
    def g0(self) -> float:
        """Input gain of the control-oriented model at xp = 0 (docs/control-design.md)."""
        return self.beta * self.Dp * (self.SA / self.VA0 + self.SB / self.VB0) / self.m

    def hydraulic_natural_frequency(self, xp: float = 0.0) -> float:
        """Undamped natural frequency [rad/s] of the linearised piston-oil mass-spring.

        The two oil columns are springs of stiffness beta*S^2/V in parallel with the load spring.
        """
        va = self.VA0 + self.SA * xp
        vb = self.VB0 - self.SB * xp
        k_oil = self.beta * (self.SA**2 / va + self.SB**2 / vb)
        return math.sqrt((k_oil + self.k) / self.m)


def friction(c: PlantConfig, xv: float) -> float:
    """Ff(v) = (a0 + a1*exp(-(v/v0)^2)) * sgn(v) + a2*v, sgn smoothed as tanh(v/v_sign)."""
    u = xv / c.v0
    return (c.a0 + c.a1 * math.exp(-u * u)) * math.tanh(xv / c.v_sign) + c.a2 * xv


def linearise(c: PlantConfig, xp: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuous (A, B, C) of eq. 1 about rest at ``xp``, moving (Coulomb slope excluded).

    States [xp, xv, PA, PB], input motor speed, output xp. The friction slope counted is the
    viscous part b + a2: the tanh smoothing of sgn(v) is a numerical device, not damping.
    """
    va = c.VA0 + c.SA * xp
    vb = c.VB0 - c.SB * xp
    a = np.array([
        [0.0, 1.0, 0.0, 0.0],
        [-c.k / c.m, -(c.b + c.a2) / c.m, c.SA / c.m, -c.SB / c.m],
        [0.0, -c.beta * c.SA / va, -c.beta * c.Cp / va, c.beta * c.Cp / va],
        [0.0, c.beta * c.SB / vb, c.beta * c.Cp / vb, -c.beta * c.Cp / vb],
    ])
    b = np.array([[0.0], [0.0], [c.beta * c.Dp / va], [-c.beta * c.Dp / vb]])
    cm = np.array([[1.0, 0.0, 0.0, 0.0]])
    return a, b, cm

