"""systemd's readiness and watchdog protocol (``sd_notify(3)``), spoken directly.

The protocol is a documented, stable interface: one datagram of ``KEY=VALUE`` lines to the
AF_UNIX socket named by ``$NOTIFY_SOCKET`` (a leading ``@`` is the abstract namespace). It is a
few lines, so they are written here rather than taken from a package: ``systemd-python`` is a C
extension that needs libsystemd's headers and a compiler on the drive PC, and ``sdnotify``
(unmaintained since 2017) sends with a blocking call, which the control loop must never make.
Here the socket is non-blocking: a datagram systemd cannot take at once is dropped and counted,
never waited for.

Off (every call a no-op) when ``$NOTIFY_SOCKET`` is unset: the command line outside systemd.
The watchdog is on when ``$WATCHDOG_USEC`` is set and ``$WATCHDOG_PID``, if set, is this
process (``sd_watchdog_enabled(3)``).
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping


class Notifier:
    def __init__(self, address: str | None, watchdog_usec: int | None = None):
        self.address = address
        self.watchdog_s = watchdog_usec / 1e6 if watchdog_usec else None
        self.sent = 0
        self.dropped = 0
        self._sock: socket.socket | None = None
        if address:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            self._sock.setblocking(False)
            self._target = "\0" + address[1:] if address.startswith("@") else address

    @classmethod
    def from_environment(cls, env: Mapping[str, str] | None = None) -> Notifier:
        env = os.environ if env is None else env
        address = env.get("NOTIFY_SOCKET") or None
        usec = None
        try:
            usec = int(env.get("WATCHDOG_USEC", ""))
            pid = env.get("WATCHDOG_PID")
            if usec <= 0 or (pid and int(pid) != os.getpid()):
                usec = None
        except ValueError:
            usec = None
        return cls(address, usec)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def send(self, *assignments: str) -> bool:
        """One datagram, e.g. ``send("READY=1", "STATUS=...")``; True if it went out."""
        if self._sock is None:
            return False
        try:
            self._sock.sendto("\n".join(assignments).encode(), self._target)
        except OSError:          # queue full (EAGAIN), or no manager listening: never wait
            self.dropped += 1
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
