"""The pytest plugin (eha_hil/pytest_plugin.py) and the project that uses it,
examples/downstream-ci/: its tests pass through pytester here, and in a fresh venv that
installs eha-hil from this tree (slow)."""

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest_plugins = ["pytester"]

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "downstream-ci"
EXAMPLE_TESTS = 5


@pytest.fixture(scope="module", autouse=True)
def _everything_imported():
    """The runs' modules imported here first: an in-process pytest run forgets the modules
    it imported when it ends, and an extension module (numpy's) cannot be imported twice."""
    import eha_hil.runs.live  # noqa: F401  (the simulated drive's loop)
    from eha_hil import lockstep

    lockstep(duration=0.01)    # (and the plant's compiled kernel, numba's)


def test_the_downstream_example_passes(pytester, monkeypatch):
    """Its own ini file (and so its gateway.toml), its tests, the plugin from the entry point
    of this installation; nothing written into the example (no cache, no bytecode)."""
    monkeypatch.setattr(sys, "dont_write_bytecode", True)
    result = pytester.runpytest_inprocess(
        "-c", str(EXAMPLE / "pyproject.toml"), "--rootdir", str(EXAMPLE), "-p",
        "no:cacheprovider", str(EXAMPLE / "tests"))
    result.assert_outcomes(passed=EXAMPLE_TESTS)


def test_the_configuration_comes_from_the_option_else_the_ini_file(pytester):
    pytester.makefile(".toml", pid='[gateway]\ncontroller = "pid"\n',
                      eso='[gateway]\ncontroller = "eso"\n')
    pytester.makepyfile(test_it="""
        def test_config(eha_config, eha_lockstep, request):
            expected = request.config.getoption("expect")
            assert (eha_config and eha_config.name) == (expected or None)
            r = eha_lockstep(duration=0.1)
            assert r.controller == (eha_config.stem if eha_config else "eso")
            assert r.cycles == 100
            assert eha_lockstep(config=None, duration=0.1).controller == "eso"
        """)
    pytester.makeconftest("""
        def pytest_addoption(parser):
            parser.addoption("--expect")
        """)
    pytester.runpytest_inprocess().assert_outcomes(passed=1)          # none: the defaults
    pytester.makeini("[pytest]\neha_config = pid.toml\n")
    pytester.runpytest_inprocess("--expect", "pid.toml").assert_outcomes(passed=1)
    pytester.runpytest_inprocess("--expect", "eso.toml",
                                 "--eha-config", "eso.toml").assert_outcomes(passed=1)
    missing = pytester.runpytest_inprocess("--eha-config", "nope.toml")
    missing.assert_outcomes(errors=1)
    missing.stdout.fnmatch_lines(["*eha-hil: the gateway configuration*nope.toml*not a file*"])


def _copy(src: Path, dst: Path) -> Path:
    """A tree without what builds, runs and version control leave in it."""
    return shutil.copytree(src, dst, ignore=shutil.ignore_patterns(
        ".git", "*.egg-info", "build", "dist", "__pycache__", ".pytest_cache", ".venv", "venv",
        "*.pyc"))


@pytest.mark.slow
def test_the_downstream_example_passes_in_a_fresh_venv(tmp_path):
    """What a downstream project's CI does: a venv of its own, eha-hil installed into it
    (from a copy of this tree: the build leaves nothing in the working tree), the example's
    tests run where nothing of this repository is on the path."""
    project = _copy(ROOT, tmp_path / "eha-hil")
    example = _copy(EXAMPLE, tmp_path / "downstream-ci")
    venv = tmp_path / "venv"
    t0 = time.monotonic()
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    python = str(venv / "bin" / "python")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    install = subprocess.run([python, "-m", "pip", "install", "-q", str(project), str(example)],
                             capture_output=True, text=True, timeout=1800, env=env)
    assert install.returncode == 0, install.stdout + install.stderr
    t_install = time.monotonic() - t0
    where = subprocess.run([python, "-c", "import eha_hil; print(eha_hil.__file__)"],
                           capture_output=True, text=True, check=True, cwd=example, env=env)
    assert Path(where.stdout.strip()).is_relative_to(venv)    # the installed copy, not this tree
    run = subprocess.run([python, "-m", "pytest", "-q", "-p", "no:cacheprovider"], cwd=example,
                         capture_output=True, text=True, timeout=900, env=env)
    assert run.returncode == 0, run.stdout + run.stderr
    assert f"{EXAMPLE_TESTS} passed" in run.stdout, run.stdout
    print(f"fresh venv: install {t_install:.0f} s, example's tests "
          f"{time.monotonic() - t0 - t_install:.0f} s")
