"""The timing settings of the gateway's loop (``[timing]``): its rate, the delays the
observer models, how a sample's age is measured, and what real time to ask for."""

from __future__ import annotations

import math
from dataclasses import dataclass

from eha_hil.config import (
    ConfigError,
    Range,
    at_least,
    require_choice,
    require_non_negative,
    require_positive,
    setting,
)
from eha_hil.timing.clock import AUTO, check_spin_s
from eha_hil.timing.cpu_latency import MAX_US, NO_REQUEST, check_cpu_latency_us
from eha_hil.timing.realtime import REALTIME_MODES

AGE_SOURCES = ("stamp", "receive")
DRIVE_TIMINGS = ("free", "sync")


@dataclass(frozen=True)
class TimingConfig:
    rate_hz: float = setting(
        1000.0, help="The loop rate [Hz]: one command and one encoder sample a period.",
        range=Range(0, 10_000, lo_open=True),
        note="above 10 kHz is more than a CAN loop carries (4 kHz at 100 % bus load); and "
             "(safety.encoder_timeout_periods + 1) / rate_hz <= 30 ms, refused as that key")
    transport_delay_s: float = setting(
        0.0002, help="The observer's model: a command computed at a deadline acts this much "
                     "later (compute plus the command frame on the wire) [s].",
        range=at_least(0))
    age_source: str = setting(
        "stamp", help="How the age of an encoder sample is known: stamp = now minus the "
                      "SampleTime the drive wrote (drive and gateway share a clock: same host, "
                      "the simulated drive, or lock-step); receive = since the frame's bus "
                      "timestamp, plus its wire time and drive_latency_s (a drive with its own "
                      "clock).", choices=AGE_SOURCES)
    drive_latency_s: float = setting(
        0.0, help="With age_source = \"receive\": the drive's latency from sampling to "
                  "transmitting [s].", range=at_least(0))
    drive_timing: str = setting(
        "free", help="When the drive samples (sim_target.node): free = on its own clock, so a "
                     "sample is 0 to one period old; sync = when the command arrives (the "
                     "command frame is its SYNC), so it is one period less the delay old.",
        choices=DRIVE_TIMINGS)
    spin_s: float | str = setting(
        AUTO, help="Real time only: how long before each deadline the wait stops sleeping and "
                   "polls the clock (eha_hil.timing.clock) [s]. \"auto\": learned from how late "
                   "this host's sleeps end (their p99 over the last second, at most 0.3 of a "
                   "period), so that the loop wakes on time and spins only the rest; a number: "
                   "that many seconds, fixed; 0: sleep only.",
        range=Range(0, math.inf, hi_open=True, also=(AUTO,)), note="< 1 / rate_hz")
    realtime: str = setting(
        "off", help="Real time by request (eha_hil.timing.realtime): off; auto asks for "
                    "SCHED_FIFO at priority, the loop pinned to cpu and, with lock_memory, "
                    "mlockall, and logs what it got; required refuses to start unless all of "
                    "it is granted (what tools/install-service.sh sets).",
        choices=REALTIME_MODES)
    priority: int = setting(
        50, help="SCHED_FIFO priority of the loop's thread (at most the unit's LimitRTPRIO).",
        range=(1, 99))
    cpu: int | None = setting(
        None, help="Pin the loop's thread to this CPU.", range=(0, 1023),
        default_doc="any CPU", example=1)
    lock_memory: bool = setting(
        True, help="mlockall while real time is asked for: no page fault in the loop (the unit's "
                   "LimitMEMLOCK=infinity).")
    cpu_latency_us: int = setting(
        0, help="PM QoS CPU-latency request held while the loop runs "
                "(eha_hil.timing.cpu_latency, /dev/cpu_dma_latency) [us]: 0 keeps idle cores "
                "polling, so a sleeping loop wakes without an idle state's exit latency; the "
                "cost is every idle core busy (power, heat; host CPU on a VM). -1: no request. "
                "Part of realtime = \"required\" unless -1.",
        range=Range(0, MAX_US, also=(NO_REQUEST,)))

    def __post_init__(self) -> None:
        require_positive("timing.rate_hz", self.rate_hz)
        check_cpu_latency_us("timing.cpu_latency_us", self.cpu_latency_us)
        check_spin_s("timing.spin_s", self.spin_s, self.period, "a whole period")
        require_choice("timing.drive_timing", self.drive_timing, DRIVE_TIMINGS)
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
