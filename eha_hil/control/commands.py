"""The commands an observer integrates over: each acts from its own instant (when it was sent
plus the transport delay) until the next one does.

The gateway's ESO (:mod:`eha_hil.control.eso`) and the supervisor's plant model
(:mod:`eha_hil.safety.feedback_model`) both predict along the commands actually sent, between
instants that fall anywhere within a period (sample ages, delays): the same piecewise-constant
input, kept here once.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable


class CommandSchedule:
    """``before``, then each pending ``(instant it acts, command)`` from its instant on."""

    __slots__ = ("before", "pending")

    def __init__(self, before: float = 0.0, pending: Iterable[tuple[float, float]] = ()):
        self.before = before                       # in force before the first pending one
        self.pending: deque[tuple[float, float]] = deque(pending)   # in time order

    def add(self, t_act: float, u: float) -> None:
        self.pending.append((t_act, u))

    @property
    def last(self) -> float:
        """The command sent last."""
        return self.pending[-1][1] if self.pending else self.before

    def at(self, t: float) -> float:
        """The command in force at ``t``."""
        u = self.before
        for t_act, u_next in self.pending:
            if t_act > t:
                break
            u = u_next
        return u

    def spans(self, t0: float, t1: float) -> list[tuple[float, float]]:
        """``(command, length)`` of each piece of ``t0 .. t1`` under one command, in order."""
        out = []

        def piece(u: float, _g0: float, h: float) -> tuple:
            out.append((u, h))
            return ()
        self.integrate(piece, (), 0.0, t0, t1)
        return out

    def integrate(self, step, x: tuple, g0: float, t0: float, t1: float) -> tuple:
        """``x`` carried from ``t0`` to ``t1``: ``x = step(*x, u, g0, h)`` over each piece of
        ``t0 .. t1`` under one command (``u``, its length ``h``), in order; the pieces of
        :meth:`spans` without building their list (the observer's prediction, twice a period)."""
        u, t = self.before, t0
        for t_act, u_next in self.pending:
            if t_act <= t:
                u = u_next
                continue
            if t_act >= t1:
                break
            x = step(*x, u, g0, t_act - t)
            t, u = t_act, u_next
        if t1 > t:
            x = step(*x, u, g0, t1 - t)
        return x

    def forget_before(self, t: float) -> None:
        """Commands acting by ``t`` are history: the last of them is the one in force."""
        pending = self.pending
        while pending and pending[0][0] <= t:
            self.before = pending.popleft()[1]

    def copy(self) -> "CommandSchedule":
        return CommandSchedule(self.before, self.pending)
