"""Robust nonlinear backstepping position control with ESO (paper eqs. 9-11 and 28).

One module over 500 lines because about a fifth is this docstring, which gives each option's
reason beside the law that applies it; the code is one controller and the gain records that
configure it, each option read by the law, the observer's set-up and the check's points alike.

With the estimates in place of the states and ``r = x1d``:

    e1 = x1 - r,        x2d = -k1 e1 + r',       e2 = x2 - x2d
    x3d = -k2 e2 + d(x2d)/dt,                    e3 = x3 - x3d
    w = ( -k3 e3 + d(x3d)/dt - d - kd(e1, d) e3 ) / g0

The derivatives of the virtual controls are analytic (docs/control-design.md section 6.2), with
the estimate ``x_{i+1}`` standing for the derivative of ``x_i``:

    d(x2d)/dt  = -k1 (x2 - r') + r''
    d2(x2d)/dt2 = -k1 (x3 - r'') + r'''
    d(x3d)/dt  = -k2 (x3 - d(x2d)/dt) + d2(x2d)/dt2

With kd frozen and perfect estimates the tracking errors obey a triangular system with poles
-k1, -k2 and -(k3 + kd). The nonlinear damping gain (Remark 3) has three readings:

``sqrt`` (docs/control-design.md reading, default)    kd1*sqrt(e1^2 + nu1) + kd2*sqrt(d^2 + nu2)
``quadratic`` (the plain-product reading)    kd1*(e1^2 + nu1) + kd2*(d^2 + nu2)
``none``                                     0 (the comparison of "kd = 0")

and is capped at ``kd_max``: a sampled loop tolerates ``(k3 + kd)*Ts`` only up to a bound (the
preset design rule in :mod:`eha_hil.control.gains` says which).

Flow feedforward (option ``flow_feedforward``; in ``1khz``, ``2khz`` and the ``-plus`` presets)
    The pump flow that moves the piston at the reference's speed, ``flow_feedforward*dx1d``
    (rad/s; the value is the loaded chamber's area over the pump displacement, ``SA/Dp``, when
    chamber B is held by the charge circuit), added to the command and kept out of the
    observer's input: that flow fills the chamber as the piston moves, it makes no jerk.
    Why: without it the ESO carries the whole flow as its disturbance, ``-g0*SA/Dp*x2``
    (about 550 m/s^3 at the sine's peak speed), and a constant-d model lags that ramp: most of
    the sine error of the 4-state design. The ratio SA/Dp is geometry, not the bulk modulus,
    so it does not change with beta as ``g0`` does. Measured (docs/control-design.md): on the
    4-state ``1khz`` gains it halves the sine error (11.4 -> 4.9 um RMS) but takes the realistic
    plant without load from 35 to 41 um (the piston stick-slips after each reversal there,
    both chambers at the charge pressure): above the 40 um of the robustness bound, so the
    default has it only beside the moving gains below. A feedforward along the reference: the
    linearised loop does not change.

Moving gains (option ``k_moving``, with ``kd2_moving``; on in ``1khz``, ``2khz``)
    k1 = k2 = k3 while the reference moves; at rest the preset's own. Why: the stick-slip of the
    unloaded plant with the flow feedforward needs a steeper d part of the damping, and with
    it the rule's 80/s oscillates on the realistic plant at half the bulk modulus (chamber B
    held, a quarter of g0); 65/s keeps it, while the steps need 80/s to settle in 0.15 s.
    The check probes the moving mode with these gains beside the mode at rest.

Soft deadband while moving (option ``deadband_slope_moving``; on in ``1khz``, ``2khz``)
    While the reference moves, a share (0.05) of an innovation inside the quantisation
    deadband corrects the estimate (see :mod:`eha_hil.control.eso`); at rest the band stays
    hard. Why: the hard band makes the estimate a relay between the edges of the count, whose
    jumps the damping gain at its cap passes to the command; alone it takes the sine HF 1.41
    -> 1.24 rad/s at 1 kHz, 1.03 -> 0.87 at 2 kHz, tracking unchanged. At rest the share is
    ``deadband_slope_rest`` (0.03 in the rate presets, rather than a hard band): after the
    realistic plant's start the piston then stays where the window's loop brought it back
    instead of swinging through the target again (hold 0.33 um at 1 kHz, 2.19 with a hard
    band; see
    :mod:`eha_hil.control.gains`). The check takes the band open (gain 1), and a slope within
    [0, 1] keeps the update between "no correction" and that.

Observer bandwidth scheduled on the reference (option ``cruise``, :class:`CruiseBandwidth`;
on in ``1khz``, ``2khz``)
    The observer corrects with the gain of a lower bandwidth (300 rad/s) while the reference
    moves fast and the estimated error is small, with the full ``wo`` near a reversal, at rest
    and whenever the error grows. Why: the lumped disturbance changes fast only where the
    friction flips (a reversal, where the reference is slow) and where the loop has lost the
    reference (the unloaded plant's stick-slip, a step's start); elsewhere the full bandwidth
    only passes the 1 um quantum to the command (sine HF 1.14 -> 0.55 rad/s at 1 kHz, the
    reversal's max unchanged). The share of the cruise gain is a smoothstep of the reference
    speed (2 -> 6 mm/s) times one of the estimated error (10 -> 5 um); towards the cruise
    gain it moves by at most ``Ts/dwell`` a period (10 ms from one end to the other, slower
    than the loop's modes: a slow change between stable loops keeps the loop stable, a fast
    one need not), back to the full gain at once, and the observer takes the full gain for a
    sample ``innovation_full`` (2 um) or more off its prediction (a frozen reading on the move,
    a blocked piston: with the slow way back only, the fault matrix detects 1-5 ms later).
    Only the gain changes; the estimate carries on (no bump). Without the error part "load
    0 N" of tools/dev/robustness.py goes from 30 to 52 um. The check probes the moving mode at the
    shares 0, 1/2 and 1 (the gain is affine in the share, so the error dynamics' polynomial
    is too).

Damping while limited (option ``limited_damping_rest``, on in the rate presets)
    While the last command was cut by the limits (speed or slew rate), the damping gain is
    taken with the disturbance part at rest (``d = 0``). Why: the disturbance estimate of a
    saturated loop is large (the command the loop wants is not what moves the piston), so
    ``kd2*|d|`` drives kd to its cap exactly when the command cannot follow it. With a real
    input gain above ``g0`` (bulk modulus x1.5) the loop then locks into a limit cycle between
    the limits (+-300 rad/s, 62 Hz, 730 um peak to peak after a 10 mm step) that no frozen-gain
    linearisation shows: the limits are open there. The same anti-windup reasoning as for the
    observer (it sees the limited command): a gain acting on a command that is not sent only
    stores trouble. The large-signal part of the stability check
    (:func:`eha_hil.control.stability.large_signal_probe`) is what catches the limit cycle.

Input gain scale (option ``g0_scale``, 1 in every preset)
    The observer and the law take ``g0_scale * g0`` for the input gain: ADRC's "b0", tuned
    rather than known. Why: above the real gain the loop is more cautious (it commands less
    per unit of demanded jerk and leaves the rest to the disturbance estimate); the linear
    design's search (``tools/dev/design_front.py --search``) finds the designs inside every
    margin limit of the scorecard only with ``g0_scale`` 1.5-3.7 (docs/scorecard.md).

In-position window (option ``in_position``, :class:`InPositionGains`, on in the rate presets)
    While the reference stands still and the estimated error is within the window, the law
    uses its own backstepping gains (and the damping cap that keeps ``k3 + kd`` where the
    rule put it), as an industrial drive switches to its in-position gains. Why: at rest the
    piston sits in the stick band, where Coulomb friction acts as a viscous damper of
    ``(a0 + a1)/v_sign`` = 5e5 N s/m and chamber B is held by the charge circuit; with the
    moving gains the loop about that plant has a mode at 1.4 Hz with a damping ratio of 0.05
    (a decay rate of 0.45/s): the hunting of the hold scenario, decaying over seconds from
    every start or step, kept alive by the encoder quantum. The window's gains (a slow
    position loop, k1 = 5/s, behind fast velocity and acceleration loops) are chosen by
    ``tools/dev/in_position_design.py`` on that linearisation: fastest slowest mode, stable over
    the input-gain range x0.5..x1.5 and with up to one period of delay (1.9/s at 1 kHz, 7.5/s
    at 2 kHz). Entering also needs the estimated speed within ``speed_window`` (a pass
    through the target is not being in position); leaving needs twice the window
    (hysteresis: no switching on the quantum), and any reference motion leaves at once. The
    stability check probes the window's gains as a mode of their own.
    Within the window the damping gain has its own cap (``kd_max``, 20/s in the rate
    presets): at rest the estimate d is mostly encoder noise through the observer, and the d
    part of kd makes a gain of it (hold with 2 um of noise: 2.1 um with the cap, 41 without).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import numpy as np

from eha_hil.config import (
    ConfigError,
    require_choice,
    require_non_negative,
    require_positive,
)

from .base import PositionController
from .eso import OBSERVER_FORMS, make_observer
from .friction import FrictionFeedforward
from .limits import CommandLimits
from .references import RefSample

_sqrt = math.sqrt

DAMPING_READINGS = ("sqrt", "quadratic", "none")


@dataclass(frozen=True)
class InPositionGains:
    """Backstepping gains within ``window`` of a standing reference (see the module doc)."""

    k1: float
    k2: float
    k3: float
    window: float = 20e-6      # [m] |x1_hat - r| to enter; leaving takes twice this
    speed_window: float = 5e-4  # [m/s] |x2_hat| to enter (a pass through the target is not
                                # being in position)
    kd_max: float | None = None  # [1/s] cap on the damping gain within the window (None: the
                                 # one that keeps k3 + kd where the rule put it)

    def __post_init__(self) -> None:
        for name in ("window", "speed_window", "k1", "k2", "k3"):
            require_positive(f"in_position.{name}", getattr(self, name))
        if self.kd_max is not None:
            require_non_negative("in_position.kd_max", self.kd_max)


@dataclass(frozen=True)
class CruiseBandwidth:
    """A lower observer bandwidth while the reference moves fast (see the module doc)."""

    wo: float                   # [rad/s] observer bandwidth at and above ``speed_cruise``
    speed_full: float = 2e-3    # [m/s] |reference speed| at and below which the full wo
    speed_cruise: float = 6e-3  # [m/s] ... at and above which ``wo``; smooth between
    error_cruise: float = 5e-6  # [m] |estimated tracking error| at and below which ``wo`` ...
    error_full: float = 10e-6   # [m] ... and at and above which the full wo; smooth between
    innovation_full: float = 2e-6  # [m] a sample this far off is corrected with the full gain
    dwell: float = 5e-3         # [s] the shortest time from the full gain to the cruise one
                                # (back: at once)

    def __post_init__(self) -> None:
        for name in ("wo", "speed_cruise", "error_full", "innovation_full", "dwell"):
            require_positive(f"cruise.{name}", getattr(self, name))
        for name in ("speed_full", "error_cruise"):
            require_non_negative(f"cruise.{name}", getattr(self, name))
        if not self.speed_full < self.speed_cruise:
            raise ConfigError("cruise.speed_full", f"must be below speed_cruise "
                              f"({self.speed_cruise!r}), got {self.speed_full!r}")
        if not self.error_cruise < self.error_full:
            raise ConfigError("cruise.error_cruise", f"must be below error_full "
                              f"({self.error_full!r}), got {self.error_cruise!r}")

    def share(self, speed: float, error: float) -> float:
        """Share of the cruise gain at this |reference speed| and |estimated error|, 0 to 1:
        the product of a smoothstep of each (the ends written out: they are most cycles)."""
        speed, error = abs(speed), abs(error)
        if speed <= self.speed_full or error >= self.error_full:
            return 0.0
        s = 1.0 if speed >= self.speed_cruise else _smoothstep(
            (speed - self.speed_full) / (self.speed_cruise - self.speed_full))
        return s if error <= self.error_cruise else s * _smoothstep(
            (self.error_full - error) / (self.error_full - self.error_cruise))


def _smoothstep(s: float) -> float:
    """0 below 0, 1 above 1, 3s^2 - 2s^3 between (no kink at either end)."""
    if s <= 0.0:
        return 0.0
    if s >= 1.0:
        return 1.0
    return s * s * (3.0 - 2.0 * s)


@dataclass(frozen=True)
class ESOGains:
    """Observer bandwidth and backstepping gains; Table 1 are the defaults of the ``paper``
    preset."""

    observer: str = "discrete"   # "discrete" (current observer) or "continuous" (paper eq. 21)
    wo: float = 400.0 * math.pi  # observer bandwidth [rad/s]: all poles at -wo (z = e^{-wo Ts})
    k1: float = 200.0
    k2: float = 400.0
    k3: float = 400.0
    kd1: float = 100.0
    kd2: float = 100.0
    nu1: float = 1.0
    nu2: float = 1.0
    kd_max: float = math.inf     # cap on the nonlinear damping gain [1/s]
    damping: str = "sqrt"
    # Options beyond the paper (off in the ``paper`` preset; each module says why):
    friction: FrictionFeedforward | None = None   # known friction jerk along the reference
    disturbance_rate: bool = False   # ESO with a disturbance-rate state (discrete observer only)
    command_filter_hz: float = 0.0   # first-order command low-pass while moving [Hz] (0: none)
    innovation_deadband: float = 0.0  # ESO innovation within +-this is quantisation [m] (0: off)
    kd2_moving: float | None = None   # kd2 while the reference moves (None: kd2 always)
    limited_damping_rest: bool = False  # kd with d = 0 while the command is cut by the limits
    in_position: InPositionGains | None = None  # own gains within a window at rest (None: off)
    flow_feedforward: float = 0.0   # pump angle per piston travel [rad/m] along the reference
    innovation_deadband_moving: float | None = None  # the deadband while the reference moves
                                                     # (None: innovation_deadband always)
    k_moving: float | None = None   # k1 = k2 = k3 while the reference moves (None: k1, k2, k3)
    deadband_slope_moving: float = 0.0  # share of an innovation inside the deadband that
                                        # corrects while the reference moves (0: a hard band)
    cruise: CruiseBandwidth | None = None  # lower observer bandwidth at speed (None: off)
    deadband_slope_rest: float = 0.0  # as deadband_slope_moving, while the reference stands still
    g0_scale: float = 1.0   # the input gain the observer and the law assume, over the
                            # configured g0 (the "b0" of ADRC; see the module doc)

    def __post_init__(self) -> None:
        require_choice("observer", self.observer, OBSERVER_FORMS)
        require_choice("damping", self.damping, DAMPING_READINGS)
        if self.disturbance_rate and self.observer != "discrete":
            raise ConfigError("disturbance_rate", "is an option of the discrete observer")
        if self.innovation_deadband and self.observer != "discrete":
            raise ConfigError("innovation_deadband", "is an option of the discrete observer")
        for name in ("wo", "k1", "k2", "k3", "g0_scale"):
            require_positive(name, getattr(self, name))
        for name in ("kd1", "kd2", "nu1", "nu2", "command_filter_hz",
                     "innovation_deadband", "flow_feedforward"):
            require_non_negative(name, getattr(self, name))
        if not self.kd_max >= 0:
            raise ConfigError("kd_max", f"must be >= 0 (inf for no cap), got {self.kd_max!r}")
        for name in ("kd2_moving", "innovation_deadband_moving"):
            if getattr(self, name) is not None:
                require_non_negative(name, getattr(self, name))
        if self.k_moving is not None:
            require_positive("k_moving", self.k_moving)
        if self.innovation_deadband_moving is not None and self.observer != "discrete":
            raise ConfigError("innovation_deadband_moving", "is an option of the discrete observer")
        for name in ("deadband_slope_moving", "deadband_slope_rest"):
            share = getattr(self, name)
            if not 0.0 <= share <= 1.0:
                raise ConfigError(name, f"must be within [0, 1], got {share!r}")
            if share and self.observer != "discrete":
                raise ConfigError(name, "is an option of the discrete observer")
        if self.cruise is not None and (self.observer != "discrete" or self.disturbance_rate):
            raise ConfigError("cruise", "is an option of the four-state discrete observer")

    def damping_gain(self, e1: float, d: float, moving: bool = False) -> float:
        """The nonlinear damping gain kd(e1, d), capped at ``kd_max``."""
        kd2 = self.kd2_moving if moving and self.kd2_moving is not None else self.kd2
        if self.damping == "sqrt":
            kd = self.kd1 * math.sqrt(e1 * e1 + self.nu1) + kd2 * math.sqrt(d * d + self.nu2)
        elif self.damping == "quadratic":
            kd = self.kd1 * (e1 * e1 + self.nu1) + kd2 * (d * d + self.nu2)
        else:
            return 0.0
        return kd if kd < self.kd_max else self.kd_max


def _kd_values(lo: float, hi: float, count: int) -> list[float]:
    """Frozen damping gains spanning [lo, hi] for the linearised check."""
    if hi <= lo * (1 + 1e-9):
        return [lo]
    if lo > 0:
        return list(np.geomspace(lo, hi, count))
    return [0.0] + list(np.geomspace(max(hi * 1e-3, 1e-6), hi, count - 1))


def _moving(ref: RefSample) -> bool:
    """The reference moves (a plain step's jump has zero derivatives: it counts as at rest)."""
    return ref.dx != 0.0 or ref.ddx != 0.0 or ref.dddx != 0.0


class ESOBacksteppingController(PositionController):
    """The paper's proposed controller: ESO on position, backstepping law, nonlinear damping."""

    name = "eso"

    def __init__(self, gains: ESOGains, g0: float, ts: float, limits: CommandLimits,
                 model_delay: float = 0.0):
        super().__init__(ts, limits)
        require_positive("g0", g0)
        self.gains = gains
        self.g0 = g0 * gains.g0_scale
        self.observer = make_observer(self.g0, gains.wo, ts, model_delay, gains.observer,
                                      gains.disturbance_rate, gains.innovation_deadband)
        self.kd = 0.0
        self._frozen_kd: float | None = None
        fc = gains.command_filter_hz
        # Share of the step towards the law's command each period (1: no filter).
        self._filter_alpha = 1.0 - math.exp(-2.0 * math.pi * fc * ts) if fc > 0 else 1.0
        self._forced_moving: bool | None = None
        self._deadband_moving = gains.innovation_deadband_moving
        self._limited = False   # the last command was cut by the limits
        self._lateness = 0.0    # this period's command leaves that late (sends_late)
        self.in_position = False
        self._forced_in_position: bool | None = None
        ip = gains.in_position
        # within the window k3 + kd stays within what the rule allowed the moving gains
        self._kd_max_in_position = (max(0.0, gains.k3 + gains.kd_max - ip.k3)
                                    if ip is not None else gains.kd_max)
        if ip is not None and ip.kd_max is not None:
            self._kd_max_in_position = min(self._kd_max_in_position, ip.kd_max)
        self._cruise = gains.cruise   # its share in the observer's gain: observer.blend
        self._forced_blend: float | None = None
        if gains.cruise is not None:
            self.observer.set_cruise_bandwidth(gains.cruise.wo, gains.cruise.innovation_full)
            self._blend_step = ts / gains.cruise.dwell

    @property
    def gains(self) -> ESOGains:
        return self._gains

    @gains.setter
    def gains(self, gains: ESOGains) -> None:
        # what step reads of the (frozen) gains every period, taken once, again with every
        # new set (the commissioning's probe replaces them)
        self._gains = gains
        self._rate_switch = gains.disturbance_rate
        self._slopes = ((gains.deadband_slope_moving, gains.deadband_slope_rest)
                        if gains.deadband_slope_moving or gains.deadband_slope_rest else None)
        self._friction = gains.friction
        self._flow_feedforward = gains.flow_feedforward
        # damping_gain's square-root case as law writes it out: (kd1, nu1, kd2 at rest,
        # kd2 moving, nu2, kd_max)
        self._sqrt_damping = ((gains.kd1, gains.nu1, gains.kd2,
                               gains.kd2 if gains.kd2_moving is None else gains.kd2_moving,
                               gains.nu2, gains.kd_max)
                              if gains.damping == "sqrt" else None)

    def reset(self, y0: float, u0: float = 0.0) -> None:
        self.observer.reset(y0, u0)
        self.last_command = u0
        self.kd = self.gains.damping_gain(0.0, -self.g0 * u0)
        self.unlimited_command = u0
        self._limited = False
        self.in_position = False
        if self.gains.cruise is not None:
            self.observer.use_blend(0.0)

    def law(self, xhat, ref: RefSample, known_jerk: float = 0.0, moving: bool | None = None
            ) -> tuple[float, float]:
        """Eq. 28: the unlimited command and the damping gain used.

        ``known_jerk`` is the part of the lumped disturbance a model gives (friction
        feedforward): removed beside the estimate ``d``, which is then only the remainder.
        ``moving``: whether the reference moves, where the caller has it (step).
        """
        g = self._gains
        x1, x2, x3, d = xhat[:4]
        r, r1, r2, r3 = ref
        e1 = x1 - r
        if moving is None:
            moving = _moving(ref) if self._forced_moving is None else self._forced_moving
        ip = g.in_position
        if ip is not None and self._forced_in_position is None:
            limit = ip.window if not self.in_position else 2.0 * ip.window
            self.in_position = not moving and abs(e1) <= limit and (
                self.in_position or abs(x2) <= ip.speed_window)
        in_position = self.in_position if self._forced_in_position is None \
            else self._forced_in_position
        if in_position:
            k1, k2, k3 = ip.k1, ip.k2, ip.k3
        elif moving and g.k_moving is not None:
            k1 = k2 = k3 = g.k_moving
        else:
            k1, k2, k3 = g.k1, g.k2, g.k3
        e2 = x2 - (-k1 * e1 + r1)
        x2d_dot = -k1 * (x2 - r1) + r2
        e3 = x3 - (-k2 * e2 + x2d_dot)
        x2d_ddot = -k1 * (x3 - r2) + r3
        x3d_dot = -k2 * (x3 - x2d_dot) + x2d_ddot
        sqrt_damping = self._sqrt_damping
        if self._frozen_kd is not None:
            kd = self._frozen_kd
        elif sqrt_damping is not None:   # g.damping_gain written out: one call a period less
            kd1, nu1, kd2_rest, kd2_moving, nu2, kd_max = sqrt_damping
            dd = 0.0 if self._limited and g.limited_damping_rest else d
            kd = (kd1 * _sqrt(e1 * e1 + nu1)
                  + (kd2_moving if moving else kd2_rest) * _sqrt(dd * dd + nu2))
            if not kd < kd_max:
                kd = kd_max
            if in_position:
                kd = min(kd, self._kd_max_in_position)
        else:
            kd = g.damping_gain(e1, 0.0 if self._limited and g.limited_damping_rest else d,
                                moving)
            if in_position:
                kd = min(kd, self._kd_max_in_position)
        return (-(k3 + kd) * e3 + x3d_dot - d - known_jerk) / self.g0, kd

    def step(self, y: float | None, ref: RefSample, age: float = 0.0) -> float:
        moving = (ref.dx != 0.0 or ref.ddx != 0.0 or ref.dddx != 0.0   # (_moving, no call)
                  ) if self._forced_moving is None else self._forced_moving
        cruise, obs = self._cruise, self.observer
        if self._rate_switch:
            obs.use_rate(moving)
        if self._deadband_moving is not None and self._frozen_kd is None:
            obs.deadband = (self._deadband_moving if moving
                            else self._gains.innovation_deadband)
        slopes = self._slopes
        if slopes is not None:
            obs.deadband_slope = slopes[0] if moving else slopes[1]
        if cruise is not None and self._forced_blend is not None:
            obs.use_blend(self._forced_blend)
        xhat = obs.update(y, age)
        if cruise is not None and self._forced_blend is None:
            # the gain of the next update: towards the cruise share this reference speed and
            # this estimated error ask for at most at the dwell's rate, back to the full gain
            # at once (and the observer itself on a sample far off, DiscreteESO.update)
            target = cruise.share(ref.dx, xhat[0] - ref.x)
            blend = obs.blend   # 0 when the observer's gate took the full gain this update
            if target < blend:
                blend = target
            elif target > blend:
                blend = blend + self._blend_step
                if blend > target:
                    blend = target
            if blend != obs.blend:
                obs.use_blend(blend)
        known = self._friction.jerk(ref) if self._friction is not None else 0.0
        w, self.kd = self.law(xhat, ref, known, moving)
        flow = self._flow_feedforward * ref.dx   # kept out of the observer's input
        w += flow
        if self._filter_alpha < 1.0 and moving:
            # The filter's state is the command sent last: the observer sees what is sent,
            # so it knows the filter and the limits after it (no windup). Only while the
            # reference moves: at rest (steps, hold) its lag beside a damping gain at the cap
            # leaves no margin at one period of delay.
            w = self.last_command + self._filter_alpha * (w - self.last_command)
        # (_limit written out: one call a period)
        self.unlimited_command = w
        u = (self.limits.apply(w, self.last_command, self.ts, float(xhat[0]))
             if self._limits_on else w)
        self._limited = u != w
        # The observer's input is the command less the flow feedforward, plus the known jerk
        # in command units: it predicts with both, so its d estimates only what the models miss.
        obs.commit(u - flow + known / self.g0, self._lateness)
        self._lateness = 0.0
        self.last_command = u
        return u

    def skip_periods(self, periods: int) -> None:
        self.observer.skip(periods)

    def sends_late(self, lateness: float) -> None:
        self._lateness = lateness

    def estimates(self) -> tuple[float, float, float, float]:
        x = self.observer.xhat
        # The four-state estimate as it is where it holds floats: a numpy scalar (a sample or
        # command given as one) in any term of the chain's step or correction makes its first
        # element one too, and the reset state's elements are floats (DiscreteESO.reset).
        if type(x[0]) is float and len(x) == 4:
            return x
        return float(x[0]), float(x[1]), float(x[2]), float(x[3])

    # -- linearisation ------------------------------------------------------------------------
    def state_vector(self) -> np.ndarray:
        v = self.observer.state_vector()
        return np.append(v, self.last_command) if self._filter_alpha < 1.0 else v

    def load_state_vector(self, v: np.ndarray) -> None:
        if self._filter_alpha < 1.0:
            self.last_command = float(v[-1])
            v = v[:-1]
        self.observer.load_state_vector(v)

    def kd_range(self, e1_bound: float, d_bound: float, moving: bool | None = None
                 ) -> tuple[float, float]:
        """Smallest and largest damping gain over |e1| <= e1_bound, |d| <= d_bound, with the
        reference moving or at rest (None: either)."""
        g = self.gains
        modes = (False, True) if moving is None else (moving,)
        return (min(g.damping_gain(0.0, 0.0, m) for m in modes),
                max(g.damping_gain(e1_bound, d_bound, m) for m in modes))

    def linearisation_points(self, e1_bound: float = 1e-3, d_bound: float = 1000.0,
                             count: int = 6) -> list[tuple[str, contextlib.AbstractContextManager]]:
        g = self.gains
        if not (g.disturbance_rate or g.kd2_moving is not None or g.command_filter_hz
                or g.k_moving is not None or g.cruise is not None):
            points = [(f"kd={kd:.4g}", self._frozen(kd))
                      for kd in _kd_values(*self.kd_range(e1_bound, d_bound), count)]
        else:
            # Each mode over its own range: moving (rate state, kd2_moving, command filter,
            # k_moving; the cruise bandwidth's blend at both ends and half way), at rest. The
            # full bandwidth's points keep the plain label (the moving mode of the
            # commissioning's reference model, eha_hil.commissioning.frequency).
            blends = (0.0, 0.5, 1.0) if g.cruise is not None else (None,)
            points = [(f"kd={kd:.4g}, {'moving' if moving else 'at rest'}"
                       + (f", cruise share {blend:g}" if moving and blend else ""),
                       self._frozen(kd, moving, blend=blend if moving else None))
                      for moving in (True, False)
                      for blend in (blends if moving else (None,))
                      for kd in _kd_values(*self.kd_range(e1_bound, d_bound, moving), count)]
        return points

    def check_points(self) -> list[tuple[str, contextlib.AbstractContextManager]]:
        """The law's points, then the in-position window's: its gains at rest, kd over its
        range there (|e1| within the window)."""
        points = self.linearisation_points()
        ip = self.gains.in_position
        if ip is not None:
            lo, hi = self.kd_range(2.0 * ip.window, 1000.0, False)
            lo = min(lo, self._kd_max_in_position)   # a cap below the range: kd is the cap
            points += [(f"kd={kd:.4g}, in position", self._frozen(kd, False, True))
                       for kd in _kd_values(lo, min(hi, self._kd_max_in_position), 6)]
        return points

    @contextlib.contextmanager
    def _frozen(self, kd: float, moving: bool | None = None, in_position: bool = False,
                blend: float | None = None):
        """The linear part: kd frozen, the observer mode, the gain set (in position or
        not) and the cruise share (None: 0, at rest) fixed, and the innovation deadband open,
        as it is for innovations beyond it (the cruise's gate on large ones off)."""
        obs = self.observer
        saved = (self._frozen_kd, self._forced_moving, obs.deadband,
                 self._forced_in_position, self._forced_blend, obs.innovation_full)
        self._frozen_kd = float(kd)
        self._forced_moving = moving
        self._forced_in_position = in_position
        self._forced_blend = 0.0 if blend is None else float(blend)
        obs.deadband = 0.0
        obs.innovation_full = math.inf   # the probes' unit samples: no gate, the share as set
        try:
            yield
        finally:
            (self._frozen_kd, self._forced_moving, obs.deadband,
             self._forced_in_position, self._forced_blend, obs.innovation_full) = saved
