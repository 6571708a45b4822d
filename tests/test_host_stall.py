"""The control loop after a stall of its host: the observer's correction after a gap, and the
lock-step stall of 20 deadlines on the sine (docs/performance.md)."""

import math

import numpy as np
import pytest

from eha_hil.control.discretise import integrator_chain, zoh_delayed
from eha_hil.control.eso import DiscreteESO
from eha_hil.gateway.config import GatewayConfig
from eha_hil.runs.lockstep import run_lockstep
from sim_target.node import DriveConfig
from sim_target.plant import PlantConfig

G0, WO, TS = 24.69, 450.0, 1e-3


def test_after_a_long_gap_every_estimate_moves_towards_the_truth():
    """Truth: the observer's own chain, at rest under the held command until the loop stalls
    for 20 periods, during which the lumped disturbance drifts at 5000 m/s^4 (105 m/s^3 over
    the 21 ms: what a held command does to the hydraulic plant's). The one-period gain read the
    40 um mismatch as built up in one period: d 105 -> 698 m/s^3 off, x3 1.1 -> 6.3 m/s^2 off."""
    obs = DiscreteESO(G0, WO, TS, 0.2e-3)
    u0, d0, rate = 6.0, -G0 * 6.0, 5000.0
    obs.reset(0.0, u0)
    obs.update(0.0)
    obs.commit(u0)
    obs.skip(20)
    h = 21 * TS
    truth = np.array([rate * h**4 / 24, rate * h**3 / 6, rate * h**2 / 2, d0 + rate * h])
    predicted = np.array([0.0, 0.0, 0.0, d0])
    est = np.array(obs.update(float(truth[0])))
    innovation = truth[0]
    # the long gap's gain: [1, 7/(2h), 42/(5h^2), 21/(2h^3)]
    assert est == pytest.approx(predicted + innovation * np.array(
        [1.0, 3.5 / h, 8.4 / h**2, 10.5 / h**3]), rel=1e-9)
    assert np.all(np.abs(est - truth) <= np.abs(predicted - truth))
    assert abs(est[3] - truth[3]) < 60.0            # was 593 m/s^3 off with the one-period gain


@pytest.mark.parametrize("periods", [2, 3, 5])
def test_lost_samples_are_corrected_with_the_gain_of_their_interval(periods):
    """Up to wo*h = 4: the current-observer gain of the interval, every pole of its error
    dynamics at exp(-wo*h); one period is the gain itself. The one-period gain over 5 periods
    had an error pole at 1.89 (a sample after the gap amplified the error)."""
    obs = DiscreteESO(G0, WO, TS, 0.2e-3)
    assert obs.gap_gain(1) == pytest.approx(obs.gain, rel=1e-12)
    phi, _ = zoh_delayed(*integrator_chain(4, 2), periods * TS, 0.0)
    f = (np.eye(4) - np.outer(obs.gap_gain(periods), np.eye(1, 4)[0])) @ phi
    assert np.allclose(np.poly(f), np.poly([math.exp(-WO * periods * TS)] * 4), atol=1e-9)


# Cycle of the sine just before its reversal at 4 s: the stall leaves the piston 21 um off. (The
# demo's record stalled at t_scn = 3.882 s, where the command of the fifth round's default had
# its ripple's peak and the piston ran 45 um ahead; the cruise bandwidth's quiet command leaves
# 3.5 um there, nothing to ride through.)
STALL_AT = 3980
STALLED = 20             # deadlines missed: max_stall_periods, the longest ridden through
E1_AT_LEAST = 15e-6      # the true error at the stall's end, for the test to test something


@pytest.mark.parametrize("late_after", [0.0, 0.58e-3])
def test_a_stall_of_20_deadlines_on_the_sine_is_ridden_through(late_after):
    """The gateway misses 20 deadlines while the drive holds the last command, then wakes on
    time or 0.58 ms late (a sample taken after its deadline). With the one-period gain after
    the gap (at the demo's stall, fifth round's default: d -148 -> -1576 m/s^3, the command
    +-100 rad/s at the slew limit, kd flipping between its bounds, 174 / 275 um) the error
    leaves the bound below; with the gap's gain it is the law's own transient, within the
    bound of the backstepping error system from the true state at the stall's end."""
    gw = GatewayConfig()
    r = run_lockstep(gw, PlantConfig.preset("realistic"), DriveConfig(sample_phase_s=0.5e-3),
                     4.2, host_stall=lambda k: STALL_AT <= k < STALL_AT + STALLED,
                     late_wakeup=lambda k: late_after if k == STALL_AT + STALLED else 0.0)
    s = r.summary()
    assert s["fault_events"] == [] and r.gateway.overruns == STALLED
    rows, gateway = r.rows, r.gateway
    t_exit = (STALL_AT + STALLED) * TS + late_after
    after = (rows["t"] >= t_exit - late_after) & (rows["t"] < t_exit + 0.3)
    # the true errors at the stall's end, in the backstepping coordinates (moving gains k,
    # damping at its cap): e1' = -k e1 + e2, e2' = -k e2 + e3, e3' = -(k + kd) e3 bound
    # |e1| by |e1_0| + (|e2_0| + |e3_0|/kd)/(e*k)
    eso = gateway.preset.eso
    k, kd = eso.k_moving, eso.kd_max
    drive = r.drive.record.arrays()
    xv = np.interp(t_exit, drive["t"], drive["xv"])
    xa = np.interp(t_exit, drive["t"], np.gradient(drive["xv"], drive["t"]))
    ref = gateway._reference.sample(t_exit - gateway._t_arm)
    e1 = np.interp(t_exit, drive["t"], drive["xp"]) - ref.x
    e2 = xv - ref.dx + k * e1
    e3 = xa - ref.ddx + k * (xv - ref.dx) + k * e2
    bound = abs(e1) + (abs(e2) + abs(e3) / kd) / (math.e * k)
    err = np.abs(rows["y"] - rows["ref_sample"])[after]
    assert E1_AT_LEAST < abs(e1) and np.nanmax(err) < bound < 120e-6
    # no chatter: the slew limit never cuts, the damping gain never flips between its bounds,
    # and the disturbance estimate within 3x its range on the sine (the one-period gain: 10x;
    # a held command the piston has settled under means about -g0*u = -250 m/s^3 here)
    command = rows["command"][after]
    assert np.max(np.abs(np.diff(command))) < 0.8 * gw.limits.slew_max * TS
    kd_min = eso.damping_gain(0.0, 0.0, True)
    assert np.count_nonzero(np.abs(np.diff(rows["kd"][after])) > 0.5 * (kd - kd_min)) == 0
    assert np.max(np.abs(rows["d"][after])) < 3 * np.max(np.abs(rows["d"][
        (rows["t"] > 3.0) & (rows["t"] < STALL_AT * TS)]))


def test_a_command_sent_late_acts_late_in_the_prediction():
    """The loop woke 0.58 ms late: its command leaves and acts that much later; the prediction
    holds the previous command until then (the drive does)."""
    delay, late, u0, u1 = 0.2e-3, 0.58e-3, 10.0, -30.0
    obs = DiscreteESO(G0, WO, TS, delay)
    obs.reset(0.0, u0)
    obs.update(0.0)
    obs.commit(u1, late)
    x = np.array(obs.update(None))
    # from rest at u0's equilibrium (jerk 0): the jerk g0*(u1 - u0) acts for Ts - delay - late
    jerk, h = G0 * (u1 - u0), TS - delay - late
    assert x[:3] == pytest.approx([jerk * h**3 / 6, jerk * h**2 / 2, jerk * h], rel=1e-9)
