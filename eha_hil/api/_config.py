"""The ``config`` argument of the public API: a gateway configuration file, the same document
as a dict, or nothing (the defaults), read into :class:`~eha_hil.settings.RunSettings`."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeAlias

from eha_hil.settings import RunSettings, drive_problems, load_settings, settings_from_mapping

#: What every ``config`` parameter takes: the path of a gateway TOML file (``eha-hil run
#: --config``), a dict with the file's tables, or None for the defaults.
Config: TypeAlias = str | os.PathLike[str] | Mapping[str, Any] | RunSettings | None


def load_config(config: Config) -> RunSettings:
    """The settings of ``config``, refused as ``eha-hil run`` refuses the file: a ConfigError
    that names the dotted key (``timing.rate_hz``) and the reason.

    A dict is the file's document (``{"timing": {"rate_hz": 2000}}``); its relative paths
    (a DBC, a drive's files) are relative to the working directory, a file's to the file.
    """
    if config is None:
        return RunSettings()
    if isinstance(config, RunSettings):
        return config
    if isinstance(config, str | os.PathLike):
        return load_settings(Path(config))
    if isinstance(config, Mapping):
        settings = settings_from_mapping(_document(config))
        problems = drive_problems(settings)      # what load_settings checks of a file
        if problems:
            raise problems[0]
        return settings
    raise TypeError(f"config must be a path, a dict or None, not {type(config).__name__}")


def _document(value: Any) -> Any:
    """A mapping as the TOML reader gives it: dicts and lists all the way down."""
    if isinstance(value, Mapping):
        return {str(k): _document(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_document(v) for v in value]
    return value
