#!/usr/bin/env python3
"""In-position gains of a rate preset: a search on the loop about the piston at rest.

At rest the piston sits in the stick band: the smoothed Coulomb and Stribeck friction acts as a
viscous damper of ``(a0 + a1)/v_sign`` (5e5 N s/m on the realistic plant), chamber B is held
at the charge pressure by the check valves and the drive's speed loop lags by ``tau_w``. The
closed loop about that linear plant has the hunting of the ``hold`` scenario as its slowest
oscillatory mode (1.4 Hz, damping ratio 0.05 with the moving gains at 1 kHz). The search runs
the backstepping gains (k1, k2, k3) of the in-position window over a grid and ranks them by the
decay rate of the slowest mode on that plant, keeping only those stable on it and on the
hydraulic model of the check with the input gain x0.5..x1.5, without delay and with one period
of delay (the window's damping gain over its range).

    python tools/dev/in_position_design.py --rate 1000
    python tools/dev/in_position_design.py --rate 2000 --top 5
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import sys
from multiprocessing import Pool

import numpy as np

from eha_hil.control.backstepping import InPositionGains
from eha_hil.control.factory import make_controller
from eha_hil.control.gains import design_for_rate
from eha_hil.control.stability import (
    LinearPlant,
    closed_loop_matrix,
    hydraulic_plant,
    spectral_radius,
)
from eha_hil.model import PlantConfig
from eha_hil.simulation import SimulationConfig
from sim_target.plant import EHAPlant

GRID = (5.0, 10.0, 20.0, 40.0, 80.0, 160.0, 320.0, 480.0)
INPUT_GAINS = (0.5, 1.0, 1.5)


def stick_band_plant(c: PlantConfig) -> LinearPlant:
    """Eq. 1 about rest in the stick band, with chamber B on the charge circuit and the drive's
    speed lag: states [xp, xv, PA, PB, motor speed]."""
    va, vb = c.VA0, c.VB0
    damping = c.b + c.a2 + (c.a0 + c.a1) / c.v_sign
    a = np.array([
        [0.0, 1.0, 0.0, 0.0, 0.0],
        [-c.k / c.m, -damping / c.m, c.SA / c.m, -c.SB / c.m, 0.0],
        [0.0, -c.beta * c.SA / va, -c.beta * c.Cp / va, c.beta * c.Cp / va, c.beta * c.Dp / va],
        [0.0, c.beta * c.SB / vb, c.beta * c.Cp / vb, -c.beta * (c.Cp + c.Kcv) / vb,
         -c.beta * c.Dp / vb],
        [0.0, 0.0, 0.0, 0.0, -1.0 / c.tau_w]])
    b = np.array([[0.0], [0.0], [0.0], [0.0], [1.0 / c.tau_w]])
    return LinearPlant(a, b, np.array([[1.0, 0.0, 0.0, 0.0, 0.0]]), "stick band")


def _scaled(p: LinearPlant, gain: float) -> LinearPlant:
    return LinearPlant(p.a, p.b * gain, p.c, f"{p.label} x{gain:g}")


def decay_rates(rate_hz: float, gains: InPositionGains | None) -> tuple[float, float]:
    """(slowest decay rate on the nominal stick-band plant, worst over every plant and delay)
    [1/s] of the window's gains (None: the moving gains); negative when unstable."""
    cfg = SimulationConfig(rate_hz=rate_hz, plant=PlantConfig.preset("realistic"))
    base = design_for_rate(rate_hz, "basic" if gains is None else "")
    preset = dataclasses.replace(base, eso=dataclasses.replace(base.eso, in_position=gains))
    stick = stick_band_plant(cfg.plant)
    hydraulic = hydraulic_plant(*EHAPlant(cfg.plant).linearise(0.0))
    nominal, worst = np.inf, np.inf
    for delay in (0.0, 1.0 / rate_hz):
        ctl = make_controller("eso", preset, rate_hz, cfg.g0, cfg.limits, delay)
        models = [m for m in ctl.linear_models()
                  if gains is None or "in position" in m.label]
        for model in (models[0], models[-1]):           # kd at both ends of its range
            plants = [_scaled(hydraulic, g) for g in INPUT_GAINS]
            if delay == 0.0:
                plants += [_scaled(stick, g) for g in INPUT_GAINS]
            for plant in plants:
                radius = spectral_radius(closed_loop_matrix(plant, model, 1.0 / rate_hz, delay))
                decay = -np.log(radius) * rate_hz
                worst = min(worst, decay)
                if plant.label == "stick band x1" and delay == 0.0:
                    nominal = min(nominal, decay)
    return nominal, worst


def _score(job):
    rate, ks = job
    return ks, decay_rates(rate, InPositionGains(*ks))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--top", type=int, default=8)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    jobs = [(args.rate, ks) for ks in itertools.product(GRID, GRID, GRID)]
    with Pool(args.jobs) as pool:
        results = pool.map(_score, jobs)
    stable = sorted((r for r in results if r[1][1] > 0), key=lambda r: -r[1][0])
    moving = decay_rates(args.rate, None)
    print(f"{args.rate:g} Hz; slowest decay rate [1/s] on the stick-band plant (nominal) and "
          f"worst over input gain x0.5..x1.5 and 0-1 period of delay")
    print(f"  moving gains (no window): nominal {moving[0]:.2f}, worst {moving[1]:.2f}")
    for (k1, k2, k3), (nominal, worst) in stable[:args.top]:
        print(f"  k1 {k1:5g}  k2 {k2:5g}  k3 {k3:5g}:  nominal {nominal:6.2f}  worst {worst:6.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
