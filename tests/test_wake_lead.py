"""The learned wake-up lead (``[timing] spin_s = "auto"``): fed oversleeps, and the clock that
sleeps to ``deadline - lead`` and spins the rest, on a fake time source. Nothing is timed."""

import threading

import numpy as np
import pytest

from eha_hil.config import ConfigError
from eha_hil.settings import settings_errors, settings_from_mapping
from eha_hil.timing.clock import (
    AUTO,
    LEAD_MARGIN_S,
    LEAD_QUANTILE,
    LEAD_WINDOW,
    MAX_LEAD_SHARE,
    MonotonicClock,
    WakeLead,
)
from eha_hil.timing.config import TimingConfig
from eha_hil.timing.scheduler import run_fixed_rate


def _fed(lead: WakeLead, oversleeps) -> WakeLead:
    """As the clock feeds it: a refresh before each sleep, the oversleep after it."""
    for x in oversleeps:
        lead.refresh()
        lead.observe(float(x))
    lead.refresh()
    return lead


def test_the_lead_converges_to_the_quantile_of_the_oversleeps_plus_the_margin():
    rng = np.random.default_rng(1)
    over = rng.gamma(4.0, 8e-6, 5 * LEAD_WINDOW)          # median ~30 us, a tail to ~150 us
    lead = _fed(WakeLead(max_s=3e-4), over)
    recent = over[-LEAD_WINDOW:]
    expected = np.quantile(recent, LEAD_QUANTILE) + LEAD_MARGIN_S
    assert lead.lead_s == pytest.approx(expected, abs=2e-6)
    # it covers all but about 1 % of the recent oversleeps
    assert 0.003 < np.mean(recent > lead.lead_s) < 0.01


def test_before_its_first_estimate_the_lead_is_the_bound_then_it_falls():
    lead = WakeLead(max_s=3e-4, every=100)
    assert lead.lead_s == 3e-4                  # on time from the first cycle
    _fed(lead, [20e-6] * 99)
    assert lead.lead_s == 3e-4                  # not recomputed every sleep
    lead.observe(20e-6)
    assert lead.lead_s == 3e-4                  # nor by the observation itself
    lead.refresh()
    assert lead.lead_s == pytest.approx(20e-6 + LEAD_MARGIN_S)


def test_a_burst_raises_the_lead_and_it_recovers_once_the_burst_leaves_the_window():
    lead = _fed(WakeLead(max_s=3e-4, window=1000, every=100), [30e-6] * 1000)
    settled = lead.lead_s
    _fed(lead, [200e-6] * 100)                 # a tenth of the window 200 us late
    assert lead.lead_s == pytest.approx(200e-6 + LEAD_MARGIN_S)
    _fed(lead, [30e-6] * 900)                   # not gone from the window yet
    assert lead.lead_s == pytest.approx(200e-6 + LEAD_MARGIN_S)
    _fed(lead, [30e-6] * 100)                   # gone: the lead is back where it was
    assert lead.lead_s == pytest.approx(settled)


def test_a_host_stall_beyond_the_bound_does_not_make_the_loop_spin():
    """No lead within the bound meets a 5 ms stall: it is not counted; oversleeps all beyond
    the bound put the lead at the bound, never beyond."""
    lead = _fed(WakeLead(max_s=3e-4, window=1000, every=100), [30e-6] * 1000)
    settled = lead.lead_s
    _fed(lead, [5e-3] * 100)
    assert lead.lead_s == pytest.approx(settled)
    _fed(lead, [5e-3] * 1000)                   # every sleep 5 ms late
    assert lead.lead_s == 3e-4
    _fed(lead, [298e-6] * 1000)                 # within the bound, but with the margin beyond
    assert lead.lead_s == 3e-4


def test_the_lead_is_never_negative_and_stays_within_its_bound():
    lead = _fed(WakeLead(max_s=3e-4, margin_s=0.0, every=10), [-1e-3] * 50)   # early returns
    assert lead.lead_s == 0.0
    lead.limit(1e-4)
    _fed(lead, [1.0] * 1000)
    assert lead.lead_s == 1e-4
    with pytest.raises(ValueError, match="max_s"):
        lead.limit(-1.0)
    with pytest.raises(ValueError, match="quantile"):
        WakeLead(quantile=1.5)


