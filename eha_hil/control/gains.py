"""Gain presets: the paper's Table 1, and gains designed for each supported loop rate.

A preset tunes both controllers. ``paper`` is Table 1 with the continuous observer: it only
behaves like the paper at update rates near 100 kHz. The rate presets follow one design rule,
:func:`design_for_rate`, written in terms of the sample time so that it scales with the rate.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from .backstepping import CruiseBandwidth, ESOGains, InPositionGains
from .friction import FrictionFeedforward
from .pid import PIDGains


@dataclass(frozen=True)
class GainPreset:
    name: str
    eso: ESOGains
    pid: PIDGains
    rate_hz: float | None      # the loop rate it was designed for (None: continuous design)
    description: str


PAPER = GainPreset(
    "paper",
    ESOGains(observer="continuous", wo=400.0 * math.pi, k1=200.0, k2=400.0, k3=400.0,
             kd1=100.0, kd2=100.0, nu1=1.0, nu2=1.0, kd_max=math.inf, damping="sqrt"),
    PIDGains(kP=5000.0, kI=100.0, kD=100.0, kff=20.0, velocity_cutoff_hz=100.0),
    None,
    "Table 1 of the paper, continuous observer; needs an update rate near 100 kHz",
)

# Design rule of the rate presets. The observer and backstepping bandwidths are bounded by the
# plant, not by the rate: above about 450 rad/s, 2 um of encoder noise and a bulk modulus at half
# its nominal value (the hydraulic mode it gives: 16 Hz, 12 Hz with chamber B held by the
# charge circuit) cost more than the bandwidth gains
# (tools/dev/robustness.py measures both). The rate bounds them from above (wo*Ts <= 0.45, where the
# sampled observer still has margin) and sets how far the nonlinear damping may go.
OBSERVER_WO_MAX = 450.0       # rad/s
OBSERVER_WO_TS_MAX = 0.45     # wo*Ts: discrete observer poles at z >= exp(-0.45) = 0.64
BACKSTEPPING_WO_OVER_K = 5.625  # k1 = k2 = k3 = wo/5.625: 80 rad/s beside wo = 450 rad/s
DAMPING_KD1 = 3e4             # 1/(m s): the e1 part adds 3/s at zero error, 300/s at 10 mm
DAMPING_NU1 = 1e-8            # m^2: (0.1 mm)^2, so that sqrt(e1^2 + nu1) follows |e1| past 0.1 mm
DAMPING_D_AT_CAP = 1000.0     # m/s^3: kd reaches its cap at this lumped disturbance (-basic);
                              # the design bound of d (the check's range, the supervisor's)
# The rate presets (``1khz``, ``2khz``, ``-plus``; ``-basic`` keeps the two values above): no e1
# part, and the d part reaching the cap at 667 m/s^3. Why: after a large step the e1 part holds
# kd at its cap for as long as the error is large, which is while the limits cut the command;
# with a real input gain x1.5 and half a period of delay that locks the 1 kHz loop into a limit
# cycle between the limits (+-300 rad/s, 1.8 mm steady-state error; the large-signal probe
# covers gain and delay together), and on the 2 kHz realistic 20 mm step it gives 6.7 %
# overshoot. The d part, 1.5x steeper, makes up the settling and sine error the e1 part bought
# (1 kHz realistic step 0.147 s, sine 11.4 um; 0.152 s and 12.7 um with the e1 part).
RATE_DAMPING_KD1 = 0.0        # 1/(m s)
RATE_DAMPING_D_AT_CAP = 667.0  # m/s^3
# (k3 + kd_max)*Ts = 0.65. With a one-sample transport delay the e3 loop alone is
# e3[k+1] = e3[k] - g*e3[k-1], g = (k3 + kd)*Ts, stable only for g < 1; with the observer and the
# hydraulic mode in the loop the bound drops to about 0.8. 0.65 keeps a margin at every delay up
# to one sample; the stability check verifies the loop over the whole range of kd up to the cap.
DAMPING_CAP_TS = 0.65
# ... and (k3 + kd_max) <= 1080/s whatever the rate: the drive's speed and slew limits
# (CommandLimits), not the rate, bound what a faster e3 loop can do. The rate bound alone would
# put the 2 kHz cap at 1300/s; beside the limits and a real input gain 1.5x g0 its step response
# is the edge of the large-signal check (a limit cycle without ``limited_damping_rest``, 6.7 %
# step overshoot with it); at 1080/s the 2 kHz step overshoots 2.5 % with the controller
# starting from command 0 (its 20 mm step is bistable, see docs/control-design.md). At 1 kHz
# the rate bound (650/s) is the smaller one.
DAMPING_CAP_MAX = 1080.0      # 1/s
# Quantisation-aware update: an innovation within half the 1 um encoder count of plant-spec.md
# is what the quantiser hides, not news about the state; correcting with it puts 2 rad/s of
# content above 20 Hz on the command. Sine HF 1.1 rad/s with the deadband, 2.07 without, the
# tracking error the same (tools/dev/robustness.py: no variation worse). For a finer encoder set
# ``innovation_deadband`` to half its count.
INNOVATION_DEADBAND = 0.5e-6  # m


# In-position gains of the rate presets (eha_hil.control.backstepping, InPositionGains), from
# tools/dev/in_position_design.py at each rate: k1 5/s, k3 480/s, k2 the search's best at that
# rate (a velocity loop at 480/s is past one period of delay at 1 kHz). Other rates: off.
IN_POSITION_K1 = 5.0
IN_POSITION_K3 = 480.0
IN_POSITION_K2 = {1000.0: 80.0, 2000.0: 480.0}
# Within the window the rate presets (and -plus) cap the damping gain at 20/s (the rule's cap
# there: 170/s at 1 kHz, 600/s at 2 kHz). Why: at rest the estimate d is mostly the encoder's
# noise passed through the observer, and kd2*|d| turns it into a gain of up to the cap on e3:
# with 2 um of noise the hold is 2.1 um peak to peak at 1 kHz with the cap, 41 um without
# (10.6 and 20 at 2 kHz). Without noise the window's loop takes the start's offset (+1.5 um)
# to -0.5 um between 1 and 2 s, which is what the hold's peak to peak measures (2.06 um at
# 1 kHz, 0.60 at 2 kHz; 0.33 and 0.25 without the cap); steps are unaffected.
IN_POSITION_KD_MAX = 20.0        # 1/s

# The ``-plus`` presets add the options beyond the paper's structure: friction
# feedforward with plant-spec.md's model, the disturbance-rate state while the reference moves,
# and a first-order command low-pass at 200 Hz against the encoder quantum amplified by the
# observer (seen by the observer: it is part of what is sent). While the reference moves the
# disturbance part of the nonlinear damping is cut to 1 % of its rule value: with the rate
# state d is estimated well, and kd driven by it only amplifies the quantisation noise; at
# rest (plain steps, hold) it keeps the rule's value, which holds step overshoot at 3 % (12 %
# with 1 % there too). At rest a -plus preset is its rate preset (``1khz``): damping,
# in-position window and innovation deadband. The deadband is off while the reference moves:
# with the rate state it raises the HF (2.7 rad/s against 2.0 without it; 4.8 against 0.3 on
# the paper plant's ideal encoder); at rest it is needed: without it the loop limit-cycles
# after a 10 mm step with the input gain x1.5 at half a period of delay (the large-signal
# probe's combined point, which the gateway's free-running sample age reaches).
PLUS_COMMAND_FILTER_HZ = 200.0
PLUS_KD2_SHARE = 0.01
# Flow feedforward of the ``-plus`` presets (eha_hil.control.backstepping): chamber A's area
# over the pump displacement of plant-spec.md (SA/Dp, chamber B on the charge circuit), the pump
# angle per metre of piston travel. Sine 2.72 um RMS there, 2.90 without; set it from a rig's
# geometry.
PLUS_FLOW_FEEDFORWARD = 7.94226e-5 / 8.43521e-8   # rad/m


# While the reference moves, the default rate presets add the flow and friction feedforward,
# and run the law at gains that keep every robustness row with them.
# The flow feedforward takes the ramp of the pump flow out of the disturbance the ESO must
# follow (most of the sine error), but without load the piston stick-slips after each
# reversal (both chambers at the charge pressure), and that row (41 um) needs more damping
# gain: the d part reaching the cap at a much smaller d (with the feedforward the ESO's d is
# small). With it the rule's 80/s oscillates on the realistic plant at half the bulk modulus
# (chamber B held: a quarter of g0; 51-71 um at 72-75/s); 65/s keeps it at 14 um and the
# reversal's max under 25 um. At rest (steps, hold) the rule's gains stay: the steps need its
# 80/s (settling 0.155 s at 70/s). The friction model above plant-spec.md's Coulomb and
# Stribeck force (x2, and x2.5 with the wider sign band below): with chamber B held the real
# input gain is half of g0, so what the law plans with g0 moves half the force (sine max
# 34.2 um without it, 27.3 at x1.5, 24.4 at x2).
# Realistic sine, 1 kHz: 2.86 / 24.4 um RMS / max with these, 11.44 / 58.5 without
# (docs/control-design.md).
MOVING_K = 65.0                    # 1/s, k1 = k2 = k3 while the reference moves
MOVING_D_AT_CAP = {1000.0: 66.7, 2000.0: 111.0}   # m/s^3, kd at its cap while moving
# The friction model's sign band is 0.3 mm/s (plant-spec's 0.1), at 2.5x its force
# (docs/control-design.md). The feedforward is a jerk pulse in the command as wide as
# the reference takes to cross the band (2.7 ms on the sine at 0.1 mm/s: content far above
# 20 Hz; 8 ms at 0.3 mm/s); the extra force makes up for what the wider band gives away before
# the reversal (max 26.5 um at x2). And while moving, a twentieth of an innovation inside the
# deadband corrects (a soft band: the hard one is a relay whose jumps reach the command). A
# share of 0.1 gives 1.05 / 0.68 rad/s at 1 / 2 kHz, but puts the lock-step test's late
# wake-up 10.3 % above its on-time RMS over 4 s (the test allows 10 %; over 10 s 6.3 %, 8.7 %
# with a hard band: one reversal's noise, which moves that much between shares of 0.03 and
# 0.2). With the wide band and the soft one, sine HF 1.14 rad/s at 1 kHz (1.41 without), 0.67
# at 2 kHz (1.03), RMS / max 2.85 / 23.7 and 2.61 / 21.6 um.
MOVING_FRICTION = FrictionFeedforward(a0=2.5 * 30.0, a1=2.5 * 20.0, v_sign=3e-4)
MOVING_DEADBAND_SLOPE = 0.05
MOVING_FLOW_FEEDFORWARD = PLUS_FLOW_FEEDFORWARD   # SA/Dp (chamber B on the charge circuit)
# The observer's bandwidth scheduled on the reference (docs/control-design.md).
# The lumped disturbance changes fast only where the friction flips (a reversal) and where the
# loop has lost the reference (the unloaded plant's stick-slip, a step's start); elsewhere it is
# slow, and the full 450 rad/s only passes the 1 um quantum to the command. So 300 rad/s while
# |reference speed| >= 6 mm/s and the estimated error <= 5 um, the full wo below 2 mm/s or beyond
# 10 um, blended smoothly; over 10 ms towards 300 rad/s (no switching faster than the loop's
# modes), back at once, and for any sample 2 um off the prediction (a frozen reading on the
# move, a blocked piston: with only the slow way back the fault matrix detects 1-5 ms later).
# Keyed on the speed alone, "load 0 N" goes from 30 to 52 um: the error is what says the loop
# is in its stick-slip there. Sine HF 0.55 rad/s at 1 kHz (1.14 at the full wo), 0.43 at 2 kHz
# (0.67).
# At rest a share of 0.03 of an innovation inside the deadband corrects, instead of a hard
# band. The hold's figure is the realistic plant's start: chamber B starts at plant-spec's
# 2 MPa and its check valve takes it to the 1 MPa charge pressure within 10 ms, a 54 N force
# step and a new leakage flow that x1 and g0 do not show (with chamber B starting at the charge
# pressure the hold is 0.01 um). The piston slips to -6.3 um by 0.37 s either way, and the
# window's slow loop brings it back past the target; with the hard band it then swings back
# through it (+1.67 -> -0.52 um over 1.1-1.7 s), with the soft band it stays where the first
# swing ends (+1.5 um, within two counts). Hard -> soft band (without the window's damping
# cap above): hold 2.19 -> 0.33 um at 1 kHz, 1.01 -> 0.25 at 2 kHz, step steady-state error
# 1.51 -> 0.62 um; the command at rest dithers more at 1 kHz (its HF over the hold 2.0 -> 2.8
# rad/s; 0.4 -> 0 at 2 kHz). A 2.5 MPa start gives 2.95 um. A share of 0.05 puts the 2 kHz
# 20 mm step on its bistable branch (8.3 % overshoot).
REST_DEADBAND_SLOPE = 0.03
MOVING_CRUISE = CruiseBandwidth(wo=300.0, speed_full=2e-3, speed_cruise=6e-3,
                                error_cruise=5e-6, error_full=10e-6, innovation_full=2e-6,
                                dwell=10e-3)


VARIANTS = ("", "basic", "plus")


def design_for_rate(rate_hz: float, variant: str = "") -> GainPreset:
    """Gains for a loop at ``rate_hz`` by the rule above: ``""`` the rate presets (``1khz``:
    the paper's structure with the quantisation-aware update), ``"basic"`` the paper's structure
    alone (``1khz-basic``: every innovation used, no in-position window), ``"plus"`` with the
    options beyond it."""
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise ValueError(f"loop rate must be a finite number > 0, got {rate_hz}")
    if variant not in VARIANTS:
        raise ValueError(f"design variant must be one of {VARIANTS}, got {variant!r}")
    fs = rate_hz
    wo = min(OBSERVER_WO_MAX, OBSERVER_WO_TS_MAX * fs)
    k = wo / BACKSTEPPING_WO_OVER_K
    kd_max = min(DAMPING_CAP_TS * fs, DAMPING_CAP_MAX) - k   # > 0 at every rate: k <= 0.08*fs
    # limited_damping_rest: the d part of kd off while the limits cut the command (see
    # eha_hil.control.backstepping); without it a real input gain 1.5x g0 limit-cycles.
    eso = ESOGains(observer="discrete", wo=wo, k1=k, k2=k, k3=k,
                   kd1=DAMPING_KD1, nu1=DAMPING_NU1, kd2=kd_max / DAMPING_D_AT_CAP, nu2=1.0,
                   kd_max=kd_max, damping="sqrt", innovation_deadband=INNOVATION_DEADBAND,
                   limited_damping_rest=True)
    name = f"{rate_hz / 1000:g}khz" if rate_hz % 1000 == 0 else f"{rate_hz:g}hz"
    if variant != "basic":
        eso = dataclasses.replace(eso, kd1=RATE_DAMPING_KD1, kd2=kd_max / RATE_DAMPING_D_AT_CAP)
        if rate_hz in IN_POSITION_K2:
            eso = dataclasses.replace(eso, in_position=InPositionGains(
                IN_POSITION_K1, IN_POSITION_K2[rate_hz], IN_POSITION_K3,
                kd_max=IN_POSITION_KD_MAX))
    if variant == "":
        if rate_hz in MOVING_D_AT_CAP:
            eso = dataclasses.replace(eso, k_moving=MOVING_K,
                                      kd2_moving=kd_max / MOVING_D_AT_CAP[rate_hz],
                                      flow_feedforward=MOVING_FLOW_FEEDFORWARD,
                                      friction=MOVING_FRICTION,
                                      deadband_slope_moving=MOVING_DEADBAND_SLOPE,
                                      cruise=MOVING_CRUISE,
                                      deadband_slope_rest=REST_DEADBAND_SLOPE)
        return GainPreset(name, eso, PAPER.pid, rate_hz,
                          f"designed for {rate_hz:g} Hz by the rate design rule")
    if variant == "basic":
        return GainPreset(f"{name}-basic", dataclasses.replace(eso, innovation_deadband=0.0),
                          PAPER.pid, rate_hz, f"designed for {rate_hz:g} Hz, the paper's "
                          "structure only (x1 and g0 known, every innovation used)")
    eso = dataclasses.replace(eso, kd2_moving=eso.kd2 * PLUS_KD2_SHARE, disturbance_rate=True,
                              innovation_deadband_moving=0.0,
                              friction=FrictionFeedforward(),
                              command_filter_hz=PLUS_COMMAND_FILTER_HZ,
                              flow_feedforward=PLUS_FLOW_FEEDFORWARD)
    return GainPreset(f"{name}-plus", eso, PAPER.pid, rate_hz,
                      f"designed for {rate_hz:g} Hz with friction and flow feedforward, "
                      "the disturbance-rate state and a command filter")


PRESETS: dict[str, GainPreset] = {p.name: p for p in (
    PAPER, design_for_rate(1000.0), design_for_rate(2000.0),
    *(design_for_rate(rate, variant) for variant in ("basic", "plus")
      for rate in (1000.0, 2000.0)))}


def preset_for(name: str, rate_hz: float) -> GainPreset:
    """``auto`` is the preset designed for this rate (or the design rule applied to it)."""
    if name == "auto":
        for preset in PRESETS.values():
            if preset.rate_hz == rate_hz:
                return preset
        return design_for_rate(rate_hz)
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown gain preset {name!r}; known: auto, "
                         f"{', '.join(PRESETS)}") from None
