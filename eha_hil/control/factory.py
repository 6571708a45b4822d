"""Building a controller from a preset, and the stability check every run starts with."""

from __future__ import annotations

import dataclasses

from eha_hil.memo import Memo

from . import stability
from .backstepping import ESOBacksteppingController
from .base import PositionController
from .gains import PRESETS, GainPreset, preset_for
from .limits import CommandLimits
from .pid import PIDController
from .stability import (
    LinearPlant,
    StabilityReport,
    assess,
    assess_large_signal,
    chain_plant,
    combined_delay,
    undelayed_probes,
)

CONTROLLERS = ("eso", "pid")


class UnstableLoopError(RuntimeError):
    """The linearised loop of a configuration has a pole outside the unit circle."""

    def __init__(self, report: StabilityReport, preset: str, controller: str,
                 suggestion: tuple[str, StabilityReport] | None):
        self.report = report
        hint = ""
        if suggestion is not None:
            name, good = suggestion
            hint = (f"; preset '{name}' is stable here (spectral radius "
                    f"{good.spectral_radius:.6f}): use --gains {name}")
        super().__init__(f"refusing to run controller '{controller}' with gain preset '{preset}': "
                         f"{report.summary()}{hint}")


def make_controller(kind: str, preset: GainPreset, rate_hz: float, g0: float,
                    limits: CommandLimits, model_delay: float = 0.0) -> PositionController:
    ts = 1.0 / rate_hz
    if kind == "eso":
        return ESOBacksteppingController(preset.eso, g0, ts, limits, model_delay)
    if kind == "pid":
        return PIDController(preset.pid, ts, limits)
    raise ValueError(f"unknown controller {kind!r}; known: {', '.join(CONTROLLERS)}")


def check_plants(kind: str, g0: float, hydraulic: LinearPlant | None) -> list[LinearPlant]:
    """The plant models a controller is checked on (see :mod:`eha_hil.control.stability`)."""
    plants = [chain_plant(g0)] if kind == "eso" else []
    if hydraulic is not None:
        plants.append(hydraulic)
    if not plants:
        raise ValueError("the PID controller can only be checked on a hydraulic plant model")
    return plants


# The check is a function of the configuration alone, and its report is immutable: a process
# that starts many runs of one configuration (a sweep, a service restarting its loop, the
# tests) pays its 0.1-0.3 s once. Keyed on values: the plant's arrays by their bytes, and the
# probe's own settings (a change to them is another check).
_CHECKED: Memo[StabilityReport] = Memo(256)
# The probes of the design without delay: the same at each sample age and delay of a loop
# (the two ages of a free-running drive probed them twice, 35 ms of the check's 0.26 s).
_UNDELAYED: Memo[tuple] = Memo(64)


def _probe_settings() -> tuple:
    return (stability.PROBE_STEP, stability.PROBE_DURATION, stability.PROBE_RESIDUAL,
            stability.INPUT_GAIN_RANGE, stability.COMBINED_DELAY_MAX_TS)


def _plant_key(plant: LinearPlant | None) -> tuple | None:
    if plant is None:
        return None
    return (plant.label, *((m.shape, m.dtype.str, m.tobytes()) for m in plant[:3]))


def check_loop(kind: str, preset: GainPreset, rate_hz: float, g0: float, delay: float,
               limits: CommandLimits, hydraulic: LinearPlant | None,
               model_delay: float | None = None, sample_age: float = 0.0) -> StabilityReport:
    """Spectral radius of this configuration's loop (does not raise); for the ESO loops of
    the rate designs also the large-signal probe, on the hydraulic model when there is one."""
    key = (kind, preset, rate_hz, g0, delay, limits, _plant_key(hydraulic), model_delay,
           sample_age, _probe_settings())
    return _CHECKED.get(key, lambda: _check_loop(kind, preset, rate_hz, g0, delay, limits,
                                                 hydraulic, model_delay, sample_age))


def _check_loop(kind: str, preset: GainPreset, rate_hz: float, g0: float, delay: float,
                limits: CommandLimits, hydraulic: LinearPlant | None,
                model_delay: float | None, sample_age: float) -> StabilityReport:
    controller = make_controller(kind, preset, rate_hz, g0, limits,
                                 delay if model_delay is None else model_delay)
    plants = check_plants(kind, g0, hydraulic)
    report = assess(controller, plants, delay, sample_age)
    if kind == "eso" and preset.rate_hz is not None:
        plant = plants[-1]
        undelayed = _UNDELAYED.get(
            (kind, preset, rate_hz, g0, limits, _plant_key(plant), _probe_settings()),
            lambda: undelayed_probes(make_controller(kind, preset, rate_hz, g0, limits, 0.0),
                                     plant))
        both = combined_delay(delay, sample_age, 1.0 / rate_hz)
        combined = None if both == delay + sample_age else make_controller(
            kind, preset, rate_hz, g0, limits, both)
        report = dataclasses.replace(report, large_signal=assess_large_signal(
            controller, undelayed, plant, delay, sample_age, combined))
    return report


def require_stable(kind: str, preset: GainPreset, rate_hz: float, g0: float, delay: float,
                   limits: CommandLimits, hydraulic: LinearPlant | None,
                   model_delay: float | None = None, sample_age: float = 0.0
                   ) -> StabilityReport:
    """The check of every run: the report if stable, else :class:`UnstableLoopError`."""
    args = (rate_hz, g0, delay, limits, hydraulic, model_delay, sample_age)
    report = check_loop(kind, preset, *args)
    if report.stable:
        return report
    raise UnstableLoopError(report, preset.name, kind, _working_preset(kind, preset, args))


def _working_preset(kind: str, preset: GainPreset, args: tuple
                    ) -> tuple[str, StabilityReport] | None:
    """The first stable preset, the one designed for this rate tried first."""
    for other in [preset_for("auto", args[0])] + list(PRESETS.values()):
        if other.name == preset.name:
            continue
        report = check_loop(kind, other, *args)
        if report.stable:
            return other.name, report
    return None
