"""The bus as an outside observer sees it: every frame decoded and given its receive verdict.

Shared by ``eha-hil log`` (decoded CSV), ``eha-hil plot`` (raw frame logs) and
``eha-hil monitor``. The verdict comes from the gateway's own
:class:`~eha_hil.protocol.receiver.FrameReceiver` consuming every message of the schema: the
same E2E profile 2 checks (CRC, alive counter), DLC, range and value-table checks. Checks that
need the gateway's clock (an encoder sample's age and sequence) are the gateway's alone.
"""

from __future__ import annotations

import time
from collections import Counter, deque
from typing import NamedTuple

import can

from eha_hil.protocol import Protocol
from eha_hil.protocol.codec import Rejection
from eha_hil.protocol.receiver import FrameReceiver, Received
from eha_hil.protocol.schema import MESSAGES

ACCEPTED = "accepted"
IGNORED = "ignored"
META_COLUMNS = ("t", "id", "dlc", "message", "verdict")


class DecodedFrame(NamedTuple):
    t: float
    frame_id: int
    dlc: int
    message: str            # the name of the bus's database (the drive's own), "-" outside it
    verdict: str            # "accepted", or the rejection reason ("e2e_crc", ...)
    values: dict            # signal values (physical), also of a rejected frame where it
                            # decodes at all: the verdict column says whether to trust them
    msg: can.Message
    role: str | None = None     # what the gateway reads it as (EHA_ENCODER, ...), accepted
    role_values: dict = {}      # the gateway's values of it (SI units), accepted only


class BusView:
    """Classifies frames as they come; counts them per message and per rejection reason.

    Names and signals come from the drive profile's database
    (:meth:`~eha_hil.protocol.codec.DriveProtocol.decode_messages`): a vendor's DBC, the
    messages of a CiA 402 node's PDO mapping, or eha.dbc. The verdict and the role (what the
    gateway reads a frame as) come from the gateway's own receiver."""

    def __init__(self, protocol: Protocol):
        self.protocol = protocol
        self.messages = {m.name: m for m in protocol.decode_messages()}
        self._by_id = {(m.frame_id, m.is_extended_frame): m for m in self.messages.values()}
        self.receiver = FrameReceiver(protocol, MESSAGES)
        self.frames: Counter = Counter()            # message -> frames seen
        self.verdicts: Counter = Counter()          # reason -> frames (rejected only)

    def classify(self, msg: can.Message) -> DecodedFrame:
        got = self.receiver.classify(msg)
        message = self._by_id.get((msg.arbitration_id, bool(msg.is_extended_id)))
        name = message.name if message is not None else "-"
        role, role_values = None, {}
        if isinstance(got, Received):
            verdict, role, role_values = ACCEPTED, got.name, got.values
        else:
            verdict = IGNORED if got is None else Rejection(got).value
            if got is not None:
                self.verdicts[verdict] += 1
        values = {}
        if message is not None and not msg.is_error_frame and not msg.is_remote_frame:
            if role is not None and message.name == role:
                values = role_values            # eha.dbc's: decoded once, by the receiver
            else:
                try:
                    values = message.decode(msg.data, decode_choices=False)
                except Exception:   # noqa: BLE001 - a frame that does not decode at all
                    values = {}
        self.frames[name] += 1
        return DecodedFrame(msg.timestamp, msg.arbitration_id, msg.dlc, name, verdict, values,
                            msg, role, role_values)

    def signal_columns(self) -> list[tuple[str, str, str]]:
        """(column, message, signal) of every signal of the database; columns carry the
        unit."""
        cols = []
        for name, message in self.messages.items():
            for s in message.signals:
                unit = f"[{s.unit}]" if s.unit else ""
                cols.append((f"{name}.{s.name}{unit}", name, s.name))
        return cols

    def choice_name(self, message: str, signal: str, value: float) -> str | float:
        """A value-table signal by its name (GwState RUNNING), any other as its value."""
        choices = self.messages[message].get_signal_by_name(signal).choices
        if choices and int(value) in choices:
            return str(choices[int(value)])
        return value


class RateMeter:
    """Frames per second of each message over the last ``window_s``, by arrival time."""

    def __init__(self, window_s: float = 1.0):
        self.window_s = window_s
        self._seen: deque[tuple[float, str]] = deque()

    def add(self, name: str, now: float | None = None) -> None:
        self._seen.append((time.monotonic() if now is None else now, name))

    def rates(self, now: float | None = None) -> dict[str, float]:
        now = time.monotonic() if now is None else now
        while self._seen and self._seen[0][0] < now - self.window_s:
            self._seen.popleft()
        counts = Counter(name for _, name in self._seen)
        return {k: v / self.window_s for k, v in sorted(counts.items())}


def frame_log_columns(frames, protocol: Protocol) -> tuple[dict, BusView]:
    """A raw frame log as columns of a cycle record, one row per speed command (the gateway's
    cycle; per encoder frame if the log has no commands): the newest accepted encoder position
    before it, its age (command frame time minus encoder frame time), the command, and the
    gateway's state and fault from its last status frame. No reference: it is not on the bus.
    """
    import numpy as np

    from eha_hil.safety.states import FaultCode, GatewayState

    view = BusView(protocol)
    y = age = float("nan")
    t_enc = None
    state, fault = int(GatewayState.START), int(FaultCode.NONE)
    cmd_rows, enc_rows = [], []
    for msg in frames:
        f = view.classify(msg)
        if f.verdict != ACCEPTED:
            continue
        v = f.role_values
        if f.role == "EHA_ENCODER":
            y, t_enc = v["Position"], f.t
            enc_rows.append((f.t, y, 0.0, float("nan"), state, fault))
        elif f.role == "EHA_GW_STATUS":
            state, fault = int(v["GwState"]), int(v["ActiveFault"])
        elif f.role == "EHA_SPEED_CMD":
            age = f.t - t_enc if t_enc is not None else float("nan")
            cmd_rows.append((f.t, y, age, v["MotorSpeedCmd"], state, fault))
    rows = cmd_rows or enc_rows
    arr = np.array(rows, dtype=float).reshape(-1, 6)
    cols = {"t": arr[:, 0], "y": arr[:, 1], "age": arr[:, 2], "command": arr[:, 3],
            "state": arr[:, 4].astype(np.int8), "fault": arr[:, 5].astype(np.int8)}
    cols["ref"] = cols["ref_sample"] = np.full(arr.shape[0], np.nan)
    return cols, view
