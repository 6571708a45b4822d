"""What the public API's runs return: frozen dataclasses, the headline figures as typed
attributes, the run's arrays, and ``to_json()``, the command's ``--json`` output whole.

Each result is made from the payload the command prints (the same summary function builds it,
:func:`json_payload` turns it into what ``--json`` prints) and from the run's record, by the
pure functions of this module; the runs themselves are in :mod:`eha_hil.api.runs` and
:mod:`eha_hil.api.rig`. The arrays are read-only copies: a result does not change.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from eha_hil.records.metrics import StepMetrics

__all__ = ["Fault", "Injection", "LimitFailure", "GatewayRun", "LockstepResult", "RigResult",
           "ScorecardResult", "SimulateResult", "StepMetrics", "json_payload"]


def json_payload(summary: Mapping[str, Any]) -> dict[str, Any]:
    """``summary`` as the command's ``--json`` prints it, read back: non-finite numbers as
    None, numpy scalars as Python numbers, tuples as lists, every key a string."""
    from eha_hil.cli.common import json_value  # (the CLI's conversion, not a second one)

    return json_value(dict(summary))


def _read_only(values: Any) -> np.ndarray:
    out = np.array(values, copy=True)
    out.flags.writeable = False
    return out


@dataclass(frozen=True)
class Fault:
    """A fault the gateway latched (``fault_events`` of the JSON)."""

    code: str                   # FaultCode name, e.g. "ENCODER_STUCK"
    t: float                    # [s] since the run started
    detail: str                 # what the detection saw
    cause: str | None = None    # the real-time demo's reading of the host's timing, else None

    @classmethod
    def from_json(cls, event: Mapping[str, Any]) -> Fault:
        return cls(event["code"], event["t"], event["detail"], event.get("cause"))


@dataclass(frozen=True)
class Injection:
    """A fault injected into the simulated drive and what came of it (``injections``)."""

    spec: str                         # as given, "stuck@4,for=1"
    kind: str
    t: float                          # [s] when it began
    detected_code: str | None         # the first fault latched at or after it, None: none
    detected_after_s: float | None
    true_travel_m: float | None       # how far the piston really moved until standstill

    @classmethod
    def from_json(cls, row: Mapping[str, Any]) -> Injection:
        return cls(row["spec"], row["kind"], row["t"], row["detected_code"],
                   row["detected_after_s"], row["true_travel_m"])


@dataclass(frozen=True)
class LimitFailure:
    """A scorecard limit that failed (``verdict.failures``)."""

    case: str
    metric: str
    value: float | None       # None: the row has no value for it (a step that never settled)
    limit: float
    kind: str                 # "max": a ceiling; "min": a floor
    row: dict[str, Any]       # the row's names: controller, corner and its own keys

    @classmethod
    def from_json(cls, f: Mapping[str, Any]) -> LimitFailure:
        return cls(f["case"], f["metric"], f["value"], f["limit"], f["kind"], dict(f["row"]))


def _steps(payload: Mapping[str, Any]) -> tuple[StepMetrics, ...]:
    return tuple(StepMetrics(s["t_start"], s["rise_time_s"], s["overshoot_pct"],
                             s["settling_time_s"], s["steady_state_error_m"])
                 for s in payload.get("steps", ()))


@dataclass(frozen=True, eq=False, kw_only=True)
class _Result:
    _json: dict[str, Any] = field(repr=False)

    def to_json(self) -> dict[str, Any]:
        """The command's ``--json`` output for the same arguments (a copy)."""
        return copy.deepcopy(self._json)


@dataclass(frozen=True, eq=False, kw_only=True)
class SimulateResult(_Result):
    """:func:`eha_hil.simulate`: the offline closed loop (``eha-hil simulate --json``)."""

    controller: str
    scenario: str
    rate_hz: float
    plant: str                          # the simulated plant's fidelity
    gains: str                          # the gain preset used
    stable: bool                        # the stability check's verdict
    spectral_radius: float
    diverged: bool
    diverged_at_s: float | None
    rms_error_m: float | None           # true position against the reference
    max_error_m: float | None
    max_abs_command_rad_s: float | None
    command_hf_rms_rad_s: float | None  # the command above 20 Hz
    position_pp_m: float | None         # hold scenario: peak to peak after 1 s
    steps: tuple[StepMetrics, ...]      # step scenario: each step's response
    wall_time_s: float
    time: np.ndarray = field(repr=False)        # [s], one sample a period
    position: np.ndarray = field(repr=False)    # true piston position [m]
    measured: np.ndarray = field(repr=False)    # the encoder's reading [m]
    reference: np.ndarray = field(repr=False)   # [m]
    command: np.ndarray = field(repr=False)     # the limited motor-speed command [rad/s]

    @classmethod
    def from_run(cls, payload: dict[str, Any], run) -> SimulateResult:
        """``payload``: :func:`json_payload` of the run's summary; ``run``: the
        :class:`eha_hil.simulation.SimulationResult`."""
        return cls(
            _json=payload, controller=payload["controller"], scenario=payload["scenario"],
            rate_hz=payload["rate_hz"], plant=payload["plant"], gains=payload["gains"],
            stable=payload["stable"], spectral_radius=payload["spectral_radius"],
            diverged=payload["diverged"], diverged_at_s=payload["diverged_at_s"],
            rms_error_m=payload["rms_error_m"], max_error_m=payload["max_error_m"],
            max_abs_command_rad_s=payload["max_abs_command_rad_s"],
            command_hf_rms_rad_s=payload["command_hf_rms_rad_s"],
            position_pp_m=payload.get("position_pp_m"), steps=_steps(payload),
            wall_time_s=payload["wall_time_s"], time=_read_only(run.t),
            position=_read_only(run.xp), measured=_read_only(run.y),
            reference=_read_only(run.ref), command=_read_only(run.command))


