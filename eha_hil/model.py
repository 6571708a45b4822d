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
    ConfigError,
    from_mapping,
    require_choice,
    require_finite,
    require_non_negative,
    require_positive,
)

FIDELITIES = ("paper", "realistic")


@dataclass(frozen=True)
class PlantConfig:
    """Every parameter of the simulated EHA (SI units). Defaults: docs/model.md, ``realistic``."""

    fidelity: str = "realistic"
    # Paper Table 1
    k: float = 4000.0            # load spring [N/m]
    b: float = 100.0             # viscous damping [N s/m]
    m: float = 80.0              # moving mass [kg]
    SA: float = 7.94226e-5       # piston area, chamber A [m^2]
    SB: float = 5.43251e-5       # annulus area, chamber B [m^2]
    Dp: float = 8.43521e-8       # pump displacement [m^3/rad]
    Cp: float = 2e-13            # pump leakage [m^5/(N s)]
    beta: float = 1.8e9          # true bulk modulus [Pa]; the controller only knows the nominal one
    # Open values fixed in docs/model.md
    xp_lim: float = 0.10         # stroke is -xp_lim .. +xp_lim [m]
    VA0: float = 1.2e-5          # chamber A volume at xp = 0 [m^3]
    VB0: float = 8.5e-6          # chamber B volume at xp = 0 [m^3]
    FL: float = 200.0            # load force, opposing positive motion [N]
    a0: float = 30.0             # Coulomb friction [N]
    a1: float = 20.0             # Stribeck excess [N]
    v0: float = 0.01             # Stribeck velocity [m/s]
    a2: float = 50.0             # viscous friction on top of b [N s/m]
    v_sign: float = 1e-4         # sgn(v) is smoothed as tanh(v / v_sign) [m/s]
    xp0: float = 0.0             # initial position [m]
    PB0: float = 2.0e6           # initial chamber B pressure [Pa]; PA follows from force balance
    # Realistic fidelity only
    Pc: float = 1.0e6            # charge accumulator pressure [Pa]
    Kcv: float = 1e-10           # check-valve conductance to the accumulator [m^3/(s Pa)]
    cv_band: float = 1e5         # pressure difference over which the check valves change over [Pa]
    P_relief: float = 25e6       # relief-valve cracking pressure, both chambers [Pa]
    K_relief: float = 1e-10      # relief-valve conductance above cracking [m^3/(s Pa)]
    w_max: float = 300.0         # motor speed limit [rad/s]
    tau_w: float = 1e-3          # drive speed-loop time constant [s] (0: ideal speed source)
    stop_k: float = 1e7          # end-stop stiffness [N/m]
    stop_c: float = 1e4          # end-stop damping [N s/m]
    encoder_resolution: float = 1e-6  # position quantum [m] (0: none)
    encoder_noise: float = 0.0   # Gaussian encoder noise, standard deviation [m]
    step_hz: float = 10_000.0    # RK4 integration rate [Hz]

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
        """The defaults of docs/model.md for one fidelity; ``paper`` has an ideal encoder."""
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
        """Input gain of the control-oriented model at xp = 0 (docs/model.md)."""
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

