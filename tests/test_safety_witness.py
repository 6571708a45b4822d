"""The pressure witness (eha_hil.safety.pressure_witness): its bound against numbers, its
verdicts on frames whose physics is known, and the gateway's use of it (lock-step)."""

import random

import can
import numpy as np
import pytest

from eha_hil.config import ConfigError
from eha_hil.gateway.config import GatewayConfig
from eha_hil.model import PlantConfig
from eha_hil.protocol import Rejection
from eha_hil.runs.lockstep import run_lockstep
from eha_hil.safety.config import SafetyConfig
from eha_hil.safety.pressure_witness import PressureWitness, _held_fit, witness_bound
from eha_hil.safety.states import FaultCode
from sim_target.faults import parse_fault
from sim_target.node import DriveConfig

NOMINAL = PlantConfig()
P = 1e-3          # status period


def test_witness_bound_against_numbers():
    b = witness_bound(NOMINAL, count=1e-6, noise=2e-6, k_sigma=5.0, tolerance=0.5)
    # the piston may move 3 counts and 2*5 sigma of noise while the reading stays frozen
    assert b.motion == pytest.approx(3e-6 + 20e-6, rel=1e-12)
    # 20 kPa in each chamber, as metres of piston travel on the nominal oil:
    # VA0*q/(beta*SA) = 1.2e-5*2e4/(1.8e9*7.94226e-5),
    # VB0*q/(beta*SB) = 8.5e-6*2e4/(1.8e9*5.43251e-5)
    assert b.quantum_a == pytest.approx(1.6788e-6, rel=1e-4)
    assert b.quantum_b == pytest.approx(1.7385e-6, rel=1e-4)
    assert b.tolerance == 0.5
    # at the end of the stroke the chamber is bigger: the same 20 kPa is more travel
    assert witness_bound(NOMINAL, count=1e-6, noise=0.0, k_sigma=5.0, tolerance=0.5,
                         y=0.09).quantum_a == pytest.approx(
        (1.2e-5 + 7.94226e-5 * 0.09) * 2e4 / (1.8e9 * 7.94226e-5), rel=1e-12)


def _frames(beta_factor, x_rate, n=4, pa0=4e6, pb0=1e6, w=150.0):
    """Status frames of a plant turning the pump at ``w`` (steady), the piston moving at
    ``x_rate``, chamber A compressing the rest in oil of ``beta_factor`` times the nominal."""
    c = NOMINAL
    out, pa = [], pa0
    for k in range(n):
        out.append((k * P, pa, pb0, w))
        va = c.VA0
        flow = c.Dp * w - c.Cp * (pa - pb0) - c.SA * x_rate
        pa += beta_factor * c.beta / va * flow * P
    return out


def _witness(w=150.0, span=1):
    wit = PressureWitness(NOMINAL, P, 0.0, count=1e-6, noise=2e-6, k_sigma=5.0, tolerance=0.5,
                          span=span)
    wit.commit(-1.0, w)         # the pump has turned at w for a second
    return wit


@pytest.mark.parametrize("span", [1, 4])
@pytest.mark.parametrize("beta_factor", [0.5, 0.75, 1.0, 1.5])
def test_a_held_piston_is_held_in_any_oil_the_design_admits(beta_factor, span):
    wit = _witness(span=span)
    frames = _frames(beta_factor, 0.0, n=7)
    verdicts = [wit.status(t, pa, pb, w, 0.0, -1.0, k) for k, (t, pa, pb, w) in enumerate(frames)]
    assert verdicts[0] is None
    for k, v in enumerate(verdicts[1:], start=1):
        assert v.statistic <= 0.0 and v.chamber == "A"
        # the pump's displacement in one period, Dp*w*P/SA = 0.159 mm, less the leakage, over
        # the span's periods
        first = max(0, k - span)
        leak = sum(NOMINAL.Cp * 0.5 * (frames[j - 1][1] + frames[j][1] - 2e6) * P
                   for j in range(first + 1, k + 1))
        assert v.displacement == pytest.approx(((k - first) * NOMINAL.Dp * 150.0 * P - leak)
                                               / NOMINAL.SA, rel=1e-9)
        # compressed in the nominal oil's terms: beta_factor times the displacement (to the
        # frames' own Euler step of the leakage)
        assert v.compression == pytest.approx(beta_factor * v.displacement, rel=0.03)
    assert wit.held() is not None


