"""Fault injection in the simulated drive: what a real drive, encoder or bus can do wrong.

A fault is written ``KIND@TIME[,KEY=VALUE...]`` (``--inject``, repeatable; ``[drive] inject``
in a config file), TIME in seconds of the drive's clock since the run started:

==================  ===========================================================================
``drop@T,p=P``      each encoder frame is lost with probability P (from T on, ``for=S`` ends it)
``drop@T,n=N``      the next N encoder frames are lost (a burst)
``delay@T,ms=D``    encoder frames leave D ms late, plus uniform jitter ``jitter=J`` ms, in order
``crc@T,n=N``       N encoder frames with a corrupted CRC byte
``counter-freeze@T,n=N``  N encoder frames repeat the alive counter of the last good one
``counter-skip@T,by=K,n=N``  N encoder frames whose alive counter advances by K per frame
``stuck@T[,for=S]`` the encoder keeps reporting the position it had at T
``jump@T,mm=X``     the encoder reading jumps by X mm at T and stays offset
``dlc@T,len=L,n=N`` N encoder frames cut (or padded) to L bytes
``silence@T,for=S`` the drive sends nothing at all for S seconds (the default: to the end)
``drive-fault@T``   the drive trips itself (DriveFault INJECTED): motor stopped, FAULT reported
``load@T,newtons=F``  the load force steps to F newtons
``block@T[,for=S]`` the piston jams where it is at T (a mechanical blockage: the encoder is right)
==================  ===========================================================================

Examples: ``--inject drop@1,p=0.01`` (1 % random loss), ``--inject silence@2,for=0.05``,
``--inject crc@2,n=8 --inject load@4,newtons=800``. Randomness comes from a PCG64 stream
seeded by ``seed``: in lock-step a run with faults is repeatable frame for frame.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import numpy as np

from eha_hil.config import ConfigError

KINDS = {
    "drop": {"p", "n", "for"},
    "delay": {"ms", "jitter", "for"},
    "crc": {"n"},
    "counter-freeze": {"n"},
    "counter-skip": {"by", "n"},
    "stuck": {"for"},
    "jump": {"mm"},
    "dlc": {"len", "n"},
    "silence": {"for"},
    "drive-fault": set(),
    "emcy": {"code"},
    "sto": {"for"},
    "load": {"newtons"},
    "block": {"for"},
}


@dataclass(frozen=True)
class FaultSpec:
    kind: str
    t: float
    params: dict = field(default_factory=dict)
    text: str = ""          # as written on the command line

    @property
    def until(self) -> float:
        return self.t + self.params.get("for", math.inf)

    def active(self, t: float) -> bool:
        return self.t <= t < self.until


# what corrupts a frame's end-to-end protection: nothing to corrupt without it
E2E_KINDS = ("crc", "counter-freeze", "counter-skip")


def inapplicable(faults, protocol) -> str | None:
    """Why one of ``faults`` cannot be played with the drive profile's frames, else None."""
    if not protocol.has_e2e:
        for f in faults:
            if f.kind in E2E_KINDS:
                return (f"{f.text or f.kind}: this drive profile's frames carry no CRC or "
                        "alive counter to corrupt (no E2E)")
    return None


def parse_fault(spec: str) -> FaultSpec:
    """``KIND@TIME[,KEY=VALUE...]``; a bad spec raises ConfigError naming what is wrong."""
    field_name = f"--inject {spec!r}"
    head, _, rest = spec.partition(",")
    kind, at, when = head.partition("@")
    kind = kind.strip()
    if kind not in KINDS:
        raise ConfigError(field_name, f"unknown fault {kind!r}; known: {', '.join(KINDS)}")
    if not at:
        raise ConfigError(field_name, "needs a time: KIND@SECONDS, e.g. drop@2.0,p=0.01")
    try:
        t = float(when)
    except ValueError:
        raise ConfigError(field_name, f"time {when!r} is not a number") from None
    if not (t >= 0 and math.isfinite(t)):
        raise ConfigError(field_name, f"time must be >= 0, got {t}")
    params: dict[str, float] = {}
    for item in filter(None, (x.strip() for x in rest.split(","))):
        key, eq, value = item.partition("=")
        if not eq or key not in KINDS[kind]:
            allowed = ", ".join(sorted(KINDS[kind])) or "none"
            raise ConfigError(field_name, f"{item!r} is not a parameter of {kind} "
                                          f"(parameters: {allowed})")
        try:       # (an EMCY error code is written in hex: code=0x7500)
            params[key] = float(int(value, 0) if key == "code" else float(value))
        except ValueError:
            raise ConfigError(field_name, f"{key}={value!r} is not a number") from None
        if key == "code" and not 0 < params[key] <= 0xFFFF:
            raise ConfigError(field_name, f"code must be an EMCY error code, 0x0001..0xFFFF, "
                                          f"got {value}")
        if params[key] < 0 and key not in ("mm", "newtons"):
            raise ConfigError(field_name, f"{key} must be >= 0")
    if kind == "drop" and ("p" in params) == ("n" in params):
        raise ConfigError(field_name, "drop takes either p=PROBABILITY or n=FRAMES")
    if kind == "drop" and not params.get("p", 0.0) <= 1.0:
        raise ConfigError(field_name, "p is a probability in [0, 1]")
    if kind == "dlc" and not 0 <= params.get("len", 7) <= 7:
        raise ConfigError(field_name, "len must lie in 0..7 (8 is the right length)")
    if kind in ("crc", "counter-freeze", "counter-skip", "dlc"):
        params.setdefault("n", 1.0)
    if kind == "counter-skip":
        params.setdefault("by", 8.0)
    if kind == "delay":
        params.setdefault("ms", 0.0)
        params.setdefault("jitter", 0.0)
    if kind == "dlc":
        params.setdefault("len", 7.0)
    if kind in ("jump", "load") and not params:
        raise ConfigError(field_name, f"{kind} needs its size ({', '.join(KINDS[kind])})")
    return FaultSpec(kind, t, params, spec)


