"""``eha-hil paper`` in parallel processes gives what the runs give one after the other."""

import json

from eha_hil.cli import main


def _table(path):
    table = json.loads((path / "metrics.json").read_text())
    for row in table.values():
        row.pop("wall_time_s")
    return table


def test_parallel_runs_equal_the_serial_ones(tmp_path, capsys):
    short = ["--duration", "0.01"]
    assert main(["paper", *short, "--out", str(tmp_path / "par"), "--jobs", "2"]) == 0
    assert main(["paper", *short, "--out", str(tmp_path / "ser"), "--jobs", "1"]) == 0
    par, ser = _table(tmp_path / "par"), _table(tmp_path / "ser")
    assert list(par) == ["sine_proposed", "sine_proposed_kd0", "sine_pid", "step_proposed",
                         "step_pid"]
    assert par == ser
    assert (par["step_proposed"]["rms_error_m"] > 0
            and par["sine_proposed"]["max_abs_command_rad_s"] > 0)
    assert (tmp_path / "par" / "fig6_tracking_error.png").stat().st_size > 0
    err = capsys.readouterr().err
    assert "5 runs in" in err and "(2 processes)" in err


def test_jobs_below_one_is_refused(capsys):
    assert main(["paper", "--jobs", "0"]) == 2
    assert "--jobs" in capsys.readouterr().err


def test_a_refused_run_is_reported_as_in_the_serial_run(tmp_path, capsys):
    # 20 kHz is too slow for the Table 1 gains: exit 3 and the check's message, no traceback
    assert main(["paper", "--rate", "20000", "--duration", "0.01", "--out", str(tmp_path),
                 "--jobs", "2"]) == 3
    assert "spectral radius" in capsys.readouterr().err
