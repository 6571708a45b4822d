"""What every position controller offers the loop, and its linearisation for the stability check.

A controller is a discrete-time system clocked by the loop: ``step(y, ref)`` takes the newest
position sample (None when none arrived this period) and the reference at this sample and returns
the limited motor-speed command. It never reads a clock.

The stability check needs the controller as a linear system. Rather than restating the
equations in matrix form (a second copy to keep in step), :meth:`linear_models` probes the real
``step`` with the command limits off and the nonlinear gain frozen: with a zero reference the
step is then linear in (internal state, y), and one call per basis vector gives its matrices.
"""

from __future__ import annotations

import contextlib
import copy
from abc import ABC, abstractmethod
from collections.abc import Iterator
from typing import NamedTuple

import numpy as np

from .limits import CommandLimits
from .references import ZERO_REF, RefSample


class DiscreteLinearModel(NamedTuple):
    """``xi[k] = A xi[k-1] + B y[k];  u[k] = C xi[k-1] + D y[k]`` about one operating point."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: float
    label: str


class PositionController(ABC):
    name: str = "controller"

    def __init__(self, ts: float, limits: CommandLimits):
        if not ts > 0:
            raise ValueError(f"controller sample time must be > 0, got {ts}")
        self.ts = ts
        self.limits = limits
        self.last_command = 0.0
        self.unlimited_command = 0.0     # this sample's command before the limits
        self._limits_on = True

    @abstractmethod
    def reset(self, y0: float, u0: float = 0.0) -> None:
        """Start from rest at measured position ``y0`` with command ``u0`` in force."""

    @abstractmethod
    def step(self, y: float | None, ref: RefSample, age: float = 0.0) -> float:
        """One sample: newest measurement (or None) and its age [s] in, limited command out."""

    def skip_periods(self, periods: int) -> None:
        """The loop missed ``periods`` deadlines (the last command stayed in force)."""

    def sends_late(self, lateness: float) -> None:
        """This period's command leaves ``lateness`` seconds after its deadline (the loop woke
        late), so it acts that much later: for controllers that model when commands act."""

    def estimates(self) -> tuple[float, float, float, float] | None:
        """Observer estimates ``(x1, x2, x3, d)``, for controllers that have them."""
        return None

    @property
    def saturated(self) -> bool:
        """The limits cut this sample's command (speed limit, slew rate or soft-limit brake)."""
        return abs(self.unlimited_command) > abs(self.last_command) + 1e-9

    def _limit(self, u: float, position: float | None) -> float:
        self.unlimited_command = u
        if not self._limits_on:
            return u
        return self.limits.apply(u, self.last_command, self.ts, position)

    # -- linearisation ------------------------------------------------------------------------
    @abstractmethod
    def state_vector(self) -> np.ndarray: ...

    @abstractmethod
    def load_state_vector(self, v: np.ndarray) -> None: ...

    @abstractmethod
    def linearisation_points(self) -> list[tuple[str, contextlib.AbstractContextManager]]:
        """Operating points as (label, context that freezes the controller's nonlinearity)."""

    def check_points(self) -> list[tuple[str, contextlib.AbstractContextManager]]:
        """Every operating point the stability check probes: the linearisation points, and
        whatever other mode a controller has (the ESO controller's in-position window)."""
        return self.linearisation_points()

    @contextlib.contextmanager
    def _without_limits(self) -> Iterator[None]:
        saved = self._limits_on, self.last_command
        self._limits_on = False
        try:
            yield
        finally:
            self._limits_on, self.last_command = saved

    def linear_models(self, age: float = 0.0) -> list[DiscreteLinearModel]:
        """One linear model per operating point, for measurements ``age`` seconds old.

        Probes a copy: the controller itself is left exactly as it was.
        """
        probe = copy.deepcopy(self)
        models = []
        for label, frozen in probe.check_points():
            with frozen, probe._without_limits():
                models.append(DiscreteLinearModel(*probe.probed_matrices(age), label))
        return models

    def probed_matrices(self, age: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """(A, B, C, D) of ``step`` as it stands (nonlinearity frozen, limits off), one probe per
        unit state and one for a unit measurement, at zero reference. Changes the state: call
        it on a copy (:meth:`linear_models` does)."""
        n = self.state_vector().size
        a = np.zeros((n, n))
        c = np.zeros(n)
        for i in range(n):
            basis = np.zeros(n)
            basis[i] = 1.0
            self.load_state_vector(basis)
            c[i] = self.step(0.0, ZERO_REF, age)
            a[:, i] = self.state_vector()
        self.load_state_vector(np.zeros(n))
        d = self.step(1.0, ZERO_REF, age)
        return a, self.state_vector().copy(), c, d
