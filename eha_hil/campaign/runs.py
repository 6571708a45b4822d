"""One run of a campaign: a sample's values applied to the base configuration, the loop run, its
figures as one row.

The base is the nominal rig: the gateway configuration the campaign names (or the defaults) and
the plant preset. A sample changes the true plant and loop; the controller keeps what it was
configured with (its ``g0`` from the nominal plant, its observer's delay from
``timing.transport_delay_s``), as in the scorecard's corners, so that a campaign measures the
design's robustness, not a retuned design. ``mode = "offline"`` runs
:func:`eha_hil.simulation.simulate` (the ``eha-hil simulate`` loop), ``"lockstep"``
:func:`eha_hil.runs.lockstep.run_lockstep` (the gateway, its frames and the simulated drive in
simulated time, as ``eha-hil demo --lockstep``: the supervisor's faults are part of the row).

:func:`run_one` is what a worker runs: a :class:`RunTask` in, a row out, nothing else read.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from eha_hil.config import ConfigError, load_toml
from eha_hil.control.gains import GainPreset
from eha_hil.control.limits import CommandLimits
from eha_hil.gateway.config import GatewayConfig
from eha_hil.model import PlantConfig
from eha_hil.records.metrics import command_hf_rms, position_peak_to_peak
from eha_hil.simulation import SimulationConfig, simulate
from sim_target.node import DriveConfig

from .sampling import noise_seed, sample_values
from .spec import CampaignSpec

PLANT_FIELDS = frozenset(f.name for f in dataclasses.fields(PlantConfig)) - {"fidelity"}
# what a SimulationConfig or GatewayConfig field refused is, as a campaign parameter
PARAMETER_OF = {"delay": "loop.delay_s", "model_delay": "timing.transport_delay_s",
                "rate_hz": "timing.rate_hz", "timing.rate_hz": "timing.rate_hz",
                "timing.transport_delay_s": "timing.transport_delay_s",
                "gains": "gateway.gains", "controller": "gateway.controller",
                "w_max": "limits.w_max", "slew_max": "limits.slew_max"}


@dataclass(frozen=True)
class Base:
    """The nominal rig every sample departs from."""

    gateway: GatewayConfig         # timing, limits, safety (lock-step), jerk limits
    controller: str                # the campaign's, else the configuration's
    gains: str
    plant: PlantConfig             # the nominal plant: what the controller is designed on
    limits: CommandLimits          # the offline loop's (the gateway's with its soft limits)
    config: str | None             # the configuration file, as the campaign names it

    @property
    def delay_s(self) -> float:
        return self.gateway.timing.transport_delay_s


def resolve_base(spec: CampaignSpec) -> Base:
    """The gateway configuration the campaign names (or the defaults), its controller and gains
    overridden by the campaign's, and the nominal plant: the configuration's ``[plant]`` table,
    else the campaign's preset (``realistic``)."""
    if spec.config is None:
        gw, has_plant = GatewayConfig(), False
        limits = CommandLimits()
    else:
        from eha_hil.settings import load_settings

        try:
            has_plant = "plant" in load_toml(spec.config)
            gw = load_settings(spec.config).gateway
        except ConfigError as err:
            where = "file not found" if err.field == str(spec.config) else str(err)
            raise ConfigError("config", f"{spec.config}: {where}") from None
        limits = gw.command_limits()
    if has_plant and spec.plant is not None:
        raise ConfigError("plant", f"the configuration {spec.config} has a [plant] table: the "
                                   f"nominal plant is that one (give the preset there, or drop "
                                   f"one of them)")
    plant = gw.plant if has_plant else PlantConfig.preset(spec.plant or "realistic")
    # (the controller and gains are checked with each run's loop: the offline one takes
    # presets a CAN loop refuses)
    return Base(dataclasses.replace(gw, plant=plant), spec.controller or gw.controller,
                spec.gains or gw.gains, plant, limits,
                None if spec.config is None else str(spec.config))


@dataclass(frozen=True)
class CampaignLoop(SimulationConfig):
    """The offline loop of one run: :class:`SimulationConfig` with the controller designed on
    the nominal plant (``g0`` from ``design_plant``, whatever the true plant's geometry or mass)
    and the ESO's gains scaled from its preset's."""

    design_plant: PlantConfig | None = None
    wo_scale: float = 1.0
    k_scale: float = 1.0
    g0_scale: float | None = None      # None: the preset's

    @property
    def g0(self) -> float:
        if self.design_plant is None:
            return super().g0
        return dataclasses.replace(self.design_plant, beta=self.nominal_beta).g0

    @property
    def preset(self) -> GainPreset:
        preset = super().preset
        if self.wo_scale == 1.0 and self.k_scale == 1.0 and self.g0_scale is None:
            return preset
        eso, k = preset.eso, self.k_scale
        changes: dict[str, Any] = {"wo": eso.wo * self.wo_scale, "k1": eso.k1 * k,
                                   "k2": eso.k2 * k, "k3": eso.k3 * k}
        if eso.k_moving is not None:
            changes["k_moving"] = eso.k_moving * k
        if eso.cruise is not None:
            changes["cruise"] = dataclasses.replace(eso.cruise, wo=eso.cruise.wo * self.wo_scale)
        if self.g0_scale is not None:
            changes["g0_scale"] = self.g0_scale
        return dataclasses.replace(preset, eso=dataclasses.replace(eso, **changes))


