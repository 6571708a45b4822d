"""Command limits: motor speed saturation and slew rate, applied before a command leaves.

The limited value is what the controller records as sent (its observer or integrator sees the
limited command), which is what keeps the loop free of windup.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from eha_hil.config import ConfigError, above, at_least, require_non_negative, setting


@dataclass(frozen=True)
class CommandLimits:
    """Speed saturation, slew rate, and soft position limits that brake instead of driving on.

    Within ``brake_zone`` of a soft limit the speed allowed towards it tapers linearly from
    ``w_max`` to zero at the limit; beyond the limit only speed away from it is allowed. Speed
    away from a limit is never restricted, so the actuator can always be brought back.
    """

    w_max: float = setting(
        300.0, help="|command| bound [rad/s]: the drive's speed limit.",
        range=above(0, inf=True), note="within the DBC's MotorSpeedCmd range (+-500 rad/s in "
                                       "dbc/eha.dbc), checked by run and check-config")
    slew_max: float = setting(
        1e5, help="|d command/dt| bound [rad/s^2]: standstill to full speed in 3 ms, the drive's "
                  "own speed loop (1 ms) being the faster; it costs the step scenario under 2 % "
                  "in RMS error (inf: no limit).", range=above(0, inf=True))
    soft_min: float = setting(
        -math.inf, help="Lower soft position limit [m]. The gateway overrides it with [safety] "
                        "soft_limits_m.", note="< soft_max")
    soft_max: float = setting(
        math.inf, help="Upper soft position limit [m]. The gateway overrides it with [safety] "
                       "soft_limits_m.")
    brake_zone: float = setting(
        0.0, help="Speed towards a soft limit tapers to 0 over this distance [m]. The gateway "
                  "overrides it with [safety] brake_zone_m.", range=at_least(0))

    def __post_init__(self) -> None:
        if not self.w_max > 0:
            raise ConfigError("w_max", f"must be > 0 (inf for no limit), got {self.w_max!r}")
        require_non_negative("slew_max", self.slew_max, allow_inf=True)
        if self.slew_max == 0:
            raise ConfigError("slew_max", "must be > 0 (a zero slew rate could never move)")
        if not self.soft_min < self.soft_max:
            raise ConfigError("soft_min", f"soft limits out of order: [{self.soft_min}, "
                                          f"{self.soft_max}]")
        require_non_negative("brake_zone", self.brake_zone)

    def apply(self, u: float, u_prev: float, ts: float, position: float | None = None) -> float:
        """``u`` moved at most ``slew_max*ts`` from ``u_prev``, within +-w_max and the brakes."""
        if math.isfinite(self.slew_max):
            step = self.slew_max * ts
            if u > u_prev + step:
                u = u_prev + step
            elif u < u_prev - step:
                u = u_prev - step
        lim = self.w_max
        u = lim if u > lim else -lim if u < -lim else u
        if position is not None:
            # (only inside the brake zone or past the limit: beyond the zone _towards is inf
            # and leaves u as it is; most periods, without the two calls)
            if u > 0.0:
                room = self.soft_max - position
                if room < self.brake_zone or room <= 0.0:
                    u = min(u, self._towards(room))
            elif u < 0.0:
                room = position - self.soft_min
                if room < self.brake_zone or room <= 0.0:
                    u = max(u, -self._towards(room))
        return u

    def _towards(self, distance: float) -> float:
        """Largest speed allowed towards a limit ``distance`` away (<= 0: past it)."""
        if distance <= 0.0:
            return 0.0
        if distance >= self.brake_zone:
            return math.inf
        return self.w_max * distance / self.brake_zone


UNLIMITED = CommandLimits(w_max=math.inf, slew_max=math.inf)
