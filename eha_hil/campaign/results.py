"""A campaign's rows: their columns, the Parquet file, and the summary (pure but for the file).

One row per run (sample x scenario). The Parquet file holds the rows sorted by sample and then
scenario in the campaign's order, so that two executors' files compare row for row (all but
``wall_time_s``); while the campaign runs, the finished rows go to ``OUT.partial`` a row group
at a time, so that a killed run leaves them behind.

The summary (:func:`summarise`, the ``--json`` object, ``eha_hil/schemas/campaign.json``):
per scenario and metric the percentiles p50, p90, p99 (the inverted-CDF estimate: a figure of a
real run, never an interpolation) and max over the runs that have the figure, the failures
(a fault, a divergence, a metric above its ``[limits]`` bound), and the worst run of each metric
with the command that runs it alone.
"""

from __future__ import annotations

import json
import math
import os
import shlex
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from eha_hil.schemas import schema_id

from .spec import METRICS, CampaignSpec

SCHEMA_ID = schema_id("campaign")     # eha_hil/schemas/campaign.json
FLAGS = ("stable", "diverged")
FIGURES = ("spectral_radius", "diverged_at_s", "rms_error_m", "max_error_m",
           "command_hf_rms_rad_s", "max_abs_command_rad_s", "position_pp_m",
           "settling_time_max_s", "overshoot_max_pct", "steady_state_error_max_m", "ms_db",
           "mt_db", "wall_time_s")
PERCENTILES = (50, 90, 99)


def columns(spec: CampaignSpec) -> list[tuple[str, str]]:
    """(name, type) of every column: int, str, float or bool."""
    params = [(p.name, "float" if p.knob.numeric else "str") for p in spec.parameters]
    return ([("sample", "int"), ("scenario", "str"), *params, ("noise_seed", "int"),
             ("stable", "bool"), ("diverged", "bool"), ("fault", "str")]
            + [(name, "float") for name in FIGURES])


def sort_rows(spec: CampaignSpec, rows: Iterable[dict]) -> list[dict]:
    order = {s: i for i, s in enumerate(spec.scenarios)}
    return sorted(rows, key=lambda r: (r["sample"], order[r["scenario"]]))


# -- the Parquet file ----------------------------------------------------------------------------
def _arrow_schema(spec: CampaignSpec, metadata: dict[str, str]):
    import pyarrow as pa

    types = {"int": pa.int64(), "str": pa.string(), "float": pa.float64(), "bool": pa.bool_()}
    return pa.schema([(name, types[kind]) for name, kind in columns(spec)],
                     metadata={k.encode(): v.encode() for k, v in metadata.items()})


def _table(schema, rows: Sequence[dict]):
    import pyarrow as pa

    return pa.Table.from_pylist([{name: row.get(name) for name in schema.names} for row in rows],
                                schema=schema)


class ResultsFile:
    """The rows of one campaign: appended as they finish, written sorted at :meth:`close`."""

    FLUSH_S = 5.0

    def __init__(self, path: str | Path, spec: CampaignSpec, about: dict[str, Any]):
        import pyarrow.parquet as pq

        self.path = Path(path)
        self.partial = self.path.with_name(self.path.name + ".partial")
        self.spec = spec
        self.schema = _arrow_schema(spec, {"eha-hil/campaign": json.dumps(about),
                                           "eha-hil/campaign-file": spec.text})
        self.rows: list[dict] = []
        self._pending: list[dict] = []
        self._writer = pq.ParquetWriter(self.partial, self.schema)
        self._flushed = time.monotonic()

    def add(self, row: dict) -> None:
        self.rows.append(row)
        self._pending.append(row)
        if time.monotonic() - self._flushed >= self.FLUSH_S:
            self.flush()

    def flush(self) -> None:
        if self._pending:
            self._writer.write_table(_table(self.schema, self._pending))
            self._pending = []
        self._flushed = time.monotonic()

    def discard(self) -> None:
        """No rows to keep (the campaign failed before any run): no file, not even the
        partial one; a file already at ``path`` stays as it was."""
        self._writer.close()
        self.partial.unlink(missing_ok=True)

    def close(self) -> Path:
        """The sorted file in place of the partial one (written aside, then renamed)."""
        import pyarrow.parquet as pq

        self.flush()
        self._writer.close()
        tmp = self.path.with_name(self.path.name + ".tmp")
        pq.write_table(_table(self.schema, sort_rows(self.spec, self.rows)), tmp)
        os.replace(tmp, self.path)
        self.partial.unlink(missing_ok=True)
        return self.path


def read_rows(path: str | Path) -> list[dict]:
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pylist()


# -- the summary ---------------------------------------------------------------------------------
def reproduce_command(prefix: str, sample: int, scenario: str) -> str:
    return f"{prefix} --only {sample}:{scenario} --json"


def campaign_prefix(path: str, seed: int | None = None, samples: int | None = None) -> str:
    """``eha-hil campaign FILE`` with the overrides a run's values depend on."""
    words = ["eha-hil", "campaign", path]
    if seed is not None:
        words += ["--seed", str(seed)]
    if samples is not None:
        words += ["--samples", str(samples)]
    return shlex.join(words)


