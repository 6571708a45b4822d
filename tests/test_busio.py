"""BusIO's direct path on python-can's virtual bus gives what VirtualBus.send and recv give."""

import copy
import threading
import time

import can
import pytest

from eha_hil.bus.io import BusIO
from eha_hil.protocol import Protocol, load_schema

FIELDS = ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "dlc",
          "data", "is_fd", "is_rx", "bitrate_switch", "error_state_indicator", "channel")


def _pair(channel, **kw):
    return (can.Bus(interface="virtual", channel=channel, **kw),
            can.Bus(interface="virtual", channel=channel))


@pytest.mark.parametrize("preserve", [False, True])
@pytest.mark.parametrize("kind", ["frame", "message", "owned"])
def test_the_direct_send_delivers_what_python_can_delivers(preserve, kind):
    proto = Protocol(load_schema())
    frame = proto.speed_cmd.frame({"Enable": 1, "MotorSpeedCmd": 3.5, "GwCycle": 9},
                                  timestamp=12.5)
    msg = frame if kind != "message" else can.Message(arbitration_id=0x123, data=[1, 2, 3],
                                                     is_extended_id=False, timestamp=12.5)
    got = {}
    for how in ("python-can", "direct"):
        a, b = _pair(f"busio-{how}-{preserve}-{kind}", preserve_timestamps=preserve)
        try:
            assert BusIO(a)._virtual_queue is not None
            t0 = time.time()
            if how == "python-can":
                a.send(msg)
            else:
                sent = copy.deepcopy(msg)     # (owned: the frame itself is handed over)
                assert BusIO(a).send(sent, owned=kind == "owned")
            out = BusIO(b).drain()
            assert a.recv(0.0) is None            # not to itself
        finally:
            a.shutdown(), b.shutdown()
        assert len(out) == 1
        rx = out[0]
        assert (rx is sent) if how == "direct" and kind == "owned" else (rx is not msg)
        assert type(rx) is type(msg)
        assert (rx.timestamp == 12.5) if preserve else (t0 <= rx.timestamp <= time.time())
        assert rx.channel == a.channel_id
        got[how] = {f: getattr(rx, f) for f in FIELDS if f != "channel"}
    assert got["direct"] == got["python-can"]
    assert got["direct"]["is_rx"] is True


def test_a_reader_waiting_in_recv_is_woken_by_the_direct_send():
    a, b = _pair("busio-wake")
    got = []
    try:
        reader = threading.Thread(target=lambda: got.append(b.recv(timeout=5.0)))
        reader.start()
        time.sleep(0.05)                  # the reader is in its timed wait
        t0 = time.perf_counter()
        assert BusIO(a).send(can.Message(arbitration_id=0x10, data=b"\x01", is_extended_id=False))
        reader.join(5.0)
        assert got and got[0] is not None and got[0].arbitration_id == 0x10
        assert time.perf_counter() - t0 < 1.0     # woken, not timed out
    finally:
        a.shutdown(), b.shutdown()


def test_own_messages_drain_order_and_limit():
    a = can.Bus(interface="virtual", channel="busio-own", receive_own_messages=True)
    try:
        io = BusIO(a, max_drain=3)
        for i in range(5):
            assert io.send(can.Message(arbitration_id=i, is_extended_id=False))
        first, rest = io.drain(), io.drain()
        assert [m.arbitration_id for m in first] == [0, 1, 2]
        assert [m.arbitration_id for m in rest] == [3, 4]
        assert all(m.is_rx is False for m in first + rest)      # its own: not received
        assert io.drain() == [] and a.queue.unfinished_tasks == 0
    finally:
        a.shutdown()


def test_a_closed_bus_and_a_replaced_send_are_honoured():
    a, b = _pair("busio-closed")
    io = BusIO(a)
    calls = []
    a.send = lambda msg, timeout=None: calls.append(msg)
    msg = can.Message(arbitration_id=0x20, is_extended_id=False)
    assert io.send(msg) and calls == [msg] and BusIO(b).drain() == []
    del a.send
    a.shutdown()
    assert not io.send(msg)
    assert io.send_failures == 1 and "closed" in io.last_error.lower()
    b.shutdown()


def test_a_bounded_queue_goes_through_python_can():
    a = can.Bus(interface="virtual", channel="busio-bounded", rx_queue_size=4)
    try:
        assert BusIO(a)._virtual_queue is None
    finally:
        a.shutdown()


def test_an_owned_frame_goes_itself_to_one_receiver_and_copies_to_the_others():
    """Three buses on a channel: the sender's owned frame reaches each other one once, itself
    at one of them, equal everywhere; to itself only with receive_own_messages."""
    proto = Protocol(load_schema())
    for own in (False, True):
        buses = [can.Bus(interface="virtual", channel=f"busio-owned-{own}",
                         preserve_timestamps=True, receive_own_messages=own and k == 0)
                 for k in range(3)]
        try:
            frame = proto.speed_cmd.frame({"Enable": 1, "MotorSpeedCmd": 1.5, "GwCycle": 2}, 3.0)
            assert BusIO(buses[0]).send(frame, owned=True)
            got = [BusIO(b).drain() for b in buses]
        finally:
            for b in buses:
                b.shutdown()
        assert [len(g) for g in got] == [1 if own else 0, 1, 1]
        rx = [m for g in got for m in g]
        assert sum(m is frame for m in rx) == 1
        assert len({id(m) for m in rx}) == len(rx)
        assert all({f: getattr(m, f) for f in FIELDS if f != "is_rx"}
                   == {f: getattr(rx[-1], f) for f in FIELDS if f != "is_rx"} for m in rx)
        assert [m.is_rx for m in rx] == ([False] if own else []) + [True, True]
