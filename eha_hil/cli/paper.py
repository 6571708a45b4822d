"""``eha-hil paper``: reproduce section 4 of the paper (sine and step, PID vs proposed).

Runs the paper's Table 1 gains with the continuous observer on the ``paper`` plant at an update
rate high enough for the continuous design (100 kHz by default), writes figures like the paper's
Figs. 4-7 and 9, and a table of the metrics (Markdown and JSON). The five runs are independent
and run in parallel processes (``--jobs``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from eha_hil.control import gains as gain_presets
from eha_hil.simulation import SimulationConfig, SimulationResult, simulate
from sim_target.plant import PlantConfig

from .common import (
    command_limits,
    format_um,
    limit_float,
    offline_rate_hz,
    positive_float,
    positive_int,
)

NO_DAMPING = "paper-kd0"


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("paper", help="reproduce the paper's section 4 and write its figures",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="paper-out", metavar="DIR", help="where figures and tables go")
    p.add_argument("--rate", type=offline_rate_hz, default=100_000.0, metavar="HZ",
                   help="update rate of controller and plant (default 100 kHz)")
    p.add_argument("--duration", type=positive_float, default=10.0, metavar="S")
    p.add_argument("--w-max", type=limit_float, default=300.0, metavar="RAD_S",
                   help="motor speed limit; with none, the raw 10 mm step drives kd*Ts past 1")
    p.add_argument("--slew-max", type=limit_float, default=float("inf"), metavar="RAD_S2",
                   help="command slew-rate limit (default none, as in the paper)")
    p.add_argument("--jobs", type=positive_int, default=None, metavar="N",
                   help="parallel processes (default: one per run, and the operating system "
                        "shares the cores among them: five runs on two cores end after 2.5 "
                        "runs' time, not the 3 of two at a time; 1: one after the other in "
                        "this process)")
    p.set_defaults(func=run)


def _runs(args: argparse.Namespace) -> list[tuple[str, SimulationConfig]]:
    plant = PlantConfig.preset("paper", step_hz=max(args.rate, 10_000.0))
    base = SimulationConfig(rate_hz=args.rate, duration=args.duration, gains="paper", plant=plant,
                            limits=command_limits(args), record_truth=True,
                            start_at_holding_command=False)   # the recorded figures' start
    no_damping = dataclasses.replace(gain_presets.PAPER.eso, damping="none")
    gain_presets.PRESETS.setdefault(NO_DAMPING, dataclasses.replace(
        gain_presets.PAPER, name=NO_DAMPING, eso=no_damping,
        description="Table 1 without the nonlinear damping (kd = 0)"))
    return [
        ("sine_proposed", dataclasses.replace(base, controller="eso", scenario="sine")),
        ("sine_proposed_kd0", dataclasses.replace(base, controller="eso", scenario="sine",
                                                  gains=NO_DAMPING)),
        ("sine_pid", dataclasses.replace(base, controller="pid", scenario="sine")),
        ("step_proposed", dataclasses.replace(base, controller="eso", scenario="step")),
        ("step_pid", dataclasses.replace(base, controller="pid", scenario="step")),
    ]


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = _runs(args)
    jobs = min(len(runs), args.jobs or len(runs))
    wall0 = time.perf_counter()
    results = _run_all(args, runs, jobs)
    sys.stderr.write(f"{len(runs)} runs in {time.perf_counter() - wall0:.1f} s wall "
                     f"({jobs} process{'es' if jobs > 1 else ''})\n")
    write_figures(out, results)
    table = metrics_table(results)
    (out / "metrics.json").write_text(json.dumps(table, indent=2) + "\n")
    (out / "metrics.md").write_text(markdown(table, args.rate))
    sys.stdout.write(markdown(table, args.rate))
    sys.stdout.write(f"\nfigures and tables in {out}/\n")
    return 0


def _run_all(args: argparse.Namespace, runs: list[tuple[str, SimulationConfig]], jobs: int
             ) -> dict[str, SimulationResult]:
    """Every run, in ``jobs`` processes; the results in the order of ``runs``."""
    if jobs == 1:
        results = {}
        for i, (name, cfg) in enumerate(runs, 1):
            label = f"[{i}/{len(runs)}] {name}"
            results[name] = simulate(cfg, progress=progress_printer(label))
            sys.stderr.write(f"\r{label}: done in {results[name].wall_time_s:.1f} s\n")
        return results
    for _, cfg in runs:
        cfg.stability()    # a refusal is reported here, as in the serial run, not by a worker
    done: dict[str, SimulationResult] = {}
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = {pool.submit(_simulate_named, args, name): name for name, _ in runs}
        for future in as_completed(futures):
            name = futures[future]
            done[name] = future.result()
            sys.stderr.write(f"[{len(done)}/{len(runs)}] {name}: done in "
                             f"{done[name].wall_time_s:.1f} s\n")
    return {name: done[name] for name, _ in runs}


def _simulate_named(args: argparse.Namespace, name: str) -> SimulationResult:
    """One run in a worker process: the configurations are rebuilt there (the kd = 0 preset
    is registered by _runs, and a spawned worker starts without it)."""
    return simulate(dict(_runs(args))[name])


def progress_printer(label: str):
    """Progress on stderr: an updating line on a terminal, a line per quarter otherwise."""
    tty = sys.stderr.isatty()
    shown = {"last": -1}

    def show(fraction: float) -> None:
        step = int(fraction * (100 if tty else 4))
        if step == shown["last"]:
            return
        shown["last"] = step
        start, end = ("\r", "") if tty else ("", "\n")
        sys.stderr.write(f"{start}{label}: {fraction * 100:3.0f} %{end}")
        sys.stderr.flush()

    return show


def metrics_table(results: dict[str, SimulationResult]) -> dict:
    table = {}
    for name, r in results.items():
        s = r.summary()
        table[name] = {k: s[k] for k in ("controller", "gains", "stable", "spectral_radius",
                                         "diverged", "rms_error_m", "max_error_m",
                                         "max_abs_command_rad_s", "wall_time_s")}
        if "steps" in s:
            table[name]["steps"] = s["steps"]
    return table


def markdown(table: dict, rate: float) -> str:
    lines = [f"# Paper section 4 reproduced at {rate:g} Hz (Table 1 gains, paper plant)", "",
             "| run | rms error (after 1 s for sine) | max error | max abs command |",
             "|---|---|---|---|"]
    for name, row in table.items():
        lines.append(f"| {name} | {format_um(row['rms_error_m'])} | {format_um(row['max_error_m'])}"
                     f" | {row['max_abs_command_rad_s']:.1f} rad/s |")
    for name, row in table.items():
        if "steps" not in row:
            continue
        lines += ["", f"{name}:", "",
                  "| step at | rise | overshoot | settling | steady-state error |",
                  "|---|---|---|---|---|"]
        for st in row["steps"]:
            rise = "n/a" if st["rise_time_s"] is None else f"{st['rise_time_s']:.3f} s"
            settle = "never" if st["settling_time_s"] is None else f"{st['settling_time_s']:.3f} s"
            lines.append(f"| {st['t_start']:g} s | {rise} | {st['overshoot_pct']:.1f} % | {settle}"
                         f" | {format_um(st['steady_state_error_m'])} |")
    return "\n".join(lines) + "\n"


def write_figures(out: Path, r: dict[str, SimulationResult]) -> None:
    from eha_hil.records.plotting import plot_comparison, plot_estimates

    prop, pid = r["sine_proposed"], r["sine_pid"]
    truth = [prop.xp, prop.xv, prop.accel, prop.disturbance]
    plot_estimates(out / "fig4_estimates.png", prop.t, truth, prop.xhat,
                   "Fig. 4: estimation performance of the ESO (sine)")
    plot_estimates(out / "fig5_estimation_errors.png", prop.t, truth, prop.xhat,
                   "Fig. 5: estimation errors of the ESO (sine)", errors=True)
    plot_comparison(out / "fig6_tracking_error.png", prop.t,
                    [[("PID", (pid.ref - pid.xp) * 1e6)],
                     [("proposed", (prop.ref - prop.xp) * 1e6),
                      ("proposed, kd = 0", (r["sine_proposed_kd0"].ref - r["sine_proposed_kd0"].xp)
                       * 1e6)]],
                    "x1d - x1 [um]", "Fig. 6: position tracking error", clip=True)
    plot_comparison(out / "fig7_control_input.png", prop.t,
                    [[("PID", pid.command), ("proposed", prop.command)]], "w [rad/s]",
                    "Fig. 7: control input")
    sp, spid = r["step_proposed"], r["step_pid"]
    plot_comparison(out / "fig9_step_tracking.png", sp.t,
                    [[("PID", spid.xp * 1e3), ("proposed", sp.xp * 1e3)]], "x1 [mm]",
                    "Fig. 9: step tracking", reference=sp.ref * 1e3)
