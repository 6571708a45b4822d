"""Closed-loop frequency response: measured by correlation, predicted by the sampled loop.

Measurement (:func:`fundamental`): over whole periods of a stepped sine, each signal is fitted
by least squares with ``c0 + c1*t + a*cos(wt) + b*sin(wt)`` (the linear term takes the slow
drift of friction stick-slip off the fundamental). The response is the ratio of the complex
amplitudes of position and reference at the same instants (the sample instants); the plant's
response, command to position, is the ratio of the position's to the command's, both driven
by the reference, which no loop noise is correlated with (the indirect closed-loop estimate:
``P = T_yr / T_ur``; a plain ratio of spectra of loop signals would be biased by the feedback
of noise). ``coherence`` is the part of the response's variance at the fundamental (1: a
pure sine; the rest is harmonics, noise and quantisation).

Model (:func:`closed_loop_response`): the loop the stability check builds
(:func:`eha_hil.control.stability.closed_loop_matrix`: nominal plant with zero-order hold and
delay, the controller probed as a linear system) with the reference as its input, the
controller's reference path probed the same way (a deep copy of the controller stepped with
unit reference samples, limits off, the damping gain frozen).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from eha_hil.control.backstepping import ESOBacksteppingController
from eha_hil.control.base import DiscreteLinearModel, PositionController
from eha_hil.control.discretise import zoh_delayed
from eha_hil.control.references import RefSample
from eha_hil.control.stability import LinearPlant, closed_loop_matrix


def fundamental(t: np.ndarray, x: np.ndarray, omega: float) -> tuple[complex, float]:
    """(complex amplitude ``b + j a`` of ``a*cos + b*sin``, share of the AC variance in it).

    With this convention ``X = |X| e^{j phi}`` for ``x = |X| sin(w t + phi)``.
    """
    tc = t - t.mean()
    basis = np.column_stack([np.ones_like(t), tc, np.cos(omega * t), np.sin(omega * t)])
    coef, *_ = np.linalg.lstsq(basis, x, rcond=None)
    a, b = coef[2], coef[3]
    ac = x - coef[0] - coef[1] * tc
    power = float(np.mean(ac * ac))
    share = (0.5 * (a * a + b * b) / power) if power > 0 else 0.0
    return complex(b, a), min(1.0, share)


def db(x: complex | float) -> float:
    return 20.0 * math.log10(abs(x)) if abs(x) > 0 else -math.inf


def deg(x: complex) -> float:
    return math.degrees(math.atan2(x.imag, x.real))


def unwrap_deg(phases: list[float]) -> list[float]:
    return list(np.degrees(np.unwrap(np.radians(phases))))


@dataclass(frozen=True)
class ReferenceModel:
    """``xi[k] = A xi[k-1] + B y[k] + E r[k];  u[k] = C xi[k-1] + D y[k] + F r[k]`` with
    ``r = (x, dx, ddx, dddx)`` of the reference at the deadline."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: float
    e: np.ndarray
    f: np.ndarray


def reference_model(controller: PositionController, age: float, disturbance: float = 0.0
                    ) -> ReferenceModel:
    """The controller as a linear system, its reference path included.

    Probes a deep copy as :meth:`PositionController.linear_models` does, with unit reference
    samples besides the unit states and measurement. The ESO controller's damping gain is
    frozen where a lumped disturbance of ``disturbance`` puts it (at zero error): the median
    estimate of a run gives the median gain it ran with, the gain being monotonic in |d|.
    """
    probe = copy.deepcopy(controller)
    n = probe.state_vector().size
    if isinstance(probe, ESOBacksteppingController):
        points = probe.linearisation_points(0.0, abs(disturbance), 2)
        # a sweep's reference moves: the law's moving mode where it has one of its own
        moving = [p for p in points if p[0].endswith(", moving")]
        _, frozen = (moving or points)[-1]
        # the friction feedforward is no linear path: about zero speed its slope is the
        # stick band's, (a0 + a1)/v_sign, where a sweep's reference hardly ever is
        probe.gains = dataclasses.replace(probe.gains, friction=None)
    else:
        _, frozen = probe.linearisation_points()[0]
    with frozen, probe._without_limits():
        a, b, c, d = probe.probed_matrices(age)
        e, f = np.zeros((n, 4)), np.zeros(4)
        for j in range(4):
            unit = [0.0] * 4
            unit[j] = 1.0
            probe.load_state_vector(np.zeros(n))
            f[j] = probe.step(0.0, RefSample(*unit), age)
            e[:, j] = probe.state_vector()
    return ReferenceModel(a, b, c, d, e, f)


