"""eha-hil: hardware-in-the-loop EHA position control over CAN.

The public API (docs/api.md)::

    from eha_hil import simulate, lockstep, scorecard, Rig, simulated_drive

Its names are looked up on first use (:mod:`eha_hil.api`, module ``__getattr__``), so that
``import eha_hil`` and the command line's start-up import none of it.
"""

from __future__ import annotations

from . import _blas  # noqa: F401  (one BLAS thread: see eha_hil/_blas.py)

__version__ = "0.1.0"

__all__ = ["simulate", "lockstep", "scorecard", "Rig", "simulated_drive", "load_config",
           "Config", "SimulateResult", "LockstepResult", "RigResult", "ScorecardResult",
           "GatewayRun", "Fault", "Injection", "LimitFailure", "StepMetrics", "ConfigError",
           "UnstableLoopError", "Protocol", "load_schema", "__version__"]

TYPE_CHECKING = False     # (typing itself is not imported for it: the CLI's start-up)
if TYPE_CHECKING:
    from .api import (
        Config,
        ConfigError,
        Fault,
        GatewayRun,
        Injection,
        LimitFailure,
        LockstepResult,
        Protocol,
        Rig,
        RigResult,
        ScorecardResult,
        SimulateResult,
        StepMetrics,
        UnstableLoopError,
        load_config,
        load_schema,
        lockstep,
        scorecard,
        simulate,
        simulated_drive,
    )

_API = frozenset(__all__) - {"__version__"}


def __getattr__(name: str) -> object:
    """The API's names, imported on first use (PEP 562): after this package is initialised,
    so that the API's imports of the package's modules are no import circle."""
    if name in _API:
        from . import api

        value = getattr(api, name)
        globals()[name] = value      # looked up once
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | _API)
