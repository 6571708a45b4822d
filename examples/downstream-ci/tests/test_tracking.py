"""The configured controller tracks, in lock-step: simulated time, the same figures on every
machine, so that the limits can be tight."""

RMS_LIMIT_M = 10e-6       # the rig's acceptance figure for the paper's sine


def test_the_sine_is_tracked_within_the_rms_limit(eha_lockstep):
    r = eha_lockstep(scenario="sine", duration=2.0)
    assert r.fault_events == ()
    assert r.rms_error_m < RMS_LIMIT_M
    assert r.to_json()["frames"]["gateway_rx"]["rejected_total"] == 0


def test_a_step_settles(eha_lockstep):
    r = eha_lockstep(scenario="step", duration=2.0)
    (step,) = r.steps                       # the 10 mm step at 1 s
    assert step.settling_time_s is not None and step.settling_time_s < 0.3
