"""A CAN bus between two processes of one host: frames as datagrams on an AF_UNIX socket pair.

The real-time demo runs its simulated drive in a process of its own (so that the drive never
waits for the gateway's interpreter lock), and needs a transport between the two whose latency
is far below the 1 ms period. python-can has none here: its ``virtual`` bus is one process
only, ``udp_multicast`` is ruled out by this project, ``socketcand`` needs SocketCAN behind it
(the kernel here has no AF_CAN), and python-can-remote (a websocket server with two threads per
client) took 0.2 ms one way at the median and 0.5-1.9 ms at the p99
(``python tools/dev/bench_remote.py``, which measures this bus beside it).

A ``SOCK_SEQPACKET`` socket pair keeps frame boundaries and order, never drops silently (a full
buffer refuses the send: counted by :class:`~eha_hil.bus.io.BusIO` like a full transmit queue),
and wakes a reader blocked in ``poll`` directly from the kernel. A frame is 22 bytes: the
timestamp (stamped when sent, as python-can's virtual bus does), identifier, flags, DLC and the
8 data bytes. Classic CAN only.
"""

from __future__ import annotations

import select
import socket
import struct
import time

import can

from eha_hil.protocol.codec import Frame

_WIRE = struct.Struct("<dIBB8s")     # timestamp, arbitration id, flags, dlc, data
_EXTENDED, _REMOTE, _ERROR = 1, 2, 4


def socket_pair() -> tuple[socket.socket, socket.socket]:
    """Two connected ends, one for each process."""
    return socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)


def pack(msg: can.Message, timestamp: float) -> bytes:
    if msg.is_fd or msg.dlc > 8:
        raise can.CanOperationError("the socket-pair bus carries classic CAN frames only")
    flags = ((_EXTENDED if msg.is_extended_id else 0) | (_REMOTE if msg.is_remote_frame else 0)
             | (_ERROR if msg.is_error_frame else 0))
    return _WIRE.pack(timestamp, msg.arbitration_id, flags, msg.dlc, bytes(msg.data))


def unpack(raw: bytes, channel: str | None) -> can.Message:
    timestamp, arbitration_id, flags, dlc, data = _WIRE.unpack(raw)
    if not flags:          # the protocol's frames: an 11-bit data frame, its copy cheap
        msg = Frame.standard(arbitration_id, data[:dlc], timestamp)
        msg.channel = channel
        return msg
    return can.Message(timestamp=timestamp, arbitration_id=arbitration_id,
                       is_extended_id=bool(flags & _EXTENDED),
                       is_remote_frame=bool(flags & _REMOTE), is_error_frame=bool(flags & _ERROR),
                       dlc=dlc, data=data[:dlc] if not flags & _REMOTE else None,
                       channel=channel, is_rx=True)


class SocketPairBus(can.BusABC):
    """One end of a :func:`socket_pair` as a python-can bus (``sock``: that end, or its file
    descriptor in the process it was passed to). ``mirror``: a bus that gets a copy of every
    frame sent and received here, with its timestamp (a frame log listening on it sees the
    traffic of both ends)."""

    def __init__(self, sock: socket.socket | int, channel: str = "socketpair",
                 mirror: can.BusABC | None = None, **kwargs):
        if isinstance(sock, int):
            sock = socket.socket(fileno=sock)
        if sock.family != socket.AF_UNIX or sock.type != socket.SOCK_SEQPACKET:
            raise can.CanInitializationError("SocketPairBus needs an AF_UNIX SOCK_SEQPACKET "
                                             "socket")
        self._sock = sock
        sock.setblocking(False)
        self.channel_info = f"AF_UNIX socket pair, fd {sock.fileno()}"
        self._channel = channel
        self._mirror = mirror
        super().__init__(channel=channel, **kwargs)

    def fileno(self) -> int:
        return self._sock.fileno()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        timestamp = time.time()
        raw = pack(msg, timestamp)
        try:
            self._sock.send(raw)
        except BlockingIOError as err:
            raise can.CanOperationError("socket-pair bus: the peer's receive buffer is full "
                                        "(it does not read)") from err
        except OSError as err:
            raise can.CanOperationError(f"socket-pair bus: {err}") from err
        if self._mirror is not None:
            self._mirror.send(unpack(raw, self._channel))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            raw = self._sock.recv(64)
        except BlockingIOError:
            if timeout == 0.0:
                return None, False
            ready, _, _ = select.select([self._sock], [], [], timeout)
            if not ready:
                return None, False
            try:
                raw = self._sock.recv(64)
            except BlockingIOError:
                return None, False
        except OSError as err:
            raise can.CanOperationError(f"socket-pair bus: {err}") from err
        if not raw:        # the peer closed its end
            raise can.CanOperationError("socket-pair bus: the peer closed its end")
        msg = unpack(raw, self._channel)
        if self._mirror is not None:
            self._mirror.send(msg)
        return msg, False

    def drain_nowait(self, limit: int) -> list[can.Message]:
        """Every frame waiting, at most ``limit``, without a timed wait (BusIO's drain)."""
        out: list[can.Message] = []
        recv, channel = self._sock.recv, self._channel
        try:
            while len(out) < limit:
                raw = recv(64)
                if not raw:
                    if out:   # what the peer sent before it closed: the next call raises
                        break
                    raise can.CanOperationError("socket-pair bus: the peer closed its end")
                out.append(unpack(raw, channel))
        except BlockingIOError:
            pass
        except OSError as err:
            raise can.CanOperationError(f"socket-pair bus: {err}") from err
        if self._mirror is not None:
            for msg in out:
                self._mirror.send(msg)
        return out

    def shutdown(self) -> None:
        super().shutdown()
        self._sock.close()
