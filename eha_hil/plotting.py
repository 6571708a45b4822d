"""Figures of closed-loop runs (matplotlib, drawn off-screen)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

UM = 1e6
MM = 1e3


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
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
    ax[0].plot(t, ref * MM, "k--", lw=1, label="reference x1d")
    ax[0].plot(t, xp * MM, lw=1.2, label="position x1")
    ax[0].set_ylabel("position [mm]")
    ax[0].legend(loc="upper right")
    ax[0].set_title(title)
    ax[1].plot(t, (ref - xp) * UM, lw=1)
    ax[1].set_ylabel("error x1d - x1 [um]")
    ax[2].plot(t, command, lw=1)
    ax[2].set_ylabel("command w [rad/s]")
    if panels == 4:
        if dist_true is not None:
            ax[3].plot(t, dist_true, lw=1.2, label="true d")
        if dist_est is not None:
            ax[3].plot(t, dist_est, "--", lw=1, label="estimated d")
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
            ax.plot(t, reference, "k--", lw=1, label="desired")
        for label, y in series:
            ax.plot(t, y, lw=1.1, label=label)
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
            ax[i].plot(t, err, lw=1)
            ax[i].set_ylabel("error " + names[i])
            _clip_to_body(ax[i], err)
        else:
            ax[i].plot(t, truth[i] * scale[i], lw=1.2, label="true")
            ax[i].plot(t, estimates[:, i] * scale[i], "--", lw=1, label="estimated")
            ax[i].set_ylabel(names[i])
            ax[i].legend(loc="upper right")
            _clip_to_body(ax[i], truth[i] * scale[i])
        ax[i].grid(alpha=0.3)
    ax[0].set_title(title)
    ax[-1].set_xlabel("t [s]")
    return _save(fig, path)
