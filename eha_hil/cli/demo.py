"""``eha-hil demo``: gateway and simulated drive, no hardware.

By default both run in real time, each on its own clock, as on hardware: the drive in a
process of its own over a socket-pair bus (``--drive-in thread``: a thread of the gateway's
process on python-can's virtual bus).
``--lockstep`` runs them in simulated time instead: the drive advances one period per gateway
cycle, deterministic and faster than real time (what CI relies on).
"""

from __future__ import annotations

import argparse
import dataclasses
import threading

from eha_hil.config import ConfigError
from eha_hil.gateway.config import GatewayConfig
from eha_hil.records.eventlog import EventLog
from eha_hil.records.junit import Check, write_junit
from eha_hil.runs.common import RunResult
from eha_hil.runs.lockstep import run_lockstep
from eha_hil.runs.realtime_demo import DRIVE_IN, run_realtime_demo
from eha_hil.settings import load_settings
from sim_target import faults as fault_injection
from sim_target.node import TIMINGS, DriveConfig

from .common import (
    add_log_level_option,
    add_loop_options,
    existing_file,
    fault_spec,
    install_stop_signals,
    non_negative_float,
    non_negative_int,
    output_file,
    plant_config,
    print_json,
    print_run_summary,
    require_a_period,
)
from .recording import add_record_options, record_sink

EPILOG = """\
examples:
  eha-hil demo                                   # 10 s sine, real time, 1 kHz
  eha-hil demo --lockstep --scenario step --json
  eha-hil demo --lockstep --log run.log && cantools decode dbc/eha.dbc < run.log
  eha-hil demo --drive-timing sync --plot run.png

exit status: 0 ran (faults are reported, not failures), 2 bad configuration, 3 refused by the
stability check

fault injection (--inject SPEC, repeatable), in the simulated drive:
""" + fault_injection.__doc__.split("\n\n", 1)[1]


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="gateway and simulated drive, no hardware",
                       description=__doc__, epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    add_loop_options(p)
    p.add_argument("--lockstep", action="store_true", help="simulated time, deterministic")
    p.add_argument("--config", type=existing_file, metavar="FILE.toml",
                   help="gateway settings (timing, safety, limits, ...) as for 'eha-hil run'")
    p.add_argument("--drive-timing", choices=TIMINGS, default=None,
                   help="free (default): the drive samples on its own clock; sync: when a "
                        "command arrives")
    p.add_argument("--transport-delay", type=non_negative_float, default=None, metavar="S",
                   help="deadline to command acting; lock-step models it, the gateway's "
                        "observer assumes it (default 0.2 ms)")
    p.add_argument("--noise", type=non_negative_float, default=None, metavar="M",
                   help="encoder noise, standard deviation [m]")
    p.add_argument("--seed", type=non_negative_int, default=0)
    p.add_argument("--log", type=output_file, metavar="FILE",
                   help="raw frames; format from the suffix (.log candump, .asc, .blf, .csv)")
    p.add_argument("--inject", type=fault_spec, action="append", default=[], metavar="SPEC",
                   help="a fault in the simulated drive, KIND@TIME[,KEY=VALUE...] (see below)")
    add_log_level_option(p)
    p.add_argument("--normal-priority", action="store_true",
                   help="real time: keep both threads at normal priority (by default they run "
                        "SCHED_FIFO where the kernel grants it, as the drive's own processor "
                        "and a drive PC would)")
    p.add_argument("--drive-in", choices=DRIVE_IN, default="process",
                   help="real time: the simulated drive in a process of its own over a "
                        "socket-pair bus (default: it never waits for the gateway's "
                        "interpreter lock), or in a thread beside the gateway on the virtual bus")
    p.add_argument("--junit", type=output_file, metavar="FILE.xml",
                   help="JUnit XML for CI: no fault latched, final state STOPPED, and after a "
                        "fault the motor commanded to zero")
    add_record_options(p)
    # Unset unless given, so that a --config file's values stand (defaults: GatewayConfig's).
    p.set_defaults(func=run, controller=None, scenario=None, rate=None, gains=None, w_max=None,
                   slew_max=None, jerk_limited=None)


def gateway_config(args: argparse.Namespace, base: GatewayConfig | None = None
                   ) -> GatewayConfig:
    """The --config file's settings (or ``base``, a configuration already read: the public
    API's dict; else the defaults), then what the command line gives."""
    if base is None:
        base = load_settings(args.config).gateway if args.config else GatewayConfig()
    timing = {"rate_hz": args.rate, "transport_delay_s": args.transport_delay,
              "drive_timing": args.drive_timing}
    limits = {"w_max": args.w_max, "slew_max": args.slew_max}
    top = {"controller": args.controller, "gains": args.gains, "scenario": args.scenario,
           "jerk_limited": args.jerk_limited}
    try:
        return dataclasses.replace(
            base, timing=dataclasses.replace(base.timing, **_given(timing)),
            limits=dataclasses.replace(base.limits, **_given(limits)), **_given(top))
    except ConfigError as err:
        name = err.field.rsplit(".", 1)[-1]
        raise ConfigError(OPTION_OF.get(name, name), err.reason) from None


OPTION_OF = {"rate_hz": "--rate", "transport_delay_s": "--transport-delay", "w_max": "--w-max",
             "slew_max": "--slew-max"}


