"""Every figure of the project (matplotlib, drawn off-screen), in this one module.

- :func:`plot_run`: an offline simulation (``eha-hil simulate --plot``).
- :func:`plot_record`: a gateway run, from its cycle records or from a raw frame log
  (``eha-hil plot``, ``eha-hil demo --plot``), one or two runs overlaid.
- :func:`plot_comparison`, :func:`plot_estimates`: the paper's figures (``eha-hil paper``).
- :func:`plot_scorecard`: ``eha-hil scorecard --plot``.
- :func:`plot_step_test`, :func:`plot_bode`, :func:`plot_identification`: the commissioning
  commands (``step-test``, ``sweep``, ``identify`` with ``--plot``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

UM = 1e6
MM = 1e3
# A line of more points than this is drawn from its M4 aggregate (tsdownsample): per pixel
# column the first, last, lowest and highest point, which renders the same pixels as the whole
# line (Jugel et al., "M4", VLDB 2014), for a figure of at most LINE_COLUMNS columns; a dashed
# line's dashes fall elsewhere along the shorter path. The paper's 100 kHz runs have 10^6
# points a trace: 4.4 s of its figures went into drawing them. A trace with a NaN or an
# infinity (a run that diverged) is drawn whole: M4 keeps only a bin's ends around a gap.
LINE_COLUMNS = 2000
DECIMATE_ABOVE = 4 * LINE_COLUMNS


def _line(ax, t: np.ndarray, y: np.ndarray, *args, **kwargs):
    """``ax.plot(t, y, ...)`` of a long time series through its M4 aggregate."""
    t, y = np.asarray(t), np.asarray(y)
    if y.size > DECIMATE_ABOVE and t.shape == y.shape and np.isfinite(y).all():
        from tsdownsample import M4Downsampler

        keep = M4Downsampler().downsample(np.ascontiguousarray(t, dtype=float),
                                          np.ascontiguousarray(y, dtype=float),
                                          n_out=4 * LINE_COLUMNS)
        t, y = t[keep], y[keep]
    return ax.plot(t, y, *args, **kwargs)


def _save(fig, path: str | Path, layout: bool = True) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if layout:
        fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_run(path: str | Path, t: np.ndarray, ref: np.ndarray, xp: np.ndarray,
             command: np.ndarray, title: str, dist_true: np.ndarray | None = None,
             dist_est: np.ndarray | None = None) -> Path:
    """Reference and position, error, command, and estimated vs true disturbance."""
    panels = 4 if dist_true is not None or dist_est is not None else 3
    fig, ax = plt.subplots(panels, 1, figsize=(9, 2.3 * panels), sharex=True)
    _line(ax[0], t, ref * MM, "k--", lw=1, label="reference x1d")
    _line(ax[0], t, xp * MM, lw=1.2, label="position x1")
    ax[0].set_ylabel("position [mm]")
    ax[0].legend(loc="upper right")
    ax[0].set_title(title)
    _line(ax[1], t, (ref - xp) * UM, lw=1)
    ax[1].set_ylabel("error x1d - x1 [um]")
    _line(ax[2], t, command, lw=1)
    ax[2].set_ylabel("command w [rad/s]")
    if panels == 4:
        if dist_true is not None:
            _line(ax[3], t, dist_true, lw=1.2, label="true d")
        if dist_est is not None:
            _line(ax[3], t, dist_est, "--", lw=1, label="estimated d")
        ax[3].set_ylabel("disturbance [m/s^3]")
        ax[3].legend(loc="upper right")
        _clip_to_body(ax[3], dist_true if dist_true is not None else dist_est)
    ax[-1].set_xlabel("t [s]")
    for a in ax:
        a.grid(alpha=0.3)
    return _save(fig, path)


def _clip_to_body(axis, series: np.ndarray) -> None:
    """Keep the start-up peaking from flattening the rest of a trace."""
    if series is None or series.size < 10:
        return
    lo, hi = np.percentile(series, [0.5, 99.5])
    pad = 0.2 * (hi - lo + 1e-12)
    axis.set_ylim(lo - pad, hi + pad)


def plot_comparison(path: str | Path, t: np.ndarray,
                    panels: Sequence[Sequence[tuple[str, np.ndarray]]], ylabel: str, title: str,
                    reference: np.ndarray | None = None, clip: bool = False) -> Path:
    """One panel per group of series (groups of very different size each get their own axis)."""
    fig, axes = plt.subplots(len(panels), 1, figsize=(9, 3.2 * len(panels)), sharex=True,
                             squeeze=False)
    for ax, series in zip(axes[:, 0], panels):
        if reference is not None:
            _line(ax, t, reference, "k--", lw=1, label="desired")
        for label, y in series:
            _line(ax, t, y, lw=1.1, label=label)
        if clip:
            _clip_to_body(ax, np.concatenate([y for _, y in series]))
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right")
    axes[0, 0].set_title(title)
    axes[-1, 0].set_xlabel("t [s]")
    return _save(fig, path)


def plot_estimates(path: str | Path, t: np.ndarray, truth: Sequence[np.ndarray],
                   estimates: np.ndarray, title: str, errors: bool = False) -> Path:
    """Four panels x1..x3 and d: true vs estimated, or the estimation errors."""
    names = ["x1 [mm]", "x2 [mm/s]", "x3 [m/s^2]", "d [m/s^3]"]
    scale = [MM, MM, 1.0, 1.0]
    fig, ax = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    for i in range(4):
        if errors:
            err = (truth[i] - estimates[:, i]) * scale[i]
            _line(ax[i], t, err, lw=1)
            ax[i].set_ylabel("error " + names[i])
            _clip_to_body(ax[i], err)
        else:
            _line(ax[i], t, truth[i] * scale[i], lw=1.2, label="true")
            _line(ax[i], t, estimates[:, i] * scale[i], "--", lw=1, label="estimated")
            ax[i].set_ylabel(names[i])
            ax[i].legend(loc="upper right")
            _clip_to_body(ax[i], truth[i] * scale[i])
        ax[i].grid(alpha=0.3)
    ax[0].set_title(title)
    ax[-1].set_xlabel("t [s]")
    return _save(fig, path)


# Gateway states as background bands (the names of eha_hil.safety.states.GatewayState).
STATE_COLOURS = {"START": "#dddddd", "WAIT_FEEDBACK": "#f3e6a5", "ARMING": "#bcd7f0",
                 "RUNNING": "#ffffff", "FAULT": "#f4b3b3", "STOPPED": "#bbbbbb"}


def plot_record(path: str | Path, runs: Mapping[str, Mapping[str, np.ndarray]], title: str,
                t_from: float | None = None, t_to: float | None = None) -> Path:
    """Position and reference, error, command, encoder age of one run or several overlaid.

    ``runs`` maps a label to columns as in a cycle record (``t``, ``y``, ``ref``,
    ``ref_sample``, ``command``, ``age``, ``state``, ``fault``, integer codes for the last
    two; ``ref`` all NaN where the source has none, a frame log). Time runs from each run's
    first row; the first run's states are drawn as coloured bands, faults as vertical lines
    (red for the first run, the run's colour for the others).
    """
    from eha_hil.safety.states import FaultCode, GatewayState

    has_ref = any(np.isfinite(c["ref"]).any() for c in runs.values())
    names = ["position", "error", "command", "age"] if has_ref else ["position", "command", "age"]
    fig, axes = plt.subplots(len(names), 1, figsize=(10, 2.2 * len(names) + 0.6), sharex=True)
    ax = dict(zip(names, axes))
    for k, (label, c) in enumerate(runs.items()):
        t = c["t"] - c["t"][0]
        sel = np.ones(t.size, bool)
        if t_from is not None:
            sel &= t >= t_from
        if t_to is not None:
            sel &= t <= t_to
        t = t[sel]
        col = {n: v[sel] for n, v in c.items() if hasattr(v, "__len__") and len(v) == sel.size}
        tag = f"{label}: " if len(runs) > 1 else ""
        _fault_marks(axes, t, col["fault"], FaultCode, tag, "red" if k == 0 else f"C{k}")
        if k == 0:
            _state_bands(axes, t, col["state"], GatewayState)
            if has_ref:
                ax["position"].plot(t, col["ref"] * MM, "k--", lw=1, label="reference")
        y_ok = np.isfinite(col["y"])
        ax["position"].plot(t[y_ok], col["y"][y_ok] * MM, lw=1.1, label=tag + "position")
        if has_ref:
            err = col["ref_sample"] - col["y"]
            ok = np.isfinite(err)
            ax["error"].plot(t[ok], err[ok] * UM, lw=0.9, label=tag + "error")
        ax["command"].plot(t, col["command"], lw=0.9, label=tag + "command")
        age_ok = np.isfinite(col["age"])
        ax["age"].plot(t[age_ok], col["age"][age_ok] * MM, ".", ms=1.5, label=tag + "age")
    ax["position"].set_ylabel("position [mm]")
    ax["position"].legend(loc="upper right", fontsize=8)
    ax["position"].set_title(title)
    if has_ref:
        ax["error"].set_ylabel("ref - y [um]")
        _clip_to_body(ax["error"], np.concatenate([
            (c["ref_sample"] - c["y"])[np.isfinite(c["ref_sample"] - c["y"])]
            for c in runs.values()]) * UM)
    ax["command"].set_ylabel("speed cmd [rad/s]")
    ax["age"].set_ylabel("encoder age [ms]")
    if len(runs) > 1:
        for a in axes:
            a.legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("t [s] from the first row")
    for a in axes:
        a.grid(alpha=0.3)
    handles = [plt.Rectangle((0, 0), 1, 1, fc=STATE_COLOURS[s.name], ec="#999999")
               for s in GatewayState]
    fig.legend(handles, [s.name for s in GatewayState], loc="lower center", ncol=6,
               fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    return _save(fig, path, layout=False)


def _state_bands(axes, t: np.ndarray, state: np.ndarray, enum) -> None:
    if t.size == 0:
        return
    change = np.flatnonzero(np.diff(state)) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [t.size - 1]])
    for i, j in zip(starts, ends):
        colour = STATE_COLOURS.get(enum(int(state[i])).name, "#ffffff")
        for a in axes:
            a.axvspan(t[i], t[j], color=colour, alpha=0.6, lw=0, zorder=0)


def _fault_marks(axes, t: np.ndarray, fault: np.ndarray, enum, tag: str, colour: str) -> None:
    onsets = np.flatnonzero((fault[1:] != 0) & (fault[1:] != fault[:-1])) + 1
    if fault.size and fault[0] != 0:
        onsets = np.concatenate([[0], onsets])
    for i in onsets:
        for a in axes:
            a.axvline(t[i], color=colour, lw=1.2, ls="-" if colour == "red" else "--", zorder=3)
        axes[0].annotate(tag + enum(int(fault[i])).name, (t[i], 1.0),
                         xycoords=("data", "axes fraction"), xytext=(3, -10),
                         textcoords="offset points", color=colour, fontsize=8)


# -- commissioning -----------------------------------------------------------------------------
def plot_step_test(path, series, title: str) -> Path:
    """``series``: (label, t_sample, reference there, position, t_command, command) per run,
    overlaid: reference and position, error, command."""
    fig, ax = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for i, (label, t, ref, y, t_cmd, cmd) in enumerate(series):
        if i == 0:
            ax[0].plot(t, ref * MM, "k--", lw=1, label="reference")
        ax[0].plot(t, y * MM, lw=1.1, label=label)
        ax[1].plot(t, (ref - y) * MM, lw=1, label=label)
        ax[2].plot(t_cmd, cmd, lw=1, label=label)
    ax[0].set_ylabel("position [mm]")
    ax[1].set_ylabel("error [mm]")
    ax[2].set_ylabel("command [rad/s]")
    ax[2].set_xlabel("t [s] (from arming)")
    ax[0].set_title(title)
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(loc="upper right")
    return _save(fig, path)


def _bode(path, title: str, gain_label: str, measured, curve, curve_fmt: str = "-",
          marks=None) -> Path:
    """Magnitude over phase against log frequency: ``measured`` as points, ``curve`` as a line,
    each ``(label, f, gain_db, phase_deg)``; ``marks(axes)`` adds lines of its own."""
    fig, ax = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    label, f, db, deg = curve
    ax[0].semilogx(f, db, curve_fmt, lw=1.2, label=label)
    ax[1].semilogx(f, deg, curve_fmt, lw=1.2, label=label.split(" (")[0])
    label, f, db, deg = measured
    ax[0].semilogx(f, db, "o", ms=5, label=label)
    ax[1].semilogx(f, deg, "o", ms=5, label=label)
    if marks is not None:
        marks(ax)
    ax[0].set_ylabel(gain_label)
    ax[1].set_ylabel("phase [deg]")
    ax[1].set_xlabel("frequency [Hz]")
    ax[0].set_title(title)
    for a in ax:
        a.grid(alpha=0.3, which="both")
        a.legend(loc="lower left")
    return _save(fig, path)


def plot_bode(path, f, gain_db, phase_deg, f_model, model_db, model_deg, title: str,
              bandwidth_hz: float | None = None) -> Path:
    """A closed-loop sweep: measured points against the model's curve, the -3 dB line."""
    def marks(ax):
        ax[0].axhline(-3.0, color="grey", lw=0.8, ls=":")
        if bandwidth_hz is not None:
            ax[0].axvline(bandwidth_hz, color="grey", lw=0.8, ls="--",
                          label=f"-3 dB at {bandwidth_hz:.2f} Hz")

    return _bode(path, title, "gain [dB]", ("measured", f, gain_db, phase_deg),
                 ("model (linearised sampled loop)", f_model, model_db, model_deg), "x-", marks)


def plot_identification(path, f, measured, model, title: str) -> Path:
    """The plant's response, command to position: measured lines and the fitted model."""
    def polar(h):
        return 20 * np.log10(np.abs(h)), np.degrees(np.unwrap(np.angle(h)))

    return _bode(path, title, "gain [dB re 1 m per rad/s]", ("measured", f, *polar(measured)),
                 ("fitted model", f, *polar(model)))


def plot_scorecard(path: str | Path, card: dict) -> Path:
    """One page of a scorecard: the frequency responses of each amplitude in every corner,
    the steps' overshoot and settling time, the load steps' peak and recovery, per corner."""
    corners = card["corners"]
    fig, axes = plt.subplots(2, 3, figsize=(15, 8.5))
    colours = {c: plt.cm.tab10(i) for i, c in enumerate(corners)}
    styles = {c: s for c, s in zip(card["controllers"], ("-", "--", ":"))}
    for ax, amplitude in zip(axes[0], sorted({r["amplitude_m"] for r in card["frf"]})):
        for row in card["frf"]:
            if row["amplitude_m"] != amplitude or not row["points"]:
                continue
            f = [p["f_hz"] for p in row["points"]]
            g = [p["gain_db"] for p in row["points"]]
            ax.semilogx(f, g, styles[row["controller"]], color=colours[row["corner"]],
                        label=f"{row['corner']} ({row['controller']})")
        ax.axhline(0.0, color="0.6", lw=0.8)
        ax.axhline(-3.0, color="0.6", lw=0.8, ls=":")
        ax.set_title(f"reference to position, {amplitude * MM:g} mm")
        ax.set_xlabel("frequency [Hz]")
        ax.set_ylabel("gain [dB]")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize=7)
    x = np.arange(len(corners))
    for ax, case, metric, scale, label in (
            (axes[1][0], "steps", "overshoot_pct", 1.0, "step overshoot [%] (worst size)"),
            (axes[1][1], "steps", "settling_time_s", 1e3, "step settling [ms] (worst size)"),
            (axes[1][2], "load_steps", "recovery_s", 1e3, "load step recovery [ms] (worst)")):
        for j, controller in enumerate(card["controllers"]):
            worst = []
            for corner in corners:
                vals = [r.get(metric) for r in card[case]
                        if r["corner"] == corner and r["controller"] == controller]
                worst.append(np.nan if any(v is None for v in vals) or not vals
                             else max(vals) * scale)
            ax.bar(x + 0.4 * j, worst, width=0.4, label=controller)
        ax.set_xticks(x + 0.2 * (len(card["controllers"]) - 1), corners, rotation=30,
                      fontsize=8)
        ax.set_title(label + " (missing: never settled)")
        ax.grid(True, axis="y", alpha=0.3)
    axes[1][0].legend(fontsize=8)
    fig.suptitle(f"scorecard, {', '.join(card['controllers'])} at {card['rate_hz']:g} Hz, "
                 f"gains {card['gains']}: {'PASS' if card['verdict']['pass'] else 'FAIL'}")
    return _save(fig, path)


