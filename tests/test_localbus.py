"""The socket-pair bus of the demo's drive process: frames intact, errors counted, not lost."""

import time

import can
import pytest

from eha_hil.bus.io import BusIO
from eha_hil.bus.local import SocketPairBus, socket_pair
from eha_hil.protocol import Protocol, load_schema
from eha_hil.protocol.codec import Frame


@pytest.fixture
def pair():
    a, b = (SocketPairBus(s) for s in socket_pair())
    yield a, b
    a.shutdown()
    b.shutdown()


def test_every_kind_of_classic_frame_arrives_as_sent(pair):
    a, b = pair
    proto = Protocol(load_schema())
    sent = [proto.speed_cmd.frame({"Enable": 1, "MotorSpeedCmd": -7.25, "GwCycle": 3}),
            can.Message(arbitration_id=0x1ABCDEF0, data=b"\x01\x02\x03", is_extended_id=True),
            can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=4, is_extended_id=False),
            can.Message(arbitration_id=0, is_error_frame=True, is_extended_id=False),
            can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False)]
    t0 = time.time()
    for msg in sent:
        a.send(msg)
    got = BusIO(b).drain()
    assert len(got) == len(sent)
    for tx, rx in zip(sent, got):
        assert (rx.arbitration_id, rx.is_extended_id, rx.is_remote_frame, rx.is_error_frame,
                rx.dlc) == (tx.arbitration_id, tx.is_extended_id, tx.is_remote_frame,
                            tx.is_error_frame, tx.dlc)
        assert bytes(rx.data or b"") == (b"" if tx.is_remote_frame else bytes(tx.data))
        assert t0 <= rx.timestamp <= time.time() and rx.is_rx
    # the protocol's frames come as Frames, and decode as sent
    assert type(got[0]) is Frame and type(got[4]) is Frame
    assert proto.speed_cmd.decode(got[0].data)["MotorSpeedCmd"] == pytest.approx(-7.25, abs=1e-2)
    assert BusIO(a).drain() == []       # nothing comes back to the sender


def test_recv_waits_and_times_out(pair):
    a, b = pair
    t0 = time.perf_counter()
    assert b.recv(0.05) is None
    assert time.perf_counter() - t0 >= 0.04
    a.send(can.Message(arbitration_id=0x55, is_extended_id=False, data=b"\x09"))
    assert b.recv(1.0).data == b"\x09"


def test_a_full_buffer_and_a_closed_peer_are_counted_not_raised(pair):
    a, b = pair
    io = BusIO(a)
    msg = can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False)
    for _ in range(100_000):          # the peer never reads: its buffer fills
        if not io.send(msg):
            break
    assert io.send_failures == 1 and "buffer is full" in io.last_error
    assert len(BusIO(b).drain()) == 256 and b.recv(0.0) is not None   # all kept, in order
    b.shutdown()
    assert not io.send(msg) and io.send_failures == 2
    rx = BusIO(a)
    rx.drain()
    assert rx.receive_failures == 1 and "closed" in rx.last_error


def test_frames_sent_before_the_peer_closed_are_drained_first(pair):
    """The demo drains the drive's last frames after its process ended: they arrive, the
    close is reported by the next drain."""
    a, b = pair
    for i in range(3):
        b.send(can.Message(arbitration_id=0x120, data=bytes([i]) * 8, is_extended_id=False))
    b.shutdown()
    io = BusIO(a)
    got = io.drain()
    assert [m.data[0] for m in got] == [0, 1, 2] and io.receive_failures == 0
    assert io.drain() == [] and io.receive_failures == 1 and "closed" in io.last_error


def test_the_mirror_sees_both_directions():
    mirror_channel = "localbus-mirror"
    with can.Bus(interface="virtual", channel=mirror_channel, preserve_timestamps=True) as m, \
            can.Bus(interface="virtual", channel=mirror_channel) as log:
        ends = socket_pair()
        a = SocketPairBus(ends[0], mirror=m)
        b = SocketPairBus(ends[1])
        try:
            a.send(can.Message(arbitration_id=0x100, data=b"\x01", is_extended_id=False))
            b.send(can.Message(arbitration_id=0x120, data=b"\x02", is_extended_id=False))
            assert b.recv(1.0).arbitration_id == 0x100
            assert BusIO(a).drain()[0].arbitration_id == 0x120
            seen = [log.recv(1.0) for _ in range(2)]
            assert [x.arbitration_id for x in seen] == [0x100, 0x120]
            assert seen[0].timestamp <= seen[1].timestamp <= time.time()
        finally:
            a.shutdown(), b.shutdown()


def test_only_a_seqpacket_unix_socket_is_taken():
    import socket
    s1, s2 = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    with pytest.raises(can.CanInitializationError):
        SocketPairBus(s1)
    s1.close(), s2.close()
