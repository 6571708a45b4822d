"""The encoder's sample stream as the gateway checks it: number, time taken and alive counter."""

from __future__ import annotations

from eha_hil.protocol import Rejection


class SampleSequence:
    """The encoder's sample stream: number, time taken and alive counter, checked together.

    A sample continues the last accepted one if it was taken later, its number advanced by
    d >= 1 but by no more than the periods elapsed (+2), and its alive counter by d too. While
    the gateway is not controlling, a drive that restarted (numbers begin anew) is adopted
    once ``restart_after`` consecutive samples agree with each other: a stray replay never is.
    """

    def __init__(self, ts: float, restart_after: int):
        self.ts = ts
        self.restart_after = restart_after
        self.last: tuple[int, int, float] | None = None       # (seq, counter, taken)
        self._candidate: tuple[tuple[int, int, float], int] | None = None

    def reset(self) -> None:
        self.last = None
        self._candidate = None

    def accept(self, seq: int, counter: int, t: float, may_restart: bool) -> Rejection | None:
        frame = (seq, counter, t)
        last = self.last
        if last is None:
            self.last = frame
            return None
        # the next sample of the stream, which nearly every call is: _continues inline
        d = (seq - last[0]) & 0xFF
        if d == 1 and t > last[2] and (counter - last[1]) & 0x0F == 1:
            self.last, self._candidate = frame, None
            return None
        verdict = self._continues(last, frame)
        if verdict is None:
            self.last, self._candidate = frame, None
            return None
        if may_restart:
            if self._candidate is not None and self._continues(self._candidate[0], frame) is None:
                n = self._candidate[1] + 1
                if n >= self.restart_after:
                    self.last, self._candidate = frame, None
                    return None
                self._candidate = (frame, n)
            else:
                self._candidate = (frame, 1)
        return verdict

    def _continues(self, last: tuple[int, int, float], frame: tuple[int, int, float]
                   ) -> Rejection | None:
        (seq0, c0, t0), (seq, c, t) = last, frame
        d = (seq - seq0) & 0xFF
        if d == 0 or t <= t0 or d > round((t - t0) / self.ts) + 2:
            return Rejection.SAMPLE_SEQ
        if (c - c0) & 0x0F != d & 0x0F:
            return Rejection.E2E_REPEAT if c == c0 else Rejection.E2E_JUMP
        return None
