"""Sensitivity peaks of the sampled loop: Ms and Mt, the robustness figures of a linear design.

The loop is the one the stability check builds (:mod:`eha_hil.control.stability`): the plant
sampled with a zero-order hold and the loop's delay, the controller as the discrete linear
system its ``step`` is at each of its check points. Broken at the measurement,

    K(z) = C (zI - A)^-1 B + D      (controller, position sample to command)
    P(z)                            (plant, command to position at the next sample)
    S = 1 / (1 - K P),  T = 1 - S   (sensitivity, complementary sensitivity)

``Ms = max |S|`` is the inverse of the distance of the Nyquist curve to -1: Ms <= 2 (6 dB)
guarantees a gain margin of at least 2 and a phase margin of at least 29 deg. ``Mt = max |T|``
is the resonance of the feedback loop itself: an undamped mode of the plant that the loop
leaves undamped shows in it first. Both are taken as the worst over the controller's
operating points (the nonlinear damping gain frozen over its range, each mode of a scheduled
law), over a log grid to 0.99 of the Nyquist frequency refined about the peak.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from eha_hil.model import PlantConfig, linearise

from .base import DiscreteLinearModel, PositionController
from .discretise import zoh_delayed
from .stability import LinearPlant, held_chamber_plant, hydraulic_plant

GRID_POINTS = 400
LOW_HZ = 0.05


@dataclass(frozen=True)
class Margins:
    ms_db: float                # peak of |S| [dB]
    mt_db: float                # peak of |T| [dB]
    ms_hz: float                # where
    mt_hz: float
    ms_at: str                  # the plant model and operating point of each peak
    mt_at: str

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def controller_response(model: DiscreteLinearModel, z: np.ndarray) -> np.ndarray:
    """K(z) of ``xi[k] = A xi[k-1] + B y[k]; u[k] = C xi[k-1] + D y[k]``."""
    n = model.a.shape[0]
    if n == 0:
        return np.full(z.shape, complex(model.d))
    # one batched solve over every frequency: (zI - A) x = B
    x = np.linalg.solve(z[:, None, None] * np.eye(n) - model.a, np.broadcast_to(
        model.b.astype(complex), (z.size, n))[..., None])[..., 0]
    return x @ model.c + model.d


def plant_frequency_response(plant: LinearPlant, ts: float, delay: float, z: np.ndarray
                             ) -> np.ndarray:
    """Command (held from ``delay`` after the deadline) to position at the deadline."""
    phi, gammas = zoh_delayed(plant.a, plant.b, ts, delay)
    n = phi.shape[0]
    rhs = sum(np.outer(z ** (-j), g[:, 0]) for j, g in enumerate(gammas))   # (F, n)
    x = np.linalg.solve(z[:, None, None] * np.eye(n) - phi, rhs[..., None])[..., 0]
    return x @ plant.c[0]


def _peaks(models: list[DiscreteLinearModel], plant: LinearPlant, ts: float, delay: float,
           freqs: np.ndarray) -> list[tuple[float, float, float, float, str]]:
    z = np.exp(2j * math.pi * freqs * ts)
    p = plant_frequency_response(plant, ts, delay, z)
    out = []
    for model in models:
        s = 1.0 / (1.0 - controller_response(model, z) * p)
        t = 1.0 - s
        i, j = int(np.argmax(np.abs(s))), int(np.argmax(np.abs(t)))
        out.append((float(np.abs(s[i])), float(freqs[i]), float(np.abs(t[j])),
                    float(freqs[j]), model.label))
    return out


def loop_margins(controller: PositionController, plants: list[LinearPlant], delay: float,
                 sample_age: float = 0.0) -> Margins:
    """Worst Ms and Mt of the loop over ``plants`` and the controller's check points.

    ``delay`` runs from the deadline to the command acting; samples are ``sample_age`` older
    than the deadline (as :func:`eha_hil.control.stability.assess`)."""
    return model_margins(controller.linear_models(sample_age), plants, controller.ts,
                         delay + sample_age)


def model_margins(models: list[DiscreteLinearModel], plants: list[LinearPlant], ts: float,
                  delay: float) -> Margins:
    """Worst Ms and Mt over the controller's linear ``models`` and ``plants``; ``delay`` from
    the sample to the command acting."""
    nyquist = 0.5 / ts
    grid = np.geomspace(LOW_HZ, 0.99 * nyquist, GRID_POINTS)
    best_s = (0.0, 0.0, "", "")
    best_t = (0.0, 0.0, "", "")
    for plant in plants:
        for ms, fs, mt, ft, label in _peaks(models, plant, ts, delay, grid):
            if ms > best_s[0]:
                best_s = (ms, fs, plant.label, label)
            if mt > best_t[0]:
                best_t = (mt, ft, plant.label, label)
    # refine each peak on a fine grid about it (a lightly damped mode is narrow)
    ms, fs = _refine(models, plants, best_s, ts, delay, nyquist, 0)
    mt, ft = _refine(models, plants, best_t, ts, delay, nyquist, 2)
    return Margins(_db(ms), _db(mt), fs, ft, f"{best_s[2]} plant, {best_s[3]}",
                   f"{best_t[2]} plant, {best_t[3]}")


def _refine(models, plants, best, ts, delay, nyquist, which) -> tuple[float, float]:
    peak, f, plant_label, point = best
    if f <= 0.0:
        return peak, f
    plant = next(p for p in plants if p.label == plant_label)
    model = [m for m in models if m.label == point]
    step = (0.99 * nyquist / LOW_HZ) ** (1.0 / (GRID_POINTS - 1))
    fine = np.geomspace(max(LOW_HZ, f / step), min(0.99 * nyquist, f * step), 41)
    row = _peaks(model, plant, ts, delay, fine)[0]
    return (row[which], row[which + 1]) if row[which] > peak else (peak, f)


def _db(x: float) -> float:
    return 20.0 * math.log10(x) if x > 0 else -math.inf


def loop_plants(plant_config: PlantConfig, xp: float = 0.0) -> list[LinearPlant]:
    """The linear models of a plant the margins are taken on, about ``xp`` (default
    mid-stroke): eq. 1 with the drive's speed lag, and on the realistic plant also with
    chamber B held by the charge circuit, last (where the piston is when it moves against a
    load: the real input gain about half of g0, the hydraulic mode at 17 Hz instead of 22;
    the model a sweep of the realistic plant is compared with)."""
    c = plant_config
    a, b, cm = linearise(c, xp)
    if c.fidelity == "realistic" and c.tau_w > 0.0:
        n = a.shape[0]
        a_l = np.zeros((n + 1, n + 1))
        a_l[:n, :n], a_l[:n, n], a_l[n, n] = a, b[:, 0], -1.0 / c.tau_w
        b_l = np.zeros((n + 1, 1))
        b_l[n, 0] = 1.0 / c.tau_w
        c_l = np.zeros((1, n + 1))
        c_l[0, 0] = 1.0
        a, b, cm = a_l, b_l, c_l
    plants = [hydraulic_plant(a, b, cm)]
    if c.fidelity == "realistic" and c.tau_w > 0.0:
        plants.append(held_chamber_plant(c, xp=xp)._replace(label="held chamber"))
    return plants
