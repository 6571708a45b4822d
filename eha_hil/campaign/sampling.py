"""Which parameter values sample ``i`` runs with: a function of the seed and ``i`` alone.

Sample ``i`` is Monte-Carlo draw ``i // G`` at grid point ``i % G`` (``G`` grid points, the
cartesian product of the grid parameters in file order, the last one varying fastest). Each drawn
parameter takes its value from a stream of its own,
``SeedSequence(seed, spawn_key=(draw, crc32(name)))``: a node of the tree that
``SeedSequence(seed).spawn`` builds (draw ``j`` is the tree's child ``j``), so that

- a sample's values do not depend on which executor or worker runs it, nor in what order, nor
  on how many samples the campaign has (``--samples`` only adds or drops draws at the end);
- adding, removing or reordering a parameter leaves the others' values as they were;
- every grid point sees the same draws (common random numbers: the difference between two grid
  points is the grid parameter's, not the luck of the draw).

The encoder noise of a draw is seeded from the same tree (key ``encoder.seed``).
"""

from __future__ import annotations

import zlib
from typing import Any

import numpy as np

from .spec import CampaignSpec

NOISE_STREAM = "encoder.seed"


def stream(seed: int, draw: int, name: str) -> np.random.Generator:
    """The random stream of parameter ``name`` in Monte-Carlo draw ``draw``."""
    key = zlib.crc32(name.encode())
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(draw, key)))


def locate(spec: CampaignSpec, sample: int) -> tuple[int, int]:
    """(Monte-Carlo draw, grid point) of sample ``sample``."""
    g = spec.grid_points
    return sample // g, sample % g


def grid_values(spec: CampaignSpec, point: int) -> dict[str, Any]:
    """The grid parameters' values at grid point ``point`` (mixed radix, last one fastest)."""
    out = {}
    for p in reversed(spec.grid):
        point, i = divmod(point, len(p.dist.values))
        out[p.name] = p.dist.values[i]
    return {p.name: out[p.name] for p in spec.grid}


def sample_values(spec: CampaignSpec, sample: int) -> dict[str, Any]:
    """Every varied parameter's value in sample ``sample``, in the file's order."""
    if not 0 <= sample < spec.sample_count:
        raise ValueError(f"sample {sample} is outside 0..{spec.sample_count - 1}")
    draw, point = locate(spec, sample)
    grid = grid_values(spec, point)
    return {p.name: grid[p.name] if p.name in grid else p.dist.draw(stream(spec.seed, draw,
                                                                             p.name))
            for p in spec.parameters}


def noise_seed(spec: CampaignSpec, sample: int) -> int:
    """The encoder noise seed of sample ``sample`` (shared by the grid points of its draw)."""
    draw, _ = locate(spec, sample)
    return int(stream(spec.seed, draw, NOISE_STREAM).integers(0, 2**31 - 1))
