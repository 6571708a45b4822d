"""The configuration file of ``eha-hil run`` (and ``demo --config``): TOML, refused by field.

Its tables are :data:`TABLES`: [bus], [gateway] (with [gateway.jerk_limits]), [timing],
[limits], [safety], [arming] and [plant], each filled into its dataclass, whose fields declare
their defaults, help, ranges and choices (:func:`eha_hil.config.setting`). Every key is
optional; an unknown key or a bad value refuses to start with its dotted name.
docs/configuration.md lists every key and ``tools/gateway.toml`` is a complete example at the
defaults, both generated from those declarations (``python -m eha_hil.config_reference``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from eha_hil.bus.io import BusConfig
from eha_hil.config import (
    ConfigError,
    at_least,
    from_mapping,
    load_toml,
    setting,
    table_errors,
)
from eha_hil.control.limits import CommandLimits
from eha_hil.drives.config import DriveProfileConfig
from eha_hil.gateway.config import ArmingConfig, GatewayConfig
from eha_hil.model import PlantConfig
from eha_hil.safety.config import SafetyConfig
from eha_hil.timing.config import TimingConfig

RUN_KEYS = ("axis", "dbc", "duration_s", "log")    # of [gateway], kept by RunSettings
#: The tables of the file, in order: the dataclass each fills and what it is for.
TABLES: dict[str, tuple[type, str]] = {
    "bus": (BusConfig, "The CAN bus, opened through python-can (eha_hil.bus.io)."),
    "gateway": (GatewayConfig, ("The controller and the reference it follows, and the run: "
                                "the axis, the DBC, how long, the frame log.")),
    "timing": (TimingConfig, ("The loop's rate, the delays the observer models, how a "
                              "sample's age is measured, and what real time to ask for.")),
    "limits": (CommandLimits, ("Command limits applied before a command leaves: the limited "
                               "value is what the controller records as sent, which keeps the "
                               "loop free of windup.")),
    "safety": (SafetyConfig, "Every threshold of the supervisor (eha_hil.safety)."),
    "arming": (ArmingConfig, "How the gateway arms: WAIT_FEEDBACK -> ARMING -> RUNNING."),
    "drive": (DriveProfileConfig, ("The drive's protocol: the simulated EHA drive's own, or any "
                                   "drive described by DBC files (docs/drives.md).")),
    "plant": (PlantConfig, ("The nominal plant: the controller's g0 and the model of the "
                            "stability check. fidelity picks the preset; any other key "
                            "overrides one of its values.")),
}
SECTIONS = tuple(TABLES)


@dataclass(frozen=True)
class RunSettings:
    gateway: GatewayConfig = field(default_factory=GatewayConfig)
    bus: BusConfig = field(default_factory=BusConfig)
    axis: int = setting(0, help="The axis: the identifiers of axis n are the DBC's + n.",
                        range=(0, 15))
    dbc: str | None = setting(
        None, help="The DBC file of the protocol (a path), checked against what the code "
                   "expects.",
        default_doc="$EHA_HIL_DBC, else the repository's dbc/eha.dbc, else the installed copy",
        example="/opt/eha-hil/share/eha-hil/eha.dbc")
    duration_s: float | None = setting(
        None, help="How long to run [s]; 0: until SIGTERM/SIGINT.", range=at_least(0, inf=True),
        file_default=0)
    log: str | None = setting(
        None, help="Log the bus's raw frames to this file (a path; its suffix picks the "
                   "format).",
        default_doc="no frame log", example="/var/log/eha-hil/frames.log")


def settings_from_mapping(doc: dict[str, Any], base: Path | None = None) -> RunSettings:
    """``base``: the directory the file's relative paths are relative to (its own; default:
    the working directory)."""
    for key in doc:
        if key not in SECTIONS:
            raise ConfigError(key, f"unknown section (known: {', '.join(SECTIONS)})")
    gw_table = dict(doc.get("gateway", {}))
    run = {k: gw_table.pop(k) for k in RUN_KEYS if k in gw_table}
    gw_fields: dict[str, Any] = {}
    for name, cls in (("timing", TimingConfig), ("safety", SafetyConfig),
                      ("arming", ArmingConfig), ("limits", CommandLimits),
                      ("drive", DriveProfileConfig)):
        if name in doc:
            gw_fields[name] = from_mapping(cls, doc[name], prefix=name)
    if "drive" in gw_fields:
        drive = gw_fields["drive"]
        gw_fields["drive"] = dataclasses.replace(drive, dbc=drive.dbc.resolved(base or Path()),
                                                 cia402=drive.cia402.resolved(base or Path()),
                                                 encoder=drive.encoder.resolved(base or Path()))
    if "plant" in doc:
        gw_fields["plant"] = PlantConfig.from_mapping(doc["plant"])
    base = GatewayConfig(**gw_fields) if gw_fields else GatewayConfig()
    gateway = from_mapping(GatewayConfig, gw_table, prefix="gateway", base=base)
    bus = from_mapping(BusConfig, doc.get("bus", {}), prefix="bus")
    for key, value in run.items():
        _check_run_key(key, value)
    duration = run.get("duration_s")
    duration = None if duration is None else float(duration) or None
    return RunSettings(gateway, bus, run.get("axis", 0), run.get("dbc"), duration, run.get("log"))


def _check_run_key(key: str, value: Any) -> None:
    if key == "axis":
        if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value < 16:
            raise ConfigError("gateway.axis", f"must be an integer in 0..15, got {value!r}")
    elif key == "duration_s":
        if isinstance(value, bool) or not isinstance(value, int | float) or not value >= 0:
            raise ConfigError("gateway.duration_s", f"must be a number >= 0, got {value!r}")
    elif not isinstance(value, str):
        raise ConfigError(f"gateway.{key}", f"must be a path string, got {value!r}")


def settings_errors(doc: dict[str, Any], base: Path | None = None) -> list[ConfigError]:
    """Every problem of a configuration document, one per key (``eha-hil check-config``);
    empty if :func:`settings_from_mapping` accepts it."""
    errors = [ConfigError(key, f"unknown section (known: {', '.join(SECTIONS)})")
              for key in doc if key not in SECTIONS]
    for name, cls in (("timing", TimingConfig), ("safety", SafetyConfig),
                      ("arming", ArmingConfig), ("limits", CommandLimits), ("bus", BusConfig),
                      ("drive", DriveProfileConfig)):
        if name in doc:
            errors += table_errors(cls, doc[name], prefix=name)
    if "plant" in doc:
        table = doc["plant"]
        try:
            base = PlantConfig.from_mapping({"fidelity": table.get("fidelity", "realistic")}
                                            if isinstance(table, dict) else {})
        except ConfigError as err:
            errors.append(err)
        else:
            errors += table_errors(PlantConfig, table, prefix="plant", base=base)
    gw_table = dict(doc.get("gateway", {})) if isinstance(doc.get("gateway", {}), dict) else None
    if gw_table is None:
        errors.append(ConfigError("gateway", "must be a table"))
    else:
        for key in RUN_KEYS:
            if key in gw_table:
                try:
                    _check_run_key(key, gw_table.pop(key))
                except ConfigError as err:
                    errors.append(err)
        errors += table_errors(GatewayConfig, gw_table, prefix="gateway")
    if not errors:
        try:      # what only the sections together decide (gains for the rate, ...)
            s = settings_from_mapping(doc, base)
        except ConfigError as err:
            errors.append(err)
        else:     # a drive profile's mapping against its files
            errors += drive_problems(s)
    return errors


def drive_problems(s: RunSettings) -> list[ConfigError]:
    """Every problem of the drive profile's mapping against its files and the settings."""
    drive = s.gateway.drive
    if drive.profile == "eha":
        return []
    from eha_hil.protocol import load_schema

    try:
        schema = load_schema(s.dbc, s.axis)
    except ConfigError as err:
        return [err]
    if drive.profile == "dbc":
        from eha_hil.drives.dbc import mapping_problems

        problems = mapping_problems(drive.dbc, schema, s.gateway.limits.w_max)
    else:
        from eha_hil.drives.canopen_master import configuration_problems

        problems = configuration_problems(drive.cia402, schema, drive.encoder)
    if s.gateway.timing.age_source == "stamp":
        problems.append(ConfigError("timing.age_source", f"\"stamp\", but the position frames "
                                    f"of profile = \"{drive.profile}\" carry no sample time: "
                                    "set age_source = \"receive\""))
    return problems


def load_settings(path: str | Path) -> RunSettings:
    """A configuration file, its relative paths relative to it; a drive profile's mapping is
    checked against its files (the first problem raises)."""
    s = settings_from_mapping(load_toml(path), Path(path).resolve().parent)
    problems = drive_problems(s)
    if problems:
        raise problems[0]
    return s


def with_overrides(s: RunSettings, **bus: Any) -> RunSettings:
    """Command-line bus options on top of the file's."""
    changes = {k: v for k, v in bus.items() if v is not None}
    if not changes:
        return s
    return dataclasses.replace(s, bus=dataclasses.replace(s.bus, **changes))