@dataclass(frozen=True)
class RunTask:
    """Everything one run needs (what a worker is sent)."""

    sample: int
    scenario: str
    values: dict[str, Any]
    noise_seed: int
    loop: CampaignLoop                     # offline: what runs; lock-step: its margins
    gateway: GatewayConfig | None = None   # lock-step only
    drive: DriveConfig | None = None


def plan_run(spec: CampaignSpec, base: Base, sample: int, scenario: str) -> RunTask:
    """The run of ``sample`` in ``scenario``; a value the loop refuses raises ConfigError naming
    the parameter and the sample."""
    values = sample_values(spec, sample)
    seed = noise_seed(spec, sample)
    try:
        return _task(spec, base, sample, scenario, values, seed)
    except ConfigError as err:
        raise _blame(err, values, sample) from None


def plan(spec: CampaignSpec, base: Base,
         only: list[tuple[int, str]] | None = None) -> list[RunTask]:
    """Every run (sample-major, scenarios in file order), or only the ``(sample, scenario)``
    given; built before any runs, so that a sample the loop refuses stops the campaign there."""
    if only is None:
        only = [(i, s) for i in range(spec.sample_count) for s in spec.scenarios]
    only = list(dict.fromkeys(only))
    for i, s in only:
        if s not in spec.scenarios:
            raise ConfigError("--only", f"{i}:{s}: the campaign runs {', '.join(spec.scenarios)}")
        if not 0 <= i < spec.sample_count:
            raise ConfigError("--only", f"{i}:{s}: the campaign has samples 0.."
                                        f"{spec.sample_count - 1}")
    return [plan_run(spec, base, i, s) for i, s in only]


def _task(spec: CampaignSpec, base: Base, sample: int, scenario: str, v: dict[str, Any],
          seed: int) -> RunTask:
    nominal, gw = base.plant, base.gateway
    rate = v.get("timing.rate_hz", gw.timing.rate_hz)
    changes = {k[6:]: x for k, x in v.items() if k.startswith("plant.") and k[6:] in PLANT_FIELDS}
    if "plant.beta_scale" in v:
        changes["beta"] = nominal.beta * v["plant.beta_scale"]
    if "plant.friction_scale" in v:
        for name in ("a0", "a1", "a2"):
            changes[name] = getattr(nominal, name) * v["plant.friction_scale"]
    changes.setdefault("step_hz", max(nominal.step_hz, rate))
    try:
        plant = dataclasses.replace(nominal, **changes)
    except ConfigError as err:
        raise ConfigError(f"plant.{err.field}", err.reason) from None
    model_delay = v.get("timing.transport_delay_s", base.delay_s)
    delay = v.get("loop.delay_s", base.delay_s)
    limit_changes = {k: v[f"limits.{k}"] for k in ("w_max", "slew_max") if f"limits.{k}" in v}
    limits = dataclasses.replace(base.limits, **limit_changes)
    controller = v.get("gateway.controller", base.controller)
    gains = v.get("gateway.gains", base.gains)
    loop = CampaignLoop(
        controller=controller, scenario=scenario, rate_hz=rate, duration=spec.duration_s,
        gains=gains, delay=delay, model_delay=model_delay, plant=plant,
        nominal_beta=nominal.beta, limits=limits, jerk_limited=gw.jerk_limited,
        jerk_limits=gw.jerk_limits, seed=seed, check=False, design_plant=nominal,
        wo_scale=v.get("controller.wo_scale", 1.0), k_scale=v.get("controller.k_scale", 1.0),
        g0_scale=v.get("controller.g0_scale"))
    if spec.mode == "offline":
        return RunTask(sample, scenario, v, seed, loop)
    if not 0 <= delay < 1.0 / rate:
        raise ConfigError("delay", f"lock-step needs a delay within one period "
                                   f"({1e3 / rate:g} ms), got {delay * 1e3:g} ms")
    timing = dataclasses.replace(gw.timing, rate_hz=rate, transport_delay_s=model_delay)
    gateway = dataclasses.replace(
        gw, controller=controller, gains=gains, scenario=scenario, timing=timing,
        limits=dataclasses.replace(gw.limits, **limit_changes))
    drive = DriveConfig(period_s=timing.period, timing=timing.drive_timing, seed=seed,
                        status_period_s=gw.safety.drive_status_period_s)
    return RunTask(sample, scenario, v, seed, loop, gateway, drive)


