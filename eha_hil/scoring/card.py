"""The scorecard: every case in every corner, run in a process pool, checked against limits."""

from __future__ import annotations

import concurrent.futures
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

from eha_hil.schemas import schema_id

from .cases import CASES, run_case
from .corners import CORNERS, Corner, Rig
from .limits import FLOORS, METRICS, check_row, describe


@dataclass
class Scorecard:
    rows: dict[str, list[dict]]       # case -> rows, in corner order
    limits: dict
    quick: bool
    rigs: tuple[Rig, ...]
    corners: tuple[Corner, ...]
    wall_time_s: float

    def worst(self) -> dict:
        """controller -> case -> metric -> {value, row}: the worst row of each metric."""
        out: dict = {}
        for case in CASES:
            for row in self.rows[case]:
                for metric in METRICS[case]:
                    value = row.get(metric)
                    if value is None and metric in FLOORS and row.get("bandwidth_above_band"):
                        continue
                    slot = out.setdefault(row["controller"], {}).setdefault(case, {})
                    old = slot.get(metric)
                    if old is None or _worse(metric, value, old["value"]):
                        slot[metric] = {"value": value, "row": describe(case, row)}
        return out

    def failures(self) -> list[dict]:
        return [f for case in CASES for row in self.rows[case]
                for f in check_row(self.limits, case, row)]

    def as_dict(self) -> dict:
        failures = self.failures()
        rig = self.rigs[0]
        return {
            "schema": schema_id("scorecard"),
            "controllers": [r.controller for r in self.rigs],
            "rate_hz": rig.rate_hz,
            "gains": rig.gains,
            "plant": rig.plant.fidelity,
            "delay_s": rig.delay_s,
            "quick": self.quick,
            "lockstep": rig.lockstep,
            "corners": [c.name for c in self.corners],
            **{case: self.rows[case] for case in CASES},
            "worst": self.worst(),
            "verdict": {"pass": not failures, "failures": failures},
            "limits": self.limits,
            "wall_time_s": self.wall_time_s,
        }


def _worse(metric: str, value, old) -> bool:
    if old is None:
        return False
    if value is None:
        return True
    return value < old if metric in FLOORS else value > old


def _task(args: tuple) -> tuple[str, int, list[dict]]:
    case, rig, corner, index, quick = args
    return case, index, run_case(case, rig, corner, quick)


def scorecard(rig: Rig, limits: dict, controllers: Sequence[str] = ("eso",), quick: bool = False,
              jobs: int | None = None, progress: Callable[[int, int], None] | None = None,
              corners: Sequence[Corner] = CORNERS) -> Scorecard:
    """Every case of every corner for each controller; ``jobs`` processes (None: the cores,
    1: in this process). ``corners``: all of them unless an engineer narrows the run (the
    verdict then covers only those)."""
    t0 = time.perf_counter()
    corners = tuple(corners)
    rigs = tuple(replace(rig, controller=c) for c in controllers)
    tasks = [(case, r, c, i, quick) for r in rigs for i, c in enumerate(corners)
             for case in CASES]
    # the long cases first, so that the pool's last tasks are short
    tasks.sort(key=lambda t: ("frf", "load_steps", "hold", "steps", "sine", "margins")
               .index(t[0]))
    jobs = (os.cpu_count() or 1) if jobs is None else jobs
    results: dict[tuple, list[dict]] = {}
    if jobs <= 1:
        for n, task in enumerate(tasks, 1):
            case, i, rows = _task(task)
            results[(task[1].controller, case, i)] = rows
            if progress:
                progress(n, len(tasks))
    else:
        with concurrent.futures.ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = {pool.submit(_task, t): t for t in tasks}
            for n, future in enumerate(concurrent.futures.as_completed(futures), 1):
                case, i, rows = future.result()
                results[(futures[future][1].controller, case, i)] = rows
                if progress:
                    progress(n, len(tasks))
    rows = {case: [row for r in rigs for i in range(len(corners))
                   for row in results[(r.controller, case, i)]] for case in CASES}
    return Scorecard(rows, limits, quick, rigs, corners, time.perf_counter() - t0)