def failures_of(row: dict, limits: dict[str, float]) -> list[dict]:
    """What failed in one run: its fault, its divergence, each metric above its limit (a metric
    the run has no figure for is not held to one: its divergence or fault says why)."""
    out = []
    if row["fault"]:
        out.append(_reason("fault", f"the gateway faulted: {row['fault']}", code=row["fault"]))
    if row["diverged"]:
        at = row["diverged_at_s"]
        out.append(_reason("diverged", "diverged" + ("" if at is None else f" at {at:g} s")))
    for metric, limit in limits.items():
        value = row.get(metric)
        if value is not None and not math.isnan(value) and value > limit:
            out.append(_reason("limit", f"{metric} = {value:.6g} > {limit:g}", metric=metric,
                               value=value, limit=limit))
    return out


def _reason(kind: str, detail: str, **extra: Any) -> dict:
    base = {"kind": kind, "detail": detail, "metric": None, "value": None, "limit": None,
            "code": None}
    return {**base, **extra}


def stats(values: Sequence[float]) -> dict[str, Any]:
    """Percentiles and max of the finite and infinite figures (inf: a step that never settled;
    JSON carries it as null, with ``infinite`` counting them)."""
    x = np.asarray([v for v in values if v is not None and not math.isnan(v)], dtype=float)
    if not x.size:
        return {"n": 0, "infinite": 0, **{f"p{q}": None for q in PERCENTILES}, "max": None}
    pct = np.percentile(x, PERCENTILES, method="inverted_cdf")
    out = {"n": int(x.size), "infinite": int(np.isinf(x).sum())}
    out.update({f"p{q}": _finite(float(p)) for q, p in zip(PERCENTILES, pct)})
    out["max"] = _finite(float(np.max(x)))
    return out


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def summarise(spec: CampaignSpec, rows: Sequence[dict], *, prefix: str, planned: int,
              interrupted: bool = False, executor: dict | None = None,
              out: str | None = None, wall_time_s: float | None = None,
              base: dict | None = None, include_rows: bool = False) -> dict:
    """The summary of ``rows`` (of ``planned`` runs), each worst run with its reproduce command
    (``prefix --only SAMPLE:SCENARIO --json``)."""
    rows = sort_rows(spec, rows)
    params = [p.name for p in spec.parameters]
    scenarios: dict[str, Any] = {}
    failing: list[dict] = []
    for scenario in spec.scenarios:
        mine = [r for r in rows if r["scenario"] == scenario]
        limits = spec.limits.get(scenario, {})
        metrics = {m: stats([r[m] for r in mine]) for m in METRICS
                   if any(r[m] is not None and not math.isnan(r[m]) for r in mine)}
        worst = {}
        for m in metrics:
            have = [r for r in mine if r[m] is not None and not math.isnan(r[m])]
            top = max(have, key=lambda r: r[m])     # the first of equals: the lowest sample
            worst[m] = {"value": _finite(top[m]), "sample": top["sample"],
                        "parameters": {k: top[k] for k in params},
                        "reproduce": reproduce_command(prefix, top["sample"], scenario)}
        counts = {"runs": 0, "faults": 0, "diverged": 0, "limits": {m: 0 for m in limits}}
        codes: dict[str, int] = {}
        for r in mine:
            reasons = failures_of(r, limits)
            if not reasons:
                continue
            counts["runs"] += 1
            for reason in reasons:
                if reason["kind"] == "fault":
                    counts["faults"] += 1
                    codes[reason["code"]] = codes.get(reason["code"], 0) + 1
                elif reason["kind"] == "diverged":
                    counts["diverged"] += 1
                else:
                    counts["limits"][reason["metric"]] += 1
            failing.append({"sample": r["sample"], "scenario": scenario, "reasons": reasons,
                            "parameters": {k: r[k] for k in params},
                            "reproduce": reproduce_command(prefix, r["sample"], scenario)})
        scenarios[scenario] = {
            "runs": len(mine), "refused_by_check": sum(not r["stable"] for r in mine),
            "metrics": metrics, "limits": limits, "failures": counts, "fault_codes": codes,
            "worst": worst,
        }
    walls = [r["wall_time_s"] for r in rows]
    summary = {
        "schema": SCHEMA_ID,
        "campaign": str(spec.path) if spec.path is not None else None,
        "mode": spec.mode,
        "base": base or {},
        "seed": spec.seed,
        "samples": spec.samples,
        "grid_points": spec.grid_points,
        "scenarios": list(spec.scenarios),
        "duration_s": spec.duration_s,
        "parameters": {p.name: p.dist.as_dict() for p in spec.parameters},
        "runs": {"planned": planned, "done": len(rows), "interrupted": interrupted,
                 "failed": len(failing)},
        "executor": executor or {},
        "out": out,
        "wall_time_s": wall_time_s,
        "run_wall_time_s": {"mean": float(np.mean(walls)) if walls else None,
                            "max": float(np.max(walls)) if walls else None,
                            "total": float(np.sum(walls)) if walls else 0.0},
        "per_scenario": scenarios,
        "failures": failing,
    }
    if include_rows:
        summary["rows"] = [_json_row(r) for r in rows]
    return summary


def _json_row(row: dict) -> dict:
    return {k: (_finite(v) if isinstance(v, float) else v) for k, v in row.items()}
