"""The ``eha-hil simulate`` command line and its JSON contract; the human summary of a run
(``demo``, ``run``) beside its unchanged JSON."""

import json
import re
import shutil
import subprocess
import sys

import pytest

from eha_hil.cli import main
from eha_hil.cli.common import describe_frames

CONTRACT = {"controller": str, "scenario": str, "rate_hz": float, "plant": str, "stable": bool,
            "rms_error_m": float, "max_error_m": float, "max_abs_command_rad_s": float}
STEP_KEYS = {"t_start", "rise_time_s", "overshoot_pct", "settling_time_s", "steady_state_error_m"}


def _json(capsys, *argv):
    assert main(["simulate", *argv, "--json"]) == 0
    out = capsys.readouterr().out
    return json.loads(out)


def test_sine_json_contract(capsys):
    s = _json(capsys, "--scenario", "sine", "--duration", "2")
    for key, typ in CONTRACT.items():
        assert isinstance(s[key], typ), key
    assert (s["controller"], s["scenario"], s["rate_hz"], s["plant"]) == \
        ("eso", "sine", 1000.0, "realistic")
    assert s["stable"] is True and 0 < s["rms_error_m"] < 40e-6
    assert "steps" not in s


def test_step_json_contract(capsys):
    s = _json(capsys, "--scenario", "step", "--duration", "2.5", "--plant", "paper")
    (step,) = s["steps"]
    assert set(step) == STEP_KEYS
    assert step["t_start"] == 1.0 and step["settling_time_s"] < 0.3


def test_a_step_that_never_settles_reports_null(capsys):
    s = _json(capsys, "--scenario", "step", "--duration", "1.05", "--controller", "pid")
    assert s["steps"][0]["settling_time_s"] is None


def test_refused_run_exits_nonzero_with_the_reason_on_stderr(capsys):
    assert main(["simulate", "--gains", "paper", "--json"]) == 3
    cap = capsys.readouterr()
    assert cap.out == ""
    assert "spectral radius" in cap.err and "--gains 1khz" in cap.err


def test_no_check_runs_the_refused_configuration(capsys):
    s = _json(capsys, "--gains", "paper", "--no-check", "--duration", "0.3", "--w-max", "inf",
              "--slew-max", "inf")
    assert s["stable"] is False and s["diverged"] is True and s["rms_error_m"] is None


@pytest.mark.parametrize("argv, field", [(["--rate", "-5"], "--rate"),
                                         (["--w-max", "-1"], "--w-max"),
                                         (["--noise=-1e-6"], "--noise"),
                                         (["--gains", "nope"], "--gains")])
def test_bad_values_refuse_to_start_naming_the_field(capsys, argv, field):
    assert main(["simulate", *argv]) == 2
    assert field in capsys.readouterr().err


def test_plant_config_file(tmp_path, capsys):
    toml = tmp_path / "plant.toml"
    toml.write_text("[plant]\nFL = 500.0\nbeta = 1.5e9\n")
    s = _json(capsys, "--plant-config", str(toml), "--duration", "1.5")
    assert s["stable"]
    toml.write_text("[plant]\nFl = 500.0\n")
    assert main(["simulate", "--plant-config", str(toml)]) == 2
    assert "plant.Fl: unknown key" in capsys.readouterr().err


def test_plot_and_csv_outputs(tmp_path, capsys):
    png, csv = tmp_path / "run.png", tmp_path / "run.csv"
    assert main(["simulate", "--duration", "1", "--plot", str(png), "--csv", str(csv)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    header, first = csv.read_text().splitlines()[:2]
    assert header.startswith("t,ref,y,xp") and "d_hat" in header and "d_true" in header
    assert len(first.split(",")) == len(header.split(","))


def test_console_script_is_installed():
    exe = shutil.which("eha-hil") or [sys.executable, "-m", "eha_hil.cli"]
    cmd = [exe] if isinstance(exe, str) else exe
    out = subprocess.run([*cmd, "simulate", "--duration", "1", "--json"], capture_output=True,
                         text=True, check=True)
    assert json.loads(out.stdout)["controller"] == "eso"


def test_stale_samples_are_told_apart_from_rejections():
    healthy = {"accepted": {"EHA_DRIVE_STATUS": 10010, "EHA_ENCODER": 9993}, "ignored": 0,
               "rejected": {"EHA_ENCODER:sample_stale": 7}, "rejected_total": 7}
    assert describe_frames(healthy) == ("20003 accepted, 7 stale samples (expected with two "
                                        "clocks), 0 rejected")
    faulty = {"accepted": {"EHA_ENCODER": 990}, "ignored": 2,
              "rejected": {"EHA_ENCODER:sample_stale": 3, "EHA_ENCODER:e2e_crc": 8,
                           "EHA_DRIVE_STATUS:e2e_jump": 1}, "rejected_total": 12}
    assert describe_frames(faulty, two_clocks=False) == (
        "990 accepted, 3 stale samples, 9 rejected (EHA_DRIVE_STATUS:e2e_jump 1, "
        "EHA_ENCODER:e2e_crc 8)")


def test_demo_summary_names_real_rejections_and_keeps_its_json(capsys):
    argv = ["demo", "--lockstep", "--duration", "2", "--inject", "crc@1,n=4"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "rejected frames" not in text
    line = next(ln for ln in text.splitlines() if "frames received:" in ln)
    assert re.fullmatch(r"  frames received: \d+ accepted, 0 stale samples, 4 rejected "
                        r"\(EHA_ENCODER:e2e_crc 4\)", line), line
    assert main(argv + ["--json"]) == 0
    rx = json.loads(capsys.readouterr().out)["frames"]["gateway_rx"]
    assert set(rx) == {"accepted", "ignored", "rejected", "rejected_total"}
    assert rx["rejected"] == {"EHA_ENCODER:e2e_crc": 4} and rx["rejected_total"] == 4


def test_a_real_time_demo_counts_its_stale_samples_as_expected(capsys):
    assert main(["demo", "--duration", "1"]) == 0
    text = capsys.readouterr().out
    assert re.search(r"^  frames received: \d+ accepted, \d+ stale samples \(expected with two "
                     r"clocks\), \d+ rejected", text, re.M), text
