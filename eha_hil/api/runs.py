"""The runs of the public API without a clock: the offline simulation, the lock-step run, the
scorecard.

Each is its command run in this process: the keywords become the command's options, parsed by
its own parser (the same defaults, the same refusals, a ConfigError naming the keyword), the
command's own functions build the run and its summary, and the result's ``to_json()`` is what
``--json`` prints for those arguments (:mod:`eha_hil.api.results`).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

from ._cli import Argv, parse
from ._config import Config, load_config
from .results import LockstepResult, ScorecardResult, SimulateResult, json_payload

__all__ = ["simulate", "lockstep", "scorecard"]

PathLike = str | os.PathLike[str]


def simulate(config: Config = None, *, controller: str | None = None,
             scenario: str | None = None, rate: float | None = None, gains: str | None = None,
             duration: float = 10.0, plant: str = "realistic",
             plant_config: PathLike | None = None, w_max: float | None = None,
             slew_max: float | None = None, jerk_limited: bool | None = None,
             delay: float = 0.0, model_delay: float | None = None, beta_scale: float = 1.0,
             load: float | None = None, noise: float | None = None, seed: int = 0,
             plant_rate: float | None = None, check: bool = True) -> SimulateResult:
    """The offline closed loop, as ``eha-hil simulate`` runs it: no bus, no clock.

    ``config`` (a gateway file, its dict, or None) gives the loop's controller, scenario,
    rate, gains, command limits (``w_max``, ``slew_max``) and ``jerk_limited``, which the
    keywords override; the plant simulated is ``plant`` (a fidelity, as ``--plant``) with
    ``plant_config``'s ``[plant]`` table. Every other keyword is the option of the same name
    (``beta_scale``: ``--beta-scale``; ``check=False``: ``--no-check``). Raises ConfigError
    (a bad value, naming the keyword or the dotted key) or UnstableLoopError (refused by the
    stability check).

    >>> r = simulate(duration=2.0)
    >>> r.rms_error_m < 10e-6
    True
    """
    from eha_hil.cli import simulate as command
    from eha_hil.simulation import simulate as run

    if config is not None:
        gw = load_config(config).gateway
        controller = gw.controller if controller is None else controller
        scenario = gw.scenario if scenario is None else scenario
        rate = gw.timing.rate_hz if rate is None else rate
        gains = gw.gains if gains is None else gains
        w_max = gw.limits.w_max if w_max is None else w_max
        slew_max = gw.limits.slew_max if slew_max is None else slew_max
        jerk_limited = gw.jerk_limited if jerk_limited is None else jerk_limited
    argv = (Argv(["simulate"]).option("--controller", controller).option("--scenario", scenario)
            .option("--rate", rate).option("--gains", gains).option("--duration", duration)
            .option("--plant", plant).option("--plant-config", plant_config)
            .option("--w-max", w_max).option("--slew-max", slew_max)
            .flag("--jerk-limited", jerk_limited).option("--delay", delay)
            .option("--model-delay", model_delay).option("--beta-scale", beta_scale)
            .option("--load", load).option("--noise", noise).option("--seed", seed)
            .option("--plant-rate", plant_rate).flag("--no-check", not check))
    result = run(command.config_from_args(parse(command, argv)))
    return SimulateResult.from_run(json_payload(result.summary()), result)


def lockstep(config: Config = None, *, scenario: str | None = None, duration: float = 10.0,
             inject: Iterable[str] | str = (), controller: str | None = None,
             rate: float | None = None, gains: str | None = None, plant: str = "realistic",
             plant_config: PathLike | None = None, w_max: float | None = None,
             slew_max: float | None = None, jerk_limited: bool | None = None,
             drive_timing: str | None = None, transport_delay: float | None = None,
             noise: float | None = None, seed: int = 0, log: PathLike | None = None,
             record: PathLike | None = None, force: bool = False) -> LockstepResult:
    """The gateway and the simulated drive over python-can's virtual bus in simulated time, as
    ``eha-hil demo --lockstep`` runs them: deterministic, faster than real time.

    ``config`` (a gateway file, its dict, or None) is ``--config``: the gateway's settings,
    which ``scenario``, ``controller``, ``rate``, ``gains``, ``w_max``, ``slew_max``,
    ``jerk_limited``, ``drive_timing`` and ``transport_delay`` override. ``inject``: faults in
    the simulated drive as ``--inject`` writes them (``"stuck@4,for=1"``); ``plant`` and
    ``plant_config``: the simulated drive's plant; ``log``: the raw frames to a file;
    ``record``: every cycle to a file (``force``: overwrite them).

    >>> r = lockstep(duration=1.0, inject=["silence@0.8"])
    >>> [f.code for f in r.fault_events], r.max_abs_command_after_fault_rad_s
    (['ENCODER_TIMEOUT'], 0.0)
    """
    from eha_hil.cli import demo as command

    argv = (Argv(["demo", "--lockstep"]).option("--scenario", scenario)
            .option("--duration", duration).repeated("--inject", inject)
            .option("--controller", controller).option("--rate", rate).option("--gains", gains)
            .option("--plant", plant).option("--plant-config", plant_config)
            .option("--w-max", w_max).option("--slew-max", slew_max)
            .flag("--jerk-limited", jerk_limited).option("--drive-timing", drive_timing)
            .option("--transport-delay", transport_delay).option("--noise", noise)
            .option("--seed", seed).option("--log", log).option("--record", record)
            .flag("--force", force))
    args = parse(command, argv)
    base = None if config is None else load_config(config).gateway
    result = command.run_demo(args, base=base)
    return LockstepResult.from_run(json_payload(result.summary()), result)


def scorecard(config: Config = None, *, quick: bool = False, lockstep: bool = False,
              jobs: int | None = None, limits: PathLike | Mapping[str, Any] | None = None,
              controller: str | Sequence[str] | None = None, rate: float | None = None,
              gains: str | None = None, plant: str = "realistic",
              plant_config: PathLike | None = None, delay: float | None = None,
              corners: Sequence[str] | None = None,
              progress: Callable[[int, int], None] | None = None) -> ScorecardResult:
    """Every case of the scorecard in every corner, against limits, as ``eha-hil scorecard``
    runs it (``passed`` is its exit status 0).

    ``config`` (a gateway file, its dict, or None) is scored as it would run: its controller,
    rate, gains, limits, delay and plant; the keywords override them (``controller``: one or
    several, side by side). ``limits``: a TOML file of limits, or its tables as a dict, over
    the defaults. ``jobs``: processes (None: the cores; 1: this one). ``corners``: only these
    (the verdict covers only those). ``progress(done, total)`` after each case.
    """
    from eha_hil.cli import scorecard as command
    from eha_hil.scoring.card import scorecard as run
    from eha_hil.scoring.limits import load_limits

    argv = (Argv(["scorecard"]).listed("--controller", controller).option("--rate", rate)
            .option("--gains", gains).option("--plant", plant)
            .option("--plant-config", plant_config).option("--delay", delay)
            .option("--jobs", jobs).flag("--quick", quick).flag("--lockstep", lockstep)
            .listed("--corners", corners))
    args = parse(command, argv)
    table = load_limits(os.fspath(limits) if isinstance(limits, os.PathLike) else limits)
    gateway = None if config is None else load_config(config).gateway
    rig, names = command.rig_from_args(args, gateway)
    card = run(rig, table, names, quick=args.quick, jobs=args.jobs, progress=progress,
               corners=args.corners)
    return ScorecardResult.from_payload(json_payload(card.as_dict()))