class FaultInjector:
    """Applies a list of faults to the drive's encoder frames and plant (sim_target.node)."""

    def __init__(self, faults: list[FaultSpec], seed: int = 0):
        self.faults = sorted(faults, key=lambda f: f.t)
        self._rng = np.random.Generator(np.random.PCG64(seed + 7919))
        self._left = {id(f): int(f.params.get("n", 0)) for f in self.faults}
        self._stuck_at: dict[int, float] = {}
        self._last_counter: int | None = None
        self._last_send_at = -math.inf
        self.injected: dict[str, int] = {}

    def _count(self, kind: str) -> None:
        self.injected[kind] = self.injected.get(kind, 0) + 1

    # -- plant side ----------------------------------------------------------------------------
    def load(self, t: float, nominal: float) -> float:
        value = nominal
        for f in self.faults:
            if f.kind == "load" and t >= f.t:
                value = f.params["newtons"]
        return value

    def blocked(self, t: float, xp: float) -> float | None:
        """Where a jam holds the piston at ``t`` (``xp``: where it is now), or None."""
        for f in self.faults:
            if f.kind == "block" and f.active(t):
                return self._stuck_at.setdefault(id(f), xp)
        return None

    def drive_fault(self, t: float) -> bool:
        return any(f.kind in ("drive-fault", "emcy") and t >= f.t for f in self.faults)

    def emcy_code(self, t: float) -> int | None:
        """The error code of the first ``emcy`` fault due by ``t`` (a CANopen drive's EMCY;
        the EHA drive reports it as its injected fault), else None."""
        return next((int(f.params.get("code", 0x1000)) for f in self.faults
                     if f.kind == "emcy" and t >= f.t), None)

    def torque_off(self, t: float) -> bool:
        """The drive's safe torque off input is open: the motor gets no torque whatever it is
        commanded, and a CiA 402 drive refuses Enable Operation."""
        return any(f.kind == "sto" and f.active(t) for f in self.faults)

    def silent(self, t: float) -> bool:
        return any(f.kind == "silence" and f.active(t) for f in self.faults)

    def reading(self, t: float, measured: float) -> float:
        """The encoder value reported: stuck or offset as the faults say."""
        for f in self.faults:
            if f.kind == "stuck" and f.active(t):
                return self._stuck_at.setdefault(id(f), measured)
        offset = sum(f.params["mm"] * 1e-3 for f in self.faults if f.kind == "jump" and t >= f.t)
        return measured + offset

    # -- frame side ----------------------------------------------------------------------------
    def times(self) -> list[float]:
        """Instants at which a fault starts or ends (the drive integrates up to each)."""
        out = [f.t for f in self.faults]
        out += [f.until for f in self.faults if math.isfinite(f.until)]
        return sorted(out)

    def encoder_frame(self, msg: can.Message, t: float, crc: Callable[[bytes, int], int]
                      ) -> tuple[can.Message, float] | None:
        """The encoder frame as it leaves (maybe altered) and when; None if it is lost.
        Frames leave in the order they were sampled (FIFO), however each one is delayed.

        ``crc(payload, counter)`` protects a payload whose counter the fault changed: a sender
        stuck on its counter still sends correctly protected frames.
        """
        send_at = t
        for f in self.faults:
            if t < f.t:
                continue
            k = f.kind
            if k == "drop":
                if "p" in f.params and f.active(t) and self._rng.random() < f.params["p"]:
                    self._count(k)
                    return None
                if "n" in f.params and self._take(f):
                    self._count(k)
                    return None
            elif k == "delay" and f.active(t):
                jitter = f.params["jitter"] * self._rng.random()
                send_at = t + (f.params["ms"] + jitter) * 1e-3
                self._count(k)
            elif k == "crc" and self._take(f):
                msg = _with_data(msg, bytes([msg.data[0] ^ 0xA5]) + bytes(msg.data[1:]))
                self._count(k)
            elif k == "counter-freeze" and self._last_counter is not None and self._take(f):
                msg = _with_counter(msg, self._last_counter, crc)
                self._count(k)
            elif k == "counter-skip" and self._last_counter is not None and self._take(f):
                msg = _with_counter(msg, self._last_counter + int(f.params["by"]), crc)
                self._count(k)
            elif k == "dlc" and self._take(f):
                n = int(f.params["len"])
                data = bytes(msg.data[:n]) + bytes(max(0, n - len(msg.data)))
                msg = can.Message(arbitration_id=msg.arbitration_id, data=data,
                                  is_extended_id=False, timestamp=msg.timestamp)
                self._count(k)
        if len(msg.data) >= 2 and not any(f.kind == "counter-freeze" and f.t <= t
                                          and self._left[id(f)] > 0 for f in self.faults):
            self._last_counter = msg.data[1] & 0x0F
        # A CAN controller sends the frames of one identifier in the order they were queued: a
        # frame held back (jitter, or the end of a delay) holds back the ones behind it too.
        send_at = max(send_at, self._last_send_at)
        self._last_send_at = send_at
        return msg, send_at

    def _take(self, f: FaultSpec) -> bool:
        if self._left[id(f)] <= 0:
            return False
        self._left[id(f)] -= 1
        return True


