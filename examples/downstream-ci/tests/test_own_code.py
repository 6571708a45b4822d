"""Our own code against the simulated drive on a virtual bus, in real time: the frames are the
drive's protocol (dbc/eha.dbc, E2E protected), which eha_hil.Protocol encodes and checks."""

import time

from eha_hil import Protocol, load_schema


def jog(bus, protocol, speed_rad_s: float, seconds: float) -> list[float]:
    """The code under test: run the pump at a speed for a while, then stop it; returns the
    positions the drive reported meanwhile [m]."""
    positions = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        bus.send(protocol.speed_cmd.frame({"Enable": 1, "MotorSpeedCmd": speed_rad_s,
                                           "GwCycle": 0}))
        for msg in iter(lambda: bus.recv(0.0), None):
            if msg.arbitration_id == protocol.encoder.frame_id:
                values = protocol.encoder.decode(msg.data)
                if isinstance(values, dict):             # else the reason it was rejected
                    positions.append(values["Position"])
        time.sleep(0.002)
    bus.send(protocol.speed_cmd.frame({"Enable": 0, "MotorSpeedCmd": 0.0, "GwCycle": 0}))
    return positions


def test_a_jog_moves_the_piston_the_way_it_is_commanded(eha_virtual_bus):
    protocol = Protocol(load_schema())
    out = jog(eha_virtual_bus, protocol, +30.0, 0.4)
    back = jog(eha_virtual_bus, protocol, -30.0, 0.4)
    assert len(out) > 50 and len(back) > 50        # the drive samples at 1 kHz
    # about 9 mm each way; loose, since a loaded host may not run this thread for longer than
    # the drive's command watchdog (50 ms), which then stops the motor
    assert out[-1] - out[0] > 0.1e-3
    assert back[-1] - back[0] < -0.1e-3