class FakeTime:
    """A time source whose sleeps end ``oversleep`` late and whose every read costs
    ``poll`` seconds (the spin's loop), recording each sleep asked for."""

    def __init__(self, oversleep: float, poll: float = 1e-6):
        self.t = 100.0
        self.oversleep, self.poll = oversleep, poll
        self.sleeps: list[tuple[float, float]] = []    # (asked at, length)
        self.reads = 0

    def now(self) -> float:
        self.t += self.poll
        self.reads += 1
        return self.t

    def sleep(self, seconds: float) -> None:
        self.sleeps.append((self.t, seconds))
        self.t += seconds + self.oversleep


def test_the_clock_sleeps_to_the_deadline_less_the_lead_and_spins_the_rest():
    fake = FakeTime(oversleep=40e-6)
    clock = MonotonicClock(AUTO, now=fake.now, sleep=fake.sleep)
    period = 1e-3
    late = []
    t0 = fake.t + period
    run_fixed_rate(clock, period, lambda deadline, lateness: late.append(lateness),
                   threading.Event(), cycles=300, t0=t0, timer_slack=False)
    assert clock.wake_lead.max_s == pytest.approx(MAX_LEAD_SHARE * period)   # told the period
    # every wait asked to wake the lead before its deadline
    for k, (asked_at, seconds) in enumerate(fake.sleeps[:5]):
        assert asked_at + seconds == pytest.approx(t0 + k * period - MAX_LEAD_SHARE * period,
                                                   abs=3e-6)
    # learned: 40 us of oversleep, 5 us of margin; the last waits wake 45 us early
    assert clock.lead_s == pytest.approx(40e-6 + LEAD_MARGIN_S, abs=2e-6)
    asked_at, seconds = fake.sleeps[-1]
    assert asked_at + seconds == pytest.approx(t0 + 299 * period - clock.lead_s, abs=3e-6)
    # then spun: on time to the poll, never late by the oversleep; no lateness accumulates
    assert max(late) < 3e-6 and len(fake.sleeps) == 300


def test_the_lead_is_recomputed_before_a_sleep_never_between_a_wake_up_and_its_deadline():
    fake = FakeTime(oversleep=40e-6)
    clock = MonotonicClock(AUTO, now=fake.now, sleep=fake.sleep)
    refreshed_before_sleep = []
    refresh = clock.wake_lead.refresh

    def watched():
        refreshed_before_sleep.append(len(fake.sleeps))
        refresh()

    clock.wake_lead.refresh = watched
    run_fixed_rate(clock, 1e-3, lambda d, lateness: None, threading.Event(), cycles=250,
                   t0=fake.t + 1e-3, timer_slack=False)
    assert refreshed_before_sleep == list(range(250))     # wait k: before its sleep k


def test_a_fixed_lead_and_no_lead():
    for spin_s, spun in ((1e-4, True), (0.0, False)):
        fake = FakeTime(oversleep=30e-6)
        clock = MonotonicClock(spin_s, now=fake.now, sleep=fake.sleep)
        late = []
        run_fixed_rate(clock, 1e-3, lambda d, lateness: late.append(lateness), threading.Event(),
                       cycles=50, t0=fake.t + 1e-3, timer_slack=False)
        assert clock.wake_lead is None and clock.lead_s == spin_s
        if spun:
            assert max(late) < 3e-6
        else:                                   # sleeps to the deadline: late by the oversleep
            assert min(late) >= 30e-6


def test_a_stall_does_not_make_the_loop_burst_or_drift():
    """A sleep that ends 2.5 periods late: the deadlines passed are skipped, the next on the
    grid is met again (absolute deadlines: nothing accumulates)."""
    fake = FakeTime(oversleep=20e-6)
    clock = MonotonicClock(AUTO, now=fake.now, sleep=fake.sleep)
    stalls = {150}
    deadlines = []

    def sleep(seconds):
        fake.sleep(seconds)
        if len(fake.sleeps) in stalls:
            fake.t += 2.5e-3

    clock._sleep = sleep
    t0 = fake.t + 1e-3
    missed = run_fixed_rate(clock, 1e-3, lambda d, lateness: deadlines.append((d, lateness)),
                            threading.Event(), cycles=300, t0=t0, timer_slack=False)
    assert missed == 2
    assert all(abs((d - t0) / 1e-3 - round((d - t0) / 1e-3)) < 1e-6 for d, _ in deadlines)
    assert max(late for _, late in deadlines[160:]) < 3e-6


