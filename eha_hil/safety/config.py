"""The safety settings of the gateway (``[safety]``): every threshold of the supervisor, refused
by name when out of range, and the bounds derived from them and the plant."""


from __future__ import annotations

import math
from dataclasses import dataclass

from eha_hil.config import ConfigError, above, at_least, require_positive, setting
from eha_hil.model import PlantConfig

# A rejection of a consumed message counts towards the fault of its class. An implausible


@dataclass(frozen=True)
class SafetyConfig:
    encoder_timeout_periods: int = setting(
        3, help="ENCODER_TIMEOUT after this many periods without an encoder sample.",
        range=at_least(1),
        note="(encoder_timeout_periods + 1) / timing.rate_hz <= 30 ms: older sample ages are "
             "ambiguous (EHA_ENCODER's 16-bit microsecond stamp wraps every 65.5 ms)")
    max_stall_periods: int = setting(
        20, help="ENCODER_TIMEOUT also when the loop itself misses more than this many "
                 "deadlines in a row while controlling (its host stalled); shorter stalls only "
                 "count as overruns. Below the drive's 50 ms command watchdog.",
        range=at_least(1))
    bad_frame_limit: int = setting(
        5, help="Rejections of consumed messages of one class within bad_frame_window_s that "
                "trip that class's fault.", range=at_least(1))
    bad_frame_window_s: float = setting(
        0.1, help="The window bad_frame_limit counts in [s].", range=above(0))
    max_counter_delta: int = setting(
        4, help="Alive-counter advance accepted (frames lost in between) for EHA_DRIVE_STATUS "
                "and EHA_RESET_REQ; the encoder's counter is checked against its sample "
                "sequence instead.", range=(1, 14))
    soft_limits_m: tuple[float, float] = setting(
        (-0.095, 0.095), help="Soft position limits [m]: commands towards one brake in "
                              "brake_zone_m; beyond it only motion away from it is allowed.",
        note="two finite numbers, the lower first")
    brake_zone_m: float = setting(
        0.005, help="Commands towards a soft limit taper to 0 over this distance [m].",
        range=at_least(0), note="the two zones must not overlap: 2 x brake_zone_m < the span "
                                "of soft_limits_m")
    tracking_error_m: float = setting(
        0.005, help="TRACKING_ERROR: |position - reference| beyond this, or the command cut by "
                    "its limits, continuously for tracking_error_time_s [m]. A 20 mm step "
                    "leaves the band and rides the speed limit for about 40 ms; a stuck encoder "
                    "does both for good.", range=above(0))
    tracking_error_time_s: float = setting(
        0.2, help="How long the tracking error must last to trip TRACKING_ERROR [s].",
        range=above(0))
    max_speed_m_s: float = setting(
        0.5, help="The piston's speed under the pump alone (Dp*w_max/SB = 0.466 m/s at 300 "
                  "rad/s) [m/s]; the plausibility reach adds what the oil can release on top of "
                  "it (oil_release_speed): a sample implying a faster piston is implausible.",
        range=above(0))
    bus_error_cycles: int = setting(
        10, help="Consecutive failed sends (or receives) before BUS_ERROR.", range=at_least(1))
    auto_rearm: bool = setting(
        False, help="Opt-in: a fault also clears rearm_delay_s after it tripped, without a "
                    "valid EHA_RESET_REQ; either way the gateway then waits for feedback anew.")
    rearm_delay_s: float = setting(
        1.0, help="With auto_rearm: the time from a fault to its automatic re-arm [s].",
        range=above(0))
    model_check: bool = setting(
        True, help="The supervisor's model check (eha_hil.safety.feedback_model): the "
                   "innovation bound is derived from the design's own numbers (the gains' "
                   "disturbance bound, slew limit, delay, ages) and the keys below; a sample n "
                   "periods after the last correction is held against the bound carried n "
                   "periods.")
    innovation_k_sigma: float = setting(
        5.0, help="Standard deviations of the innovation in the bound.", range=(3.0, 20.0))
    encoder_noise_m: float = setting(
        2e-6, help="The encoder noise the gains are designed for [m].", range=(0.0, 1e-4))
    delay_uncertainty_periods: float = setting(
        0.5, help="Error of the transport-delay model, in periods.", range=(0.0, 20.0))
    innovation_window: int = setting(
        8, help="Samples in the window of the model check.",
        note="innovation_hits..64, refused as safety.innovation_hits")
    innovation_hits: int = setting(
        3, help="ENCODER_STUCK / ENCODER_IMPLAUSIBLE / OVERLOAD when this many of the last "
                "innovation_window samples leave the bound (one outlier must not trip).",
        range=at_least(2), note="<= innovation_window")
    estimate_bound_factor: float = setting(
        3.0, help="MODEL_MISMATCH: |d_hat| beyond g0*w_max (the chain's lumped d at a steady "
                  "speed is -g0*u) plus this many times the design bound DAMPING_D_AT_CAP "
                  "(1000 m/s^3) ...", range=(1.0, 20.0))
    estimate_bound_time_s: float = setting(
        0.05, help="... for this long [s].", range=(0.001, 1.0))
    pressure_witness: bool = setting(
        True, help="The pressure witness (eha_hil.safety.pressure_witness): a reading frozen "
                   "within one count while the drive's pressures show the pump's flow going into "
                   "a moving piston is ENCODER_STUCK. Its bound is derived from the 20 kPa "
                   "pressure signal, the areas and volumes, the encoder's count and noise, and "
                   "bulk_modulus_tolerance. It needs EHA_DRIVE_STATUS at the drive's status PDO "
                   "period.")
    drive_status_period_s: float = setting(
        0.001, help="The period EHA_DRIVE_STATUS is expected at: the drive's status PDO period "
                    "(1 ms: 13.5 % of a 1 Mbit/s bus) [s].", range=(0.0005, 0.1))
    drive_status_timeout_periods: int = setting(
        10, help="DRIVE_STATUS_TIMEOUT when no EHA_DRIVE_STATUS arrives for this many "
                 "drive_status_period_s while controlling.", range=(2, 1000),
        note="x drive_status_period_s <= 1 s: a drive silent for longer is no longer watched")
    bulk_modulus_tolerance: float = setting(
        0.5, help="The oil's bulk modulus is known to +- this fraction (the design's robustness "
                  "range).", range=(0.0, 0.9))
    witness_span_periods: int = setting(
        4, help="The witness decides over the last this many status periods of a frozen "
                "reading, in one oil.", range=(1, 64))

    def __post_init__(self) -> None:
        if self.encoder_timeout_periods < 1:
            raise ConfigError("safety.encoder_timeout_periods", "must be >= 1")
        if self.max_stall_periods < 1:
            raise ConfigError("safety.max_stall_periods", "must be >= 1")
        if self.bad_frame_limit < 1:
            raise ConfigError("safety.bad_frame_limit", "must be >= 1")
        require_positive("safety.bad_frame_window_s", self.bad_frame_window_s)
        if not 1 <= self.max_counter_delta <= 14:
            raise ConfigError("safety.max_counter_delta", "must lie in 1..14")
        lo, hi = self.soft_limits_m
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ConfigError("safety.soft_limits_m", f"limits out of order or not finite: "
                                                      f"[{lo}, {hi}]")
        if not 0 <= self.brake_zone_m:
            raise ConfigError("safety.brake_zone_m", "must be >= 0")
        if 2 * self.brake_zone_m >= hi - lo:
            raise ConfigError("safety.brake_zone_m", "the two brake zones overlap")
        require_positive("safety.tracking_error_m", self.tracking_error_m)
        require_positive("safety.tracking_error_time_s", self.tracking_error_time_s)
        require_positive("safety.max_speed_m_s", self.max_speed_m_s)
        if self.bus_error_cycles < 1:
            raise ConfigError("safety.bus_error_cycles", "must be >= 1")
        require_positive("safety.rearm_delay_s", self.rearm_delay_s)
        _require_range("safety.innovation_k_sigma", self.innovation_k_sigma, 3.0, 20.0)
        _require_range("safety.encoder_noise_m", self.encoder_noise_m, 0.0, 1e-4)
        _require_range("safety.delay_uncertainty_periods", self.delay_uncertainty_periods,
                       0.0, 20.0)
        if not 2 <= self.innovation_hits <= self.innovation_window <= 64:
            raise ConfigError("safety.innovation_hits", f"need 2 <= innovation_hits <= "
                                                        f"innovation_window <= 64 (one outlier "
                                                        f"must not trip), got "
                                                        f"{self.innovation_hits} of "
                                                        f"{self.innovation_window}")
        _require_range("safety.estimate_bound_factor", self.estimate_bound_factor, 1.0, 20.0)
        _require_range("safety.estimate_bound_time_s", self.estimate_bound_time_s, 0.001, 1.0)
        _require_range("safety.drive_status_period_s", self.drive_status_period_s, 0.0005, 0.1)
        if not (isinstance(self.drive_status_timeout_periods, int)
                and 2 <= self.drive_status_timeout_periods <= 1000):
            raise ConfigError("safety.drive_status_timeout_periods",
                              f"must be an integer in 2..1000, got "
                              f"{self.drive_status_timeout_periods!r}")
        if self.drive_status_timeout_periods * self.drive_status_period_s > 1.0:
            raise ConfigError("safety.drive_status_timeout_periods",
                              f"{self.drive_status_timeout_periods} x "
                              f"{self.drive_status_period_s:g} s: a drive silent for over a "
                              f"second is no longer watched")
        _require_range("safety.bulk_modulus_tolerance", self.bulk_modulus_tolerance, 0.0, 0.9)
        if not (isinstance(self.witness_span_periods, int)
                and 1 <= self.witness_span_periods <= 64):
            raise ConfigError("safety.witness_span_periods",
                              f"must be an integer in 1..64, got {self.witness_span_periods!r}")


def oil_release_speed(safety: SafetyConfig, plant: PlantConfig) -> float:
    """The speed [m/s] the oil can add to the pump's: the rod-side chamber, at its largest
    within the soft limits and in the softest oil the design tolerates, an undamped spring on
    the piston, letting go of its whole range, from the relief pressure to none. (Beta
    x0.5 and +1000 N drove the piston at 0.52 m/s after the 20 mm step, chamber B letting go
    of 17 MPa as the pump slowed: 0.52 mm in one period against the 0.55 mm of the pump's
    0.5 m/s alone.)"""
    stroke = max(abs(x) for x in safety.soft_limits_m)
    volume = plant.VB0 + plant.SB * stroke
    beta = (1.0 - safety.bulk_modulus_tolerance) * plant.beta
    return plant.P_relief * math.sqrt(volume / (beta * plant.m))


def _require_range(name: str, value: float, lo: float, hi: float) -> None:
    if not (isinstance(value, int | float) and lo <= value <= hi):
        raise ConfigError(name, f"must lie in [{lo:g}, {hi:g}], got {value!r}")
