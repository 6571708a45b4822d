"""Receive-side validation shared by gateway and drive: every frame accepted or counted.

A node names the messages it consumes. Each received frame is classified: accepted (decoded,
CRC and alive counter good), ignored (a schema message this node does not consume, e.g. another
node's status), or rejected with a :class:`Rejection` that is counted per message and reason.
The alive counter check follows E2E profile 2: a delta of 0 is a repeat, a delta up to
``max_counter_delta`` is accepted (frames were lost), a larger one is a jump. After a jump the
next frame is accepted if it continues either the last accepted counter (the jumping frame was
a stray one) or the jump's counter (a burst was lost): one bad frame costs one rejection, never
the good frame after it.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import NamedTuple

import can

from .codec import Protocol, Rejection


class Received(NamedTuple):
    name: str
    values: dict
    timestamp: float
    msg: can.Message


class _AliveCounter:
    """One message's E2E alive-counter state: the last accepted counter, a jump's counter
    (the next frame may continue it), the last frame's timestamp (for the resync gap)."""

    __slots__ = ("last", "jump", "last_time")

    def __init__(self) -> None:
        self.last: int | None = None
        self.jump: int | None = None
        self.last_time: float | None = None


class _Accepted:
    """How many frames of one message were accepted (a slot: a Counter's item update costs
    four times as much, per frame)."""

    __slots__ = ("n",)

    def __init__(self) -> None:
        self.n = 0


# Received(...) through its generated __new__ is a Python call per frame (a partial of
# tuple.__new__ one more): tuple.__new__(Received, values), as _make makes it, called directly
_new_tuple = tuple.__new__


@dataclass
class FrameReceiver:
    protocol: Protocol
    consumes: tuple[str, ...]
    max_counter_delta: int = 3
    # Messages whose alive counter the consuming node checks itself, against a stronger
    # sequence of its own (the gateway: EHA_ENCODER's sample number and time).
    node_sequenced: tuple[str, ...] = ()
    # A message silent for this long starts a new counter sequence (E2E resynchronisation):
    # sporadic messages such as a reset request, or a sender that was restarted.
    resync_gap_s: float = 0.5
    rejected: Counter = field(default_factory=Counter)   # (message or "-", Rejection) -> n
    ignored: int = 0

    def __post_init__(self) -> None:
        codecs = self.protocol.codecs
        # a drive profile may lack a role (a drive without a heartbeat): nothing to consume
        self.consumes = tuple(n for n in self.consumes if n in codecs)
        # the alive counters checked here (not those the node checks itself, nor of messages
        # without one: a drive profile's without E2E)
        self._counters = {n: _AliveCounter() for n in self.consumes
                          if n not in self.node_sequenced
                          and getattr(codecs[n], "alive_counter", True)}
        self._accepted = {n: _Accepted() for n in self.consumes}
        # the messages with accepted frames, in the order the first of each came (as a
        # Counter's keys are)
        self._accepted_order: dict[str, None] = {}
        # by identifier: (name, the codec's decode, its alive counter or None, its accepted
        # count), one lookup
        consumed = {n: (n, codecs[n].decode, self._counters.get(n), self._accepted[n])
                    for n in self.consumes}
        pairs = [(codecs[n], c) for n, c in consumed.items()]
        more = getattr(self.protocol, "more_codecs", {})
        pairs += [(codec, (n, codec.decode, None, self._accepted[n]))
                  for n in self.consumes for codec in more.get(n, ())]
        self._consumed = {codec.frame_id: c for codec, c in pairs
                          if not getattr(codec, "is_extended", False)}
        self._consumed_extended = {codec.frame_id: c for codec, c in pairs
                                   if getattr(codec, "is_extended", False)}
        self._rejected_total = sum(self.rejected.values())
        self._counter_steps = frozenset(range(1, self.max_counter_delta + 1))

    @property
    def accepted(self) -> Counter:
        """Frames accepted per message (those with any), a Counter made on each read."""
        return Counter({n: self._accepted[n].n for n in self._accepted_order})

    @property
    def rejected_total(self) -> int:
        """Sum of :attr:`rejected`, kept as they are counted (the gateway reads it every
        cycle)."""
        return self._rejected_total

    def resync(self, name: str | None = None) -> None:
        """Forget the alive counters (after a timeout, the next frame starts a new sequence)."""
        for n in ([name] if name else self._counters):
            alive = self._counters.get(n)
            if alive is not None:
                alive.last = alive.jump = None

    def classify(self, msg: can.Message) -> Received | Rejection | None:
        """Accepted frame, the rejection (counted), or None for an ignored schema frame."""
        if msg.is_error_frame:
            return self._reject("-", Rejection.ERROR_FRAME)
        consumed = (self._consumed.get(msg.arbitration_id) if not msg.is_extended_id
                    else self._consumed_extended.get(msg.arbitration_id))
        if consumed is None:
            if msg.arbitration_id in (self.protocol.by_id if not msg.is_extended_id
                                      else self.protocol.by_id_extended):
                self.ignored += 1
                return None
            return self._reject("-", Rejection.UNKNOWN_ID)
        name, decode, alive, accepted = consumed
        if msg.is_remote_frame:
            return self._reject(name, Rejection.REMOTE_FRAME)
        decoded = decode(msg.data)
        if type(decoded) is Rejection:      # (an Enum member's type is its class)
            return self._reject(name, decoded)
        if decoded is None:      # a multiplexed frame of the message that carries no sample
            self.ignored += 1
            return None
        timestamp = msg.timestamp
        if alive is not None:
            last_time = alive.last_time
            if last_time is not None and timestamp - last_time > self.resync_gap_s:
                alive.last = alive.jump = None        # resync(name)
            alive.last_time = timestamp
            counter = int(decoded["E2E_Counter"])
            last = alive.last
            # the next counter of the sequence, which nearly every frame is: _check_counter's
            # first case without the call
            if (last is not None and (counter - last) & 0x0F in self._counter_steps
                    and alive.jump is None):
                alive.last = counter
            else:
                verdict = self._check_counter(alive, counter)
                if verdict is not None:
                    return self._reject(name, verdict)
        accepted.n += 1
        if accepted.n == 1:
            self._accepted_order[name] = None
        return _new_tuple(Received, (name, decoded, timestamp, msg))

    def _check_counter(self, alive: _AliveCounter, counter: int) -> Rejection | None:
        last, jump = alive.last, alive.jump
        ok = self._counter_steps
        if last is None or (counter - last) & 0x0F in ok or \
                (jump is not None and (counter - jump) & 0x0F in ok):
            alive.last = counter
            alive.jump = None
            return None
        if counter == last:
            return Rejection.E2E_REPEAT
        alive.jump = counter
        return Rejection.E2E_JUMP

    def count(self, name: str, reason: Rejection) -> Rejection:
        """A frame accepted here, rejected after all by the consuming node's own checks."""
        accepted = self._accepted[name]
        accepted.n -= 1
        if accepted.n <= 0:
            accepted.n = 0
            self._accepted_order.pop(name, None)
        return self._reject(name, reason)

    def _reject(self, name: str, reason: Rejection) -> Rejection:
        self.rejected[(name, reason)] += 1
        self._rejected_total += 1
        return reason

    def summary(self) -> dict:
        return {"accepted": dict(self.accepted), "ignored": self.ignored,
                "rejected": {f"{n}:{r.value}": c for (n, r), c in sorted(self.rejected.items())},
                "rejected_total": self.rejected_total}
