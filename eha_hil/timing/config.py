"""The timing settings of the gateway's loop (``[timing]``): its rate, the delays the
observer models, how a sample's age is measured, and what real time to ask for."""

from __future__ import annotations

from dataclasses import dataclass

from eha_hil.config import (
    ConfigError,
    require_choice,
    require_non_negative,
    require_positive,
)
from eha_hil.timing.clock import AUTO, check_spin_s
from eha_hil.timing.cpu_latency import check_cpu_latency_us
from eha_hil.timing.realtime import REALTIME_MODES

AGE_SOURCES = ("stamp", "receive")


@dataclass(frozen=True)
class TimingConfig:
    rate_hz: float = 1000.0
    # The observer's model: a command computed at a deadline acts this much later (compute
    # plus the command frame on the wire).
    transport_delay_s: float = 0.0002
    # How the age of an encoder sample is known: "stamp" = now minus the SampleTime the drive
    # wrote (drive and gateway share a clock: same host, or lock-step); "receive" = since the
    # frame's bus timestamp, plus its wire time and the drive's sampling latency.
    age_source: str = "stamp"
    drive_latency_s: float = 0.0
    # When the drive samples (sim_target.node): "free" on its own clock, so a sample is 0 to one
    # period old; "sync" when the command arrives, so it is one period less the delay old.
    drive_timing: str = "free"
    # Real time only: how long before each deadline the wait stops sleeping and polls the
    # clock (eha_hil.timing.clock). "auto": learned from how late this host's sleeps end (their p99
    # over the last second, at most 0.3 of a period), so that the loop wakes on time and spins
    # only the rest; a number: that many seconds, fixed; 0: sleep only.
    spin_s: float | str = AUTO
    # Real time by request (eha_hil.timing.realtime): "off"; "auto" asks for SCHED_FIFO at
    # ``priority``, the loop pinned to ``cpu`` (None: any) and, with ``lock_memory``, mlockall,
    # and logs what it got; "required" refuses to start unless all of it is granted.
    realtime: str = "off"
    priority: int = 50
    cpu: int | None = None
    lock_memory: bool = True
    # PM QoS CPU-latency request held while the loop runs (eha_hil.timing.cpu_latency): 0 keeps idle
    # cores polling, so a sleeping loop wakes without an idle state's exit latency; the cost is
    # every idle core busy (power, heat; host CPU on a VM). -1: no request.
    cpu_latency_us: int = 0

    def __post_init__(self) -> None:
        require_positive("timing.rate_hz", self.rate_hz)
        check_cpu_latency_us("timing.cpu_latency_us", self.cpu_latency_us)
        check_spin_s("timing.spin_s", self.spin_s, self.period, "a whole period")
        require_choice("timing.drive_timing", self.drive_timing, ("free", "sync"))
        if self.rate_hz > 10_000:
            raise ConfigError("timing.rate_hz", f"{self.rate_hz:g} Hz is beyond what a CAN loop "
                                                f"carries (4 kHz at 100 % bus load)")
        require_non_negative("timing.transport_delay_s", self.transport_delay_s)
        require_choice("timing.age_source", self.age_source, AGE_SOURCES)
        require_non_negative("timing.drive_latency_s", self.drive_latency_s)
        require_choice("timing.realtime", self.realtime, REALTIME_MODES)
        if not 1 <= self.priority <= 99:
            raise ConfigError("timing.priority", f"SCHED_FIFO priorities are 1..99, got "
                                                 f"{self.priority!r}")
        if self.cpu is not None and not 0 <= self.cpu < 1024:
            raise ConfigError("timing.cpu", f"must be a CPU number >= 0, got {self.cpu!r}")

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz

    def sample_ages(self) -> tuple[float, ...]:
        """Ages of the encoder sample at a deadline that the stability check must cover."""
        if self.drive_timing == "sync":
            return (max(0.0, self.period - self.transport_delay_s),)
        return (0.0, self.period)