def test_a_frozen_reading_on_a_moving_piston_is_stuck():
    """The pump at 150 rad/s, the piston taking half its flow (80 mm/s): in one period the
    pump displaces 0.159 mm, chamber A compresses 0.080 mm; (1 - 0.5)*(0.159 - 0.023) - 0.080
    < 0 would still pass in the softest oil admitted, but with the piston taking 90 % it is
    0.5*(0.159 - 0.023) - 0.016 = 0.052 mm over the 1.7 um quantum: stuck."""
    c = NOMINAL
    d = c.Dp * 150.0 * P / c.SA
    half = _witness()
    got = [half.status(t, pa, pb, w, 0.0, -1.0, k)
           for k, (t, pa, pb, w) in enumerate(_frames(1.0, 0.5 * d / P))]
    assert all(v.statistic <= 1.0 for v in got[1:])
    most = _witness()
    got = [most.status(t, pa, pb, w, 0.0, -1.0, k)
           for k, (t, pa, pb, w) in enumerate(_frames(1.0, 0.9 * d / P))]
    v = got[-1]
    leak = c.Cp * (4e6 - 1e6) * P / c.SA            # (nearly: PA moves a little)
    expected = (0.5 * (d - leak - 23e-6) - v.compression) / (1.6788e-6)
    assert v.statistic == pytest.approx(expected, rel=0.01)
    assert v.statistic > 25.0 and most.held() is None


@pytest.mark.parametrize("y", [-0.09, 0.09])
def test_the_pressure_quantum_is_the_chamber_s_at_the_frozen_reading(y):
    """The same shortfall of compression, with the reading frozen near an end of the stroke:
    the 20 kPa step is piston travel in chamber A's volume there (0.40x / 1.60x mid-stroke's),
    so the statistic is the mid-stroke one scaled by the inverse."""
    c = NOMINAL
    frames = _frames(1.0, 0.9 * c.Dp * 150.0 / c.SA)
    mid, end = _witness(), _witness()
    at_mid = [mid.status(t, pa, pb, w, 0.0, -1.0, k) for k, (t, pa, pb, w) in enumerate(frames)]
    at_end = [end.status(t, pa, pb, w, y, -1.0, k) for k, (t, pa, pb, w) in enumerate(frames)]
    scale = (c.VA0 + c.SA * y) / c.VA0
    assert at_end[-1].displacement == at_mid[-1].displacement
    assert at_end[-1].compression == pytest.approx(scale * at_mid[-1].compression, rel=1e-12)
    quantum = (c.VA0 + c.SA * y) * 2e4 / (c.beta * c.SA)
    floor = 0.5 * (at_end[-1].displacement - 23e-6)
    assert at_end[-1].statistic == pytest.approx((floor - at_end[-1].compression) / quantum,
                                                 rel=1e-9)


def _steady(x_rate, n=6, pa=4e6, pb=1e6):
    """Status frames of a piston moving at ``x_rate`` with the pump delivering just its flow and
    the leakage: the pressures steady (a piston moving freely at a steady speed)."""
    c = NOMINAL
    w = (c.SA * x_rate + c.Cp * (pa - pb)) / c.Dp
    return w, [(k * P, pa, pb, w) for k in range(n)]


def test_a_frozen_reading_on_a_steadily_moving_piston_is_named_within_two_periods():
    """24 mm/s, the sine's speed at mid-stroke: the pump displaces 24 um a period, no more than
    a frozen reading allows (x_m, 23 um), so one period never decides; two periods' 48 um with
    the pressures steady do: 0.5*(48 - 23) um over the 1.7 um quantum."""
    w, frames = _steady(0.024)
    one, four = _witness(w), _witness(w, span=4)
    by_one = [one.status(t, pa, pb, wm, 0.0, -1.0, k) for k, (t, pa, pb, wm) in enumerate(frames)]
    by_four = [four.status(t, pa, pb, wm, 0.0, -1.0, k)
               for k, (t, pa, pb, wm) in enumerate(frames)]
    assert all(v.statistic < 1.0 for v in by_one[1:])
    assert by_four[1].statistic < 1.0
    assert by_four[2].displacement == pytest.approx(48e-6, rel=1e-9)
    assert by_four[2].statistic == pytest.approx(0.5 * (48e-6 - 23e-6) / 1.6788e-6, rel=1e-3)
    # the span slides: four periods at most
    assert by_four[5].displacement == pytest.approx(96e-6, rel=1e-9)
    assert four.held() is None