def closed_loop_response(plant: LinearPlant, ctrl: ReferenceModel, ts: float, delay: float,
                         age: float, freqs_hz) -> np.ndarray:
    """Reference to position at the sample instants, at each frequency (complex).

    The loop is ``closed_loop_matrix`` (whose state is the plant at the sample instant, the
    controller, the commands in flight); the reference enters where the controller takes it,
    at the deadline, ``age`` after the sample: so the ratio is taken against the reference
    at the sample instant, as measured, by the factor ``exp(j w age)``.
    """
    linear = DiscreteLinearModel(ctrl.a, ctrl.b, ctrl.c, ctrl.d, "reference")
    m = closed_loop_matrix(plant, linear, ts, delay + age)
    _, gammas = zoh_delayed(plant.a, plant.b, ts, delay + age)
    n_p, n_c = plant.a.shape[0], ctrl.b.size
    n = m.shape[0]
    # The reference's column: u[k] = F r[k] acts as the newest command, xi moves by E r[k].
    inputs = np.zeros((n, 4))
    inputs[:n_p] = np.outer(gammas[0][:, 0], ctrl.f)
    inputs[n_p:n_p + n_c] = ctrl.e
    if n > n_p + n_c:
        inputs[n_p + n_c] = ctrl.f
    out = np.zeros(n)
    out[:n_p] = plant.c[0]
    result = []
    for f_hz in np.atleast_1d(freqs_hz):
        w = 2 * math.pi * f_hz
        z = np.exp(1j * w * ts)
        r = np.array([1.0, 1j * w, -(w * w), -1j * w**3])
        x = np.linalg.solve(z * np.eye(n) - m, inputs @ r)
        # x is the state at k for r[k] = e^{jwkTs}: position at k against r at k (z^0), plus
        # the age between the sample and the deadline at which r was taken.
        result.append(complex(out @ x) * np.exp(1j * w * age))
    return np.array(result)


def plant_response(plant: LinearPlant, ts: float, delay: float, freqs_hz) -> np.ndarray:
    """Command (held from ``delay`` after the deadline) to position at the deadline."""
    phi, gammas = zoh_delayed(plant.a, plant.b, ts, delay)
    n = phi.shape[0]
    out = []
    for f_hz in np.atleast_1d(freqs_hz):
        z = np.exp(2j * math.pi * f_hz * ts)
        g = sum(gm[:, 0] * z ** (-j) for j, gm in enumerate(gammas))
        out.append(complex(plant.c[0] @ np.linalg.solve(z * np.eye(n) - phi, g)))
    return np.array(out)


def bandwidth(freqs: list[float], gains_db: list[float], level_db: float = -3.0
              ) -> float | None:
    """First frequency where the gain falls below ``level_db``, interpolated in log f."""
    for i in range(1, len(freqs)):
        g0, g1 = gains_db[i - 1], gains_db[i]
        if g0 >= level_db > g1:
            u = (g0 - level_db) / (g0 - g1)
            return float(math.exp(math.log(freqs[i - 1]) + u * math.log(freqs[i] / freqs[i - 1])))
    return None


# -- the sweep's result ------------------------------------------------------------------------
def analyse_sweep(rows: np.ndarray, plan, controller: PositionController, plant: LinearPlant,
                  transport_delay: float) -> dict:
    """Measured points, model, plant estimate, bandwidth and peak, from the gateway's rows.

    ``rows``: the controlled cycles (encoder sample, its age, the reference at its instant,
    the command sent, the observer's disturbance estimate). Frequencies whose measurement
    window was not reached (a stopped run) are left out. The model is evaluated at each
    measured frequency with the damping gain frozen where the run's median disturbance
    estimate put it, at the run's median sample age.
    """
    sampled = rows[np.isfinite(rows["y"])]
    t_s = sampled["t_scn"] - sampled["age"]
    t_c = rows["t_scn"]
    age = float(np.median(sampled["age"])) if sampled.size else 0.0
    ts = controller.ts
    points, model, plant_points = [], [], []
    for f, t0, t1 in zip(plan.freqs, plan.t_measure, plan.t_end):
        in_s = (t_s >= t0) & (t_s < t1)
        in_c = (t_c >= t0) & (t_c < t1)
        if t_s.size == 0 or t_s[-1] < t1 - 2 * ts or in_s.sum() < 8:
            continue
        w = 2 * math.pi * f
        y, coherence = fundamental(t_s[in_s], sampled["y"][in_s], w)
        r, _ = fundamental(t_s[in_s], sampled["ref_sample"][in_s], w)
        u, _ = fundamental(t_c[in_c], rows["command"][in_c], w)
        g = y / r
        d_op = float(np.median(np.abs(sampled["d"][in_s]))) if np.isfinite(
            sampled["d"][in_s]).any() else 0.0
        ctrl = reference_model(controller, age, d_op)
        g_model = closed_loop_response(plant, ctrl, ts, transport_delay, age, [f])[0]
        # y at the sample instants, u at the deadlines: their own time bases above
        p = y / u
        p_model = plant_response(plant, ts, transport_delay, [f])[0]
        points.append({"f_hz": f, "gain_db": db(g), "phase_deg": deg(g),
                       "coherence": coherence, "amplitude_m": abs(r)})
        model.append({"f_hz": f, "gain_db": db(g_model), "phase_deg": deg(g_model)})
        plant_points.append({"f_hz": f, "gain_db": db(p), "phase_deg": deg(p),
                             "model_gain_db": db(p_model), "model_phase_deg": deg(p_model)})
    for series in (points, model):
        for pt, ph in zip(series, unwrap_deg([pt["phase_deg"] for pt in series])):
            pt["phase_deg"] = ph
    freqs = [pt["f_hz"] for pt in points]
    return {"points": points, "model": model,
            "bandwidth_hz": bandwidth(freqs, [pt["gain_db"] for pt in points]),
            "peak_db": max((pt["gain_db"] for pt in points), default=None),
            "model_bandwidth_hz": bandwidth(freqs, [pt["gain_db"] for pt in model]),
            "model_peak_db": max((pt["gain_db"] for pt in model), default=None),
            "plant": plant_points, "sample_age_s": age}
