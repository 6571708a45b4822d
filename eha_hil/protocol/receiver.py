"""Receive-side validation shared by gateway and drive: every frame accepted or counted.

A node names the messages it consumes. Each received frame is classified: accepted (decoded,
CRC and alive counter good), ignored (a schema message this node does not consume, e.g. another
node's status), or rejected with a :class:`Rejection` that is counted per message and reason.
The alive counter check follows E2E profile 2: a delta of 0 is a repeat, a delta up to
``max_counter_delta`` is accepted (frames were lost), a larger one is a jump; the frame after a
jump is judged against the jump's counter, so one lost burst costs one rejection.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import NamedTuple

import can

from .codec import MessageCodec, Protocol, Rejection


class Received(NamedTuple):
    name: str
    values: dict
    timestamp: float
    msg: can.Message


@dataclass
class FrameReceiver:
    protocol: Protocol
    consumes: tuple[str, ...]
    max_counter_delta: int = 3
    rejected: Counter = field(default_factory=Counter)   # (message or "-", Rejection) -> n
    accepted: Counter = field(default_factory=Counter)
    ignored: int = 0
    error_frames: int = 0

    def __post_init__(self) -> None:
        self._consumed = {self.protocol.codecs[n].frame_id: self.protocol.codecs[n]
                          for n in self.consumes}
        self._last_counter: dict[str, int | None] = {n: None for n in self.consumes}

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def resync(self, name: str | None = None) -> None:
        """Forget the alive counters (after a timeout, the next frame starts a new sequence)."""
        for n in ([name] if name else self._last_counter):
            self._last_counter[n] = None

    def classify(self, msg: can.Message) -> Received | Rejection | None:
        """Accepted frame, the rejection (counted), or None for an ignored schema frame."""
        if msg.is_error_frame:
            self.error_frames += 1
            return self._reject("-", Rejection.ERROR_FRAME)
        codec = self._consumed.get(msg.arbitration_id) if not msg.is_extended_id else None
        if codec is None:
            if not msg.is_extended_id and msg.arbitration_id in self.protocol.by_id:
                self.ignored += 1
                return None
            return self._reject("-", Rejection.UNKNOWN_ID)
        if msg.is_remote_frame:
            return self._reject(codec.name, Rejection.REMOTE_FRAME)
        decoded = codec.decode(msg.data)
        if isinstance(decoded, Rejection):
            return self._reject(codec.name, decoded)
        verdict = self._check_counter(codec, int(decoded["E2E_Counter"]))
        if verdict is not None:
            return self._reject(codec.name, verdict)
        self.accepted[codec.name] += 1
        return Received(codec.name, decoded, msg.timestamp, msg)

    def _check_counter(self, codec: MessageCodec, counter: int) -> Rejection | None:
        last = self._last_counter[codec.name]
        self._last_counter[codec.name] = counter
        if last is None:
            return None
        delta = (counter - last) & 0x0F
        if delta == 0:
            self._last_counter[codec.name] = last
            return Rejection.E2E_REPEAT
        if delta > self.max_counter_delta:
            return Rejection.E2E_JUMP
        return None

    def _reject(self, name: str, reason: Rejection) -> Rejection:
        self.rejected[(name, reason)] += 1
        return reason

    def summary(self) -> dict:
        return {"accepted": dict(self.accepted), "ignored": self.ignored,
                "rejected": {f"{n}:{r.value}": c for (n, r), c in sorted(self.rejected.items())},
                "rejected_total": self.rejected_total}
