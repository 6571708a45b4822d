"""The public Python API of eha-hil (docs/api.md), also importable from ``eha_hil`` itself.

- :func:`simulate`: the offline closed loop (``eha-hil simulate``);
- :func:`lockstep`: the gateway and the simulated drive in simulated time
  (``eha-hil demo --lockstep``);
- :func:`scorecard`: every case in every corner against limits (``eha-hil scorecard``);
- :class:`Rig`: the gateway in real time on a bus, in a thread (``eha-hil run``);
- :func:`simulated_drive`: the simulated drive on a fresh virtual bus, in a thread
  (``eha-hil sim``).

``config`` is everywhere a gateway TOML file, a dict of its tables, or None (the defaults),
refused as the file is (a ConfigError naming the dotted key). Each result is frozen, its
headline figures typed, and its ``to_json()`` is the command's ``--json`` output for the same
arguments.
"""

from eha_hil.config import ConfigError
from eha_hil.control.factory import UnstableLoopError
from eha_hil.protocol import Protocol, load_schema

from ._config import Config, load_config
from .results import (
    Fault,
    GatewayRun,
    Injection,
    LimitFailure,
    LockstepResult,
    RigResult,
    ScorecardResult,
    SimulateResult,
    StepMetrics,
)
from .rig import Rig, simulated_drive
from .runs import lockstep, scorecard, simulate

__all__ = ["simulate", "lockstep", "scorecard", "Rig", "simulated_drive", "load_config",
           "Config", "SimulateResult", "LockstepResult", "RigResult", "ScorecardResult",
           "GatewayRun", "Fault", "Injection", "LimitFailure", "StepMetrics", "ConfigError",
           "UnstableLoopError", "Protocol", "load_schema"]
