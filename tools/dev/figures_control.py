#!/usr/bin/env python3
"""What the default gain preset adds to the paper's structure, drawn: the control-design
figure of docs/control-design.md (docs/control-design.png).

Four presets on the realistic plant at 1 kHz: ``1khz-basic`` (the paper's structure), ``1khz``
(the default: the quantisation-aware update, the flow and friction feedforward with the moving
gains, the wider friction band and the soft deadband while moving, the observer bandwidth
scheduled on the reference and the soft deadband at rest), ``1khz-no-cruise-no-rest-slope``
(the default without those last two: what they buy) and ``1khz-plus`` (friction feedforward,
disturbance-rate state, command filter). Four panels: the sine's tracking error around the
velocity reversal at 3 s; the spectrum of its command after 1 s; the ``hold`` scenario (6 s,
the hunting at rest) of the first three, the default with its in-position window; and the step
on the paper plant with the bulk modulus x1.5 and half a period of delay, where the damping
gain's e1 part (``-basic`` keeps it) locks the loop into a limit cycle between the command
limits.

    python tools/dev/figures_control.py            # writes docs/control-design.png
    python tools/dev/figures_control.py --out f.png --rate 2000
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
from scipy.signal import welch

from eha_hil.control.gains import PRESETS
from eha_hil.simulation import SimulationConfig, simulate
from sim_target.plant import PlantConfig

ROOT = Path(__file__).resolve().parents[2]      # the repository (this file: tools/dev/)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "control-design.png",
                    help="the PNG written (default: docs/control-design.png in this tree)")
    ap.add_argument("--rate", type=float, default=1000.0)
    args = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    khz = f"{args.rate / 1000:g}khz"
    reduced = f"{khz}-no-cruise-no-rest-slope"
    default = PRESETS[khz]
    PRESETS[reduced] = dataclasses.replace(default, name=reduced, eso=dataclasses.replace(
        default.eso, cruise=None, deadband_slope_rest=0.0))
    fig, (ax_e, ax_s, ax_h, ax_l) = plt.subplots(1, 4, figsize=(19, 3.6))
    for gains in (f"{khz}-basic", reduced, khz, f"{khz}-plus"):
        r = simulate(SimulationConfig(scenario="sine", rate_hz=args.rate, gains=gains,
                                      duration=10.0, plant=PlantConfig.preset("realistic")))
        s = r.summary()
        label = (f"{gains}: RMS {s['rms_error_m'] * 1e6:.1f} um, max "
                 f"{s['max_error_m'] * 1e6:.1f} um, HF {s['command_hf_rms_rad_s']:.2f} rad/s")
        near = (r.t > 2.9) & (r.t < 3.2)
        ax_e.plot(r.t[near], r.error[near] * 1e6, label=label)
        f, p = welch(r.command[r.t >= 1.0], fs=args.rate, nperseg=1024)
        ax_s.semilogy(f, np.sqrt(p), label=gains)
    ax_e.set(xlabel="t [s]", ylabel="error [um]", title="error at the reversal at t = 3 s")
    ax_e.legend(fontsize=7)
    ax_s.axvline(20.0, color="grey", lw=0.8, ls="--")
    ax_s.set(xlabel="f [Hz]", ylabel="command [rad/s/sqrt(Hz)]",
             title="command spectrum after 1 s (dashed: 20 Hz)")
    ax_s.legend(fontsize=7)
    for gains in (f"{khz}-basic", reduced, khz):
        r = simulate(SimulationConfig(scenario="hold", rate_hz=args.rate, gains=gains,
                                      duration=6.0, plant=PlantConfig.preset("realistic")))
        pp = r.summary()["position_pp_m"]
        ax_h.plot(r.t, r.error * 1e6, label=f"{gains}: peak to peak after 1 s {pp * 1e6:.1f} um")
    ax_h.axvline(1.0, color="grey", lw=0.8, ls="--")
    ax_h.set(xlabel="t [s]", ylabel="position - start [um]", ylim=(-15, 15),
             title="hold: hunting at rest (dashed: 1 s)")
    ax_h.legend(fontsize=7)
    for gains in (f"{khz}-basic", khz):
        # check=False: the check refuses -basic here (the limit cycle drawn)
        r = simulate(SimulationConfig(scenario="step", rate_hz=args.rate, gains=gains,
                                      duration=5.0, delay=0.5 / args.rate, check=False,
                                      plant=PlantConfig.preset("paper", beta=1.5 * 1.8e9)))
        ax_l.plot(r.t, r.xp * 1e3, label=gains, lw=0.8)
    ax_l.set(xlabel="t [s]", ylabel="position [mm]",
             title="step, paper plant, beta x1.5, delay 0.5 Ts")
    ax_l.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(args.out, dpi=90)
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
