"""``eha-hil simulate``: the offline closed loop, no bus and no clock."""

from __future__ import annotations

import argparse
import sys

import numpy as np

from eha_hil.simulation import SimulationConfig, SimulationResult, simulate

from .common import (
    add_loop_options,
    command_limits,
    finite_float,
    format_um,
    non_negative_float,
    non_negative_int,
    offline_rate_hz,
    output_file,
    plant_config,
    positive_float,
    print_json,
    require_a_period,
)

EPILOG = """\
examples:
  eha-hil simulate --scenario sine --json
  eha-hil simulate --controller pid --plant paper --plot pid.png
  eha-hil simulate --gains paper --rate 100000 --plant paper --w-max inf   (the paper's design)
  eha-hil simulate --gains paper --no-check --duration 1   (what the check refuses, at 1 kHz)

exit status: 0 ran, 2 bad configuration, 3 refused by the stability check (message on stderr)
"""


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="offline closed loop: controller sampled, plant integrated",
                       description=__doc__, epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    add_loop_options(p, rate_type=offline_rate_hz)
    p.add_argument("--delay", type=non_negative_float, default=0.0, metavar="S",
                   help="transport delay from sampling to the command acting (default 0)")
    p.add_argument("--model-delay", type=non_negative_float, default=None, metavar="S",
                   help="delay the observer assumes (default: --delay)")
    p.add_argument("--beta-scale", type=positive_float, default=1.0, metavar="X",
                   help="true bulk modulus over nominal (the controller keeps the nominal g0)")
    p.add_argument("--load", type=finite_float, default=None, metavar="N", help="load force FL")
    p.add_argument("--noise", type=non_negative_float, default=None, metavar="M",
                   help="encoder noise, standard deviation [m] (default: the plant's, 0)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="seed of the encoder noise")
    p.add_argument("--plant-rate", type=offline_rate_hz, default=None, metavar="HZ",
                   help="RK4 integration rate (default 10 kHz, at least the loop rate)")
    p.add_argument("--no-check", dest="check", action="store_false",
                   help="run even if the stability check refuses the configuration")
    p.add_argument("--csv", type=output_file, metavar="FILE",
                   help="write the per-sample record as CSV")
    p.set_defaults(func=run)


def config_from_args(args: argparse.Namespace) -> SimulationConfig:
    require_a_period(args.duration, args.rate)
    nominal = plant_config(args)
    overrides = {"beta": args.beta_scale * nominal.beta}
    if args.noise is not None:
        overrides["encoder_noise"] = args.noise
    if args.load is not None:
        overrides["FL"] = args.load
    step_hz = args.plant_rate if args.plant_rate else max(nominal.step_hz, args.rate)
    overrides["step_hz"] = step_hz
    return SimulationConfig(
        controller=args.controller, scenario=args.scenario, rate_hz=args.rate,
        duration=args.duration, gains=args.gains, delay=args.delay, model_delay=args.model_delay,
        plant=plant_config(args, **overrides), nominal_beta=nominal.beta,
        limits=command_limits(args), jerk_limited=args.jerk_limited, seed=args.seed,
        check=args.check, record_truth=bool(args.plot or args.csv))


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    result = simulate(cfg)
    summary = result.summary()
    if args.plot:
        plot(args.plot, result)
    if args.csv:
        write_csv(args.csv, result)
    if args.json:
        print_json(summary)
    else:
        print_human(summary)
    return 0


def plot(path: str, r: SimulationResult) -> None:
    from eha_hil.records.plotting import plot_run

    cfg = r.config
    title = (f"{cfg.controller} on the {cfg.plant.fidelity} plant, {cfg.scenario}, "
             f"{cfg.rate_hz:g} Hz, gains {cfg.preset.name}")
    plot_run(path, r.t, r.ref, r.xp, r.command, title, r.disturbance,
             None if r.xhat is None else r.xhat[:, 3])


def write_csv(path: str, r: SimulationResult) -> None:
    cols = {"t": r.t, "ref": r.ref, "y": r.y, "xp": r.xp, "xv": r.xv, "PA": r.pa, "PB": r.pb,
            "command": r.command, "unlimited": r.unlimited}
    if r.xhat is not None:
        for i, name in enumerate(("x1_hat", "x2_hat", "x3_hat", "d_hat")):
            cols[name] = r.xhat[:, i]
        cols["kd"] = r.kd
    if r.disturbance is not None:
        cols["accel"] = r.accel
        cols["d_true"] = r.disturbance
    np.savetxt(path, np.column_stack(list(cols.values())), delimiter=",",
               header=",".join(cols), comments="", fmt="%.9g")


def print_human(s: dict) -> None:
    out = sys.stdout
    out.write(f"{s['controller']} / {s['scenario']} / {s['plant']} plant / {s['rate_hz']:g} Hz / "
              f"gains {s['gains']}\n")
    out.write(f"  stability check: {'stable' if s['stable'] else 'UNSTABLE'}, spectral radius "
              f"{s['spectral_radius']:.6f}\n")
    if s["diverged"]:
        out.write(f"  DIVERGED at t = {s['diverged_at_s']:.4f} s\n")
    out.write(f"  rms error {format_um(s['rms_error_m'])}, "
              f"max error {format_um(s['max_error_m'])}, "
              f"max |command| {s['max_abs_command_rad_s']:.1f} rad/s\n")
    if s["command_hf_rms_rad_s"] is not None:
        out.write(f"  command above 20 Hz: {s['command_hf_rms_rad_s']:.3f} rad/s RMS\n")
    if s.get("position_pp_m") is not None:
        out.write(f"  position peak to peak after 1 s: {format_um(s['position_pp_m'])}\n")
    for st in s.get("steps", []):
        settle = "never" if st["settling_time_s"] is None else f"{st['settling_time_s']:.3f} s"
        rise = "n/a" if st["rise_time_s"] is None else f"{st['rise_time_s']:.3f} s"
        out.write(f"  step at {st['t_start']:g} s: rise {rise}, overshoot "
                  f"{st['overshoot_pct']:.1f} %, settling {settle}, steady-state error "
                  f"{format_um(st['steady_state_error_m'])}\n")
    out.write(f"  wall time {s['wall_time_s']:.2f} s\n")