def test_spin_s_in_the_configuration():
    assert TimingConfig().spin_s == AUTO                  # run, the service, the demo
    s = settings_from_mapping({"timing": {"spin_s": 0.0001}})
    assert s.gateway.timing.spin_s == 0.0001
    assert settings_from_mapping({"timing": {"spin_s": 0}}).gateway.timing.spin_s == 0.0
    for bad, words in (("fast", 'must be "auto"'), (-1, ">= 0"), (True, "a number or a string"),
                       (0.002, "a whole period"), (float("inf"), "finite")):
        with pytest.raises(ConfigError) as err:
            settings_from_mapping({"timing": {"spin_s": bad}})
        assert err.value.field == "timing.spin_s" and words in err.value.reason
        assert [e.field for e in settings_errors({"timing": {"spin_s": bad}})] == ["timing.spin_s"]
    with pytest.raises(ConfigError, match="spin_s"):
        MonotonicClock("fast")


def test_check_config_names_a_bad_spin_s(tmp_path, capsys):
    from eha_hil.cli import main

    cfg = tmp_path / "g.toml"
    cfg.write_text('[timing]\nspin_s = "fast"\n')
    assert main(["check-config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "timing.spin_s" in err and 'must be "auto"' in err and "'fast'" in err


@pytest.mark.parametrize("spin_s, learned", [(AUTO, True), (0.0001, False)])
def test_run_reports_its_wake_up_lead(spin_s, learned, capsys):
    """``run``'s summary says how its waits ended: the learned lead within its bound (it starts
    at the bound and a short run may not leave it), or the fixed one as set."""
    import uuid

    from eha_hil.bus.io import BusConfig
    from eha_hil.cli.common import print_run_summary
    from eha_hil.gateway.config import GatewayConfig
    from eha_hil.runs.live import run_gateway

    gw = GatewayConfig(timing=TimingConfig(spin_s=spin_s, cpu_latency_us=-1))
    bus = BusConfig(interface="virtual", channel=f"eha-{uuid.uuid4().hex}")
    s = run_gateway(gw, bus, 0.05, threading.Event()).summary()
    w = s["wake_lead"]
    assert w["spin_s"] == spin_s and w["learned"] is learned
    if learned:
        assert 0.0 <= w["lead_us"] <= MAX_LEAD_SHARE * 1e3 * 1e3 / gw.timing.rate_hz + 1e-9
    else:
        assert w["lead_us"] == pytest.approx(100.0)
    print_run_summary(s)
    assert "wake-up lead: " + ("learned" if learned else "fixed") in capsys.readouterr().out


@pytest.mark.parametrize("config, spin_s, learned", [
    (None, AUTO, True), ("[timing]\nspin_s = 0.0001\n", 0.0001, False),
    ("[timing]\nspin_s = 0\n", 0.0, False)])
def test_sim_waits_with_the_lead_of_its_configuration(tmp_path, capsys, config, spin_s, learned):
    """``eha-hil sim``'s ticks wait as the demo's drive does: the learned lead by default, the
    one ``[timing] spin_s`` of its --config fixes otherwise; its JSON says which."""
    import json
    import uuid

    from eha_hil.cli import main

    args = ["sim", "--interface", "virtual", "--channel", f"eha-{uuid.uuid4().hex}",
            "--duration", "0.05"]
    if config is not None:
        path = tmp_path / "gateway.toml"
        path.write_text(config)
        args += ["--config", str(path)]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["samples_sent"] >= 40
    w = out["wake_lead"]
    assert w["spin_s"] == spin_s and w["learned"] is learned
    if learned:
        # what it learns is WakeLead's (tested above); here only that it learns, within the
        # drive's bound: 50 ticks leave it at the bound it starts from
        assert 0.0 < w["lead_us"] <= MAX_LEAD_SHARE * 1e3 + 1e-9
    else:
        assert w["lead_us"] == pytest.approx(spin_s * 1e6)


def test_sim_refuses_a_lead_of_its_whole_period(tmp_path, capsys):
    """A fixed lead the gateway's 1 kHz allows is the whole period of a 5 kHz drive: refused
    with the field and the reason, before the bus is opened."""
    from eha_hil.cli import main

    path = tmp_path / "gateway.toml"
    path.write_text("[timing]\nspin_s = 0.0005\n")
    assert main(["sim", "--interface", "virtual", "--channel", "unused", "--rate", "5000",
                 "--duration", "0.01", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert "timing.spin_s" in err and "the drive's whole period at --rate 5000 (0.0002 s)" in err
