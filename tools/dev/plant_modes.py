#!/usr/bin/env python3
"""Operating points and open-loop modes of the realistic plant (docs/control-design.md):
steady motion at a speed and load, and the eigenvalues of the plant's Jacobian there
(position, speed, both chamber pressures; the drive's speed lag left out), to tell where the
plant itself is unstable and the controller must hold it.

    python tools/dev/plant_modes.py
    python tools/dev/plant_modes.py --load 0 --speed 0.02 --speed -0.02

A positive eigenvalue is an open-loop unstable mode: without load the charge circuit's
check-valve change-over puts one on every motion towards +x.
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np
from scipy.optimize import fsolve

from sim_target.plant import EHAPlant, PlantConfig

STEPS = (1e-7, 1e-7, 10.0, 10.0)   # finite-difference steps: m, m/s, Pa, Pa


def operating_points(load: float, speed: float) -> list[tuple[float, float, float, np.ndarray]]:
    """(pump speed, PA, PB, eigenvalues) of each steady motion found at ``speed``."""
    c = PlantConfig.preset("realistic", FL=load, tau_w=0.0)
    f = EHAPlant(c)._derivative_realistic

    def residual(z):
        w, pa, pb = z
        d = f(0.0, speed, pa, pb, w, w, load)
        return [d[1] * c.m, d[2] / 1e9, d[3] / 1e9]

    guesses = [(speed * c.SA / c.Dp, 1.2e6, 1.0e6), (speed * c.SB / c.Dp, 1.0e6, 1.5e6),
               (1.0, 3e6, 1e6), (-1.0, 1e6, 2e6), (speed * c.SA / c.Dp + 10.0, 1.13e6, 1.0e6)]
    found = []
    for guess in guesses:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            z, _, ok, _ = fsolve(residual, guess, full_output=True)
        if ok != 1 or max(abs(r) for r in residual(z)) > 1e-6:
            continue
        w, pa, pb = z
        if any(abs(w - o[0]) < 1e-3 and abs(pa - o[1]) < 10 for o in found):
            continue
        x0 = np.array([0.0, speed, pa, pb])
        jac = np.zeros((4, 4))
        for j, h in enumerate(STEPS):
            up, down = x0.copy(), x0.copy()
            up[j] += h
            down[j] -= h
            jac[:, j] = (np.array(f(*up, w, w, load)[:4])
                         - np.array(f(*down, w, w, load)[:4])) / (2 * h)
        found.append((w, pa, pb, np.linalg.eigvals(jac)))
    return found


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--load", type=float, action="append", help="load force [N] (repeatable)")
    ap.add_argument("--speed", type=float, action="append", help="piston speed [m/s]")
    args = ap.parse_args()
    loads = args.load or [200.0, 0.0]
    speeds = args.speed or [0.0, 1e-5, 5e-3, 0.02, -0.02]
    for load in loads:
        for speed in speeds:
            for w, pa, pb, ev in operating_points(load, speed):
                slow = sorted(ev, key=lambda e: -e.real)[:3]
                print(f"load {load:6.0f} N  speed {speed * 1e3:7.2f} mm/s  pump {w:7.2f} rad/s  "
                      f"PA {pa / 1e6:.3f}  PB {pb / 1e6:.3f} MPa  modes "
                      + ", ".join(f"{e.real:8.1f}{e.imag:+7.1f}j" for e in slow))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
