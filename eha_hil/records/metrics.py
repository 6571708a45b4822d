"""Tracking metrics of docs/control-design.md section 4, computed from sampled records.

Undefined metrics (a step that never settles) are ``None``, never an exception.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from eha_hil.control.references import StepSegment

SETTLING_BAND = 0.02      # +-2 % of the step size
STEADY_WINDOW_S = 0.2     # steady-state error: mean |e| over the last 0.2 s before the next step
SINE_SKIP_S = 1.0         # sine metrics start after the start-up peaking
SKIPPED_SCENARIOS = ("sine", "hold")   # scenarios whose metrics start after SINE_SKIP_S
COMMAND_HF_CUTOFF_HZ = 20.0  # command_hf_rms: what a 2nd-order zero-phase low-pass at 20 Hz removes


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else math.nan


@dataclass(frozen=True)
class StepMetrics:
    """One step segment ``[t_start, t_end)`` from ``start`` to ``target``.

    rise_time_s: time from 10 % to 90 % of the step (first crossings after t_start).
    overshoot_pct: largest excursion beyond the target, in % of the step size (>= 0).
    settling_time_s: time from t_start after which |x - target| stays within 2 % of the step
        size until the end of the segment; None if it is outside the band at the end.
    steady_state_error_m: mean |x - target| over the last 0.2 s of the segment.
    """

    t_start: float
    rise_time_s: float | None
    overshoot_pct: float
    settling_time_s: float | None
    steady_state_error_m: float

    def as_dict(self) -> dict:
        return asdict(self)


def step_metrics(t: np.ndarray, x: np.ndarray, seg: StepSegment, band_floor: float = 0.0
                 ) -> StepMetrics:
    """Rise 10-90 %, overshoot, settling into the larger of 2 % of the step and
    ``band_floor`` [m] (a small step's 2 % is below the encoder's count), steady-state error
    over the last 0.2 s."""
    sel = (t >= seg.t_start) & (t < seg.t_end)
    ts, xs = t[sel], x[sel]
    size = seg.target - seg.start
    if ts.size == 0 or size == 0:
        raise ValueError(f"step at t = {seg.t_start} s has no samples or zero size")
    progress = (xs - seg.start) / size  # 0 before, 1 at the target, > 1 overshooting
    rise = None
    i10 = np.argmax(progress >= 0.1) if np.any(progress >= 0.1) else None
    i90 = np.argmax(progress >= 0.9) if np.any(progress >= 0.9) else None
    if i10 is not None and i90 is not None and i90 >= i10:
        rise = float(ts[i90] - ts[i10])
    overshoot = max(0.0, float(np.max(progress) - 1.0) * 100.0)
    outside = np.abs(xs - seg.target) > max(SETTLING_BAND * abs(size), band_floor)
    if outside[-1]:
        settling = None
    elif not outside.any():
        settling = 0.0
    else:
        last_out = int(np.nonzero(outside)[0][-1])
        settling = float(ts[last_out + 1] - seg.t_start)
    tail = ts >= seg.t_end - STEADY_WINDOW_S
    sse = float(np.mean(np.abs(xs[tail] - seg.target)))
    return StepMetrics(seg.t_start, rise, overshoot, settling, sse)


def tracking_window(t: np.ndarray, scenario: str) -> np.ndarray:
    """Samples that count for RMS/max error: after 1 s for sine and hold, the whole run
    otherwise."""
    return t >= SINE_SKIP_S if scenario in SKIPPED_SCENARIOS else np.ones_like(t, dtype=bool)


def command_hf_rms(t: np.ndarray, command: np.ndarray, rate_hz: float,
                   cutoff_hz: float = COMMAND_HF_CUTOFF_HZ) -> float:
    """RMS of the command minus its zero-phase low-pass, over the samples after 1 s.

    The low-pass is a 2nd-order Butterworth at ``cutoff_hz`` run forwards and backwards
    (``scipy.signal.sosfiltfilt``: zero phase, so the slow part cancels exactly and what is
    left is the content above the cutoff: the chatter a pump hears). It filters the whole
    record, so the first second only serves as the filter's run-in. NaN when no sample is
    after 1 s or the record is too short for the filter.
    """
    from scipy.signal import butter, sosfiltfilt  # 1 s to import: only where it is used

    sel = t >= SINE_SKIP_S
    sos = butter(2, cutoff_hz, fs=rate_hz, output="sos")
    if not sel.any() or command.size <= 3 * (2 * sos.shape[0] + 1):   # sosfiltfilt's padding
        return math.nan
    slow = sosfiltfilt(sos, command)
    return rms((command - slow)[sel])


def position_peak_to_peak(t: np.ndarray, x: np.ndarray) -> float:
    """max - min of the position over the samples after 1 s (NaN when there is none)."""
    xs = x[t >= SINE_SKIP_S]
    return float(np.ptp(xs)) if xs.size else math.nan
