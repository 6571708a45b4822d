"""Step-test analysis: the plant-spec step metrics of each step, from the encoder samples.

One code path with ``simulate``: :func:`eha_hil.records.metrics.step_metrics` on the samples
(taken at ``t_scn - age``, the instant each was taken) and the step segments of the reference
followed.
"""

from __future__ import annotations

import numpy as np

from eha_hil.control.references import StepSegment
from eha_hil.records.metrics import step_metrics

# A step cut short by the end of a run (or a stop) is reported if it had this long.
MIN_STEP_S = 0.25


def analyse_steps(t: np.ndarray, y: np.ndarray, t_cmd: np.ndarray, command: np.ndarray,
                  segments: list[StepSegment]) -> list[dict]:
    """Metrics per step: ``t_start``, ``target_m``, rise, overshoot, settling, steady-state
    error (:class:`eha_hil.records.metrics.StepMetrics`) and ``peak_command_rad_s`` over the
    segment.

    ``t``/``y``: the samples (excitation time, position); ``t_cmd``/``command``: the commands
    sent at each deadline (excitation time). Steps without ``MIN_STEP_S`` of samples are left
    out (a run stopped early).
    """
    if t.size == 0:
        return []
    t_last = float(t[-1])
    out = []
    for seg in segments:
        if seg.t_start >= t_last - MIN_STEP_S:
            continue
        seg = seg._replace(t_end=min(seg.t_end, t_last + 1e-9))
        metrics = step_metrics(t, y, seg).as_dict()
        in_seg = (t_cmd >= seg.t_start) & (t_cmd < seg.t_end)
        metrics["target_m"] = seg.target
        metrics["peak_command_rad_s"] = (float(np.max(np.abs(command[in_seg])))
                                         if in_seg.any() else None)
        out.append(metrics)
    return out