def _blame(err: ConfigError, values: dict[str, Any], sample: int) -> ConfigError:
    """The parameter a refused field comes from (``beta``: ``plant.beta_scale`` where that is
    varied), with the sample that drew the value."""
    field = PARAMETER_OF.get(err.field, err.field)
    if field == "plant.beta" and "plant.beta_scale" in values:
        field = "plant.beta_scale"
    if field in ("plant.a0", "plant.a1", "plant.a2") and "plant.friction_scale" in values:
        field = "plant.friction_scale"
    drawn = ", ".join(f"{k} = {x:g}" if isinstance(x, float) else f"{k} = {x}"
                      for k, x in values.items())
    if field in values:
        key = f"parameters.{field}"
    elif field in ("gateway.controller", "gateway.gains"):
        key = field.removeprefix("gateway.")     # the campaign's own key (or its config's)
    else:
        key = f"parameters ({field})"
    return ConfigError(key, f"sample {sample} ({drawn or 'no parameters'}): {err.reason}")


# -- a worker's part -----------------------------------------------------------------------------
def run_one(task: RunTask) -> dict[str, Any]:
    """Run ``task``; its row: sample, scenario, the sampled values, the figures, wall time."""
    t0 = time.perf_counter()
    figures = _lockstep(task) if task.gateway is not None else _offline(task)
    return {"sample": task.sample, "scenario": task.scenario, **task.values,
            "noise_seed": task.noise_seed, **figures, "wall_time_s": time.perf_counter() - t0}


def _offline(task: RunTask) -> dict[str, Any]:
    s = simulate(task.loop).summary()
    return _figures(s, s["margins"], fault="", diverged=s["diverged"],
                    diverged_at=s["diverged_at_s"], hf=s["command_hf_rms_rad_s"])


def _lockstep(task: RunTask) -> dict[str, Any]:
    from eha_hil.runs.lockstep import run_lockstep

    loop = task.loop
    r = run_lockstep(task.gateway, loop.plant, task.drive, loop.duration,
                     transport_delay=loop.delay)
    s = r.summary()
    rows = r.rows
    armed = np.isfinite(rows["t_scn"])
    hf = command_hf_rms(rows["t_scn"][armed], rows["command"][armed], loop.rate_hz)
    s["max_abs_command_rad_s"] = (float(np.max(np.abs(rows["command"][armed])))
                                  if armed.any() else None)
    t_scn, y, _ = r.tracking()
    if loop.scenario == "hold":
        s["position_pp_m"] = position_peak_to_peak(t_scn, y)
    fault = s["fault_events"][0]["code"] if s["fault_events"] else ""
    return _figures(s, loop.margins().as_dict(), fault=fault, diverged=False, diverged_at=None,
                    hf=None if fault else hf)


def _figures(s: dict, margins: dict, fault: str, diverged: bool, diverged_at: float | None,
             hf: float | None) -> dict[str, Any]:
    steps = s.get("steps") or []
    settling = [math.inf if st["settling_time_s"] is None else st["settling_time_s"]
                for st in steps]
    out = {
        "stable": bool(s["stable"]),
        "spectral_radius": _num(s["spectral_radius"]),
        "diverged": bool(diverged),
        "diverged_at_s": _num(diverged_at),
        "fault": fault,
        "rms_error_m": _num(s["rms_error_m"]),
        "max_error_m": _num(s["max_error_m"]),
        "command_hf_rms_rad_s": _num(hf),
        "max_abs_command_rad_s": _num(s.get("max_abs_command_rad_s")),
        "position_pp_m": _num(s.get("position_pp_m")),
        "settling_time_max_s": max(settling) if settling else None,
        "overshoot_max_pct": max((st["overshoot_pct"] for st in steps), default=None),
        "steady_state_error_max_m": max((st["steady_state_error_m"] for st in steps),
                                        default=None),
        "ms_db": _num(margins["ms_db"]),
        "mt_db": _num(margins["mt_db"]),
    }
    if fault:      # a run the supervisor stopped has no figures of the whole run to compare
        for key in ("rms_error_m", "max_error_m", "position_pp_m", "settling_time_max_s",
                    "overshoot_max_pct", "steady_state_error_max_m"):
            out[key] = None
    return out


def _num(x: Any) -> float | None:
    """A figure, None where there is none (NaN: the run was too short for it)."""
    if x is None:
        return None
    x = float(x)
    return None if math.isnan(x) else x