@dataclass(frozen=True, eq=False, kw_only=True)
class GatewayRun(_Result):
    """A run of the gateway over the bus: what :class:`LockstepResult` and
    :class:`RigResult` share (the run summary of ``eha-hil demo`` and ``eha-hil run``)."""

    mode: str                           # "lockstep" or "realtime"
    controller: str
    scenario: str
    rate_hz: float
    gains: str
    stable: bool
    spectral_radius: float
    rms_error_m: float | None           # encoder samples against the reference, while armed
    max_error_m: float | None
    cycles: int
    missed_cycles: int
    final_state: str                    # "STOPPED" after every run that ended
    fault_events: tuple[Fault, ...]
    first_safe_command_after_fault_s: float | None
    max_abs_command_after_fault_rad_s: float | None   # 0.0: the motor was stopped
    steps: tuple[StepMetrics, ...]
    wall_time_s: float
    time: np.ndarray = field(repr=False)        # [s] each cycle's deadline since the run began
    position: np.ndarray = field(repr=False)    # the sample used [m] (NaN: none that cycle)
    reference: np.ndarray = field(repr=False)   # [m] (NaN outside arming and running)
    command: np.ndarray = field(repr=False)     # the speed sent [rad/s]
    enable: np.ndarray = field(repr=False)      # the command's Enable
    rows: np.ndarray = field(repr=False)        # the whole cycle record (CYCLE_FIELDS)

    @property
    def faulted(self) -> bool:
        return bool(self.fault_events)

    @staticmethod
    def _fields(payload: dict[str, Any], run) -> dict[str, Any]:
        rows = run.rows
        origin = run.gateway.t_origin
        t = rows["t"] - (origin if origin is not None else (rows["t"][0] if rows.size else 0.0))
        return dict(
            _json=payload, mode=payload["mode"], controller=payload["controller"],
            scenario=payload["scenario"], rate_hz=payload["rate_hz"], gains=payload["gains"],
            stable=payload["stable"], spectral_radius=payload["spectral_radius"],
            rms_error_m=payload["rms_error_m"], max_error_m=payload["max_error_m"],
            cycles=payload["cycles"], missed_cycles=payload["missed_cycles"],
            final_state=payload["final_state"],
            fault_events=tuple(Fault.from_json(e) for e in payload["fault_events"]),
            first_safe_command_after_fault_s=payload["first_safe_command_after_fault_s"],
            max_abs_command_after_fault_rad_s=payload["max_abs_command_after_fault_rad_s"],
            steps=_steps(payload), wall_time_s=payload["wall_time_s"], time=_read_only(t),
            position=_read_only(rows["y"]), reference=_read_only(rows["ref"]),
            command=_read_only(rows["command"]), enable=_read_only(rows["enable"] != 0),
            rows=_read_only(rows))


@dataclass(frozen=True, eq=False, kw_only=True)
class LockstepResult(GatewayRun):
    """:func:`eha_hil.lockstep`: gateway and simulated drive in simulated time
    (``eha-hil demo --lockstep --json``)."""

    injections: tuple[Injection, ...]

    @classmethod
    def from_run(cls, payload: dict[str, Any], run) -> LockstepResult:
        """``payload``: :func:`json_payload` of the run's summary; ``run``: the
        :class:`eha_hil.runs.common.RunResult`."""
        return cls(**cls._fields(payload, run),
                   injections=tuple(Injection.from_json(i)
                                    for i in payload.get("injections", ())))


@dataclass(frozen=True, eq=False, kw_only=True)
class RigResult(GatewayRun):
    """:class:`eha_hil.Rig`: the gateway in real time on a bus (``eha-hil run --json``)."""

    @classmethod
    def from_run(cls, payload: dict[str, Any], run) -> RigResult:
        return cls(**cls._fields(payload, run))


@dataclass(frozen=True, eq=False, kw_only=True)
class ScorecardResult(_Result):
    """:func:`eha_hil.scorecard` (``eha-hil scorecard --json``); every case's rows, the worst
    of each metric and the limits are in :meth:`to_json`."""

    controllers: tuple[str, ...]
    rate_hz: float
    gains: str
    plant: str
    delay_s: float
    quick: bool
    lockstep: bool
    corners: tuple[str, ...]
    passed: bool                          # every limit holds (the command's exit status 0)
    failures: tuple[LimitFailure, ...]
    wall_time_s: float

    @classmethod
    def from_payload(cls, payload: dict[str, Any]) -> ScorecardResult:
        verdict = payload["verdict"]
        return cls(
            _json=payload, controllers=tuple(payload["controllers"]), rate_hz=payload["rate_hz"],
            gains=payload["gains"], plant=payload["plant"], delay_s=payload["delay_s"],
            quick=payload["quick"], lockstep=payload["lockstep"],
            corners=tuple(payload["corners"]), passed=verdict["pass"],
            failures=tuple(LimitFailure.from_json(f) for f in verdict["failures"]),
            wall_time_s=payload["wall_time_s"])

    def worst(self, controller: str | None = None) -> dict[str, Any]:
        """case -> metric -> {value, row}: the worst row of each metric, of ``controller``
        (default: the first scored)."""
        return copy.deepcopy(self._json["worst"][controller or self.controllers[0]])
