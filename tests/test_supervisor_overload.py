"""The supervisor's force test reads the model's force at the charge level: a held load with the
oil softened is no overload, a real overload and a jam still are."""

import numpy as np
import pytest

from eha_hil.gateway.config import GatewayConfig
from eha_hil.runs.lockstep import run_lockstep
from eha_hil.safety.config import SafetyConfig
from eha_hil.safety.feedback_model import plant_matrices
from eha_hil.safety.model_check import ModelCheck
from sim_target.faults import parse_fault
from sim_target.node import DriveConfig
from sim_target.plant import PlantConfig

TS = 1e-3
SOFT_OIL = 0.9e9            # beta x0.5, the softest the design tolerates


def _model_check(plant=None):
    return ModelCheck(SafetyConfig(), plant or PlantConfig(), TS, 0.0002, 1e5 * TS, 1e-6)


def _level(plant, dp):
    """The oil's level raised by ``dp`` with the force that keeps the piston's balance."""
    return np.array([0.0, 0.0, dp, dp, 0.0, -(plant.SA - plant.SB) * dp])


def test_the_oil_level_is_a_mode_the_position_cannot_see():
    """The root of the false OVERLOAD: the model's pressures can drift together, its unknown
    force with them, without a trace in the positions it predicts."""
    plant = PlantConfig()
    a, _, _ = plant_matrices(plant)
    v = _level(plant, 1e6)
    assert np.max(np.abs(a @ v)) <= 1e-9 * np.max(np.abs(a)) * np.max(np.abs(v))
    mc = _model_check(plant)
    mc.start(0.01, 0.0)
    for k in range(20):
        mc.model.commit(k * TS, -45.0)
    x = np.array(mc.model.estimate)
    shifted = mc.model.copy()
    shifted._xs = tuple(x + _level(plant, -28e6))
    p0, p1 = mc.model.predict(0.02), shifted.predict(0.02)
    assert p1[0] == pytest.approx(p0[0], abs=1e-12)
    assert abs(p1[5] - p0[5]) == pytest.approx((plant.SA - plant.SB) * 28e6, rel=1e-9)

    # ... and moved to the charge level, both read the same force
    def at_charge(x):
        return tuple(np.array(x) + _level(plant, plant.Pc - min(x[2], x[3])))
    assert mc.held_force(at_charge(p1)) == pytest.approx(mc.held_force(at_charge(p0)),
                                                         rel=1e-9)


def test_held_force_against_numbers():
    """The false OVERLOAD's state (beta x0.5, -1000 N, 1.30 s after the step): chambers at -26.9
    and -7.8 MPa, force 1962 N; its lower chamber at Pc, 1261 N of the 1479 N chamber B holds
    at the relief pressure (1693 N of the 1986 N limit). The least of the levels between the
    model's own and the charge level counts (the paper's plant keeps its own)."""
    plant = PlantConfig()
    mc = _model_check(plant)
    area, limit = plant.SA - plant.SB, mc.force_limit
    out = plant.SB * plant.P_relief - plant.SA * plant.Pc + plant.FL     # B high
    into = plant.SA * plant.P_relief - plant.SB * plant.Pc - plant.FL    # A high
    assert 1478.0 < out < 1479.0 and 1731.0 < into < 1732.0
    xs = (0.01, 0.0, -26.92e6, -7.76e6, -45.0, 1962.0)
    at_charge = 1962.0 - area * (plant.Pc + 26.92e6)
    assert 1255.0 < at_charge < 1265.0
    assert mc.held_force(xs) == pytest.approx(at_charge * limit / out, rel=1e-12)
    assert mc.held_force(xs) < limit
    # the model's level above the charge level, then below it: the smaller counts
    high = (0.0, 0.0, 30e6, 10e6, 0.0, -1500.0)
    assert mc.held_force(high) == pytest.approx((1500.0 - area * 9e6) * limit / into,
                                                rel=1e-12)
    low = (0.0, 0.0, 3e6, -10e6, 0.0, -1500.0)
    assert mc.held_force(low) == 1500.0
    # a level between them that balances the piston by itself: no force
    assert mc.held_force((0.0, 0.0, -30e6, -12e6, 0.0, 500.0)) == 0.0
    assert _model_check(PlantConfig.preset("paper")).held_force(xs) == 1962.0


def _run(load, duration, scenario="step", faults=()):
    gw = GatewayConfig(scenario=scenario)
    return run_lockstep(gw, PlantConfig.preset("realistic", beta=SOFT_OIL, FL=load),
                        DriveConfig(), duration, faults=[parse_fault(f) for f in faults])


