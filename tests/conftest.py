"""Shared fixtures: loopback-only python-can-remote server, SocketCAN availability."""

from __future__ import annotations

import errno
import re
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest


def socketcan_available(channel: str = "vcan0") -> tuple[bool, str]:
    """AF_CAN exists as a constant everywhere; only creating and binding a socket tells."""
    if not hasattr(socket, "AF_CAN"):
        return False, "socket.AF_CAN is not defined on this platform"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as err:
        return False, (f"the kernel has no CAN support (AF_CAN socket: "
                       f"{errno.errorcode.get(err.errno, err.errno)}); run tools/vcan-setup.sh "
                       f"on a Linux box with the vcan module")
    try:
        s.bind((channel,))
    except OSError as err:
        return False, (f"{channel} is not up ({errno.errorcode.get(err.errno, err.errno)}): "
                       f"run tools/vcan-setup.sh")
    finally:
        s.close()
    return True, ""


_ok, _why = socketcan_available()
requires_vcan = pytest.mark.skipif(not _ok, reason=_why)


def load_tool(name: str):
    """The developer script ``tools/dev/<name>.py`` as a module (tools/dev/ is not a package)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "tools" / "dev" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def remote_server():
    """A python-can-remote server on 127.0.0.1 (port chosen by the kernel), stopped after."""
    proc = subprocess.Popen([sys.executable, "-m", "can_remote", "-i", "virtual", "-c", "eha",
                             "-H", "127.0.0.1", "-p", "0"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            bufsize=1)
    killer = threading.Timer(60.0, proc.kill)   # a start-up on a loaded host
    killer.start()
    port = None
    for line in proc.stderr:
        m = re.search(r"Connect using channel 'ws://localhost:(\d+)/'", line)
        if m:
            port = int(m.group(1))
            break
    killer.cancel()
    if port is None:
        proc.kill()
        pytest.fail(f"python-can-remote did not start (exit {proc.wait()})")
    drain = threading.Thread(target=lambda: [None for _ in proc.stderr], daemon=True)
    drain.start()
    socket.create_connection(("127.0.0.1", port), timeout=2.0).close()
    try:
        yield f"ws://127.0.0.1:{port}/"
    finally:
        # SIGTERM: a SIGINT is ignored by a server started from a shell's background job (the
        # test run's, inherited), and the teardown then waited out the 5 s below
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        drain.join(1.0)
        proc.stderr.close()


def wait_for_a_steady_drive(remote_server: str, timeout: float = 60.0) -> None:
    """Until a drive's frames flow on the python-can-remote server, however long its start-up
    takes on a loaded host. python-can-remote delivers the first tens of milliseconds of a new
    sender in a burst, each frame stamped when forwarded, so samples that waited beyond half
    their stamp's wrap there pass for fresh ones and the genuine ones after them fail as
    replays (a transport's start-up, not the gateway's; on CAN frames never wait so): the
    burst is let through first."""
    import can

    sniffer = can.Bus(interface="remote", channel=remote_server)
    try:
        t0 = time.monotonic()
        while sniffer.recv(0.5) is None:
            assert time.monotonic() - t0 < timeout, f"the drive sent no frame in {timeout:g} s"
        time.sleep(1.0)                      # its start-up burst through
    finally:
        sniffer.shutdown()
