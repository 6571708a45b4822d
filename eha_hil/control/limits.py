"""Command limits: motor speed saturation and slew rate, applied before a command leaves.

The limited value is what the controller records as sent (its observer or integrator sees the
limited command), which is what keeps the loop free of windup.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from eha_hil.config import ConfigError, require_non_negative


@dataclass(frozen=True)
class CommandLimits:
    w_max: float = 300.0          # |command| bound [rad/s]: the drive's speed limit
    slew_max: float = math.inf    # |d command/dt| bound [rad/s^2]

    def __post_init__(self) -> None:
        if not self.w_max > 0:
            raise ConfigError("w_max", f"must be > 0 (inf for no limit), got {self.w_max!r}")
        require_non_negative("slew_max", self.slew_max, allow_inf=True)
        if self.slew_max == 0:
            raise ConfigError("slew_max", "must be > 0 (a zero slew rate could never move)")

    def apply(self, u: float, u_prev: float, ts: float) -> float:
        """``u`` moved at most ``slew_max*ts`` away from ``u_prev``, then within +-w_max."""
        if math.isfinite(self.slew_max):
            step = self.slew_max * ts
            if u > u_prev + step:
                u = u_prev + step
            elif u < u_prev - step:
                u = u_prev - step
        lim = self.w_max
        return lim if u > lim else -lim if u < -lim else u


UNLIMITED = CommandLimits(w_max=math.inf)