def test_a_held_load_on_soft_oil_is_no_overload():
    """Was OVERLOAD at 1.309 s: 1991 N of unknown force to hold the reading after the step,
    the -45 rad/s that makes up chamber B's leakage under the load read as a force."""
    r = _run(-1000.0, 1.4)
    assert r.gateway.fault_events == [], r.summary()["fault_events"]
    mc = r.gateway.supervisor.model_check
    assert 1000.0 < mc.peak_force < mc.force_limit / 1.1


@pytest.mark.parametrize("scenario, load, inject, within", [
    ("sine", -1000.0, "load@3,newtons=5000", 0.010),
    # the force test at the sine's mid-stroke (the pressure witness names it a jam): 34 ms
    # pulled (before, a false OVERLOAD at 0.97 s came first), 14 ms pushed (14 ms before)
    ("sine", -1000.0, "block@4", 0.040),
    ("sine", 1000.0, "block@4", 0.020)],
    ids=["overload", "jam-pulled", "jam-pushed"])
def test_an_overload_and_a_jam_on_soft_loaded_oil_are_still_named(scenario, load, inject,
                                                                  within):
    s = _run(load, float(inject.split("@")[1].split(",")[0]) + 0.2, scenario, [inject]).summary()
    (rep,) = s["injections"]
    assert rep["detected_code"] == "OVERLOAD", s["fault_events"]
    assert 0.0 <= rep["detected_after_s"] <= within
    assert s["max_abs_command_after_fault_rad_s"] == 0.0



def test_the_plausibility_reach_against_numbers():
    """The pump's 0.5 m/s and the oil's release: chamber B at its largest within the soft
    limits (1.37e-5 m^3) in oil of 0.9 GPa letting go of 25 MPa on the 80 kg, 0.344 m/s."""
    from eha_hil.safety.config import oil_release_speed
    from eha_hil.safety.supervisor import Supervisor
    plant, safety = PlantConfig(), SafetyConfig()
    release = oil_release_speed(safety, plant)
    volume = plant.VB0 + plant.SB * 0.095
    assert release == pytest.approx(25e6 * np.sqrt(volume / (0.9e9 * 80.0)), rel=1e-12)
    assert 0.343 < release < 0.345
    trips = []
    sup = Supervisor(safety, plant, TS, 0.0002, 1e5 * TS, 300.0, 1e-6,
                     lambda *a: trips.append(a))
    assert sup.reach_speed == pytest.approx(0.5 + release, rel=1e-12)
    # one period: 0.844 mm and the 50 um of noise and quantum admitted, beyond that rejected
    assert sup.plausible(0.0, 0.000, 0.000) and sup.plausible(0.0, 0.001, 0.001)
    assert sup.plausible(0.00089, 0.002, 0.002)
    assert not sup.plausible(0.00089 + 0.00090, 0.003, 0.003)
    assert trips == []
    # not in the innovation bound's sample-age term: the pump's speed over the age's
    # uncertainty (one frame's wire time, 135 us, where the age comes from the receive time)
    receive = ModelCheck(safety, plant, TS, 0.0002, 1e5 * TS, 135e-6)
    assert receive.bound.age == pytest.approx(0.5 * 135e-6, rel=1e-12)


def test_a_piston_driven_by_load_and_soft_oil_is_plausible():
    """Beta x0.5 and +1000 N: the 20 mm step at 4 s drives the piston at 0.52 m/s, 0.52 mm in
    a period where the pump's 0.5 m/s alone admitted 0.55 mm (margin 1.06)."""
    r = _run(1000.0, 4.2)
    assert r.gateway.fault_events == [], r.summary()["fault_events"]
    rows = r.rows
    taken = np.isfinite(rows["age"])
    step = np.max(np.abs(np.diff(rows["y"][taken])))
    assert 0.5e-3 < step                       # the fast case it is meant to be
    assert (r.gateway.supervisor.reach_speed * TS + 50e-6) / step > 1.5
    assert r.drive.record.arrays()["xv"].min() < -0.51


def test_a_small_jump_is_named_when_the_age_comes_from_the_receive_time():
    """With age_source = "receive" the sample-age term is one frame's wire time at the pump's
    speed (68 um). At the plausibility reach instead (114 um) this 0.3 mm jump passed the
    model unnamed, the controller holding the piston 0.3 mm off for the rest of the run."""
    from eha_hil.timing.config import TimingConfig

    gw = GatewayConfig(scenario="sine", timing=TimingConfig(age_source="receive"))
    r = run_lockstep(gw, PlantConfig.preset("realistic"), DriveConfig(), 1.6,
                     faults=[parse_fault("jump@1.5,mm=0.3")])
    (event,) = r.gateway.fault_events
    assert event.code.name == "ENCODER_IMPLAUSIBLE"
    assert 1.5 < event.t <= 1.5 + 0.003
    assert r.rows["command"][-1] == 0.0
