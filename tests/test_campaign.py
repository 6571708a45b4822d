"""eha-hil campaign: the file refused key by key, the sampling a function of (seed, sample)
alone, the same rows from every executor, the rows kept on Ctrl-C, each worst run reproduced by
its command, the summary against its schema."""

from __future__ import annotations

import contextlib
import io
import json
import math
import shlex
from pathlib import Path

import jsonschema
import pytest

from eha_hil.campaign import runs as campaign_runs
from eha_hil.campaign.distributions import Distribution
from eha_hil.campaign.executors import run_tasks
from eha_hil.campaign.results import read_rows, stats
from eha_hil.campaign.runs import plan, resolve_base
from eha_hil.campaign.sampling import noise_seed, sample_values, stream
from eha_hil.campaign.spec import load_campaign, parse_campaign
from eha_hil.cli import main
from eha_hil.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]
SCHEMA = json.loads((ROOT / "eha_hil" / "schemas" / "campaign.json").read_text())

SMALL = """\
scenarios = ["sine", "step"]
duration_s = 1.3
samples = 2
seed = 11

[parameters]
plant.beta_scale = { dist = "uniform", low = 0.5, high = 1.5 }
plant.FL = { dist = "normal", mean = 200.0, std = 400.0, low = -1000.0, high = 1000.0 }
plant.friction_scale = { dist = "lognormal", median = 1.0, sigma = 0.3 }
"loop.delay_s" = { dist = "uniform", low = 0.1e-3, high = 0.6e-3 }
gateway.gains = { dist = "grid", values = ["1khz", "1khz-basic"] }

[limits]
rms_error_m = 6e-6
[limits.step]
overshoot_max_pct = 4.0
"""


def _cli(*argv: str) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(list(argv))
    return code, out.getvalue()


def _spec(text: str, tmp_path: Path | None = None):
    import tomllib

    return parse_campaign(tomllib.loads(text), tmp_path)


def _without_wall_time(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in rows]


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """The small campaign run once on the local pool: (file, summary, Parquet rows)."""
    d = tmp_path_factory.mktemp("campaign")
    path = d / "small.toml"
    path.write_text(SMALL)
    out = d / "local.parquet"
    code, text = _cli("campaign", str(path), "--jobs", "2", "--out", str(out), "--json")
    summary = json.loads(text)
    assert code == 1, "the limits are set so that some runs fail"
    return path, summary, read_rows(out)


