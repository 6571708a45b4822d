"""PID baseline of paper eq. 37, sampled.

    w = kP (r - y) + kI integral(r - y) dt + kD (r' - v) + kff r'

``v`` is the piston velocity estimated from the measured position alone: the backward difference
of two samples through a first-order low-pass with corner ``velocity_cutoff_hz``, discretised
exactly (``a = exp(-2 pi fc Ts)``):

    v[k] = a v[k-1] + (1 - a) (y[k] - y[k-1]) / Ts

The integral is a backward-Euler sum. Anti-windup is conditional integration: when the command is
limited and the error would drive it further into the limit, the integrator holds.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import numpy as np

from eha_hil.config import require_non_negative, require_positive

from .base import PositionController
from .limits import CommandLimits
from .references import RefSample


@dataclass(frozen=True)
class PIDGains:
    kP: float = 5000.0   # rad/s per m
    kI: float = 100.0    # rad/s per m s
    kD: float = 100.0    # rad/s per m/s
    kff: float = 20.0    # rad/s per m/s of desired velocity
    velocity_cutoff_hz: float = 100.0

    def __post_init__(self) -> None:
        for name in ("kP", "kI", "kD", "kff"):
            require_non_negative(name, getattr(self, name))
        require_positive("velocity_cutoff_hz", self.velocity_cutoff_hz)


class PIDController(PositionController):
    name = "pid"

    def __init__(self, gains: PIDGains, ts: float, limits: CommandLimits):
        super().__init__(ts, limits)
        self.gains = gains
        self.alpha = math.exp(-2.0 * math.pi * gains.velocity_cutoff_hz * ts)
        self.integral = 0.0
        self.velocity = 0.0
        self.y_prev = 0.0

    def reset(self, y0: float, u0: float = 0.0) -> None:
        self.y_prev = y0
        self.velocity = 0.0
        # Bumpless start: the integrator carries the command in force.
        self.integral = u0 / self.gains.kI if self.gains.kI > 0 else 0.0
        self.last_command = u0

    def step(self, y: float | None, ref: RefSample, age: float = 0.0) -> float:
        # The baseline takes samples as they come; their age is not compensated.
        g = self.gains
        if y is None:
            y = self.y_prev  # no new sample: hold the last one (zero velocity increment)
        e = ref.x - y
        self.velocity = (self.alpha * self.velocity
                         + (1.0 - self.alpha) * (y - self.y_prev) / self.ts)
        self.y_prev = y
        integral = self.integral + self.ts * e
        w = g.kP * e + g.kI * integral + g.kD * (ref.dx - self.velocity) + g.kff * ref.dx
        u = self._limit(w, y)
        pushing_further = (w > u and e > 0) or (w < u and e < 0)
        if not pushing_further:
            self.integral = integral
        self.last_command = u
        return u

    def state_vector(self) -> np.ndarray:
        return np.array([self.integral, self.velocity, self.y_prev])

    def load_state_vector(self, v: np.ndarray) -> None:
        self.integral, self.velocity, self.y_prev = (float(x) for x in v)

    def linearisation_points(self) -> list[tuple[str, contextlib.AbstractContextManager]]:
        return [("linear", contextlib.nullcontext())]
