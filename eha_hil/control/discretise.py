"""Zero-order-hold discretisation with a transport delay, shared by the observer and the check.

A command computed at sample k is applied from ``k*Ts + delay`` on and held. With
``delay = (m + f) * Ts`` (m whole periods, 0 <= f < 1) the held input over [k*Ts, (k+1)*Ts) is
u[k-m-1] for the first f*Ts and u[k-m] for the rest, so (Franklin, Powell & Workman, Digital
Control of Dynamic Systems, section 4.3.4)

    x[k+1] = Phi x[k] + sum_j Gamma[j] u[k-j],   Gamma[m] = int_0^{(1-f)Ts} e^{As} ds B,
                                                 Gamma[m+1] = e^{A(1-f)Ts} int_0^{f Ts} e^{As} ds B.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm


def zoh(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(e^{A dt}, int_0^dt e^{As} ds B) from one exponential of the augmented matrix."""
    n, m = a.shape[0], b.shape[1]
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = a * dt
    aug[:n, n:] = b * dt
    e = expm(aug)
    return e[:n, :n], e[:n, n:]


def zoh_delayed(a: np.ndarray, b: np.ndarray, ts: float, delay: float
                ) -> tuple[np.ndarray, list[np.ndarray]]:
    """Phi and the input matrices Gamma[0..m+1] of a held input delayed by ``delay`` seconds."""
    if ts <= 0:
        raise ValueError(f"sample time must be > 0, got {ts}")
    if delay < 0 or not math.isfinite(delay):
        raise ValueError(f"transport delay must be finite and >= 0, got {delay}")
    whole = int(math.floor(delay / ts + 1e-12))
    frac = delay / ts - whole
    if frac < 1e-12:
        frac = 0.0
    phi, _ = zoh(a, b, ts)
    gammas = [np.zeros_like(b) for _ in range(whole + 2)]
    late_phi, late_gamma = zoh(a, b, (1.0 - frac) * ts)
    gammas[whole] = late_gamma
    if frac > 0.0:
        _, early_gamma = zoh(a, b, frac * ts)
        gammas[whole + 1] = late_phi @ early_gamma
    while len(gammas) > 1 and not gammas[-1].any():
        gammas.pop()
    return phi, gammas


def integrator_chain(order: int, input_row: int) -> tuple[np.ndarray, np.ndarray]:
    """A chain of ``order`` integrators, input entering the derivative of state ``input_row``."""
    a = np.eye(order, k=1)
    b = np.zeros((order, 1))
    b[input_row, 0] = 1.0
    return a, b
