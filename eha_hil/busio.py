"""Opening the bus from configuration, and the loop's non-blocking receive and send.

``open_bus`` accepts any python-can interface by name (``socketcan`` on ``can0``/``vcan0``,
``virtual``, ``remote`` for python-can-remote, ``pcan``, ``kvaser``, ...), with bitrate and receive
filters for the identifiers the node consumes. On SocketCAN the filters are installed in the
kernel, so foreign frames never reach the process; elsewhere python-can filters in software.

``BusIO`` never blocks the loop and never lets a bus error escape. A failed send is counted
and dropped: nothing stale is queued for replay. The retry is the next cycle's fresh command,
one attempt per period, never a burst; while sends fail, frames that are not essential (the
heartbeat) back off and are not tried at all. The caller reads ``consecutive_failures`` to
decide when the bus has failed (BUS_ERROR).
"""

from __future__ import annotations

import errno
import queue
from dataclasses import dataclass, field
from typing import Any

import can
from can.interfaces.virtual import VirtualBus

from eha_hil.config import ConfigError, require_positive

SEND_ERRORS = (can.CanError, OSError, BrokenPipeError, ValueError)


def wire_time_s(dlc: int, bitrate: float, extended: bool = False) -> float:
    """Worst-case wire time of a classic CAN data frame, bit stuffing included.

    A standard frame carries 44 + 8*dlc bits of which 34 + 8*dlc are stuffable (one stuff bit
    per four), plus 3 bits of interframe space: 111 to 135 bits for 8 data bytes.
    """
    base, stuffable = (64, 54) if extended else (44, 34)
    bits = base + 8 * dlc + (stuffable + 8 * dlc - 1) // 4 + 3
    return bits / bitrate


@dataclass(frozen=True)
class BusConfig:
    interface: str = "virtual"
    channel: str = "eha0"
    bitrate: int = 1_000_000
    kernel_filters: bool | None = None   # default: on for socketcan, off elsewhere
    options: dict[str, Any] = field(default_factory=dict)   # passed to can.Bus as is

    def __post_init__(self) -> None:
        if not self.interface:
            raise ConfigError("bus.interface", "must name a python-can interface")
        if self.interface not in can.interfaces.VALID_INTERFACES:
            raise ConfigError("bus.interface", f"unknown interface {self.interface!r}; python-can "
                                               f"knows {', '.join(sorted(can.interfaces.VALID_INTERFACES))}")
        require_positive("bus.bitrate", self.bitrate)

    @property
    def filters_in_use(self) -> bool:
        return self.interface == "socketcan" if self.kernel_filters is None else self.kernel_filters


def open_bus(cfg: BusConfig, receive_ids: list[int], **extra: Any) -> can.BusABC:
    kwargs: dict[str, Any] = {"interface": cfg.interface, "channel": cfg.channel, **cfg.options,
                              **extra}
    if cfg.interface not in ("virtual", "remote"):
        kwargs.setdefault("bitrate", cfg.bitrate)
    if cfg.filters_in_use:
        kwargs["can_filters"] = [{"can_id": i, "can_mask": 0x7FF, "extended": False}
                                 for i in receive_ids]
    try:
        return can.Bus(**kwargs)
    except (can.CanError, OSError, ImportError, ValueError, TypeError) as err:
        raise ConfigError("bus", f"cannot open {cfg.interface} channel {cfg.channel!r}: "
                                 f"{err}") from err


def _virtual_queue(bus: can.BusABC) -> queue.Queue | None:
    """The receive queue of a python-can virtual bus (each receiver's frames wait in a
    ``queue.Queue`` that senders put copies into), else None."""
    q = getattr(bus, "queue", None) if isinstance(bus, VirtualBus) else None
    return q if isinstance(q, queue.Queue) else None


class BusIO:
    def __init__(self, bus: can.BusABC, max_drain: int = 256):
        self.bus = bus
        self.max_drain = max_drain
        # On the virtual bus, recv(0) is a timed wait on the queue that raises queue.Empty to
        # say "nothing": 1.2 us for the empty read that ends every drain, 2 us a frame. Its
        # queue is read directly instead (qsize, get_nowait: what recv does without the
        # timeout), while the bus is open and filters nothing; otherwise recv as on any bus.
        self._virtual_queue = _virtual_queue(bus)
        self.sent = 0
        self.send_failures = 0
        self.consecutive_failures = 0
        self.receive_failures = 0
        self.consecutive_receive_failures = 0
        self.last_error: str | None = None
        self.backed_off = 0             # non-essential frames not tried while sends failed

    def drain(self) -> list[can.Message]:
        """Everything received since the last call (at most ``max_drain`` frames)."""
        q = self._virtual_queue
        if q is not None and not self.bus._is_shutdown and self.bus.filters is None:
            out = []
            while len(out) < self.max_drain and q.qsize():
                try:
                    out.append(q.get_nowait())
                except queue.Empty:       # another reader took it (never in this project)
                    break
            self.consecutive_receive_failures = 0
            return out
        out = []
        try:
            for _ in range(self.max_drain):
                msg = self.bus.recv(0.0)
                if msg is None:
                    break
                out.append(msg)
        except SEND_ERRORS as err:
            self.receive_failures += 1
            self.consecutive_receive_failures += 1
            self.last_error = f"receive: {err}"
        else:
            self.consecutive_receive_failures = 0
        return out

    def send(self, msg: can.Message, essential: bool = True) -> bool:
        """Try once, never block; a non-essential frame is not tried while sends fail."""
        if not essential and self.consecutive_failures:
            self.backed_off += 1
            return False
        try:
            self.bus.send(msg, timeout=0.0)
        except SEND_ERRORS as err:
            self.send_failures += 1
            if essential:
                self.consecutive_failures += 1
            code = getattr(err, "error_code", None)
            self.last_error = (f"send: {err}" + (" (ENOBUFS: transmit queue full)"
                                                 if code == errno.ENOBUFS else ""))
            return False
        self.sent += 1
        if essential:
            self.consecutive_failures = 0
        return True