@pytest.mark.parametrize("x_rate", [0.0, 0.002, -0.002])
def test_a_still_piston_and_a_slow_move_within_the_reading_s_window_are_held(x_rate):
    """At rest (the pump replacing the leakage) and creeping at 2 mm/s either way (8 um over
    the four periods, inside the 23 um a frozen reading allows): never stuck, held."""
    w, frames = _steady(x_rate, n=12)
    wit = _witness(w, span=4)
    got = [wit.status(t, pa, pb, wm, 0.0, -1.0, k) for k, (t, pa, pb, wm) in enumerate(frames)]
    assert all(v.statistic <= 0.0 for v in got[1:])
    assert wit.held() is not None and wit.peak == 0.0


def _fit(disp, comp, motion=23e-6):
    """The held piston's fit of frames with these displacements and compressions (piston
    travel), over the oils x0.5 .. x1.5."""
    return _held_fit(0.5, 1.5, motion, [0.5 * a - b for a, b in zip(disp, comp)],
                     [1.5 * a - b for a, b in zip(disp, comp)])


def test_one_oil_over_the_span_tells_what_no_pair_of_frames_can():
    """The stuck reading on the sine at 4 s (lock-step, realistic plant): the pump displaced 0,
    23.9, 73.8, 164.4 um while chamber A compressed 0, 0, 26.9, 94.0 um. Each pair of frames
    fits a held piston in some oil the design admits (the second period's alone in 0.54x the
    nominal); the four frames in one oil do not: the first period's 23.9 um without compression
    took all the 23 um a frozen reading allows."""
    disp = [0.0, 23.9e-6, 73.8e-6, 164.4e-6]
    comp = [0.0, 0.0, 26.9e-6, 94.0e-6]
    for i in range(4):
        for j in range(i + 1, 4):
            assert _fit([disp[i], disp[j]], [comp[i], comp[j]]) <= 1.7e-6
    assert _fit(disp, comp) > 1.7e-6
    # a shift of origin is the same fit
    assert _fit([d + 1e-3 for d in disp], [c - 2e-3 for c in comp]) == \
        pytest.approx(_fit(disp, comp), abs=1e-15)
    # over one period, the floor of the one-period witness: 0.5*(D - x_m) - C, or
    # 1.5*(D - x_m) - C below x_m, where it is above 0
    assert _fit([0.0, 100e-6], [0.0, 10e-6]) == pytest.approx(0.5 * 77e-6 - 10e-6, abs=1e-15)
    assert _fit([0.0, 20e-6], [0.0, -10e-6]) == pytest.approx(1.5 * -3e-6 + 10e-6, abs=1e-15)


def test_the_fit_is_the_least_over_the_oils_admitted():
    """Against the fit taken on a fine grid of the oil's stiffness: exact above 0 (corners at
    the frames' crossings), at or below 0 exactly where the grid's least is."""
    rng = random.Random(7)
    grid = 0.5 + np.arange(10001) / 10000
    for _ in range(300):
        n = rng.randint(2, 5)
        disp = [rng.uniform(-200e-6, 200e-6) for _ in range(n)]
        comp = [rng.uniform(-150e-6, 150e-6) for _ in range(n)]
        fit = _fit(disp, comp)
        lines = grid[:, None] * np.array(disp) - np.array(comp)    # s*D_k - C_k, per s
        least = float(np.min(lines.max(axis=1) - lines.min(axis=1) - grid * 23e-6))
        assert (fit <= 0.0) == (least <= 0.0)
        if fit > 0.0:
            # (the grid's step times the steepest line: 1e-4 x 0.43 mm)
            assert least - 5e-8 <= fit <= least + 1e-12