def _with_data(msg: can.Message, data: bytes) -> can.Message:
    return can.Message(arbitration_id=msg.arbitration_id, data=data, is_extended_id=False,
                       timestamp=msg.timestamp)


def _with_counter(msg: can.Message, counter: int, crc: Callable[[bytes, int], int]
                  ) -> can.Message:
    """The same payload under another alive counter, correctly protected for it."""
    data = bytearray(msg.data)
    data[1] = (data[1] & 0xF0) | (counter & 0x0F)
    data[0] = crc(data, counter)
    return _with_data(msg, bytes(data))


# A motor commanded to zero and slower than this is at standstill: its pump then delivers less
# than 1 mm/s of piston speed (Dp/SA = 1.06 mm per radian).
STANDSTILL_RAD_S = 1.0


def injection_report(faults: list[FaultSpec], events: list[tuple[str, float]],
                     record: dict[str, np.ndarray], t_origin: float) -> list[dict]:
    """Per injection: the first fault latched at or after it, how soon, and how far the piston
    really went.

    ``events`` are (code, run-relative time) of the latched faults; ``record`` is the drive's
    true state at each sample (:meth:`sim_target.node.DriveRecord.arrays`), on the drive clock
    whose run starts at ``t_origin``. ``true_travel_m`` is the largest |xp - xp(t)| from the
    injection until the simulated motor is at standstill after the fault (or the end of the
    run). What the piston did after that is its own: ``travel_to_end_m`` the largest |xp -
    xp(t)| to the end of the run, ``creep_m_s`` its mean speed from the motor's standstill to
    the end (a stopped pump does not hold a loaded piston: leakage lets it sink).
    """
    t_rec = record["t"] - t_origin
    out = []
    for f in faults:
        after = [(code, t) for code, t in events if t >= f.t - 1e-9]
        code, t_fault = after[0] if after else (None, None)
        travel = to_end = creep = None
        start = int(np.searchsorted(t_rec, f.t - 1e-9))
        if start < t_rec.size:
            end = t_rec.size
            if t_fault is not None:
                still = np.flatnonzero((t_rec > t_fault) & (record["command"] == 0.0)
                                       & (np.abs(record["wm"]) < STANDSTILL_RAD_S))
                if still.size:
                    end = int(still[0]) + 1
            xp = record["xp"][start:]
            travel = float(np.max(np.abs(xp[:end - start] - xp[0])))
            to_end = float(np.max(np.abs(xp - xp[0])))
            if end < t_rec.size:
                creep = float(abs(record["xp"][-1] - record["xp"][end - 1])
                              / (t_rec[-1] - t_rec[end - 1]))
        out.append({"spec": f.text or f"{f.kind}@{f.t:g}", "kind": f.kind, "t": f.t,
                    "detected_code": code,
                    "detected_after_s": None if t_fault is None else t_fault - f.t,
                    "true_travel_m": travel, "travel_to_end_m": to_end, "creep_m_s": creep})
    return out
