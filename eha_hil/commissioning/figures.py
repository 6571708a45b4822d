"""Figures of the commissioning commands (matplotlib, off-screen)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from eha_hil.config import ConfigError  # noqa: E402


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    fig.tight_layout()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
    except (OSError, ValueError) as err:
        raise ConfigError("--plot", f"{path}: {err}") from None
    finally:
        plt.close(fig)
    return path


def plot_step_test(path, series, title: str) -> Path:
    """``series``: (label, t_sample, reference there, position, t_command, command) per run,
    overlaid: reference and position, error, command."""
    fig, ax = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for i, (label, t, ref, y, t_cmd, cmd) in enumerate(series):
        if i == 0:
            ax[0].plot(t, ref * 1e3, "k--", lw=1, label="reference")
        ax[0].plot(t, y * 1e3, lw=1.1, label=label)
        ax[1].plot(t, (ref - y) * 1e3, lw=1, label=label)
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


def plot_bode(path, f, gain_db, phase_deg, f_model, model_db, model_deg, title: str,
              bandwidth_hz: float | None = None) -> Path:
    """Measured points against the model's curve: magnitude and phase."""
    fig, ax = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    ax[0].semilogx(f_model, model_db, "x-", lw=1.2, label="model (linearised sampled loop)")
    ax[0].semilogx(f, gain_db, "o", ms=5, label="measured")
    ax[0].axhline(-3.0, color="grey", lw=0.8, ls=":")
    if bandwidth_hz is not None:
        ax[0].axvline(bandwidth_hz, color="grey", lw=0.8, ls="--",
                      label=f"-3 dB at {bandwidth_hz:.2f} Hz")
    ax[1].semilogx(f_model, model_deg, "x-", lw=1.2, label="model")
    ax[1].semilogx(f, phase_deg, "o", ms=5, label="measured")
    ax[0].set_ylabel("gain [dB]")
    ax[1].set_ylabel("phase [deg]")
    ax[1].set_xlabel("frequency [Hz]")
    ax[0].set_title(title)
    for a in ax:
        a.grid(alpha=0.3, which="both")
        a.legend(loc="lower left")
    return _save(fig, path)


def plot_identification(path, f, measured, model, title: str) -> Path:
    """The plant's response, command to position: measured lines and the fitted model."""
    fig, ax = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    ax[0].semilogx(f, 20 * np.log10(np.abs(measured)), "o", ms=5, label="measured")
    ax[0].semilogx(f, 20 * np.log10(np.abs(model)), "-", lw=1.2, label="fitted model")
    ax[1].semilogx(f, np.degrees(np.unwrap(np.angle(measured))), "o", ms=5, label="measured")
    ax[1].semilogx(f, np.degrees(np.unwrap(np.angle(model))), "-", lw=1.2, label="fitted model")
    ax[0].set_ylabel("gain [dB re 1 m per rad/s]")
    ax[1].set_ylabel("phase [deg]")
    ax[1].set_xlabel("frequency [Hz]")
    ax[0].set_title(title)
    for a in ax:
        a.grid(alpha=0.3, which="both")
        a.legend(loc="lower left")
    return _save(fig, path)
