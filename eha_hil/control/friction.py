"""Friction feedforward along the reference: the jerk a known friction model makes.

Why. On the realistic plant the largest sine tracking errors are at the velocity reversals:
Coulomb plus Stribeck friction flips by ``2*(a0 + a1)`` within a few milliseconds, the
acceleration jumps with it, and the ESO, which sees the flip only as a lumped-disturbance
impulse, needs several milliseconds to re-estimate it. Friction compensation by a model is the
standard remedy in servo drives (Armstrong-Helouvry, Dupont & Canudas de Wit, "A survey of
models, analysis tools and compensation methods for the control of machines with friction",
Automatica 30(7), 1994, section 5: model-based feedforward on the desired velocity, which is
smooth and known ahead, unlike the measured one); ADRC keeps the known part of the plant out of
the observer's work ("model-assisted" ESO, Gao, "Active disturbance rejection control: a
paradigm shift in feedback control system design", ACC 2006; Sun & Gao, "A DSP-based active
disturbance rejection control design for a 1-kW H-bridge DC-DC power converter", IEEE TIE
52(5), 2005, where the known model enters the ESO as a known input).

What. With the friction force of plant-spec.md,
``Ff(v) = (a0 + a1*exp(-(v/v0)^2))*tanh(v/v_sign) + a2*v``, the acceleration carries
``-Ff(v)/m`` and the jerk of the control-oriented model ``dx3/dt = g0*u + d`` carries its
derivative, ``-Ff'(v)*dv/dt/m``. Evaluated along the reference (velocity and acceleration of
``x1d``, taken ``lead`` seconds ahead to make up for the drive's speed loop and the hold), this
is a known part of ``d``: the law removes it and the observer predicts with it, so the ESO only
has to estimate what the model misses. At rest (zero reference velocity and acceleration) it is
zero: it does nothing for holding still.

Measured (docs/control-design.md): alone it takes the sine max error from 61.7 to 58 um only.
The piston still sticks for 30-40 ms at each reversal: with chamber B held by the charge
circuit the real input gain is about half of g0, so the flow planned with g0 moves half the
force, and the release of the stick band is slower than the reference crosses it. Scaled or
widened models did no better. Beside the disturbance-rate state it is worth 20 % in RMS.
The default rate presets use it beside the flow feedforward, with a sign band ``v_sign`` three
times plant-spec's at 2.5x force: the jerk is a pulse as long as the reference takes to cross
the band, and at plant-spec's 0.1 mm/s (2.7 ms) most of its command content is above 20 Hz.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from eha_hil.config import require_non_negative, require_positive

from .references import RefSample

_tanh, _exp = math.tanh, math.exp


@dataclass(frozen=True)
class FrictionFeedforward:
    """A friction model (plant-spec.md's by default, or identified values) and its lead."""

    a0: float = 30.0          # Coulomb friction [N]
    a1: float = 20.0          # Stribeck excess [N]
    v0: float = 0.01          # Stribeck velocity [m/s]
    a2: float = 50.0          # viscous friction [N s/m]
    v_sign: float = 1e-4      # sgn(v) smoothed as tanh(v/v_sign) [m/s]
    mass: float = 80.0        # moving mass [kg]: friction force to acceleration
    # [s] ahead, for the drive's speed loop and the hold; measured best at 0 (1.5 and 4 ms
    # cost 2-4 % of sine RMS): the stick band, not the drive, sets the timing.
    lead: float = 0.0

    def __post_init__(self) -> None:
        for name in ("a0", "a1", "a2", "lead"):
            require_non_negative(f"friction.{name}", getattr(self, name))
        for name in ("v0", "v_sign", "mass"):
            require_positive(f"friction.{name}", getattr(self, name))

    def slope(self, v: float) -> float:
        """dFf/dv [N s/m] at velocity ``v``."""
        s = math.tanh(v / self.v_sign)
        u = v / self.v0
        stribeck = self.a1 * math.exp(-u * u)
        return ((self.a0 + stribeck) * (1.0 - s * s) / self.v_sign
                - 2.0 * u / self.v0 * stribeck * s + self.a2)

    def jerk(self, ref: RefSample) -> float:
        """The jerk [m/s^3] friction makes along ``ref``, ``lead`` seconds ahead."""
        tau = self.lead
        if tau == 0.0:
            # the default, without the lead's terms: x + 0*y is x for a finite y but for a
            # zero's sign, which neither the slope at v nor the test of a sees
            v, a = ref.dx, ref.ddx
        else:
            v = ref.dx + tau * ref.ddx + 0.5 * tau * tau * ref.dddx
            a = ref.ddx + tau * ref.dddx
        if a == 0.0:
            return 0.0
        # (slope(v) written out: one call a period less; the same expression)
        v_sign, v0, stribeck_excess = self.v_sign, self.v0, self.a1
        s = _tanh(v / v_sign)
        u = v / v0
        stribeck = stribeck_excess * _exp(-u * u)
        slope = ((self.a0 + stribeck) * (1.0 - s * s) / v_sign
                 - 2.0 * u / v0 * stribeck * s + self.a2)
        return -slope * a / self.mass