# -- the file --------------------------------------------------------------------------------------
BASE = 'scenarios = ["sine"]\nsamples = 2\nseed = 1\n'
BAD = [
    ('foo = 1\n' + BASE, "foo"),
    ('scenarios = ["sine"]\nsamples = 2\n', "seed"),
    ('scenarios = ["sine", "zigzag"]\nsamples = 2\nseed = 1\n', "scenarios[1]"),
    ('scenarios = ["sine"]\nsamples = 0\nseed = 1\n', "samples"),
    (BASE + 'duration_s = -1\n', "duration_s"),
    (BASE + 'mode = "realtime"\n', "mode"),
    (BASE + '[parameters]\nplant.nope = { dist = "uniform", low = 0, high = 1 }\n',
     "parameters.plant.nope"),
    (BASE + '[parameters]\nplant.beta_scale = { low = 0.5, high = 1.5 }\n',
     "parameters.plant.beta_scale.dist"),
    (BASE + '[parameters]\nplant.beta_scale = { dist = "uniform", low = 1.5, high = 0.5 }\n',
     "parameters.plant.beta_scale.high"),
    (BASE + '[parameters]\nplant.beta_scale = { dist = "uniform", low = -1, high = 0.5 }\n',
     "parameters.plant.beta_scale.low"),
    (BASE + '[parameters]\nplant.a0 = { dist = "normal", mean = 30, std = 10 }\n',
     "parameters.plant.a0.low"),
    (BASE + '[parameters]\nplant.FL = { dist = "normal", mean = 0, std = 1, clip = 3 }\n',
     "parameters.plant.FL.clip"),
    (BASE + '[parameters]\nplant.FL = { dist = "normal", mean = 0, std = 0 }\n',
     "parameters.plant.FL.std"),
    (BASE + '[parameters]\nplant.FL = { dist = "lognormal", sigma = 0.3 }\n',
     "parameters.plant.FL.median"),
    (BASE + '[parameters]\ngateway.gains = { dist = "choice", values = ["1khz", "fast"] }\n',
     "parameters.gateway.gains.values[1]"),
    (BASE + '[parameters]\ngateway.gains = { dist = "uniform", low = 0, high = 1 }\n',
     "parameters.gateway.gains.dist"),
    (BASE + '[parameters]\nplant.FL = { dist = "grid", values = [0, 500, 0] }\n',
     "parameters.plant.FL.values"),
    (BASE + '[parameters]\nplant.FL = { dist = "choice", values = [0, 1], weights = [1] }\n',
     "parameters.plant.FL.weights"),
    (BASE + 'mode = "lockstep"\n[parameters]\n'
            'controller.k_scale = { dist = "uniform", low = 0.8, high = 1.2 }\n',
     "parameters.controller.k_scale"),
    (BASE + 'controller = "pid"\n[parameters]\n'
            'controller.wo_scale = { dist = "uniform", low = 0.8, high = 1.2 }\n',
     "parameters.controller.wo_scale"),
    (BASE + '[parameters]\nplant.beta_scale = { dist = "uniform", low = 0.5, high = 1.5 }\n'
            'plant.beta = { dist = "uniform", low = 1e9, high = 2e9 }\n',
     "parameters.plant.beta_scale"),
    (BASE + '[limits.sine]\nnope_m = 1e-6\n', "limits.sine.nope_m"),
    (BASE + '[limits.hold]\nrms_error_m = 1e-6\n', "limits.hold"),
]


@pytest.mark.parametrize("text, field", BAD, ids=[f for _, f in BAD])
def test_a_bad_file_names_the_key(text, field):
    with pytest.raises(ConfigError) as err:
        _spec(text)
    assert err.value.field == field, err.value


def test_a_value_the_loop_refuses_names_the_parameter_and_the_sample(tmp_path):
    # a stroke the chambers cannot hold: only the combination refuses it, at plan time
    spec = _spec(BASE + '[parameters]\nplant.xp_lim = { dist = "uniform", low = 0.1, '
                        'high = 0.2 }\n')
    with pytest.raises(ConfigError) as err:
        plan(spec, resolve_base(spec))
    assert err.value.field == "parameters (plant.VA0)"
    assert "sample 0 (plant.xp_lim = " in err.value.reason
    spec = _spec(BASE + 'mode = "lockstep"\n[parameters]\n'
                        '"loop.delay_s" = { dist = "uniform", low = 0.5e-3, high = 2e-3 }\n')
    with pytest.raises(ConfigError) as err:
        plan(spec, resolve_base(spec))
    assert err.value.field == "parameters.loop.delay_s"