def plot_design_front(path: str | Path, designs: Sequence[dict], front: Sequence[dict],
                      presets: Mapping[str, dict], rate_hz: float) -> Path:
    """tools/dev/design_front.py: every linear design's nominal bandwidth against its worst
    corner's peak, the front joined, the shipped presets marked (linear and measured)."""
    def bw(r):
        return np.nan if r["bandwidth_hz"] is None else r["bandwidth_hz"]

    fig, ax = plt.subplots(figsize=(7.5, 5))
    ax.scatter([bw(r) for r in designs], [r["worst_peak_db"] for r in designs], s=12,
               color="0.6", label="linear designs (wo, k)")
    ax.plot([bw(r) for r in front], [r["worst_peak_db"] for r in front], "o-", color="C0",
            label="front")
    for r in front:
        ax.annotate(f"{r['wo']:.0f}/{r['k']:.0f}", (bw(r), r["worst_peak_db"]), fontsize=7,
                    xytext=(3, 3), textcoords="offset points")
    for name, p in presets.items():
        ax.plot(bw(p["linear"]), p["linear"]["worst_peak_db"], "s", color="C3",
                label=f"{name}, linear")
        if "measured" in p:
            ax.plot(bw(p["measured"]), p["measured"]["worst_peak_db"], "*", ms=12, color="C3",
                    label=f"{name}, measured (scorecard)")
    ax.axhline(3.0, color="C2", ls=":", label="limit, every corner: +3 dB")
    ax.axvline(15.0, color="C2", ls="--", label="limit, nominal bandwidth: 15 Hz")
    ax.set_xlabel("nominal bandwidth, reference to position [Hz]")
    ax.set_ylabel("worst corner's peak [dB]")
    ax.set_title(f"linear ESO + backstepping front at {rate_hz:g} Hz")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    return _save(fig, path)
