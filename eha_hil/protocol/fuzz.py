"""Random and mutated frames for fuzzing a node's receive path (tests and
tools/dev/fuzz_receive.py).

Five kinds, mixed: random frames (identifier one the gateway decodes, in the drive profile's
format, or anywhere in 11 bits; any length, random bytes), bit flips of genuine frames (1 to 8
bits), replays of genuine frames seen earlier, genuine frames cut or padded to another length,
and oddities (remote frames, error frames, a decoded number in the other identifier format).
Seeded: a run is repeatable. Wrong lengths are cuts: a classic CAN frame cannot carry more than
8 bytes.
"""

from __future__ import annotations

from collections import deque

import can
import numpy as np

from .codec import Protocol

KINDS = ("random", "bitflip", "replay", "dlc", "odd")
WEIGHTS = (0.3, 0.3, 0.2, 0.1, 0.1)


class FrameFuzzer:
    def __init__(self, protocol: Protocol, seed: int = 0, history: int = 5000):
        self.rng = np.random.Generator(np.random.PCG64(seed))
        # the identifiers the gateway decodes, each with its format (a drive profile's
        # frames may be extended)
        codecs = [*protocol.codecs.values(),
                  *(c for more in protocol.more_codecs.values() for c in more)]
        self.ids = sorted({(c.frame_id, bool(getattr(c, "is_extended", False)))
                           for c in codecs})
        self.history: deque[can.Message] = deque(maxlen=history)
        self.made = {k: 0 for k in KINDS}

    def observe(self, msg: can.Message) -> None:
        """A genuine frame from the bus, material for mutations and replays."""
        if not msg.is_error_frame and not msg.is_remote_frame:
            self.history.append(msg)

    def frames(self, n: int, timestamp: float) -> list[can.Message]:
        kinds = self.rng.choice(len(KINDS), size=n, p=WEIGHTS)
        return [self._make(KINDS[k], timestamp) for k in kinds]

    def _make(self, kind: str, ts: float) -> can.Message:
        rng = self.rng
        if kind in ("bitflip", "replay", "dlc") and len(self.history) < 2:
            kind = "random"
        self.made[kind] += 1
        if kind == "random":
            ident, extended = (self.ids[int(rng.integers(0, len(self.ids)))]
                               if rng.random() < 0.5 else (int(rng.integers(0, 0x800)), False))
            dlc = int(rng.integers(0, 9))
            return can.Message(arbitration_id=ident, data=rng.bytes(dlc),
                               is_extended_id=extended, timestamp=ts)
        if kind == "odd":
            which = rng.integers(0, 3)
            ident, extended = self.ids[int(rng.integers(0, len(self.ids)))]
            if which == 0:
                return can.Message(arbitration_id=ident, is_remote_frame=True, dlc=8,
                                   is_extended_id=extended, timestamp=ts)
            if which == 1:
                return can.Message(arbitration_id=0x20000000 | int(rng.integers(0, 0x1FF)),
                                   is_error_frame=True, timestamp=ts)
            # the other format of a decoded number: another message altogether
            return can.Message(arbitration_id=ident & 0x7FF if extended else ident,
                               data=rng.bytes(8), is_extended_id=not extended, timestamp=ts)
        # pick from all but the newest frame: a replay is of the past
        src = self.history[int(rng.integers(0, len(self.history) - 1))]
        data = bytearray(src.data)
        if kind == "bitflip":
            for bit in rng.choice(len(data) * 8, size=int(rng.integers(1, 9)), replace=False):
                data[bit // 8] ^= 1 << (bit % 8)
        elif kind == "dlc":
            data = data[: int(rng.integers(0, len(data)))]   # classic CAN: at most 8 bytes
        return can.Message(arbitration_id=src.arbitration_id, data=bytes(data),
                           is_extended_id=src.is_extended_id, timestamp=ts)


class FuzzedDrain:
    """A node's ``drain`` with ``per_cycle`` fuzz frames mixed in at random places among the
    genuine ones (which also feed the fuzzer's history). ``fuzzer=None``: the genuine frames
    only, counted the same way, for the clean run to compare with."""

    def __init__(self, drain, fuzzer: FrameFuzzer | None, per_cycle: int):
        self._drain = drain
        self.fuzzer = fuzzer
        self.per_cycle = per_cycle
        self.drained = 0

    def __call__(self) -> list[can.Message]:
        frames = self._drain()
        if self.fuzzer is not None:
            for f in frames:
                self.fuzzer.observe(f)
            pool = frames + self.fuzzer.frames(self.per_cycle,
                                               frames[0].timestamp if frames else 0.0)
            frames = [pool[i] for i in self.fuzzer.rng.permutation(len(pool))]
        self.drained += len(frames)
        return frames


def run_fuzzed_lockstep(duration: float, seed: int | None, per_cycle: int = 50,
                        gateway_config=None):
    """Gateway and simulated drive in lock-step with ``per_cycle`` fuzz frames mixed into
    every cycle's receive queue (``seed=None``: none, the clean run to compare with).
    Returns (run result, the fuzzer, frames drained)."""
    from eha_hil.gateway.config import GatewayConfig
    from eha_hil.runs.lockstep import run_lockstep
    from sim_target.node import DriveConfig
    from sim_target.plant import PlantConfig

    state = {}

    def hook(k, gateway, drive):
        if k == 0:
            fuzzer = None if seed is None else FrameFuzzer(gateway.protocol, seed=seed)
            state["drain"] = gateway.io.drain = FuzzedDrain(gateway.io.drain, fuzzer, per_cycle)

    r = run_lockstep(gateway_config or GatewayConfig(), PlantConfig.preset("realistic"),
                     DriveConfig(), duration, on_cycle=hook)
    return r, state["drain"].fuzzer, state["drain"].drained