def test_the_cli_refuses_a_bad_file_with_exit_2_naming_the_key(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(BASE + '[parameters]\nplant.beta_scale = { dist = "uniform", low = 2, '
                           'high = 1 }\n')
    assert main(["campaign", str(path)]) == 2
    assert "parameters.plant.beta_scale.high" in capsys.readouterr().err
    config = tmp_path / "with-config.toml"
    config.write_text('config = "missing.toml"\n' + BASE)
    assert main(["campaign", str(config)]) == 2
    assert "config: " in capsys.readouterr().err


# -- sampling --------------------------------------------------------------------------------------
def test_a_sample_depends_on_the_seed_and_its_index_alone():
    spec = _spec(SMALL)
    forward = [sample_values(spec, i) for i in range(spec.sample_count)]
    backward = [sample_values(spec, i) for i in reversed(range(spec.sample_count))][::-1]
    assert forward == backward
    # more samples: the first ones stay as they were
    more = spec.with_overrides(samples=20)
    assert [sample_values(more, i) for i in range(spec.sample_count)] == forward
    # the parameters in another order: each keeps its values
    lines = SMALL.splitlines()
    start = lines.index("[parameters]") + 1
    params = lines[start:start + 4]
    reordered = "\n".join(lines[:start] + params[::-1] + lines[start + 4:])
    again = _spec(reordered)
    assert [sample_values(again, i) for i in range(spec.sample_count)] == forward
    assert spec.with_overrides(seed=12).seed == 12
    assert sample_values(spec.with_overrides(seed=12), 0) != forward[0]


def test_the_grid_points_share_each_draw():
    spec = _spec(SMALL)
    assert (spec.grid_points, spec.sample_count, spec.run_count) == (2, 4, 8)
    a, b = sample_values(spec, 2), sample_values(spec, 3)     # draw 1 at both grid points
    assert (a["gateway.gains"], b["gateway.gains"]) == ("1khz", "1khz-basic")
    assert {k: v for k, v in a.items() if k != "gateway.gains"} == \
           {k: v for k, v in b.items() if k != "gateway.gains"}
    assert noise_seed(spec, 2) == noise_seed(spec, 3) != noise_seed(spec, 0)


def test_the_distributions_draw_within_their_bounds():
    rng = stream(5, 0, "x")
    clipped = Distribution("normal", mean=0.0, std=1.0, low=-0.5, high=0.5)
    x = [clipped.draw(rng) for _ in range(500)]
    assert min(x) == -0.5 and max(x) == 0.5
    logn = Distribution("lognormal", median=2.0, sigma=0.2)
    y = sorted(logn.draw(rng) for _ in range(501))
    assert min(y) > 0 and 1.8 < y[250] < 2.2
    choice = Distribution("choice", values=("a", "b"), weights=(0.0, 1.0))
    assert {choice.draw(rng) for _ in range(50)} == {"b"}
    uniform = Distribution("uniform", low=1.0, high=2.0)
    assert all(1.0 <= uniform.draw(rng) < 2.0 for _ in range(200))


# -- runs, executors, results ----------------------------------------------------------------------
def test_the_rows_are_one_per_run_with_every_column(small):
    path, summary, rows = small
    spec = load_campaign(path)
    assert [(r["sample"], r["scenario"]) for r in rows] == \
           [(i, s) for i in range(4) for s in ("sine", "step")]
    assert {"plant.beta_scale", "gateway.gains", "noise_seed", "rms_error_m", "max_error_m",
            "command_hf_rms_rad_s", "fault", "diverged", "wall_time_s"} <= set(rows[0])
    assert rows[0] == {**rows[0], **sample_values(spec, 0)}
    assert all(r["fault"] == "" and not r["diverged"] for r in rows)
    step = [r for r in rows if r["scenario"] == "step"]
    assert all(r["settling_time_max_s"] > 0 and r["position_pp_m"] is None for r in step)
    assert summary["runs"] == {"planned": 8, "done": 8, "interrupted": False,
                               "failed": len(summary["failures"])}


def test_local_and_dask_give_the_same_rows(small, tmp_path):
    """Two runs on a LocalCluster of two worker processes: the local pool's rows exactly (and
    the reproduce test below: this process's)."""
    path, _, rows = small
    out = tmp_path / "dask.parquet"
    code, _ = _cli("campaign", str(path), "--executor", "dask", "--jobs", "2", "--only",
                   "3:step", "--only", "0:sine", "--out", str(out), "--json")
    assert code in (0, 1)
    local = [r for r in rows if (r["sample"], r["scenario"]) in ((0, "sine"), (3, "step"))]
    assert _without_wall_time(read_rows(out)) == _without_wall_time(local)


@pytest.mark.slow
def test_local_and_dask_give_the_same_file(small, tmp_path):
    path, _, rows = small
    out = tmp_path / "dask.parquet"
    code, _ = _cli("campaign", str(path), "--executor", "dask", "--jobs", "2", "--out",
                   str(out), "--json")
    assert code == 1
    assert _without_wall_time(read_rows(out)) == _without_wall_time(rows)


def test_ctrl_c_keeps_the_finished_rows(tmp_path, monkeypatch, capsys):
    path = tmp_path / "c.toml"
    path.write_text(SMALL.replace("duration_s = 1.3", "duration_s = 1.1"))
    real, calls = campaign_runs.run_one, []

    def interrupted_at_the_third(task):
        calls.append(task)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(task)

    monkeypatch.setattr(campaign_runs, "run_one", interrupted_at_the_third)
    out = tmp_path / "c.parquet"
    assert main(["campaign", str(path), "--jobs", "1", "--out", str(out), "--json"]) == 130
    captured = capsys.readouterr()
    assert "interrupted: 2 of 8 runs done" in captured.err
    summary = json.loads(captured.out)
    assert summary["runs"]["interrupted"] and summary["runs"]["done"] == 2
    assert [(r["sample"], r["scenario"]) for r in read_rows(out)] == [(0, "sine"), (0, "step")]
    assert not out.with_name(out.name + ".partial").exists()


def test_the_worst_run_is_reproduced_by_its_command(small):
    path, summary, _ = small
    worst = summary["per_scenario"]["sine"]["worst"]["rms_error_m"]
    argv = shlex.split(worst["reproduce"])
    assert argv[:3] == ["eha-hil", "campaign", str(path)]
    code, text = _cli(*argv[1:])
    alone = json.loads(text)
    assert alone["rows"][0]["rms_error_m"] == worst["value"]
    assert alone["per_scenario"]["sine"]["worst"]["rms_error_m"]["value"] == worst["value"]
    assert alone["rows"][0]["sample"] == worst["sample"] and alone["out"] is None
    assert code == (1 if alone["failures"] else 0)
    jsonschema.Draft202012Validator(SCHEMA).validate(alone)


def test_the_summary_conforms_to_its_schema(small):
    _, summary, _ = small
    jsonschema.Draft202012Validator.check_schema(SCHEMA)
    assert summary["schema"] == SCHEMA["$id"] == "eha-hil/campaign/1"
    jsonschema.Draft202012Validator(SCHEMA).validate(summary)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.Draft202012Validator(SCHEMA).validate({**summary, "extra": 1})
    sine = summary["per_scenario"]["sine"]
    assert set(sine["metrics"]["rms_error_m"]) == {"n", "infinite", "p50", "p90", "p99", "max"}
    assert sine["failures"]["limits"]["rms_error_m"] == sum(
        any(r["metric"] == "rms_error_m" for r in f["reasons"])
        for f in summary["failures"] if f["scenario"] == "sine")
    assert summary["failures"] and all(f["reproduce"].endswith("--json")
                                       for f in summary["failures"])


def test_percentiles_are_figures_of_real_runs_and_inf_is_counted():
    s = stats([3.0, 1.0, None, 2.0, math.inf])
    assert s == {"n": 4, "infinite": 1, "p50": 2.0, "p90": None, "p99": None, "max": None}
    s = stats([float(i) for i in range(1, 101)])
    assert (s["p50"], s["p90"], s["p99"], s["max"]) == (50.0, 90.0, 99.0, 100.0)


def test_lockstep_runs_through_the_gateway(tmp_path):
    spec = _spec('scenarios = ["hold"]\nsamples = 1\nseed = 3\nduration_s = 1.2\n'
                 'mode = "lockstep"\n[parameters]\n'
                 'plant.beta_scale = { dist = "choice", values = [0.7] }\n')
    (row,) = run_tasks(plan(spec, resolve_base(spec)), "local", jobs=1)
    assert row["fault"] == "" and row["plant.beta_scale"] == 0.7
    assert row["position_pp_m"] is not None and row["rms_error_m"] < 10e-6
