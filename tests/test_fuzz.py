"""Fuzzing the gateway's receive path: 100 000 random and mutated frames, seeded."""

import numpy as np

from eha_hil.gateway.config import GatewayConfig
from eha_hil.protocol import FrameReceiver, Protocol, Rejection, load_schema
from eha_hil.protocol.fuzz import FrameFuzzer, FuzzedDrain, run_fuzzed_lockstep
from eha_hil.runs.lockstep import run_lockstep
from eha_hil.safety.config import SafetyConfig
from sim_target.node import DriveConfig
from sim_target.plant import PlantConfig

PER_CYCLE = 50
DURATION = 2.0
# Faults from rejections off: this test is about what a bad frame can do to the command.
NO_TRIP = SafetyConfig(bad_frame_limit=10**9)


def run(fuzz_seed=None):
    r, fuzzer, drained = run_fuzzed_lockstep(DURATION, fuzz_seed, PER_CYCLE,
                                             GatewayConfig(safety=NO_TRIP))
    return r, {"fuzzer": fuzzer, "drained": drained}


def test_no_bad_frame_changes_the_command_and_the_counters_add_up():
    clean, _ = run()
    fuzzed, state = run(fuzz_seed=2026)
    n_fuzz = sum(state["fuzzer"].made.values())
    assert n_fuzz == PER_CYCLE * round(DURATION * 1000) >= 100_000
    assert all(v > 5_000 for v in state["fuzzer"].made.values())     # every kind, plenty
    # no exception escaped (the run completed every cycle) and the command is untouched
    assert fuzzed.rows.size == clean.rows.size
    assert np.array_equal(clean.rows["command"], fuzzed.rows["command"])
    assert np.array_equal(clean.rows["y"], fuzzed.rows["y"], equal_nan=True)
    assert fuzzed.gateway.fault_events == []
    rx = fuzzed.gateway.receiver
    # every drained frame is accounted for exactly once
    assert sum(rx.accepted.values()) + rx.ignored + rx.rejected_total == state["drained"]
    clean_rx = clean.gateway.receiver
    # only the genuine encoder samples got through. A replayed EHA_DRIVE_STATUS can pass E2E
    # profile 2 when its 4-bit counter happens to fit (the status has no sample number): it
    # can only ever stop the loop (a FAULT state latches, nothing else is acted on).
    assert rx.accepted["EHA_ENCODER"] == clean_rx.accepted["EHA_ENCODER"]
    assert rx.accepted["EHA_DRIVE_STATUS"] >= clean_rx.accepted["EHA_DRIVE_STATUS"]
    assert rx.rejected_total >= 0.75 * n_fuzz      # the rest: ignored (other nodes' IDs)
    for reason in (Rejection.E2E_CRC, Rejection.WRONG_DLC, Rejection.UNKNOWN_ID,
                   Rejection.REMOTE_FRAME, Rejection.ERROR_FRAME, Rejection.SAMPLE_SEQ):
        assert sum(c for (_, r), c in rx.rejected.items() if r == reason) > 0, reason


def test_with_the_default_limits_a_flood_of_bad_frames_is_a_fault_with_a_safe_stop():
    def hook(k, gateway, drive):
        if k == 1500:
            gateway.io.drain = FuzzedDrain(gateway.io.drain, FrameFuzzer(gateway.protocol, 7),
                                           PER_CYCLE)

    r = run_lockstep(GatewayConfig(), PlantConfig.preset("realistic"), DriveConfig(), 2.0,
                     on_cycle=hook)
    first = r.gateway.fault_events[0]
    assert 1.5 <= first.t <= 1.502
    assert np.all(r.rows["command"][r.rows["t"] >= first.t] == 0.0)


def test_receiver_alone_never_raises_on_any_frame():
    proto = Protocol(load_schema())
    rx = FrameReceiver(proto, ("EHA_ENCODER", "EHA_DRIVE_STATUS", "EHA_RESET_REQ"))
    fuzzer = FrameFuzzer(proto, seed=11)
    for _ in range(200):
        fuzzer.observe(proto.encoder.frame({"EncoderStatus": 0, "Position": 0.001,
                                            "SampleTime": 1, "SampleSeq": 1}))
    frames = fuzzer.frames(100_000, timestamp=0.0)
    for f in frames:
        rx.classify(f)
    assert sum(rx.accepted.values()) + rx.ignored + rx.rejected_total == len(frames)


def test_corrupted_live_samples_that_pass_the_crc_move_the_position_by_a_bounded_amount():
    """CRC-8 misses about 1 in 256 multi-bit corruptions. A corrupted copy of the genuine
    sample, arriving in its place, is then caught by the sequence and plausibility checks
    unless the position it carries lies within what the piston could have moved."""
    from eha_hil.bus.io import BusIO
    from eha_hil.gateway.cycle import Gateway
    from eha_hil.safety.supervisor import PLAUSIBLE_MARGIN_M

    proto = Protocol(load_schema())
    rng = np.random.Generator(np.random.PCG64(5))
    passed_crc = used = 0
    worst = 0.0
    gw = Gateway(GatewayConfig(), proto, BusIO(None))
    for trial in range(20_000):
        gw._sequence.reset()
        y0 = 0.004
        for k in range(3):          # three genuine samples: the sequence and the last position
            gw._fresh_sample(_received(proto, k, y0), k * 1e-3, 0.0)
        gw.supervisor.reset()
        gw.supervisor.plausible(y0, 2e-3, 2e-3)      # the last position used
        genuine = proto.encoder.encode({"EncoderStatus": 0, "Position": y0 + 1e-5,
                                        "SampleTime": 3000, "SampleSeq": 3}, 3)
        data = bytearray(genuine)
        for bit in rng.choice(64, size=int(rng.integers(2, 9)), replace=False):
            data[bit // 8] ^= 1 << (bit % 8)
        values = proto.encoder.decode(bytes(data))
        if isinstance(values, Rejection):
            continue
        passed_crc += 1
        got = gw.receiver.classify(_msg(proto, data, 3e-3))
        if isinstance(got, Rejection) or got is None:
            continue
        fresh = gw._fresh_sample(got, 3e-3, 0.0)
        if fresh is None or isinstance(fresh, Rejection):
            continue
        reach = gw.supervisor.reach_speed * 1e-3 + PLAUSIBLE_MARGIN_M
        if abs(fresh[0] - y0) > reach:
            continue                # the plausibility check of _receive rejects it
        used += 1
        worst = max(worst, abs(fresh[0] - (y0 + 1e-5)))
    assert 20 < passed_crc < 250          # about 1/256 of 20 000
    assert used <= passed_crc
    assert worst <= 0.85 * 1e-3 + PLAUSIBLE_MARGIN_M + 1e-5


def _received(proto, k, y):
    from eha_hil.protocol import Received

    data = proto.encoder.encode({"EncoderStatus": 0, "Position": y, "SampleTime": k * 1000,
                                 "SampleSeq": k}, k)
    return Received("EHA_ENCODER", proto.encoder.decode(data), k * 1e-3, _msg(proto, data, k))


def _msg(proto, data, t):
    import can

    return can.Message(arbitration_id=proto.encoder.frame_id, data=bytes(data),
                       is_extended_id=False, timestamp=t)
