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
import time
from dataclasses import dataclass
from typing import Any

import can
from can.interfaces.virtual import VirtualBus

from eha_hil.config import ConfigError, above, require_positive, setting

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
    interface: str = setting(
        "virtual", help="The python-can interface: socketcan, virtual, remote (python-can-remote), "
                        "pcan, kvaser, ...",
        note="a python-can interface (can.interfaces.VALID_INTERFACES)")
    channel: str = setting(
        "eha0", help="The channel of that interface: can0 for a SocketCAN adapter, vcan0 for the "
                     "simulated drive (tools/vcan-setup.sh), any name on the virtual bus.")
    bitrate: int = setting(
        1_000_000, help="The bus bitrate [bit/s]; not passed to the virtual and remote "
                        "interfaces.", range=above(0))
    kernel_filters: bool | None = setting(
        None, help="Receive filters for the identifiers the node consumes, installed in the "
                   "kernel on SocketCAN (foreign frames never reach the process); elsewhere "
                   "python-can filters in software.",
        default_doc="true on socketcan, false elsewhere", example=True)
    options: dict[str, Any] = setting(  # noqa: RUF009 (a dataclasses.field, default_factory)
        factory=dict, help="Passed to can.Bus as is, e.g. receive_own_messages = false.")

    def __post_init__(self) -> None:
        if not self.interface:
            raise ConfigError("bus.interface", "must name a python-can interface")
        if self.interface not in can.interfaces.VALID_INTERFACES:
            raise ConfigError("bus.interface",
                              f"unknown interface {self.interface!r}; python-can "
                              f"knows {', '.join(sorted(can.interfaces.VALID_INTERFACES))}")
        require_positive("bus.bitrate", self.bitrate)

    @property
    def filters_in_use(self) -> bool:
        return self.interface == "socketcan" if self.kernel_filters is None else self.kernel_filters


def open_bus(cfg: BusConfig, receive_ids: list[int | tuple[int, bool]], **extra: Any
             ) -> can.BusABC:
    """The configured bus; with kernel filters, for the identifiers in ``receive_ids`` (each
    an 11-bit identifier, or (identifier, extended))."""
    kwargs: dict[str, Any] = {"interface": cfg.interface, "channel": cfg.channel, **cfg.options,
                              **extra}
    if cfg.interface not in ("virtual", "remote"):
        kwargs.setdefault("bitrate", cfg.bitrate)
    if cfg.filters_in_use:
        pairs = [i if isinstance(i, tuple) else (i, False) for i in receive_ids]
        kwargs["can_filters"] = [{"can_id": i, "can_mask": 0x1FFFFFFF if ext else 0x7FF,
                                  "extended": ext} for i, ext in pairs]
    try:
        return can.Bus(**kwargs)
    except (can.CanError, OSError, ImportError, ValueError, TypeError) as err:
        raise ConfigError("bus", f"cannot open {cfg.interface} channel {cfg.channel!r}: "
                                 f"{err}") from err


def _virtual_queue(bus: can.BusABC) -> queue.Queue | None:
    """The receive queue of a python-can virtual bus (each receiver's frames wait in an
    unbounded ``queue.Queue`` that senders put copies into), else None: a bounded queue, or a
    virtual bus whose internals are not what this module knows, goes through recv and send."""
    q = getattr(bus, "queue", None) if isinstance(bus, VirtualBus) else None
    if (type(q) is not queue.Queue or q.maxsize > 0 or type(bus).send is not VirtualBus.send
            or not isinstance(getattr(bus, "channel", None), list)):
        return None
    return q


def _hand_over(q: queue.Queue, msg: can.Message) -> None:
    """``q.put(msg)`` for an unbounded queue, without the parts that cannot apply: no wait
    for room, and the condition notified only when a reader waits on it (a thread in
    ``recv(timeout)``). 0.3 against 1.2 us for put and get_nowait together. (Written out in
    :meth:`BusIO._send_virtual`.)"""
    with q.mutex:
        q.queue.append(msg)
        q.unfinished_tasks += 1
        if q.not_empty._waiters:
            q.not_empty.notify()


class BusIO:
    def __init__(self, bus: can.BusABC, max_drain: int = 256):
        self.bus = bus
        self.max_drain = max_drain
        # On the virtual bus, recv(0) is a timed wait on the queue that raises queue.Empty to
        # say "nothing": 1.2 us for the empty read that ends every drain, 2 us a frame. Its
        # queue is read directly instead (under its lock, all at once: what get_nowait does
        # frame by frame), while the bus is open and filters nothing; else recv as on any bus.
        # Sending, python-can's virtual bus deep-copies the frame for each other receiver and
        # puts it into its queue (2.5 us of the 3.4 us that a frame costs from send to drain);
        # the same is done here without deepcopy's dispatch and put's locking rounds.
        self._virtual_queue = _virtual_queue(bus)
        # A bus that can hand over everything waiting at once (eha_hil.bus.local) does so.
        self._drain_nowait = getattr(bus, "drain_nowait", None)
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
        # (BusABC.filters' own slot: the property is a Python call a cycle)
        if q is not None and not self.bus._is_shutdown and self.bus._filters is None:
            self.consecutive_receive_failures = 0
            pending = q.queue
            if not pending:      # read without the lock: a deque's length is atomic
                return []
            with q.mutex:        # what get_nowait does, for all of them at once
                if len(pending) <= self.max_drain:
                    out = list(pending)
                    pending.clear()
                else:
                    out = [pending.popleft() for _ in range(self.max_drain)]
                q.unfinished_tasks -= len(out)
            return out
        out = []
        try:
            if self._drain_nowait is not None and self.bus.filters is None:
                out = self._drain_nowait(self.max_drain)
            else:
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

    def send(self, msg: can.Message, essential: bool = True, owned: bool = False) -> bool:
        """Try once, never block; a non-essential frame is not tried while sends fail.
        ``owned``: the caller hands the frame over and keeps no use of it (a frame made for
        this send), so on the virtual bus one receiver gets it itself, not a copy."""
        if not essential and self.consecutive_failures:
            self.backed_off += 1
            return False
        try:
            # (a send put on the bus object itself, a wrapper or a fault injected, is called)
            if self._virtual_queue is not None and "send" not in self.bus.__dict__:
                self._send_virtual(msg, owned)
            else:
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

    def _send_virtual(self, msg: can.Message, owned: bool = False) -> None:
        """``VirtualBus.send`` (python-can 4): a copy stamped with the send time (or the
        frame's own, ``preserve_timestamps``), the channel and is_rx, to every other queue of
        the channel (its own too with ``receive_own_messages``). The queues are unbounded: a
        put never fails."""
        bus = self.bus
        if not bus._open:           # _check_if_open's test without its call; its error
            bus._check_if_open()
        timestamp = msg.timestamp if bus.preserve_timestamps else time.time()
        own = self._virtual_queue
        channel_id = bus.channel_id
        queues, to_self = bus.channel, bus.receive_own_messages
        # an owned frame goes itself to the last receiver, after every copy is made of it
        last = None
        if owned and queues:
            last = queues[-1]
            if last is own and not to_self:
                last = queues[-2] if len(queues) > 1 else None
        for q in queues:
            if q is own and not to_self:
                continue
            # what deepcopy calls, without its dispatch
            dup = msg if q is last else msg.__deepcopy__(None)
            dup.timestamp = timestamp
            dup.channel = channel_id
            dup.is_rx = q is not own
            with q.mutex:                    # _hand_over(q, dup), written out
                q.queue.append(dup)
                q.unfinished_tasks += 1
                if q.not_empty._waiters:
                    q.not_empty.notify()
