"""The gateway's configuration: timing, safety, command limits, arming and the controller,
checked together (the controller's stability included) before a run."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from eha_hil.config import (
    ConfigError,
    above,
    at_least,
    describe,
    require_choice,
    require_positive,
    setting,
)
from eha_hil.control.factory import CONTROLLERS
from eha_hil.control.gains import PRESETS, preset_for
from eha_hil.control.limits import CommandLimits
from eha_hil.control.references import (
    SCENARIOS,
    JerkLimits,
)
from eha_hil.drives.config import DriveProfileConfig
from eha_hil.model import PlantConfig
from eha_hil.safety.config import SafetyConfig
from eha_hil.timing.config import TimingConfig

# JerkLimits refuses a limit that is not a finite number > 0 with a ValueError of its own
JERK_LIMIT = "> 0, finite"


@dataclass(frozen=True)
class ArmingConfig:
    feedback_samples: int = setting(
        3, help="Consecutive valid encoder samples that move WAIT_FEEDBACK on to ARMING.",
        range=at_least(1))
    blend_s: float = setting(
        0.5, help="ARMING: the reference joins the scenario from the measured position at rest "
                  "over this long [s]; > 0, so that it never jumps to it.", range=above(0))

    def __post_init__(self) -> None:
        if self.feedback_samples < 1:
            raise ConfigError("arming.feedback_samples", "must be >= 1")
        # > 0: the reference must join the scenario from rest, not jump to it.
        require_positive("arming.blend_s", self.blend_s)


@dataclass(frozen=True)
class GatewayConfig:
    controller: str = setting(
        "eso", help="The position controller: eso (the ESO + backstepping law) or pid.",
        choices=CONTROLLERS)
    gains: str = setting(
        "auto", help="The gain preset (eha_hil.control.gains): auto = the preset designed for "
                     "timing.rate_hz (or the design rule applied to it).",
        choices=("auto", *PRESETS),
        note="a preset with the continuous observer (paper) only with controller = \"pid\"")
    scenario: str = setting(
        "sine", help="The reference the run follows (docs/control-design.md section 4): sine (the "
                     "paper's Fig. 3), step (the step sequence: +10 mm, -10 mm, back to 0) or "
                     "hold (rest at the start position: what shows hunting at standstill).",
        choices=SCENARIOS)
    jerk_limited: bool = setting(
        False, help="The step scenario's steps as jerk-limited (seven-segment, time-optimal) "
                    "moves within [gateway.jerk_limits], instead of jumps.")
    jerk_limits: JerkLimits = setting(  # noqa: RUF009 (a dataclasses.field, default_factory)
        factory=JerkLimits, help="Kinematic limits of a jerk-limited step (with jerk_limited = "
                                 "true). A 10 mm move in 0.22 s: slow enough in acceleration "
                                 "that the disturbance the oil stiffness makes of the velocity "
                                 "(about -omega_h^2 * v) changes within the observer's reach.",
        # (JerkLimits, of eha_hil.control.references, declares no settings of its own)
        keys={"v_max": describe("Speed limit of the move [m/s].", note=JERK_LIMIT),
              "a_max": describe("Acceleration limit [m/s^2].", note=JERK_LIMIT),
              "j_max": describe("Jerk limit [m/s^3].", note=JERK_LIMIT)})
    limits: CommandLimits = field(default_factory=CommandLimits)
    timing: TimingConfig = field(default_factory=TimingConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    arming: ArmingConfig = field(default_factory=ArmingConfig)
    drive: DriveProfileConfig = field(default_factory=DriveProfileConfig)
    status_period_s: float = setting(
        0.02, help="The period of the EHA_GW_STATUS heartbeat [s] (10-100 Hz).",
        range=(0.01, 0.1))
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