def test_no_verdict_where_the_valves_take_the_flow_or_the_frames_do_not_fit():
    wit = _witness()
    with pytest.raises(ValueError, match="span"):
        _witness(span=0)
    # chambers within 5 cv_band: the check valves share the flow
    assert [wit.status(t, pa, pa - 2e5, w, 0.0, -1.0, k)
            for k, (t, pa, _, w) in enumerate(_frames(1.0, 0.0))] == [None] * 4
    # at the relief valves
    wit.reset()
    assert all(wit.status(t, pa + 20e6, pb, w, 0.0, -1.0, k) is None
               for k, (t, pa, pb, w) in enumerate(_frames(1.0, 0.0)))
    # a reading that froze after the earlier frame; a lost frame in between
    wit.reset()
    f = _frames(1.0, 0.0)
    assert wit.status(*f[0], 0.0, -1.0, 0) is None
    assert wit.status(*f[1], 0.0, f[1][0], 1) is None       # frozen only from this frame
    assert wit.status(*f[3], 0.0, f[1][0], 3) is None       # frame 2 lost: starts anew
    # pressures the signal saturates, or below vacuum
    wit.reset()
    assert all(wit.status(t, pa, -1e5, w, 0.0, -1.0, k) is None
               for k, (t, pa, _, w) in enumerate(f))
    # replays: a counter out of turn; two frames in one period (neither a start for the next)
    wit.reset()
    assert wit.status(*f[0], 0.0, -1.0, 5) is None
    assert wit.status(*f[1], 0.0, -1.0, 7) is None
    assert wit.status(*f[2], 0.0, -1.0, 8) is not None       # in turn again: a verdict
    wit.reset()
    assert wit.status(*f[0], 0.0, -1.0, 0) is None
    assert wit.status(f[0][0] + 1e-6, *f[0][1:], 0.0, -1.0, 1) is None   # twice in a period
    assert wit.status(*f[1], 0.0, -1.0, 2) is None
    assert wit.status(*f[2], 0.0, -1.0, 3) is not None


def _run(inject, duration, safety=None, drive=None, scenario="sine"):
    gw = GatewayConfig(scenario=scenario, safety=safety or SafetyConfig())
    return run_lockstep(gw, PlantConfig.preset("realistic"), drive or DriveConfig(), duration,
                        faults=[parse_fault(f) for f in inject])


def test_a_stuck_reading_on_the_sine_is_decided_by_the_pressures():
    """Stuck at mid-stroke on the sine (23 mm/s, at 4 s): the witness names it in 3 ms, 0.21 mm
    of true travel, over four periods in one oil; over one period it waited 8 ms (0.49 mm) for
    the pressure to settle once the controller sped the pump up, and the model alone takes
    19 ms. The motor is commanded to stop."""
    with_witness = _run(["stuck@4"], 4.1).summary()
    (rep,) = with_witness["injections"]
    first = with_witness["fault_events"][0]
    assert first["code"] == "ENCODER_STUCK" and "pressure witness" in first["detail"]
    assert rep["detected_after_s"] <= 0.003 + 1e-9
    assert rep["true_travel_m"] <= 0.25e-3
    assert with_witness["max_abs_command_after_fault_rad_s"] == 0.0
    one_period = _run(["stuck@4"], 4.1, SafetyConfig(witness_span_periods=1)).summary()
    assert one_period["injections"][0]["detected_after_s"] > 0.005
    without = _run(["stuck@4"], 4.1, SafetyConfig(pressure_witness=False)).summary()
    assert without["fault_events"][0]["code"] == "ENCODER_STUCK"
    assert without["injections"][0]["detected_after_s"] > rep["detected_after_s"]


def test_a_jammed_piston_is_an_overload_not_a_stuck_encoder():
    r = _run(["block@2.5"], 2.6)
    first = r.gateway.fault_events[0]
    assert first.code == FaultCode.OVERLOAD, first.detail
    assert "piston held against the pump" in first.detail
    assert r.summary()["injections"][0]["true_travel_m"] == 0.0
    assert r.summary()["max_abs_command_after_fault_rad_s"] == 0.0


def test_drive_status_freshness_follows_the_configured_period():
    """A drive whose status comes at 50 Hz where 1 kHz is expected: DRIVE_STATUS_TIMEOUT within
    drive_status_timeout_periods of arming; configured for it, no fault."""
    slow = DriveConfig(status_period_s=0.02)
    r = _run([], 1.0, drive=slow)
    first = r.gateway.fault_events[0]
    assert first.code == FaultCode.DRIVE_STATUS_TIMEOUT, first.detail
    assert "drive_status_period_s" in first.detail
    assert r.summary()["max_abs_command_after_fault_rad_s"] == 0.0
    ok = _run([], 1.0, SafetyConfig(drive_status_period_s=0.02, drive_status_timeout_periods=3),
              drive=slow)
    assert ok.gateway.fault_events == []
    # silence: the encoder's timeout names it first
    r = _run(["silence@0.8"], 1.0)
    assert r.gateway.fault_events[0].code == FaultCode.ENCODER_TIMEOUT


