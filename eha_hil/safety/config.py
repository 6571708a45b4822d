"""The safety settings of the gateway (``[safety]``): every threshold of the supervisor, refused
by name when out of range, and the bounds derived from them and the plant."""


from __future__ import annotations

import math
from dataclasses import dataclass

from eha_hil.config import ConfigError, require_positive
from eha_hil.model import PlantConfig

# A rejection of a consumed message counts towards the fault of its class. An implausible


@dataclass(frozen=True)
class SafetyConfig:
    encoder_timeout_periods: int = 3     # ENCODER_TIMEOUT after this many periods without sample
    # ... and after the loop itself misses this many deadlines in a row (its host stalled);
    # shorter stalls only count as overruns. Below the drive's 50 ms command watchdog.
    max_stall_periods: int = 20
    bad_frame_limit: int = 5             # rejections of one class within the window trip it
    bad_frame_window_s: float = 0.1
    # Alive-counter advance accepted (frames lost in between) for EHA_DRIVE_STATUS and
    # EHA_RESET_REQ; the encoder's counter is checked against its sample sequence instead.
    max_counter_delta: int = 4
    soft_limits_m: tuple[float, float] = (-0.095, 0.095)
    brake_zone_m: float = 0.005          # commands towards a soft limit taper to 0 over this
    # TRACKING_ERROR: |position - reference| beyond tracking_error_m, or the command cut by
    # its limits, continuously for tracking_error_time_s. A 20 mm step leaves the band and
    # rides the speed limit for about 40 ms; a stuck encoder does both for good.
    tracking_error_m: float = 0.005
    tracking_error_time_s: float = 0.2
    # The piston's speed under the pump alone (Dp*w_max/SB = 0.466 m/s at 300 rad/s); the
    # plausibility reach adds what the oil can release on top of it (oil_release_speed): a
    # sample implying a faster piston is implausible.
    max_speed_m_s: float = 0.5
    bus_error_cycles: int = 10           # consecutive failed sends (or receives) before BUS_ERROR
    auto_rearm: bool = False
    rearm_delay_s: float = 1.0
    # The model check (eha_hil.safety.feedback_model): the innovation bound is derived from the design's
    # numbers; these are its inputs and the decision's window.
    model_check: bool = True
    innovation_k_sigma: float = 5.0      # standard deviations of the innovation in the bound
    encoder_noise_m: float = 2e-6        # the encoder noise the gains are designed for
    delay_uncertainty_periods: float = 0.5   # error of the transport-delay model, in periods
    innovation_window: int = 8           # samples in the window ...
    innovation_hits: int = 3             # ... of which this many out of the bound trip
    # MODEL_MISMATCH: |d_hat| beyond g0*w_max (the chain's lumped d at a steady speed is
    # -g0*u) plus this many times the design bound DAMPING_D_AT_CAP ...
    estimate_bound_factor: float = 3.0
    estimate_bound_time_s: float = 0.05  # ... for this long
    # The pressure witness (eha_hil.safety.pressure_witness): EHA_DRIVE_STATUS is expected every
    # drive_status_period_s (the drive's status PDO period); none for drive_status_timeout_periods
    # of them while controlling is DRIVE_STATUS_TIMEOUT. The bulk modulus is known to
    # +-bulk_modulus_tolerance (the design's robustness range). The witness decides over the
    # last witness_span_periods status periods of a frozen reading, in one oil.
    pressure_witness: bool = True
    drive_status_period_s: float = 0.001
    drive_status_timeout_periods: int = 10
    bulk_modulus_tolerance: float = 0.5
    witness_span_periods: int = 4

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
