"""The corners a controller is scored in: the nominal rig and one departure from it each.

Each corner changes one thing of the simulated plant or the loop, as a rig may differ from its
model: the bulk modulus (air in the oil, a stiffer oil), the load, the loop's transport delay,
the encoder's noise. The controller keeps what it was configured with (its ``g0`` from the
nominal bulk modulus, its delay model from the nominal delay), so that a corner measures the
design's robustness, not a retuned design.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from eha_hil.control.limits import CommandLimits
from eha_hil.gateway.config import GatewayConfig
from eha_hil.simulation import SimulationConfig
from sim_target.plant import PlantConfig

NOMINAL_DELAY_S = 0.2e-3   # the gateway's default transport delay


@dataclass(frozen=True)
class Corner:
    name: str
    beta_scale: float = 1.0
    load_n: float | None = None       # None: the plant's own load
    delay_s: float | None = None      # None: the scorecard's delay
    noise_m: float | None = None      # None: the plant's own noise


CORNERS = (
    Corner("nominal"),
    Corner("beta_x0.5", beta_scale=0.5),
    Corner("beta_x1.5", beta_scale=1.5),
    Corner("load_0", load_n=0.0),
    Corner("load_1000", load_n=1000.0),
    Corner("delay_0.5ms", delay_s=0.5e-3),
    Corner("noise_2um", noise_m=2e-6),
)
CORNER_NAMES = tuple(c.name for c in CORNERS)


@dataclass(frozen=True)
class Rig:
    """What is scored: a controller and its configuration on a nominal plant, all corners."""

    controller: str = "eso"
    rate_hz: float = 1000.0
    gains: str = "auto"
    plant: PlantConfig = dataclasses.field(default_factory=PlantConfig)
    delay_s: float = NOMINAL_DELAY_S
    limits: CommandLimits | None = None   # None: the defaults
    lockstep: bool = False            # through the gateway, the bus and the simulated drive
    # the configuration scored in lock-step (its drive profile, timing, safety), its
    # controller, gains, limits, rate and delay as above; None: the defaults
    gateway: GatewayConfig | None = None

    def simulation(self, corner: Corner, scenario: str = "hold", duration: float = 1.0,
                   noise_m: float | None = None, seed: int = 0) -> SimulationConfig:
        """The offline loop of this rig in ``corner``; ``noise_m`` beyond the corner's."""
        p = self.plant
        changes: dict = {"beta": p.beta * corner.beta_scale,
                         "step_hz": max(p.step_hz, self.rate_hz)}
        if corner.load_n is not None:
            changes["FL"] = corner.load_n
        noise = max(x for x in (p.encoder_noise, corner.noise_m, noise_m) if x is not None)
        changes["encoder_noise"] = noise
        delay = self.delay_s if corner.delay_s is None else corner.delay_s
        extra = {} if self.limits is None else {"limits": self.limits}
        return SimulationConfig(
            controller=self.controller, scenario=scenario, rate_hz=self.rate_hz,
            duration=duration, gains=self.gains, delay=delay, model_delay=self.delay_s,
            plant=dataclasses.replace(p, **changes), nominal_beta=p.beta, seed=seed,
            check=False, **extra)


def corner(name: str) -> Corner:
    for c in CORNERS:
        if c.name == name:
            return c
    raise ValueError(f"unknown corner {name!r}; known: {', '.join(CORNER_NAMES)}")