@pytest.mark.parametrize("bad", [{"bulk_modulus_tolerance": 0.95},
                                 {"witness_span_periods": 0},
                                 {"witness_span_periods": 65},
                                 {"witness_span_periods": 2.0},
                                 {"bulk_modulus_tolerance": -0.1},
                                 {"drive_status_period_s": 0.2},
                                 {"drive_status_period_s": 1e-4},
                                 {"drive_status_timeout_periods": 1},
                                 {"drive_status_timeout_periods": 2.5},
                                 {"drive_status_timeout_periods": 200,
                                  "drive_status_period_s": 0.01}])
def test_witness_settings_are_refused_out_of_range(bad):
    with pytest.raises(ConfigError) as err:
        SafetyConfig(**bad)
    assert err.value.field.startswith("safety.")


def _drain_hook(edit):
    """An ``on_cycle`` hook that passes every cycle's drained frames through ``edit(k, frames,
    gateway)`` (k: the drain's count, from 1) before the gateway classifies them."""
    def hook(k, gateway, drive):
        if k != 0:
            return
        drain, calls = gateway.io.drain, [0]

        def edited():
            calls[0] += 1
            return edit(calls[0], drain(), gateway)
        gateway.io.drain = edited
    return hook


@pytest.mark.parametrize("scenario, cycle", [("sine", 1005), ("step", 1120)])
def test_a_replayed_status_in_a_cycle_without_a_sample_is_not_evidence(scenario, cycle):
    """A status frame 16 periods old, replayed just before the genuine one: its 4-bit alive
    counter is the next one, so it passes E2E and the genuine frame is rejected as a repeat.
    The cycle's encoder frame is lost. The reading is legitimately frozen there (the sine's
    turning point, the step's settling), so the replay's old pressures, paired with the last
    frame, would show a compression the piston never made: a false ENCODER_STUCK (it was,
    when the witness forgot only the frames of a cycle with a sample)."""
    sent = []

    def replay(k, frames, gateway):
        sid, eid = gateway.protocol.drive_status.frame_id, gateway.protocol.encoder.frame_id
        out = []
        for f in frames:
            if f.arbitration_id == sid:
                if k == cycle:
                    old = sent[-16]
                    old.timestamp = f.timestamp
                    out.append(old)
                sent.append(f)
            if k == cycle and f.arbitration_id == eid:
                continue
            out.append(f)
        return out

    r = run_lockstep(GatewayConfig(scenario=scenario), PlantConfig.preset("realistic"),
                     DriveConfig(), cycle / 1000 + 0.1, on_cycle=_drain_hook(replay))
    rejected = r.gateway.receiver.rejected
    assert dict(rejected) == {("EHA_DRIVE_STATUS", Rejection.E2E_REPEAT): 1}
    assert r.gateway.fault_events == []


def test_bad_frames_of_another_message_do_not_blind_the_witness():
    """A malformed EHA_RESET_REQ in every cycle (the bad-frame limit raised, so that they do not
    trip by themselves): the stuck reading on the sine is still the witness's to name, as fast
    as on a clean bus (3 ms, 0.21 mm). When any rejected frame reset it, the model check named
    it after 21 ms and 2.0 mm of true travel."""
    def foreign(k, frames, gateway):
        rid = gateway.protocol.codecs["EHA_RESET_REQ"].frame_id
        if frames:
            frames.insert(0, can.Message(arbitration_id=rid, is_extended_id=False, data=b"\x01",
                                         timestamp=frames[0].timestamp))
        return frames

    gw = GatewayConfig(safety=SafetyConfig(bad_frame_limit=10**9))
    clean = _run(["stuck@4"], 4.1).summary()
    r = run_lockstep(gw, PlantConfig.preset("realistic"), DriveConfig(), 4.1,
                     faults=[parse_fault("stuck@4")], on_cycle=_drain_hook(foreign))
    assert r.gateway.receiver.rejected[("EHA_RESET_REQ", Rejection.WRONG_DLC)] == 4100
    summary = r.summary()
    (rep,) = summary["injections"]
    first = summary["fault_events"][0]
    assert first["code"] == "ENCODER_STUCK" and "pressure witness" in first["detail"]
    assert rep["detected_after_s"] == clean["injections"][0]["detected_after_s"] <= 0.003 + 1e-9
    assert rep["true_travel_m"] == clean["injections"][0]["true_travel_m"] <= 0.25e-3
    assert summary["max_abs_command_after_fault_rad_s"] == 0.0
