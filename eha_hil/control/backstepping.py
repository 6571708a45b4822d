"""Robust nonlinear backstepping position control with ESO (paper eqs. 9-11 and 28).

With the estimates in place of the states and ``r = x1d``:

    e1 = x1 - r,        x2d = -k1 e1 + r',       e2 = x2 - x2d
    x3d = -k2 e2 + d(x2d)/dt,                    e3 = x3 - x3d
    w = ( -k3 e3 + d(x3d)/dt - d - kd(e1, d) e3 ) / g0

The derivatives of the virtual controls are analytic (docs/model.md section 4), with the estimate
``x_{i+1}`` standing for the derivative of ``x_i``:

    d(x2d)/dt  = -k1 (x2 - r') + r''
    d2(x2d)/dt2 = -k1 (x3 - r'') + r'''
    d(x3d)/dt  = -k2 (x3 - d(x2d)/dt) + d2(x2d)/dt2

With kd frozen and perfect estimates the tracking errors obey a triangular system with poles
-k1, -k2 and -(k3 + kd). The nonlinear damping gain (Remark 3) has three readings:

``sqrt`` (docs/model.md reading, default)    kd1*sqrt(e1^2 + nu1) + kd2*sqrt(d^2 + nu2)
``quadratic`` (the plain-product reading)    kd1*(e1^2 + nu1) + kd2*(d^2 + nu2)
``none``                                     0 (the comparison of "kd = 0")

and is capped at ``kd_max``: a sampled loop tolerates ``(k3 + kd)*Ts`` only up to a bound (the
preset design rule in :mod:`eha_hil.control.gains` says which).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import numpy as np

from eha_hil.config import ConfigError, require_choice, require_non_negative, require_positive

from .base import PositionController
from .eso import OBSERVER_FORMS, make_observer
from .limits import CommandLimits
from .references import RefSample

DAMPING_READINGS = ("sqrt", "quadratic", "none")


@dataclass(frozen=True)
class ESOGains:
    """Observer bandwidth and backstepping gains; Table 1 are the defaults of the ``paper`` preset."""

    observer: str = "discrete"   # "discrete" (current observer) or "continuous" (paper eq. 21)
    wo: float = 400.0 * math.pi  # observer bandwidth [rad/s]: all poles at -wo (z = e^{-wo Ts})
    k1: float = 200.0
    k2: float = 400.0
    k3: float = 400.0
    kd1: float = 100.0
    kd2: float = 100.0
    nu1: float = 1.0
    nu2: float = 1.0
    kd_max: float = math.inf     # cap on the nonlinear damping gain [1/s]
    damping: str = "sqrt"

    def __post_init__(self) -> None:
        require_choice("observer", self.observer, OBSERVER_FORMS)
        require_choice("damping", self.damping, DAMPING_READINGS)
        for name in ("wo", "k1", "k2", "k3"):
            require_positive(name, getattr(self, name))
        for name in ("kd1", "kd2", "nu1", "nu2"):
            require_non_negative(name, getattr(self, name))
        if not self.kd_max >= 0:
            raise ConfigError("kd_max", f"must be >= 0 (inf for no cap), got {self.kd_max!r}")

    def damping_gain(self, e1: float, d: float) -> float:
        """The nonlinear damping gain kd(e1, d), capped at ``kd_max``."""
        if self.damping == "sqrt":
            kd = self.kd1 * math.sqrt(e1 * e1 + self.nu1) + self.kd2 * math.sqrt(d * d + self.nu2)
        elif self.damping == "quadratic":
            kd = self.kd1 * (e1 * e1 + self.nu1) + self.kd2 * (d * d + self.nu2)
        else:
            return 0.0
        return kd if kd < self.kd_max else self.kd_max


class ESOBacksteppingController(PositionController):
    """The paper's proposed controller: ESO on position, backstepping law, nonlinear damping."""

    name = "eso"

    def __init__(self, gains: ESOGains, g0: float, ts: float, limits: CommandLimits,
                 model_delay: float = 0.0):
        super().__init__(ts, limits)
        require_positive("g0", g0)
        self.gains = gains
        self.g0 = g0
        self.observer = make_observer(g0, gains.wo, ts, model_delay, gains.observer)
        self.kd = 0.0
        self._frozen_kd: float | None = None

    def reset(self, y0: float, u0: float = 0.0) -> None:
        self.observer.reset(y0, u0)
        self.last_command = u0
        self.kd = self.gains.damping_gain(0.0, -self.g0 * u0)
        self.unlimited_command = u0

    def law(self, xhat, ref: RefSample) -> tuple[float, float]:
        """Eq. 28: the unlimited command and the damping gain used."""
        g = self.gains
        x1, x2, x3, d = xhat
        r, r1, r2, r3 = ref
        k1, k2 = g.k1, g.k2
        e1 = x1 - r
        e2 = x2 - (-k1 * e1 + r1)
        x2d_dot = -k1 * (x2 - r1) + r2
        e3 = x3 - (-k2 * e2 + x2d_dot)
        x2d_ddot = -k1 * (x3 - r2) + r3
        x3d_dot = -k2 * (x3 - x2d_dot) + x2d_ddot
        kd = g.damping_gain(e1, d) if self._frozen_kd is None else self._frozen_kd
        return (-(g.k3 + kd) * e3 + x3d_dot - d) / self.g0, kd

    def step(self, y: float | None, ref: RefSample, age: float = 0.0) -> float:
        xhat = self.observer.update(y, age)
        w, self.kd = self.law(xhat, ref)
        u = self._limit(w, float(xhat[0]))
        self.observer.commit(u)
        self.last_command = u
        return u

    def skip_periods(self, periods: int) -> None:
        self.observer.skip(periods)

    def estimates(self) -> tuple[float, float, float, float]:
        return tuple(float(v) for v in self.observer.xhat)

    # -- linearisation ------------------------------------------------------------------------
    def state_vector(self) -> np.ndarray:
        return self.observer.state_vector()

    def load_state_vector(self, v: np.ndarray) -> None:
        self.observer.load_state_vector(v)

    def kd_range(self, e1_bound: float, d_bound: float) -> tuple[float, float]:
        """Smallest and largest damping gain over |e1| <= e1_bound, |d| <= d_bound."""
        g = self.gains
        return g.damping_gain(0.0, 0.0), g.damping_gain(e1_bound, d_bound)

    def linearisation_points(self, e1_bound: float = 1e-3, d_bound: float = 1000.0,
                             count: int = 6) -> list[tuple[str, contextlib.AbstractContextManager]]:
        lo, hi = self.kd_range(e1_bound, d_bound)
        if hi <= lo * (1 + 1e-9):
            values = [lo]
        elif lo > 0:
            values = list(np.geomspace(lo, hi, count))
        else:
            values = [0.0] + list(np.geomspace(max(hi * 1e-3, 1e-6), hi, count - 1))
        return [(f"kd={kd:.4g}", self._frozen(kd)) for kd in values]

    @contextlib.contextmanager
    def _frozen(self, kd: float):
        saved = self._frozen_kd
        self._frozen_kd = float(kd)
        try:
            yield
        finally:
            self._frozen_kd = saved
