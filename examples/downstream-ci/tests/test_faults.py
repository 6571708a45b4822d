"""A fault in the drive stops the motor: injected into the simulated drive, in lock-step."""

import pytest


@pytest.mark.parametrize("spec, code", [("stuck@1.2,for=0.3", "ENCODER_STUCK"),
                                        ("silence@1.2", "ENCODER_TIMEOUT")])
def test_an_encoder_fault_stops_the_motor(eha_lockstep, spec, code):
    r = eha_lockstep(duration=1.6, inject=[spec])
    (fault,) = r.fault_events
    assert fault.code == code and 1.2 <= fault.t < 1.25
    assert r.max_abs_command_after_fault_rad_s == 0.0    # zero speed from that cycle on
    assert not r.enable[r.time > fault.t].any()          # and Enable off