def _given(values: dict) -> dict:
    return {k: v for k, v in values.items() if v is not None}


def run(args: argparse.Namespace) -> int:
    stop = threading.Event()
    install_stop_signals(stop)
    finish(args, run_demo(args, stop))
    return 0


def run_demo(args: argparse.Namespace, stop: threading.Event | None = None,
             base: GatewayConfig | None = None) -> RunResult:
    """The run the command's arguments ask for (the public API's ``lockstep`` makes the same
    one); ``base``: the gateway configuration in place of ``--config``'s (:func:`gateway_config`).
    """
    gw = gateway_config(args, base)
    require_a_period(args.duration, gw.timing.rate_hz)
    overrides = {} if args.noise is None else {"encoder_noise": args.noise}
    plant = plant_config(args, **overrides)
    drive = DriveConfig(period_s=gw.timing.period, timing=gw.timing.drive_timing, seed=args.seed,
                        status_period_s=gw.safety.drive_status_period_s)
    faults = list(args.inject)
    record = record_sink(args)
    stop = threading.Event() if stop is None else stop
    events = EventLog()
    if args.lockstep:
        result = run_lockstep(gw, plant, drive, args.duration, log_path=args.log, stop=stop,
                              faults=faults, after_cycle=events.observe, record=record)
    else:
        result = run_realtime_demo(gw, plant, drive, args.duration, log_path=args.log, stop=stop,
                                   faults=faults, spin_s=gw.timing.spin_s,
                                   real_time=not args.normal_priority,
                                   after_cycle=events.observe, record=record,
                                   drive_in=args.drive_in)
    events.close(result.gateway)
    return result


def finish(args: argparse.Namespace, result: RunResult) -> None:
    summary = result.summary()
    if args.junit:
        write_junit(args.junit, "eha-hil demo", junit_checks(summary), summary["wall_time_s"],
                    {k: summary[k] for k in ("mode", "controller", "scenario", "rate_hz",
                                             "gains", "cycles", "missed_cycles",
                                             "rms_error_m", "max_error_m")}
                    | {"injected": [i["spec"] for i in summary["injections"]]})
    if args.plot:
        plot(args.plot, result)
    if args.json:
        print_json(summary)
        return
    print_run_summary(summary)
    own = summary.get("drive", {}).get("own_timing")
    if own and own.get("ticks"):
        longest = own["longest_stall_s"]
        print(f"  simulated drive: {own['priority']}, its own lateness p99 "
              f"{own['lateness_p99_s'] * 1e6:.0f} us, {own['stalls']} stalls beyond a period"
              + (f" (longest {longest * 1e3:.1f} ms)" if longest else ""))
    after = summary["timing"].get("samples_after_deadline")
    if after and after["cycles"]:
        print(f"  gateway woke late: {after['cycles']} cycles used a sample taken after their "
              f"deadline, taken back to it along the estimated velocity (stretches up to "
              f"{after['longest_stretch_s']:.2f} s): the host, not the drive; their commands "
              "left late")


def junit_checks(s: dict) -> list[Check]:
    """What a demo run is judged on (its summary ``s``): no fault latched and the run ended
    STOPPED; after a fault, the first disabled zero-speed command within a period of it and
    no command but zero from then on until a reset (the checks after a fault are skipped in a
    run without one)."""
    where = f"demo.{s['mode']}"
    faults = s["fault_events"]
    found = "; ".join(f"{e['code']} at t = {e['t']:.4f} s: {e['detail']}"
                      + (f" (cause: {e['cause']})" if e.get("cause") else "") for e in faults)
    checks = [Check(where, "no fault latched", found or None),
              Check(where, "final state STOPPED", None if s["final_state"] == "STOPPED"
                    else f"final state {s['final_state']}")]
    period = 1.0 / s["rate_hz"]
    first, largest = (s["first_safe_command_after_fault_s"],
                      s["max_abs_command_after_fault_rad_s"])
    if not faults:
        skip = "no fault latched"
        return checks + [Check(where, SAFE_COMMAND, skipped=skip),
                         Check(where, ZERO_AFTER_FAULT, skipped=skip)]
    if first is None:
        late = "no disabled zero-speed command after the fault"
    elif first > period * (1 + 1e-9):
        late = (f"the first disabled zero-speed command {first * 1e3:.3f} ms after the fault, "
                f"beyond one period ({period * 1e3:g} ms)")
    else:
        late = None
    return checks + [Check(where, SAFE_COMMAND, late),
                     Check(where, ZERO_AFTER_FAULT, None if largest == 0.0 else
                           f"a command of {largest:.6g} rad/s after the fault")]


SAFE_COMMAND = "disabled zero-speed command within a period of the fault"
ZERO_AFTER_FAULT = "motor commanded to zero after the fault"


def plot(path: str, r: RunResult) -> None:
    """The figure ``eha-hil plot`` draws of this run's record."""
    from eha_hil.records.plotting import plot_record

    cfg = r.gateway.cfg
    title = (f"{cfg.controller} over CAN ({r.mode}), {cfg.scenario}, {cfg.timing.rate_hz:g} Hz, "
             f"gains {r.gateway.preset.name}")
    plot_record(path, {"run": {n: r.rows[n] for n in r.rows.dtype.names}}, title)
