"""Position encoder of the simulated drive: quantised, optionally noisy, seeded."""

from __future__ import annotations

import numpy as np


class Encoder:
    """Reads the piston position as a real encoder would report it.

    Gaussian noise of standard deviation ``noise`` [m] is added before quantisation to
    ``resolution`` [m] (0: no quantisation); the random stream is a seeded PCG64, so a run is
    repeatable sample for sample.
    """

    def __init__(self, resolution: float = 0.0, noise: float = 0.0, seed: int = 0):
        if resolution < 0 or noise < 0:
            raise ValueError(f"encoder resolution and noise must be >= 0, "
                             f"got {resolution}, {noise}")
        self.resolution = resolution
        self.noise = noise
        self._rng = np.random.Generator(np.random.PCG64(seed))

    def read(self, xp: float) -> float:
        """The position as measured [m]."""
        x = self._noisy(xp)
        if self.resolution > 0:
            return round(x / self.resolution) * self.resolution
        return x

    def _noisy(self, xp: float) -> float:
        return xp + self.noise * float(self._rng.standard_normal()) if self.noise > 0 else xp
