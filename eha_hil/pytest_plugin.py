"""The pytest plugin of eha-hil: a project's own tests against the gateway and the simulated
drive, without hardware (docs/api.md#the-pytest-plugin).

Installed with the package (entry point ``pytest11``), so loaded in every pytest session of
an environment that has eha-hil: it registers one option, one ini key and the fixtures below,
and imports nothing of the API until a fixture is used.

- ``--eha-config FILE`` (ini ``eha_config``, relative to the ini file): the gateway
  configuration the fixtures use (default: the defaults);
- ``eha_config``: that configuration's path, or None;
- ``eha_lockstep``: ``eha_lockstep(scenario=..., duration=..., inject=..., **kw)`` runs
  :func:`eha_hil.lockstep` with that configuration (``config=`` overrides it);
- ``eha_virtual_bus``: a python-can virtual bus with the simulated drive on it, in real time
  in a thread (:func:`eha_hil.simulated_drive`), stopped and closed after the test.
"""

from __future__ import annotations

from pathlib import Path

import pytest

OPTION = "--eha-config"
INI = "eha_config"


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("eha-hil", "eha-hil: gateway and simulated drive")
    group.addoption(OPTION, dest="eha_config", metavar="FILE", default=None,
                    help="gateway configuration (TOML) of the eha_* fixtures (default: ini "
                         f"{INI}, else the defaults)")
    parser.addini(INI, "gateway configuration (TOML) of the eha_* fixtures, relative to the "
                       "ini file", default=None)


@pytest.fixture(scope="session")
def eha_config(pytestconfig: pytest.Config) -> Path | None:
    """The gateway configuration of the session: ``--eha-config`` (relative to the working
    directory), else ini ``eha_config`` (relative to the ini file), else None (the
    defaults)."""
    given = pytestconfig.getoption("eha_config")
    if given:
        path = Path(given).resolve()
    else:
        value = pytestconfig.getini(INI)
        if not value:
            return None
        base = pytestconfig.inipath.parent if pytestconfig.inipath else pytestconfig.rootpath
        path = (base / value).resolve()
    if not path.is_file():
        raise pytest.UsageError(f"eha-hil: the gateway configuration {str(path)!r} "
                                f"({OPTION} / ini {INI}) is not a file")
    return path


@pytest.fixture
def eha_lockstep(eha_config):
    """A function that runs the gateway and the simulated drive in lock-step with the
    session's configuration and returns the :class:`eha_hil.LockstepResult`: the keywords of
    :func:`eha_hil.lockstep` (``eha_lockstep(duration=2, inject=["silence@1"])``)."""
    from eha_hil.api import lockstep

    def run(**kw):
        kw.setdefault("config", eha_config)
        return lockstep(kw.pop("config"), **kw)

    return run


@pytest.fixture
def eha_virtual_bus(eha_config):
    """A python-can virtual bus with the simulated drive on it, in real time in a thread: the
    test's code sends commands and reads positions on it (or gives it to
    :class:`eha_hil.Rig`); the drive follows the session's configuration. Stopped and closed
    after the test."""
    from eha_hil.api import simulated_drive

    with simulated_drive(eha_config) as bus:
        yield bus
