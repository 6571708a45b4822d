"""The gateway's configuration: timing, safety, command limits, arming and the controller,
checked together (the controller's stability included) before a run."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from eha_hil.config import (
    ConfigError,
    require_choice,
    require_positive,
)
from eha_hil.control.factory import CONTROLLERS
from eha_hil.control.gains import preset_for
from eha_hil.control.limits import CommandLimits
from eha_hil.control.references import (
    SCENARIOS,
    JerkLimits,
)
from eha_hil.model import PlantConfig
from eha_hil.safety.config import SafetyConfig
from eha_hil.timing.config import TimingConfig


@dataclass(frozen=True)
class ArmingConfig:
    feedback_samples: int = 3
    blend_s: float = 0.5

    def __post_init__(self) -> None:
        if self.feedback_samples < 1:
            raise ConfigError("arming.feedback_samples", "must be >= 1")
        # > 0: the reference must join the scenario from rest, not jump to it.
        require_positive("arming.blend_s", self.blend_s)


@dataclass(frozen=True)
class GatewayConfig:
    controller: str = "eso"
    gains: str = "auto"
    scenario: str = "sine"
    jerk_limited: bool = False
    jerk_limits: JerkLimits = field(default_factory=JerkLimits)
    limits: CommandLimits = field(default_factory=CommandLimits)
    timing: TimingConfig = field(default_factory=TimingConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    arming: ArmingConfig = field(default_factory=ArmingConfig)
    status_period_s: float = 0.02
    # Nominal plant: g0 for the controller, and the linearised model of the stability check.
    plant: PlantConfig = field(default_factory=PlantConfig)

    def __post_init__(self) -> None:
        require_choice("controller", self.controller, CONTROLLERS)
        require_choice("scenario", self.scenario, SCENARIOS)
        if not 0.01 <= self.status_period_s <= 0.1:
            raise ConfigError("status_period_s", "the heartbeat runs at 10-100 Hz: "
                                                 f"0.01..0.1 s, got {self.status_period_s}")
        try:
            preset = preset_for(self.gains, self.timing.rate_hz)
        except ValueError as err:
            raise ConfigError("gains", str(err)) from None
        if (self.safety.encoder_timeout_periods + 1) * self.timing.period > 0.03:
            raise ConfigError("safety.encoder_timeout_periods",
                              f"(timeout + 1) periods = "
                              f"{(self.safety.encoder_timeout_periods + 1) * self.timing.period:g}"
                              f" s: sample ages beyond 30 ms are ambiguous (EHA_ENCODER's "
                              f"16-bit microsecond stamp wraps every 65.5 ms)")
        if self.controller == "eso" and preset.eso.observer == "continuous":
            raise ConfigError("gains", f"preset {preset.name!r} uses the continuous observer, "
                                       f"which needs update rates near 100 kHz and fresh "
                                       f"samples; a CAN loop needs a discrete preset (auto, "
                                       f"1khz, 2khz)")

    def command_limits(self) -> CommandLimits:
        lo, hi = self.safety.soft_limits_m
        return dataclasses.replace(self.limits, soft_min=lo, soft_max=hi,
                                   brake_zone=self.safety.brake_zone_m)
