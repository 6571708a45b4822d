"""The seventh round: the in-position window's damping cap (the hold under encoder noise)."""

import dataclasses

import pytest

from eha_hil.config import ConfigError
from eha_hil.control.backstepping import ESOBacksteppingController, InPositionGains
from eha_hil.control.gains import IN_POSITION_KD_MAX, PRESETS, GainPreset
from eha_hil.control.limits import UNLIMITED
from eha_hil.simulation import SimulationConfig, simulate
from sim_target.plant import PlantConfig

G0 = 24.69
NOISY = PlantConfig.preset("realistic", encoder_noise=2e-6)


def _window(base: str, **in_position) -> GainPreset:
    p = PRESETS[base]
    ip = dataclasses.replace(p.eso.in_position, **in_position)
    return dataclasses.replace(p, name=f"{base}-{'-'.join(in_position)}",
                               eso=dataclasses.replace(p.eso, in_position=ip))


def _hold_pp(preset: GainPreset, plant: PlantConfig, rate: float) -> float:
    known = preset.name in PRESETS
    PRESETS[preset.name] = preset
    try:
        return simulate(SimulationConfig(scenario="hold", duration=4.0, rate_hz=rate,
                                         gains=preset.name, plant=plant)
                        ).summary()["position_pp_m"]
    finally:
        if not known:
            del PRESETS[preset.name]


def test_window_options_named_when_invalid():
    with pytest.raises(ConfigError, match="in_position.kd_max"):
        InPositionGains(5.0, 80.0, 480.0, kd_max=-1.0)


def test_damping_cap_is_in_the_rate_presets():
    for name in ("1khz", "2khz", "1khz-plus", "2khz-plus"):
        assert PRESETS[name].eso.in_position.kd_max == IN_POSITION_KD_MAX
    for name in ("1khz-basic", "paper"):
        assert PRESETS[name].eso.in_position is None


def test_window_law_uses_the_cap_and_the_check_probes_up_to_it():
    ctl = ESOBacksteppingController(PRESETS["1khz"].eso, G0, 1e-3, UNLIMITED)
    ctl.reset(0.0)
    ctl.in_position = True   # a large d: the rule would take kd to its cap of 170/s
    _, kd = ctl.law((0.0, 0.0, 0.0, 900.0), (0.0, 0.0, 0.0, 0.0), moving=False)
    assert kd == IN_POSITION_KD_MAX
    probed = [p for p in ctl.check_points() if "in position" in p[0]]
    assert max(float(label.split(",")[0][3:]) for label, _ in probed) == \
        pytest.approx(IN_POSITION_KD_MAX, rel=1e-3)


@pytest.mark.parametrize("rate, now_max, old_min", [(1000.0, 4e-6, 30e-6),
                                                    (2000.0, 14e-6, 17e-6)])
def test_damping_cap_brings_the_noisy_hold_down_and_off_gives_the_old_figure(rate, now_max,
                                                                            old_min):
    # 2 um of encoder noise over 4 s: 1 kHz 2.1 um (41.5 at the rule's cap), 2 kHz 10.6 (20.0)
    base = f"{rate / 1000:g}khz"
    now = _hold_pp(PRESETS[base], NOISY, rate)
    old = _hold_pp(_window(base, kd_max=None), NOISY, rate)
    assert now < now_max < old_min < old


def test_damping_cap_off_gives_the_sixth_rounds_hold():
    assert _hold_pp(_window("1khz", kd_max=None), PlantConfig.preset("realistic"),
                    1000.0) < 0.5e-6   # 0.33 um
